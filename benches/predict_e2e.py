#!/usr/bin/env python3
"""`monoscene predict` end to end against the reference's own way to the same labels: a fresh
Python process that imports torch and the reference, `torch.load`s the checkpoint, builds the
network, loads the state dict, reads and normalizes the image and runs the forward and the
argmax. Each side is a child process, timed from its start to its exit (what a user waits
for), alternating round by round. Peak RSS comes from each child's own rusage (`wait4`).

The checkpoint is the official NYUv2 network (B7, feature 200) in the official Lightning
layout (`state_dict` with `net_rgb.` / `net_3d_decoder.` keys and `hyper_parameters`),
written by torch itself with PyTorch's default initialisation (`--write-checkpoint`; timing
only). Ours reads that same file, the NYUv2 sample image and its scan (the camera), and writes
its labels, rendering and point cloud. The reference side uses the Rust bench's pseudo-random
projection instead of projecting the scan: that spares it a step ours does.

Usage (from the workspace root, with a venv holding torch 2.15 and geffnet):

    cargo build --release -p monoscene-cli
    python benches/predict_e2e.py --reference REF [--rounds 3] [--threads 2] \\
        [--checkpoint /tmp/monoscene_nyu_torch.ckpt]
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

here = os.path.dirname(os.path.abspath(__file__))
root = os.path.dirname(here)
binary = os.path.join(root, "target", "release", "monoscene")
sample = os.path.join(root, "monoscene-data", "tests", "fixtures", "NYUtest")
IMAGE = os.path.join(sample, "NYU0001_0000_color.jpg")
SCAN = os.path.join(sample, "NYU0001_0000.bin")


def write_checkpoint(reference, path):
    import torch

    sys.path.insert(0, here)
    import torch_model as tm
    tm.use_reference(reference)

    dataset, _, n_classes, feature, project_scale, scene = tm.MODELS["nyu"]
    torch.manual_seed(0)
    model = tm.build_model(dataset, n_classes, feature, project_scale, scene)
    hp = {"dataset": "NYU", "n_classes": n_classes, "feature": feature,
          "project_scale": project_scale, "full_scene_size": scene, "n_relations": 4,
          "context_prior": True, "project_res": ["1", "2", "4", "8"]}
    torch.save({"state_dict": model.state_dict(), "hyper_parameters": hp}, path)


def reference_predict(reference, path, threads):
    """The reference's load + forward (run as a child: `--stage reference`)."""
    import numpy as np
    import torch
    from PIL import Image

    sys.path.insert(0, here)
    import torch_model as tm
    tm.use_reference(reference)

    torch.set_num_threads(threads)
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    hp = ckpt["hyper_parameters"]
    model = tm.build_model(hp["dataset"], hp["n_classes"], hp["feature"], hp["project_scale"],
                           tuple(hp["full_scene_size"]))
    model.load_state_dict(ckpt["state_dict"])
    model.eval()
    img = np.asarray(Image.open(IMAGE).convert("RGB"), dtype=np.float32) / 255.0
    mean, std = np.array([0.485, 0.456, 0.406]), np.array([0.229, 0.224, 0.225])
    img = torch.from_numpy(((img - mean) / std).astype(np.float32)).permute(2, 0, 1)[None]
    h, w = img.shape[2:]
    scene = hp["full_scene_size"]
    pix, fov = tm.projection(scene[0] * scene[1] * scene[2], h, w)
    with torch.inference_mode():
        x_rgb = tm.forward_2d(model, img)
        batch = {"img": img, "projected_pix_1": [pix], "fov_mask_1": [fov]}
        out = tm.forward_3d(model, x_rgb, batch, 1)["ssc_logit"]
        labels = out.argmax(1).numpy().astype(np.uint8)
    assert labels.shape == (1, *scene), labels.shape


def timed(cmd, env=None):
    """Wall seconds and peak RSS (MiB) of the child `cmd`."""
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    err = p.stderr.read().decode()
    p.returncode = os.waitstatus_to_exitcode(status)
    if p.returncode != 0:
        sys.exit("%s failed (%d): %s" % (cmd[0], p.returncode, err[-2000:]))
    return wall, usage.ru_maxrss / 1024, err


def cpu():
    name, flags = "unknown", set()
    with open("/proc/cpuinfo") as f:
        for line in f:
            if line.startswith("model name") and name == "unknown":
                name = line.split(":", 1)[1].strip()
            if line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
    isa = "avx512" if "avx512f" in flags else "avx2" if "avx2" in flags else "generic"
    return name, isa


def summary(a, ours, theirs):
    """The JSON line of a run: the CPU, the rounds' seconds, medians, ratio and peak RSS of
    `ours` and `theirs` (lists of (seconds, MiB))."""
    import torch

    name, isa = cpu()
    med = lambda xs: statistics.median(x[0] for x in xs)  # noqa: E731
    return {
        "cpu": name, "isa": os.environ.get("MONOSCENE_ISA", isa), "threads": a.threads,
        "torch": torch.__version__, "rounds": a.rounds,
        "ours_s": [round(x[0], 2) for x in ours], "reference_s": [round(x[0], 2) for x in theirs],
        "ours_median_s": round(med(ours), 2), "reference_median_s": round(med(theirs), 2),
        "ratio": round(med(ours) / med(theirs), 3),
        "ours_peak_rss_mb": round(max(x[1] for x in ours)),
        "reference_peak_rss_mb": round(max(x[1] for x in theirs)),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reference", required=True, help="a checkout of astra-vision/MonoScene")
    ap.add_argument("--checkpoint", default="/tmp/monoscene_nyu_torch.ckpt")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--stage", choices=["write", "reference"], help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.stage == "write":
        return write_checkpoint(a.reference, a.checkpoint)
    if a.stage == "reference":
        return reference_predict(a.reference, a.checkpoint, a.threads)
    me = [sys.executable, os.path.abspath(__file__), "--reference", a.reference,
          "--checkpoint", a.checkpoint, "--threads", str(a.threads)]
    if not os.path.exists(a.checkpoint):
        subprocess.run(me + ["--stage", "write"], check=True)
    env = dict(os.environ, RAYON_NUM_THREADS=str(a.threads))
    ours, theirs, stages = [], [], ""
    with tempfile.TemporaryDirectory() as out:
        ours_cmd = [binary, "predict", "--checkpoint", a.checkpoint, "--preset", "nyu",
                    "--image", IMAGE, "--scan", SCAN, "--out", out, "--verbose"]
        for r in range(a.rounds):
            w, rss, err = timed(ours_cmd, env)
            stages = [line for line in err.splitlines() if line.startswith("times:")][-1]
            ours.append((w, rss))
            print("round %d: ours %.1f s (%.0f MiB)" % (r, w, rss), file=sys.stderr, flush=True)
            w, rss, _ = timed(me + ["--stage", "reference"])
            theirs.append((w, rss))
            print("round %d: reference %.1f s (%.0f MiB)" % (r, w, rss), file=sys.stderr,
                  flush=True)
    print(json.dumps({**summary(a, ours, theirs), "ours_last_stages": stages}))


if __name__ == "__main__":
    main()
