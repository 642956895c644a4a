"""Time an ONNX MonoScene model, such as our own `monoscene export`, in OpenVINO or onnxruntime.

The runtime column of the whole-network comparison beside `bench_model` (ours) and
`benches/torch_model.py` (PyTorch). The inputs are the same as theirs: a `torch.randn` image
and the Rust bench's pseudo-random projection (`torch_model.projection`), fed as `img`,
`projected_pix` and `fov_mask` (the names our exporter and the reference's torch.onnx export
use). There is one untimed warm-up run, then `--runs` timed ones, on the CPU with `--threads`
threads. OpenVINO runs with its latency hint; onnxruntime with all graph optimizations.

This prints one JSON line: the fields of `torch_model.py`'s (without the 2d/3d split), plus
`"runtime"`, `onnx_mb` and `build_s` (reading and compiling the model). `peak_rss_mb` is the
process's VmHWM.

Usage (from the repository root, in a venv with torch, numpy and `pip install openvino`
and/or onnxruntime):

    target/release/monoscene export --checkpoint NYU.safetensors --out /tmp/ours_nyu.onnx
    python benches/onnx_model.py --onnx /tmp/ours_nyu.onnx --model nyu --runtime openvino \\
        [--runs 3] [--threads 2]

`examples/synthetic_checkpoint.rs` writes the official networks with synthetic weights.
"""
import argparse
import json
import os
import statistics
import sys
import time

here = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, here)
import torch_model as tm  # noqa: E402


def session(runtime, path, threads):
    """A callable `feeds -> ssc_logit` and its runtime's name."""
    if runtime == "openvino":
        import openvino as ov

        core = ov.Core()
        model = core.read_model(path)
        compiled = core.compile_model(model, "CPU", {
            "INFERENCE_NUM_THREADS": threads,
            "PERFORMANCE_HINT": "LATENCY",
            "INFERENCE_PRECISION_HINT": "f32",
        })
        names = [i.get_any_name() for i in compiled.inputs]
        request = compiled.create_infer_request()

        def run(feeds):
            request.infer({n: feeds[n] for n in names})
            return request.get_output_tensor(0).data

        return run, "openvino " + ov.__version__
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    sess = ort.InferenceSession(path, opts, providers=["CPUExecutionProvider"])
    names = [i.name for i in sess.get_inputs()]

    def run(feeds):
        return sess.run(["ssc_logit"], {n: feeds[n] for n in names})[0]

    return run, "onnxruntime " + ort.__version__


def main():
    import torch

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--onnx", required=True)
    ap.add_argument("--model", choices=["nyu", "kitti"], default="nyu")
    ap.add_argument("--runtime", choices=["openvino", "onnxruntime"], default="openvino")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    dataset, (h, w), n_classes, feature, project_scale, scene = tm.MODELS[a.model]
    t0 = time.perf_counter()
    run, runtime = session(a.runtime, a.onnx, a.threads)
    build_s = time.perf_counter() - t0
    torch.manual_seed(0)
    grid = [s // project_scale for s in scene]
    pix, fov = tm.projection(grid[0] * grid[1] * grid[2], h, w)
    feeds = {"img": torch.randn(1, 3, h, w).numpy(), "projected_pix": pix.numpy(),
             "fov_mask": fov.numpy()}
    times, shape = [], None
    for r in range(max(a.runs, 1) + 1):
        t0 = time.perf_counter()
        out = run(feeds)
        t = time.perf_counter() - t0
        print("%s %s run %d: %.3f s" % (a.model, runtime, r, t), file=sys.stderr, flush=True)
        shape = list(out.shape[1:])
        if r > 0:
            times.append(t)
    expected = [n_classes, *scene]
    assert shape == expected, (shape, expected)
    r3 = lambda x: round(x, 3)  # noqa: E731
    print(json.dumps({
        "model": a.model, "runtime": runtime, "precision": "F32", "input": [h, w],
        "output": shape, "threads": a.threads, "runs": len(times),
        "median_s": r3(statistics.median(times)), "min_s": r3(min(times)),
        "times_s": [r3(t) for t in times], "build_s": r3(build_s),
        "onnx_mb": round(os.path.getsize(a.onnx) / 2**20), "peak_rss_mb": round(tm.peak_rss_mb()),
    }), flush=True)


if __name__ == "__main__":
    main()
