#!/usr/bin/env python3
"""Per-image throughput of `monoscene predict` over many NYUv2 images: one process for a
folder of N images (the model loaded once) against N processes of one image each (each
loading it), alternating round by round. Wall time of each child from start to exit, as a
user waits for it; peak RSS from the child's own rusage.

The images are N copies of the NYUv2 sample (`NAME_color.jpg` with its scan `NAME.bin`
beside it), so every forward does the same work. Any NYUv2 checkpoint serves; the official
network with the reference's synthetic weights is written by the example:

    cargo build --release -p monoscene-cli
    cargo run --release --example synthetic_checkpoint -- nyu /tmp/nyu_synth.safetensors
    python3 benches/predict_many.py --checkpoint /tmp/nyu_synth.safetensors [--images 10] [--rounds 1]
"""
import argparse
import os
import resource
import shutil
import subprocess
import tempfile
import time

here = os.path.dirname(os.path.abspath(__file__))
root = os.path.dirname(here)
binary = os.path.join(root, "target", "release", "monoscene")
sample = os.path.join(root, "monoscene-data", "tests", "fixtures", "NYUtest")


def timed(cmd):
    """(seconds, peak RSS in MiB) of one child."""
    t = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(p.pid, 0)
    secs = time.perf_counter() - t
    err = p.stderr.read().decode(errors="replace")
    p.stderr.close()
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{err}")
    return secs, usage.ru_maxrss / 1024


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--images", type=int, default=10)
    ap.add_argument("--rounds", type=int, default=1)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = os.path.join(tmp, "images")
        os.makedirs(folder)
        for k in range(a.images):
            shutil.copy(os.path.join(sample, "NYU0001_0000_color.jpg"), os.path.join(folder, f"IMG{k:04}_color.jpg"))
            shutil.copy(os.path.join(sample, "NYU0001_0000.bin"), os.path.join(folder, f"IMG{k:04}.bin"))
        base = [binary, "--quiet", "predict", "--checkpoint", a.checkpoint]
        many, single = [], []
        for r in range(a.rounds):
            out = os.path.join(tmp, f"many{r}")
            many.append(timed(base + ["--image", folder, "--out", out]))
            runs = []
            for k in range(a.images):
                img = os.path.join(folder, f"IMG{k:04}_color.jpg")
                runs.append(timed(base + ["--image", img, "--out", os.path.join(tmp, f"one{r}")]))
            single.append((sum(s for s, _ in runs), max(m for _, m in runs)))
            print(f"round {r + 1}: one process {many[-1][0]:.1f} s, {a.images} processes {single[-1][0]:.1f} s", flush=True)
    n = a.images
    m = min(s for s, _ in many)
    s = min(t for t, _ in single)
    print(f"{n} NYUv2 images, best of {a.rounds} round(s):")
    print(f"  one process, the folder: {m:.1f} s ({m / n:.2f} s an image, {n / m:.3f} images/s), peak RSS {max(x for _, x in many):.0f} MiB")
    print(f"  {n} processes, one image each: {s:.1f} s ({s / n:.2f} s an image, {n / s:.3f} images/s), peak RSS {max(x for _, x in single):.0f} MiB")
    print(f"  per-image time, folder over single runs: {m / s:.2f}")


if __name__ == "__main__":
    main()
