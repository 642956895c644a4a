#!/usr/bin/env python3
"""PyTorch CPU reference timings for the heavy MonoScene ops.

Our own benchmark script (not reference code): it times the same ops the
Rust/candle port implements, so the two can be compared on the same machine.

Each case is timed for two passes, f32, torch.set_num_threads(THREADS):
  forward   y = op(x, w) under torch.no_grad()
  backward  d/d(x, w) of sum(y * g) for a fixed random g, i.e.
            loss = sum(y * g); loss.backward(). Only the backward call is timed;
            the forward that builds the graph runs outside the timer.
Warm-up: one untimed run, then the median of --runs timed runs (default 5,
at least 3). If the warm-up took longer than --slow-s seconds (default 20),
the run count is cut so the pass stays within about 3 * --slow-s seconds
(at least 1 run); the "runs" field says how many were used.

gflops = 2 * MACs / time (forward); backward counts 2x the forward flops
(grad wrt input + grad wrt weight). Convs have no bias.

Output: one JSON line per case and pass on stdout:
  {"op", "shape", "pass", "median_ms", "gflops", "peak_rss_mb",
   "base_rss_mb", "runs", "threads"}
peak_rss_mb is getrusage(RUSAGE_SELF).ru_maxrss of the process that ran the
pass; base_rss_mb is the same taken just before the case's tensors were made
(after importing torch), so peak - base is roughly the case's own memory.

Usage:
  torch_ops.py                      driver: every case, each pass in a fresh
                                    subprocess (meaningful per-pass peak RSS)
  torch_ops.py --only a,b           driver over a subset of cases
  torch_ops.py --case NAME [--pass forward|backward|both]
                                    run one case in this process
  torch_ops.py --list               list the cases and their full shapes
  --smoke                           tiny shapes (checks the script, not speed)
  --threads N (default 2)  --runs N (default 5)  --slow-s S (default 20)
"""

import argparse
import json
import math
import os
import resource
import statistics
import subprocess
import sys
import time


def _rss_mb():
    # Linux: ru_maxrss is in KiB.
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _fmt(shape):
    return "x".join(str(s) for s in shape)


def tf_same_pad(size, k, s, d=1):
    """TF 'SAME' padding for one dimension: (before, after), extra at the end."""
    total = max((math.ceil(size / s) - 1) * s + (k - 1) * d + 1 - size, 0)
    return total // 2, total - total // 2


# name -> spec. kind: conv3d | convT3d | dw2d | conv2d.
# in: input shape (N, C, ...), cout, k, stride, pad, dil, outpad.
CASES = {
    "conv3d_c64_d1": dict(kind="conv3d", full=(1, 64, 128, 128, 16), smoke=(1, 8, 8, 8, 4),
                          cout=64, smoke_cout=8, k=3, stride=1, pad=1, dil=1),
    "conv3d_c64_d3": dict(kind="conv3d", full=(1, 64, 128, 128, 16), smoke=(1, 8, 8, 8, 4),
                          cout=64, smoke_cout=8, k=3, stride=1, pad=3, dil=3),
    "conv3d_c32_full": dict(kind="conv3d", full=(1, 32, 256, 256, 32), smoke=(1, 4, 16, 16, 4),
                            cout=32, smoke_cout=4, k=3, stride=1, pad=1, dil=1),
    "conv3d_head_c200_d3": dict(kind="conv3d", full=(1, 200, 60, 36, 60), smoke=(1, 8, 8, 8, 4),
                                cout=200, smoke_cout=8, k=3, stride=1, pad=3, dil=3),
    "conv3d_crp_c800_d2": dict(kind="conv3d", full=(1, 800, 15, 9, 15), smoke=(1, 8, 8, 8, 4),
                               cout=800, smoke_cout=8, k=3, stride=1, pad=2, dil=2),
    "conv_transpose3d_s2": dict(kind="convT3d", full=(1, 64, 128, 128, 16), smoke=(1, 8, 8, 8, 4),
                                cout=32, smoke_cout=4, k=3, stride=2, pad=1, dil=1, outpad=1),
    "dw_k5_s1": dict(kind="dw2d", full=(1, 384, 120, 160), smoke=(1, 8, 12, 16),
                     k=5, stride=1, dil=1),
    "dw_k3_s2": dict(kind="dw2d", full=(1, 192, 240, 320), smoke=(1, 8, 24, 32),
                     k=3, stride=2, dil=1),
    "conv2d_decoder": dict(kind="conv2d", full=(1, 2784, 30, 40), smoke=(1, 32, 6, 8),
                           cout=1280, smoke_cout=16, k=3, stride=1, pad=1, dil=1),
    "bn_train_relu": dict(kind="bn_train", full=(1, 64, 64, 64, 16), smoke=(1, 8, 8, 8, 4),
                          k=1, stride=1, dil=1),
}


def build(name, smoke):
    """Returns (fn(x, w) -> y, x, w, shape_str, macs)."""
    import torch
    import torch.nn.functional as F

    c = CASES[name]
    ishape = c["smoke"] if smoke else c["full"]
    n, cin = ishape[0], ishape[1]
    spatial = ishape[2:]
    k, s, d = c["k"], c["stride"], c["dil"]
    kind = c["kind"]
    g = torch.Generator().manual_seed(0)

    if kind == "conv3d" or kind == "conv2d":
        cout = c["smoke_cout"] if smoke else c["cout"]
        p = c["pad"]
        nd = len(spatial)
        wshape = (cout, cin) + (k,) * nd
        conv = F.conv3d if nd == 3 else F.conv2d

        def fn(x, w):
            return conv(x, w, None, stride=s, padding=p, dilation=d)

        osp = [(i + 2 * p - d * (k - 1) - 1) // s + 1 for i in spatial]
        macs = n * cout * math.prod(osp) * cin * k ** nd
        desc = f"in={_fmt(ishape)} w={_fmt(wshape)} k{k} s{s} p{p} d{d}"
    elif kind == "convT3d":
        cout = c["smoke_cout"] if smoke else c["cout"]
        p, op = c["pad"], c["outpad"]
        # conv_transpose weight layout: (Cin, Cout/groups, k, k, k)
        wshape = (cin, cout, k, k, k)

        def fn(x, w):
            return F.conv_transpose3d(x, w, None, stride=s, padding=p,
                                      output_padding=op, dilation=d)

        osp = [(i - 1) * s - 2 * p + d * (k - 1) + op + 1 for i in spatial]
        # every input element scatters into Cout * k^3 outputs
        macs = n * cin * math.prod(spatial) * cout * k ** 3
        desc = f"in={_fmt(ishape)} w={_fmt(wshape)} k{k} s{s} p{p} op{op}"
    elif kind == "dw2d":
        cout = cin
        wshape = (cin, 1, k, k)
        (pt, pb), (pl, pr) = [tf_same_pad(i, k, s, d) for i in spatial]

        def fn(x, w):
            xp = F.pad(x, (pl, pr, pt, pb))
            return F.conv2d(xp, w, None, stride=s, padding=0, dilation=d, groups=cin)

        osp = [math.ceil(i / s) for i in spatial]
        macs = n * cout * math.prod(osp) * k * k
        desc = (f"in={_fmt(ishape)} w={_fmt(wshape)} depthwise k{k} s{s} "
                f"tf-same pad(t{pt},b{pb},l{pl},r{pr})")
    elif kind == "bn_train":
        # Train-mode batch norm (weight w, bias 0.1) then ReLU, as bench_ops' case.
        cout = cin
        wshape = (cin,)
        osp = list(spatial)
        bias = torch.full((cin,), 0.1)

        def fn(x, w):
            rm, rv = torch.zeros(cin), torch.ones(cin)
            return F.relu(F.batch_norm(x, rm, rv, w, bias, training=True, momentum=0.1, eps=1e-5))

        macs = n * cin * math.prod(spatial)
        desc = f"in={_fmt(ishape)} train, ReLU"
    else:
        raise ValueError(kind)

    x = torch.randn(ishape, generator=g, dtype=torch.float32)
    w = torch.randn(wshape, generator=g, dtype=torch.float32) * (1.0 / math.sqrt(max(math.prod(wshape[1:]), 1)))
    oshape = (n, cout) + tuple(osp)
    with torch.no_grad():
        y = fn(x, w)
    assert tuple(y.shape) == oshape, (name, tuple(y.shape), oshape)
    desc += f" out={_fmt(oshape)}"
    return fn, x, w, desc, macs


def _time(step, runs, slow_s):
    t0 = time.perf_counter()
    step()  # warm-up
    warm = time.perf_counter() - t0
    if warm > slow_s:
        runs = max(1, min(runs, int((3 * slow_s) // warm)))
    ts = []
    for _ in range(runs):
        ts.append(step())
    return statistics.median(ts), runs


def run_case(name, passes, smoke, runs, slow_s, threads):
    import torch

    torch.set_num_threads(threads)
    base = _rss_mb()
    fn, x, w, desc, macs = build(name, smoke)
    out = []
    for p in passes:
        if p == "forward":
            def step():
                with torch.no_grad():
                    t0 = time.perf_counter()
                    y = fn(x, w)
                    t = time.perf_counter() - t0
                del y
                return t
            flops = 2.0 * macs
        else:
            xg = x.detach().requires_grad_(True)
            wg = w.detach().requires_grad_(True)
            gy = torch.randn(fn(x, w).shape, generator=torch.Generator().manual_seed(1))

            def step():
                # Same user-level computation as the Rust bench: backward of sum(y * g).
                xg.grad = None
                wg.grad = None
                loss = (fn(xg, wg) * gy).sum()
                t0 = time.perf_counter()
                loss.backward()
                t = time.perf_counter() - t0
                assert xg.grad.shape == xg.shape and wg.grad.shape == wg.shape
                del loss
                return t
            flops = 2.0 * 2.0 * macs
        med, used = _time(step, runs, slow_s)
        rec = {"op": name, "shape": desc, "pass": p,
               "median_ms": round(med * 1e3, 3),
               "gflops": round(flops / med / 1e9, 3),
               "peak_rss_mb": round(_rss_mb(), 1),
               "base_rss_mb": round(base, 1),
               "runs": used, "threads": threads}
        print(json.dumps(rec), flush=True)
        out.append(rec)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--list", action="store_true", help="list cases and exit")
    ap.add_argument("--case", help="run this one case in-process")
    ap.add_argument("--pass", dest="pass_", default="both",
                    choices=["forward", "backward", "both"])
    ap.add_argument("--only", help="driver: comma-separated subset of cases")
    ap.add_argument("--smoke", action="store_true", help="tiny shapes")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--slow-s", type=float, default=20.0)
    a = ap.parse_args()
    if a.runs < 3:
        ap.error("--runs must be >= 3")

    if a.list:
        for n, c in CASES.items():
            print(f"{n:22s} {c['kind']:8s} in={_fmt(c['full'])}")
        return 0

    if a.case:
        if a.case not in CASES:
            ap.error(f"unknown case {a.case!r}; see --list")
        passes = ["forward", "backward"] if a.pass_ == "both" else [a.pass_]
        run_case(a.case, passes, a.smoke, a.runs, a.slow_s, a.threads)
        return 0

    names = list(CASES) if not a.only else a.only.split(",")
    for n in names:
        if n not in CASES:
            ap.error(f"unknown case {n!r}; see --list")
    rc = 0
    for n in names:
        for p in ("forward", "backward"):
            cmd = [sys.executable, os.path.abspath(__file__), "--case", n, "--pass", p,
                   "--threads", str(a.threads), "--runs", str(a.runs),
                   "--slow-s", str(a.slow_s)] + (["--smoke"] if a.smoke else [])
            r = subprocess.run(cmd)
            if r.returncode != 0:
                print(json.dumps({"op": n, "pass": p, "error": f"exit {r.returncode}"}),
                      flush=True)
                rc = 1
    return rc


if __name__ == "__main__":
    sys.exit(main())
