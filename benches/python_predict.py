#!/usr/bin/env python3
"""The Python package's `Predictor.load` + `predict` against the reference's load + forward, in
the same script on the same machine: each side a fresh Python process timed from its start to
its exit, alternating round by round, with its peak RSS (from `wait4`). The checkpoint and the
reference side are those of `predict_e2e.py` (the official NYUv2 network in the official
Lightning layout, written by torch; the NYUv2 sample image and its scan).

The reference's own package is also named `monoscene`, so the two sides run in two
environments: this script and the reference in one with torch and geffnet, ours in the one
`--ours-python` names (where `pip install ./monoscene-py` put the package).

Usage (from the workspace root):

    python benches/python_predict.py --reference REF --ours-python VENV/bin/python \\
        [--rounds 3] [--threads 2]
"""
import argparse
import json
import os
import subprocess
import sys

here = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, here)
import predict_e2e as e2e  # noqa: E402  (its checkpoint, reference side, timing and CPU name)


def ours(path, threads):
    """The package's load + predict (run as a child: `--stage ours`)."""
    import monoscene

    p = monoscene.Predictor.load(path, threads=threads)
    labels = p.predict(e2e.IMAGE, monoscene.Camera.nyu_scan(e2e.SCAN))
    assert labels.shape == p.grid_shape, labels.shape


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reference", required=True, help="a checkout of astra-vision/MonoScene")
    ap.add_argument("--checkpoint", default="/tmp/monoscene_nyu_torch.ckpt")
    ap.add_argument("--ours-python", default=sys.executable,
                    help="the Python with the monoscene package installed")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--stage", choices=["ours"], help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.stage == "ours":
        return ours(a.checkpoint, a.threads)
    me = [a.ours_python, os.path.abspath(__file__), "--reference", a.reference,
          "--checkpoint", a.checkpoint, "--threads", str(a.threads)]
    theirs_cmd = [sys.executable, os.path.join(here, "predict_e2e.py"), "--reference",
                  a.reference, "--checkpoint", a.checkpoint, "--threads", str(a.threads)]
    if not os.path.exists(a.checkpoint):
        subprocess.run(theirs_cmd + ["--stage", "write"], check=True)
    mine, theirs = [], []
    for r in range(a.rounds):
        w, rss, _ = e2e.timed(me + ["--stage", "ours"])
        mine.append((w, rss))
        print("round %d: ours %.1f s (%.0f MiB)" % (r, w, rss), file=sys.stderr, flush=True)
        w, rss, _ = e2e.timed(theirs_cmd + ["--stage", "reference"])
        theirs.append((w, rss))
        print("round %d: reference %.1f s (%.0f MiB)" % (r, w, rss), file=sys.stderr, flush=True)
    print(json.dumps(e2e.summary(a, mine, theirs)))


if __name__ == "__main__":
    main()
