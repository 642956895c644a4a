#!/usr/bin/env python3
"""Runs the Rust op benchmark and the PyTorch one case by case, interleaved (so both see the
same machine state), and prints a table of time ratios (Rust / PyTorch; < 1 means faster).

Usage (from the workspace root, with a venv holding torch 2.15):
  cargo build --release -p monoscene-model --example bench_ops
  /work/venv-ref/bin/python monoscene-model/benches/compare_ops.py [--runs 3] [--only a,b]
"""
import argparse, json, os, subprocess, sys

here = os.path.dirname(os.path.abspath(__file__))
root = os.path.dirname(os.path.dirname(here))
rust = os.path.join(root, "target", "release", "examples", "bench_ops")


def lines(cmd):
    out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
    return [json.loads(l) for l in out.splitlines() if l.startswith("{")]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--only", default="")
    a = ap.parse_args()
    cases = subprocess.run([rust, "--list"], capture_output=True, text=True, check=True).stdout.split()
    if a.only:
        cases = [c for c in cases if c in a.only.split(",")]
    rows = []
    for c in cases:
        r = {(d["pass"]): d for d in lines([rust, "--case", c, "--runs", str(a.runs)])}
        t = {(d["pass"]): d for d in lines([sys.executable, os.path.join(here, "torch_ops.py"),
                                             "--case", c, "--runs", str(max(a.runs, 3))])}
        for p in ("forward", "backward"):
            row = {"op": c, "pass": p, "rust_ms": r[p]["median_ms"], "torch_ms": t[p]["median_ms"],
                   "ratio": round(r[p]["median_ms"] / t[p]["median_ms"], 3),
                   "rust_gflops": r[p]["gflops"], "torch_gflops": t[p]["gflops"],
                   "rust_rss_mb": r[p]["peak_rss_mb"], "torch_rss_mb": t[p]["peak_rss_mb"]}
            rows.append(row)
            print(json.dumps(row), flush=True)
    print("\n| op | pass | rust ms | torch ms | rust/torch | rust RSS MB | torch RSS MB |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: |")
    for r in rows:
        print(f"| {r['op']} | {r['pass']} | {r['rust_ms']:.1f} | {r['torch_ms']:.1f} | {r['ratio']:.2f} | "
              f"{r['rust_rss_mb']:.0f} | {r['torch_rss_mb']:.0f} |")


if __name__ == "__main__":
    main()
