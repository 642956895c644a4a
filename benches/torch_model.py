"""Time the PyTorch reference MonoScene networks' forward pass (eval mode, batch 1) on the CPU.

This is the PyTorch side of `monoscene-model/examples/bench_model.rs`, on the same two models:

* NYUv2: 480x640 image -> 12 x 60x36x60 logits, feature 200, project_scale 1;
* SemanticKITTI: 370x1220 image -> 20 x 256x256x32 logits, feature 64, project_scale 2;

both on `tf_efficientnet_b7_ns`, FLoSP over the 2D scales 1, 2, 4, 8, the 3D context prior on
with 4 relations, a `torch.randn` image and the Rust bench's deterministic pseudo-random
projection (`projection` below, a port of the Rust function: about 70 % of the voxels in view).

The network modules are the reference's own, imported from `--reference` (never copied here):
`UNet2D.build` (net_rgb), `FLoSP` (one per 2D scale) and the NYU / KITTI `UNet3D`. Only
`MonoScene.forward` is re-wired below, without its `.cuda()` calls, because the reference's
`MonoScene` is a `pytorch_lightning.LightningModule` (not installed here). `UNet2D.build` fetches
the pretrained B7 through `torch.hub.load("rwightman/gen-efficientnet-pytorch", ...)`; that call
is redirected to the installed `geffnet` with `pretrained=False` (no download). Weights are
PyTorch's default init (timing only); everything runs in eval mode under `torch.inference_mode()`.
`--bf16` runs both halves under `torch.autocast(device, dtype=torch.bfloat16)`. `--device cuda`
runs on the GPU (the model, image and projection moved there, each timing after
`torch.cuda.synchronize()`), adding `"device"` and `"peak_gpu_mb"` (`torch.cuda.max_memory_allocated`).

Each model runs in a child process of its own (this script with `--model`), so its peak RSS
(VmHWM) is its own. One JSON line per model, as the Rust bench prints: `{"model", "precision",
"input", "output", "threads", "runs", "median_s", "min_s", "times_s", "median_2d_s",
"median_3d_s", "build_s", "peak_rss_mb"}`; 2d = net_rgb's forward, 3d = the FLoSP projections +
the 3D decoder. `times_s` are the timed runs, after one untimed warm-up forward. Progress and
the reference's own prints go to stderr.

Usage (from the repository root):

    # REF: a checkout of the reference, astra-vision/MonoScene (only its monoscene/ is used)
    python benches/torch_model.py --reference REF \\
        [--model nyu|kitti|both] [--runs 3] [--threads 2] [--bf16] [--device cpu|cuda]

Needs torch and geffnet (and numpy), not pytorch_lightning.
"""
import argparse
import contextlib
import json
import statistics
import subprocess
import sys
import time

import numpy as np
import torch
import torch.nn as nn

# name -> (dataset, image (H, W), n_classes, feature, project_scale, full_scene_size)
MODELS = {
    "nyu": ("NYU", (480, 640), 12, 200, 1, (60, 36, 60)),
    "kitti": ("kitti", (370, 1220), 20, 64, 2, (256, 256, 32)),
}
PROJECT_RES = ["1", "2", "4", "8"]  # the reference's scale_2ds / project_res
N_RELATIONS = 4
M64 = (1 << 64) - 1


def peak_rss_mb():
    """VmHWM of this process, in MiB."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def projection(n, h, w):
    """The Rust bench's `projection`: voxel i's pixel from a splitmix-like hash of i (u64
    wrapping arithmetic), about 70 % of the voxels in view. Returns (projected_pix (n, 2)
    int64 as (x, y), fov_mask (n,) bool)."""
    with np.errstate(over="ignore"):
        z = np.arange(n, dtype=np.uint64) * np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(29))) * np.uint64(0xBF58476D1CE4E5B9)
        z = z ^ (z >> np.uint64(32))
    px = (z % np.uint64(w)).astype(np.int64)
    py = ((z >> np.uint64(20)) % np.uint64(h)).astype(np.int64)
    fov = ((z >> np.uint64(40)) % np.uint64(10)) < np.uint64(7)
    # Cross-check a few entries against exact Python integer arithmetic.
    for i in (0, 1, 2, n // 2, n - 1):
        y = (i * 0x9E3779B97F4A7C15) & M64
        y = ((y ^ (y >> 29)) * 0xBF58476D1CE4E5B9) & M64
        y ^= y >> 32
        assert (px[i], py[i], bool(fov[i])) == (y % w, (y >> 20) % h, (y >> 40) % 10 < 7), i
    pix = torch.from_numpy(np.stack([px, py], axis=1))
    return pix, torch.from_numpy(fov)


def use_reference(tree):
    """Imports `monoscene` from the reference `tree`: its folders hold no `__init__.py`, and
    Python prefers any installed package of that name (such as ours) to such a folder."""
    import os
    import types

    sys.path.insert(0, tree)
    pkg = types.ModuleType("monoscene")
    pkg.__path__ = [os.path.join(tree, "monoscene")]
    sys.modules["monoscene"] = pkg


def import_geffnet():
    """geffnet, which decorates its activations with `torch.jit.script`: PyTorch 2.16 has none,
    and the plain functions compute the same."""
    if not hasattr(torch.jit, "script"):
        torch.jit.script = lambda fn: fn
    import geffnet
    return geffnet


def build_model(dataset, n_classes, feature, project_scale, full_scene_size):
    """MonoScene.__init__'s networks: net_rgb, projects, net_3d_decoder."""
    geffnet = import_geffnet()
    from monoscene.models.unet2d import UNet2D
    from monoscene.models.flosp import FLoSP
    from monoscene.models.unet3d_nyu import UNet3D as UNet3DNYU
    from monoscene.models.unet3d_kitti import UNet3D as UNet3DKitti

    hub_load = torch.hub.load

    def local_hub_load(repo, name, *args, **kwargs):
        # UNet2D.build's torch.hub.load("rwightman/gen-efficientnet-pytorch", name,
        # pretrained=True): the same geffnet constructor, untrained, no download.
        if repo != "rwightman/gen-efficientnet-pytorch":
            return hub_load(repo, name, *args, **kwargs)
        kwargs["pretrained"] = False
        return geffnet.create_model(name, *args, **kwargs)

    model = nn.Module()
    torch.hub.load = local_hub_load
    try:
        model.projects = nn.ModuleDict(
            {s: FLoSP(full_scene_size, project_scale=project_scale, dataset=dataset)
             for s in ["1", "2", "4", "8"]}
        )
        if dataset == "NYU":
            model.net_3d_decoder = UNet3DNYU(
                n_classes, nn.BatchNorm3d, n_relations=N_RELATIONS, feature=feature,
                full_scene_size=full_scene_size, context_prior=True,
            )
        else:
            model.net_3d_decoder = UNet3DKitti(
                n_classes, nn.BatchNorm3d, project_scale=project_scale, feature=feature,
                full_scene_size=full_scene_size, context_prior=True,
            )
        model.net_rgb = UNet2D.build(out_feature=feature, use_decoder=True)
    finally:
        torch.hub.load = hub_load
    return model.eval()


def forward_2d(model, img):
    return model.net_rgb(img)


def forward_3d(model, x_rgb, batch, project_scale):
    """The rest of MonoScene.forward (FLoSP per 2D scale, summed; the 3D UNet), without the
    .cuda() calls."""
    bs = len(batch["img"])
    x3ds = []
    for i in range(bs):
        x3d = None
        for scale_2d in PROJECT_RES:
            scale_2d = int(scale_2d)
            projected_pix = batch["projected_pix_{}".format(project_scale)][i]
            fov_mask = batch["fov_mask_{}".format(project_scale)][i]
            if x3d is None:
                x3d = model.projects[str(scale_2d)](
                    x_rgb["1_" + str(scale_2d)][i], projected_pix // scale_2d, fov_mask
                )
            else:
                x3d += model.projects[str(scale_2d)](
                    x_rgb["1_" + str(scale_2d)][i], projected_pix // scale_2d, fov_mask
                )
        x3ds.append(x3d)
    return model.net_3d_decoder({"x3d": torch.stack(x3ds)})


def run_model(name, runs, threads, bf16, device="cpu"):
    dataset, (h, w), n_classes, feature, project_scale, scene = MODELS[name]
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(sys.stderr):  # the reference prints progress
        model = build_model(dataset, n_classes, feature, project_scale, scene)
    build_s = time.perf_counter() - t0

    img = torch.randn(1, 3, h, w)
    grid = [s // project_scale for s in scene]
    pix, fov = projection(grid[0] * grid[1] * grid[2], h, w)
    dev = torch.device(device)
    model, img, pix, fov = model.to(dev), img.to(dev), pix.to(dev), fov.to(dev)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    batch = {
        "img": img,
        "projected_pix_{}".format(project_scale): [pix],
        "fov_mask_{}".format(project_scale): [fov],
    }
    amp = (lambda: torch.autocast(dev.type, dtype=torch.bfloat16)) if bf16 else contextlib.nullcontext

    total, t2d, t3d = [], [], []
    out_shape, finite = None, True
    with torch.inference_mode():
        for run in range(runs + 1):  # run 0: warm-up
            t0 = time.perf_counter()
            with amp():
                x_rgb = forward_2d(model, img)
            sync()
            t1 = time.perf_counter()
            with amp():
                out = forward_3d(model, x_rgb, batch, project_scale)
            del x_rgb
            sync()
            t2 = time.perf_counter()
            print("%s run %d: %.3f s (2d %.3f, 3d %.3f)" % (name, run, t2 - t0, t1 - t0, t2 - t1),
                  file=sys.stderr, flush=True)
            if run == 0:
                out_shape = list(out["ssc_logit"].shape[1:])
                finite = bool(torch.isfinite(out["ssc_logit"]).all())
                del out
                continue
            del out
            total.append(t2 - t0)
            t2d.append(t1 - t0)
            t3d.append(t2 - t1)
    expected = [n_classes, *scene]
    assert out_shape == expected, (out_shape, expected)
    if not finite:
        print("warning: %s logits not all finite (default init)" % name, file=sys.stderr)

    r3 = lambda x: round(x, 3)
    extra = {}
    if dev.type == "cuda":
        extra = {"device": torch.cuda.get_device_name(dev),
                 "peak_gpu_mb": round(torch.cuda.max_memory_allocated(dev) / 2**20),
                 # PyTorch's default lets cuDNN's f32 convolutions use TF32 tensor cores.
                 "cudnn_allow_tf32": torch.backends.cudnn.allow_tf32}
    print(json.dumps({
        "model": name,
        **extra,
        "precision": "Bf16" if bf16 else "F32",
        "input": [h, w],
        "output": out_shape,
        "threads": torch.get_num_threads(),
        "runs": runs,
        "median_s": r3(statistics.median(total)),
        "min_s": r3(min(total)),
        "times_s": [r3(t) for t in total],
        "median_2d_s": r3(statistics.median(t2d)),
        "median_3d_s": r3(statistics.median(t3d)),
        "build_s": r3(build_s),
        "peak_rss_mb": round(peak_rss_mb()),
    }), flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reference", required=True, help="extracted astra-vision/MonoScene tree")
    ap.add_argument("--model", choices=["nyu", "kitti", "both"], default="both")
    ap.add_argument("--runs", type=int, default=3, help="timed forwards after 1 warm-up")
    ap.add_argument("--threads", type=int, default=2, help="torch.set_num_threads")
    ap.add_argument("--bf16", action="store_true", help="torch.autocast(device, bfloat16)")
    ap.add_argument("--device", default="cpu", help="cpu or cuda")
    args = ap.parse_args()
    runs = max(args.runs, 1)

    if args.model != "both":
        use_reference(args.reference)
        run_model(args.model, runs, args.threads, args.bf16, args.device)
        return
    for name in ["nyu", "kitti"]:
        cmd = [sys.executable, __file__, "--reference", args.reference, "--model", name,
               "--runs", str(runs), "--threads", str(args.threads),
               "--device", args.device] + (["--bf16"] if args.bf16 else [])
        # The child's stderr (progress) passes through; its stdout is the JSON line.
        res = subprocess.run(cmd, stdout=subprocess.PIPE, text=True)
        sys.stdout.write(res.stdout)
        sys.stdout.flush()
        if res.returncode != 0:
            sys.exit("benchmark of %s failed (exit %d)" % (name, res.returncode))


if __name__ == "__main__":
    main()
