#!/usr/bin/env python3
"""Whole-network forward of ours against the PyTorch reference, in one script on one machine:
`bench_model` and `benches/torch_model.py` alternate (round by round, so both see the same
machine state) for NYUv2 and SemanticKITTI, then a table of medians and ratios (Rust / PyTorch;
< 1 is faster) with the CPU and the kernel path each Rust figure came from.

Usage (from the workspace root, with a venv holding torch 2.15 and geffnet):

    cargo build --release -p monoscene-model --example bench_model
    python benches/compare_model.py --reference REF [--rounds 2] [--runs 1] [--model nyu,kitti]
        [--isa avx2,avx512]    # kernel paths of ours to run (MONOSCENE_ISA); default: detected

REF is a checkout of astra-vision/MonoScene. Each round runs every path of ours and PyTorch
once per model (each with one untimed warm-up and `--runs` timed forwards).
"""
import argparse
import json
import os
import statistics
import subprocess
import sys

here = os.path.dirname(os.path.abspath(__file__))
root = os.path.dirname(here)
rust = os.path.join(root, "target", "release", "examples", "bench_model")


def cpu():
    name, flags = "unknown", set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name") and name == "unknown":
                    name = line.split(":", 1)[1].strip()
                if line.startswith("flags") and not flags:
                    flags = set(line.split(":", 1)[1].split())
    except OSError:
        pass
    wide = sorted(f for f in flags if f.startswith("avx512") or f.startswith("amx"))
    return f"{name}, {os.cpu_count()} cores, " + (" ".join(wide) if wide else "no AVX-512")


def run(cmd, env=None):
    out = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if out.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed:\n{out.stderr[-2000:]}")
    return [json.loads(l) for l in out.stdout.splitlines() if l.startswith("{")]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--reference", required=True)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--runs", type=int, default=1)
    ap.add_argument("--model", default="nyu,kitti")
    ap.add_argument("--isa", default="")
    a = ap.parse_args()
    paths = [p for p in a.isa.split(",") if p] or [None]
    results = {}
    for r in range(a.rounds):
        for model in a.model.split(","):
            for isa in paths:
                env = dict(os.environ)
                if isa:
                    env["MONOSCENE_ISA"] = isa
                for d in run([rust, "--model", model, "--runs", str(a.runs)], env):
                    key = (model, "rust " + d["isa"])
                    results.setdefault(key, []).append(d)
                    print(json.dumps({"round": r, **d}), flush=True)
            for d in run([sys.executable, os.path.join(here, "torch_model.py"), "--reference",
                          a.reference, "--model", model, "--runs", str(a.runs)]):
                results.setdefault((model, "torch"), []).append(d)
                print(json.dumps({"round": r, "impl": "torch", **d}), flush=True)
    med = lambda ds, k: statistics.median(x for d in ds for x in (d["times_s"] if k == "all" else [d[k]]))
    print(f"\nCPU: {cpu()}; threads {results[next(iter(results))][0]['threads']}")
    print("| model | implementation | forward s | 2D s | 3D s | peak RSS MB | / PyTorch |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: |")
    for model in a.model.split(","):
        t = med(results[(model, "torch")], "all")
        for (m, impl), ds in sorted(results.items()):
            if m != model:
                continue
            f = med(ds, "all")
            print(f"| {model} | {impl} | {f:.2f} | {med(ds, 'median_2d_s'):.2f} | "
                  f"{med(ds, 'median_3d_s'):.2f} | {max(d['peak_rss_mb'] for d in ds):.0f} | {f / t:.2f} |")


if __name__ == "__main__":
    main()
