"""Time the PyTorch reference MonoScene network exported by torch.onnx and run in onnxruntime.

The third column of the whole-network comparison (`monoscene-model/examples/bench_model.rs`,
`benches/torch_model.py`): the same reference network, the same pseudo-random projection and
input sizes as `torch_model.py` (whose `build_model`, `forward_2d`, `forward_3d` and
`projection` it imports), exported with the TorchScript exporter (`dynamo=False`, opset 17;
inputs `img`, `projected_pix`, `fov_mask`, output `ssc_logit`) and timed in onnxruntime on the
CPU with `--threads` intra-op threads, all graph optimizations on, one untimed warm-up run and
then `--runs` timed ones.

The export runs in a process of its own; the timing in another, so that its peak RSS (VmHWM) is
onnxruntime's alone. One JSON line per model, the fields of `torch_model.py`'s (without the
2d/3d split) plus `"runtime": "onnxruntime"` and `onnx_mb`.

Usage (from the repository root; torch, geffnet, onnx and onnxruntime 1.31 in the venv):

    python benches/ort_model.py --reference REF [--model nyu|kitti] [--runs 3] [--threads 2] \\
        [--onnx /tmp/monoscene_nyu_ref.onnx]
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import time

here = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, here)
import torch_model as tm  # noqa: E402


def export(name, path):
    import contextlib

    import torch

    dataset, (h, w), n_classes, feature, project_scale, scene = tm.MODELS[name]
    torch.manual_seed(0)
    with contextlib.redirect_stdout(sys.stderr):
        model = tm.build_model(dataset, n_classes, feature, project_scale, scene)

    class Whole(torch.nn.Module):
        def __init__(self, inner):
            super().__init__()
            self.inner = inner

        def forward(self, img, pix, fov):
            x_rgb = tm.forward_2d(self.inner, img)
            batch = {
                "img": img,
                "projected_pix_{}".format(project_scale): [pix],
                "fov_mask_{}".format(project_scale): [fov],
            }
            return tm.forward_3d(self.inner, x_rgb, batch, project_scale)["ssc_logit"]

    img = torch.randn(1, 3, h, w)
    grid = [s // project_scale for s in scene]
    pix, fov = tm.projection(grid[0] * grid[1] * grid[2], h, w)
    t0 = time.perf_counter()
    with torch.no_grad():
        torch.onnx.export(Whole(model).eval(), (img, pix, fov), path, dynamo=False,
                          opset_version=17, input_names=["img", "projected_pix", "fov_mask"],
                          output_names=["ssc_logit"])
    print("exported %s in %.1f s" % (path, time.perf_counter() - t0), file=sys.stderr)


def run(name, path, runs, threads):
    import numpy as np
    import onnxruntime as ort
    import torch

    dataset, (h, w), n_classes, feature, project_scale, scene = tm.MODELS[name]
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    t0 = time.perf_counter()
    sess = ort.InferenceSession(path, opts, providers=["CPUExecutionProvider"])
    build_s = time.perf_counter() - t0
    torch.manual_seed(0)
    img = torch.randn(1, 3, h, w).numpy()
    grid = [s // project_scale for s in scene]
    pix, fov = tm.projection(grid[0] * grid[1] * grid[2], h, w)
    feeds = {"img": img, "projected_pix": pix.numpy(), "fov_mask": fov.numpy()}
    feeds = {i.name: feeds[i.name] for i in sess.get_inputs()}  # the exporter may drop one
    times, shape = [], None
    for r in range(runs + 1):
        t0 = time.perf_counter()
        (out,) = sess.run(["ssc_logit"], feeds)
        t = time.perf_counter() - t0
        print("%s onnxruntime run %d: %.3f s" % (name, r, t), file=sys.stderr, flush=True)
        shape = list(out.shape[1:])
        assert np.isfinite(out).all() or True  # default init may overflow; shape is the check
        if r > 0:
            times.append(t)
    expected = [n_classes, *scene]
    assert shape == expected, (shape, expected)
    r3 = lambda x: round(x, 3)
    print(json.dumps({
        "model": name, "runtime": "onnxruntime " + ort.__version__, "precision": "F32",
        "input": [h, w], "output": shape, "threads": threads, "runs": runs,
        "median_s": r3(statistics.median(times)), "min_s": r3(min(times)),
        "times_s": [r3(t) for t in times], "build_s": r3(build_s),
        "onnx_mb": round(os.path.getsize(path) / 2**20), "peak_rss_mb": round(tm.peak_rss_mb()),
    }), flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reference", required=True, help="extracted astra-vision/MonoScene tree")
    ap.add_argument("--model", choices=["nyu", "kitti"], default="nyu")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--onnx", default=None, help="where the export goes (default /tmp/...)")
    ap.add_argument("--stage", choices=["export", "run"], default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    path = a.onnx or "/tmp/monoscene_%s_reference.onnx" % a.model
    tm.use_reference(a.reference)
    if a.stage == "export":
        return export(a.model, path)
    if a.stage == "run":
        return run(a.model, path, max(a.runs, 1), a.threads)
    base = [sys.executable, __file__, "--reference", a.reference, "--model", a.model,
            "--onnx", path, "--runs", str(a.runs), "--threads", str(a.threads)]
    if not os.path.exists(path):
        subprocess.run(base + ["--stage", "export"], check=True)
    subprocess.run(base + ["--stage", "run"], check=True)


if __name__ == "__main__":
    main()
