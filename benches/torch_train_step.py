"""Time one training step of the PyTorch reference MonoScene on the Rust bench's batch.

This is the PyTorch side of `examples/bench_train_step.rs`: the same demo model (NYUv2,
12 classes, feature 16, project_scale 1, scene 60x36x60, project_res 1/2/4/8, 4 relations,
context prior, frustum size 8, every loss on) with `tf_efficientnet_b0_ns` instead of the
reference's hard-coded B7, on the very batch the Rust example dumps, on the CPU. The network
modules and loss functions are the reference's own (imported from `--reference`, never copied
here); only `MonoScene.forward` / `MonoScene.step` are re-wired below, on the CPU, because
the reference is a `pytorch_lightning.LightningModule` (not installed here) and its forward
calls `.cuda()`. The losses themselves call no `.cuda()`, so no monkeypatching is needed.
Weights use PyTorch's default init (timing only); BatchNorm runs in train mode; the optimizer
is the reference's AdamW(lr=1e-4, weight_decay=1e-4).

It prints one JSON line per phase per timed step (after one warm-up step), then a summary
line with the medians, the parameter count and the loss terms of the first (warm-up) step.

Usage (from the repository root):

    # REF: a checkout of the reference, astra-vision/MonoScene (only its monoscene/ is used)
    cargo build --release --example bench_train_step
    target/release/examples/bench_train_step --dump /tmp/demo_batch.safetensors
    python benches/torch_train_step.py --reference REF \\
        --batch /tmp/demo_batch.safetensors [--runs 3] [--threads 2]

`--size full` builds the official network instead (as the reference's `UNet2D.build`, on
`tf_efficientnet_b7_ns`, feature 200, or `--feature F`) for the batch of
`bench_train_step --size full --dump F`; `--limit-gib G` caps the process's address space
(`RLIMIT_AS`), so that running out of memory is an allocation error that the script reports
(`{"died": ...}` with the peak resident memory reached), not the kernel's OOM killer. Each
run also reports its peak resident memory.

`--device cuda` runs the step on the GPU (the model and batch moved there, each phase timed
after `torch.cuda.synchronize()`), adding `"peak_gpu_gib"` (`torch.cuda.max_memory_allocated`).

Needs torch, geffnet, numpy and safetensors (not pytorch_lightning).
"""
import argparse
import json
import resource
import statistics
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F
try:
    from safetensors.numpy import load_file
except ImportError:
    # The GPU machine's Python may lack safetensors (and has no registry); its format is simple:
    # a little-endian u64 header length, a JSON header of dtype, shape and byte offsets, data.
    def load_file(path):
        import numpy as np
        types = {"F64": np.float64, "F32": np.float32, "F16": np.float16, "I64": np.int64,
                 "I32": np.int32, "I16": np.int16, "I8": np.int8, "U64": np.uint64,
                 "U32": np.uint32, "U16": np.uint16, "U8": np.uint8, "BOOL": np.bool_}
        raw = open(path, "rb").read()
        n = int.from_bytes(raw[:8], "little")
        header = json.loads(raw[8:8 + n])
        header.pop("__metadata__", None)
        data = raw[8 + n:]
        return {k: np.frombuffer(data[a:b], dtype=types[h["dtype"]]).reshape(h["shape"]).copy()
                for k, h in header.items() for a, b in [h["data_offsets"]]}

# The demo model: Config { backbone: B0, feature: 16, ..Config::nyu() }.
N_CLASSES, FEATURE, PROJECT_SCALE = 12, 16, 1
FULL_SCENE_SIZE = (60, 36, 60)
PROJECT_RES = ["1", "2", "4", "8"]
N_RELATIONS = 4


def build_model(full):
    """net_rgb (UNet2D on B0, or the reference's B7 one when `full`), projects (FLoSP per 2D
    scale) and net_3d_decoder (UNet3D NYU)."""
    from torch_model import import_geffnet
    geffnet = import_geffnet()
    from monoscene.models.unet2d import UNet2D, UpSampleBN
    from monoscene.models.flosp import FLoSP
    from monoscene.models.unet3d_nyu import UNet3D

    if full:
        # As UNet2D.build (which downloads pretrained weights through torch.hub): B7 without
        # global_pool and classifier, 2560 features; DecoderBN's channels are B7's own.
        backend = geffnet.create_model("tf_efficientnet_b7_ns", pretrained=False)
        backend.global_pool = nn.Identity()
        backend.classifier = nn.Identity()
        net_rgb = UNet2D(backend, num_features=2560, out_feature=FEATURE, use_decoder=True)
        return assemble(net_rgb), {}

    # As UNet2D.build, but on B0: drop global_pool and classifier, num_features = conv_head's
    # channels (1280 for B0, 2560 for B7).
    backend = geffnet.create_model("tf_efficientnet_b0_ns", pretrained=False)
    backend.global_pool = nn.Identity()
    backend.classifier = nn.Identity()
    num_features = backend.conv_head.out_channels
    net_rgb = UNet2D(backend, num_features=num_features, out_feature=FEATURE, use_decoder=True)

    # DecoderBN hard-codes B7's skip channels (224, 80, 48, 32 for encoder features 8, 6, 5,
    # 4). Rebuild those four UpSampleBN with the B0 encoder's channels, read from a dry run,
    # as the Rust decoder does (up1's skip is the image: 3 channels for both).
    with torch.no_grad():
        feats = net_rgb.encoder(torch.zeros(1, 3, 64, 64))
    ch = {i: feats[i].shape[1] for i in (4, 5, 6, 8, 11)}  # B0: 16, 24, 40, 112, 1280
    dec = net_rgb.decoder
    dec.up16 = UpSampleBN(num_features + ch[8], dec.feature_1_16)
    dec.up8 = UpSampleBN(dec.feature_1_16 + ch[6], dec.feature_1_8)
    dec.up4 = UpSampleBN(dec.feature_1_8 + ch[5], dec.feature_1_4)
    dec.up2 = UpSampleBN(dec.feature_1_4 + ch[4], dec.feature_1_2)
    return assemble(net_rgb), ch


def assemble(net_rgb):
    """The whole network around `net_rgb`, as the reference's MonoScene module holds it."""
    from monoscene.models.flosp import FLoSP
    from monoscene.models.unet3d_nyu import UNet3D

    model = nn.Module()
    model.net_rgb = net_rgb
    model.projects = nn.ModuleDict(
        {s: FLoSP(FULL_SCENE_SIZE, project_scale=PROJECT_SCALE, dataset="NYU") for s in ["1", "2", "4", "8"]}
    )
    model.net_3d_decoder = UNet3D(
        N_CLASSES, nn.BatchNorm3d, n_relations=N_RELATIONS, feature=FEATURE,
        full_scene_size=FULL_SCENE_SIZE, context_prior=True,
    )
    return model


def load_batch(path, device="cpu"):
    """The Rust dump as the reference's NYU collate would give it (per-sample lists)."""
    d = {k: torch.from_numpy(v).to(device) for k, v in load_file(path).items()}
    bs = d["img"].shape[0]
    n_frustums = d["frustums_class_dists"].shape[1]
    ids = d["frustum_ids"].long()  # (bs, 60, 36, 60), 255 = in no frustum
    masks = ids.unsqueeze(1) == torch.arange(n_frustums, device=ids.device).view(1, -1, 1, 1, 1)
    return {
        "img": d["img"],
        "projected_pix_1": list(d["projected_pix_1"]),
        "fov_mask_1": list(d["fov_mask_1"].bool()),
        "target": d["target"],  # uint8, as the reference's dataset gives it
        "frustums_masks": list(masks),  # each (n_frustums, 60, 36, 60) bool
        "frustums_class_dists": list(d["frustums_class_dists"]),
        "CP_mega_matrices": list(d["CP_mega_matrix"]),
    }, d["class_weights"]


def forward(model, batch):
    """MonoScene.forward, without the .cuda() calls."""
    img = batch["img"]
    x_rgb = model.net_rgb(img)
    x3ds = []
    for i in range(len(img)):
        x3d = None
        projected_pix = batch["projected_pix_{}".format(PROJECT_SCALE)][i]
        fov_mask = batch["fov_mask_{}".format(PROJECT_SCALE)][i]
        for scale_2d in PROJECT_RES:
            scale_2d = int(scale_2d)
            y = model.projects[str(scale_2d)](
                x_rgb["1_" + str(scale_2d)][i], projected_pix // scale_2d, fov_mask
            )
            x3d = y if x3d is None else x3d + y
        x3ds.append(x3d)
    return model.net_3d_decoder({"x3d": torch.stack(x3ds)})


def losses(out_dict, batch, class_weights):
    """MonoScene.step's loss wiring (training: every term), without logging and metrics."""
    from monoscene.loss.ssc_loss import sem_scal_loss, CE_ssc_loss, KL_sep, geo_scal_loss
    from monoscene.loss.CRP_loss import compute_super_CP_multilabel_loss

    bs = len(batch["img"])
    ssc_pred, target = out_dict["ssc_logit"], batch["target"]
    terms = {}
    terms["relation_ce_super"] = compute_super_CP_multilabel_loss(
        out_dict["P_logits"], batch["CP_mega_matrices"]
    )
    terms["ssc"] = CE_ssc_loss(ssc_pred, target, class_weights.type_as(batch["img"]))
    terms["sem_scal"] = sem_scal_loss(ssc_pred, target)
    terms["geo_scal"] = geo_scal_loss(ssc_pred, target)

    frustums_masks = torch.stack(batch["frustums_masks"])
    frustums_class_dists = torch.stack(batch["frustums_class_dists"]).float()
    n_frustums = frustums_class_dists.shape[1]
    pred_prob = F.softmax(ssc_pred, dim=1)
    batch_cnt = frustums_class_dists.sum(0)  # (n_frustums, n_classes)
    frustum_loss, frustum_nonempty = 0, 0
    for frus in range(n_frustums):
        frustum_mask = frustums_masks[:, frus, :, :, :].unsqueeze(1).float()
        prob = frustum_mask * pred_prob  # bs, n_classes, H, W, D
        prob = prob.reshape(bs, N_CLASSES, -1).permute(1, 0, 2).reshape(N_CLASSES, -1)
        cum_prob = prob.sum(dim=1)
        total_cnt = torch.sum(batch_cnt[frus])
        total_prob = prob.sum()
        if total_prob > 0 and total_cnt > 0:
            frustum_target_proportion = batch_cnt[frus] / total_cnt
            cum_prob = cum_prob / total_prob
            frustum_loss += KL_sep(cum_prob, frustum_target_proportion)
            frustum_nonempty += 1
    terms["frustums"] = frustum_loss / frustum_nonempty
    return sum(terms.values()), terms


def emit(obj):
    print(json.dumps(obj), flush=True)


def peak_gib():
    """This process's peak resident memory so far (ru_maxrss is in KiB on Linux)."""
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20, 2)


def peak_gpu_gib():
    """The peak GPU memory PyTorch allocated so far, when on a GPU."""
    if not torch.cuda.is_available() or not torch.cuda.is_initialized():
        return None
    return round(torch.cuda.max_memory_allocated() / 2**30, 2)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reference", required=True, help="extracted astra-vision/MonoScene tree")
    ap.add_argument("--batch", required=True, help="bench_train_step --dump output")
    ap.add_argument("--runs", type=int, default=3, help="timed steps after 1 warm-up")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--size", choices=["demo", "full"], default="demo")
    ap.add_argument("--feature", type=int, help="3D feature size (16 demo, 200 full)")
    ap.add_argument("--limit-gib", type=float, help="cap the address space (RLIMIT_AS)")
    ap.add_argument("--device", default="cpu", help="cpu or cuda")
    args = ap.parse_args()
    global FEATURE
    FEATURE = args.feature or (200 if args.size == "full" else 16)
    if args.limit_gib:
        cap = int(args.limit_gib * 2**30)
        resource.setrlimit(resource.RLIMIT_AS, (cap, cap))
    from torch_model import use_reference
    use_reference(args.reference)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    model, ch = build_model(args.size == "full")
    dev = torch.device(args.device)
    model = model.to(dev)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    model.train()
    params = sum(p.numel() for p in model.parameters())
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4, weight_decay=1e-4)
    batch, class_weights = load_batch(args.batch, dev)
    backbone = "tf_efficientnet_b7_ns" if args.size == "full" else "tf_efficientnet_b0_ns"
    emit({"model": "%s, feature %d" % (backbone, FEATURE), "encoder_taps": ch,
          "params": params, "threads": torch.get_num_threads(), "torch": torch.__version__})

    rows, first_terms = [], None
    for run in range(args.runs + 1):
        phase = "forward"
        try:
            sync()
            t0 = time.perf_counter()
            opt.zero_grad()
            t1 = time.perf_counter()
            out = forward(model, batch)
            sync()
            t2 = time.perf_counter()
            loss, terms = losses(out, batch, class_weights)
            sync()
            t3 = time.perf_counter()
            phase = "backward"
            loss.backward()
            sync()
            t4 = time.perf_counter()
            phase = "optimizer"
            opt.step()
            sync()
            t5 = time.perf_counter()
        except (RuntimeError, MemoryError) as e:
            emit({"died": "out of memory" if "alloc" in str(e) or isinstance(e, MemoryError)
                  else str(e)[:200], "phase": phase, "step": run, "feature": FEATURE,
                  "limit_gib": args.limit_gib, "peak_rss_gib": peak_gib()})
            sys.exit(3)
        if first_terms is None:
            first_terms = {k: v.item() for k, v in terms.items()}
            first_terms["total"] = loss.item()
            emit({"loss_terms": first_terms})
        if run == 0:
            continue  # warm-up
        row = {"model forward": t2 - t1, "forward+losses": t3 - t1, "backward": t4 - t3,
               "optimizer": t5 - t4, "full step": t5 - t0}
        rows.append(row)
        for phase, s in row.items():
            emit({"phase": phase, "ms": round(s * 1e3, 1)})
        emit({"peak_rss_gib": peak_gib(), "peak_gpu_gib": peak_gpu_gib()})

    med = lambda k: round(statistics.median(r[k] for r in rows) * 1e3, 1)
    emit({"summary": {"median_full_step_ms": med("full step"),
                      "median_forward_losses_ms": med("forward+losses"),
                      "median_backward_ms": med("backward"),
                      "median_model_forward_ms": med("model forward"),
                      "params": params, "feature": FEATURE, "peak_rss_gib": peak_gib(),
                      "peak_gpu_gib": peak_gpu_gib(), "device": args.device,
                      "loss_terms": first_terms}})


if __name__ == "__main__":
    main()
