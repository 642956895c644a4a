"""PyTorch counterpart of `cargo run --release -p monoscene-losses --example bench_losses`.

Times loss evaluation + backward on a SemanticKITTI-size batch (logits 1x20x256x256x32,
64 disjoint 8x8 frustums, CRP relations 4 x 4096 x 512) with the formulas of the MonoScene
reference training step, written out here in PyTorch: the SCAL losses class by class, the
frustum proportion loss frustum by frustum on masked probability volumes, the relation loss as
BCE-with-logits with per-relation pos_weight. A vectorized variant of the frustum loss (one
masked reduction for all frustums) and of the semantic SCAL (one soft confusion matrix from a
matmul with the one-hot targets) are timed too, alone and in a `total_vectorized` sum.
Prints one JSON line per case:
{"case": ..., "median_ms": ..., "min_ms": ..., "runs": ...} (same case names as the Rust
example).

Usage: python bench_losses_torch.py [--runs 5] [--threads 2] [--cases a,b,...]
(needs torch; e.g. /work/venv-ref/bin/python)
"""
import argparse
import json
import time

import torch
import torch.nn.functional as F

C, X, Y, Z = 20, 256, 256, 32
SIDE = 8
R, N_VOX, N_SUPER = 4, 4096, 512


def bce_to_one(x):
    return F.binary_cross_entropy(x, torch.ones_like(x))


def weighted_ce(logits, target, weights):
    return F.cross_entropy(logits, target.long(), weight=weights, ignore_index=255)


def semantic_scal(logits, target):
    prob = F.softmax(logits, dim=1)
    known = target != 255
    labels = target[known]
    acc, present = 0.0, 0
    for c in range(prob.shape[1]):
        p_c = prob[:, c][known]
        is_c = (labels == c).float()
        n_c = is_c.sum()
        if n_c == 0:
            continue
        present += 1
        hit = (p_c * is_c).sum()
        term = 0.0
        if p_c.sum() > 0:
            term = term + bce_to_one(hit / p_c.sum())
        term = term + bce_to_one(hit / n_c)
        not_c = 1.0 - is_c
        if not_c.sum() > 0:
            term = term + bce_to_one(((1.0 - p_c) * not_c).sum() / not_c.sum())
        acc = acc + term
    return acc / present


def semantic_scal_vectorized(logits, target):
    """The same loss from one soft confusion matrix (a matmul with the one-hot targets)."""
    n_cls = logits.shape[1]
    prob = F.softmax(logits, dim=1).transpose(0, 1).reshape(n_cls, -1)  # C, B*V
    labels = target.reshape(-1).long()
    known = labels != 255
    prob, labels = prob[:, known], labels[known]
    onehot = F.one_hot(labels, n_cls).to(prob.dtype)  # V', C
    conf = prob @ onehot  # conf[c, k]: p_c summed over voxels labelled k
    n_k = onehot.sum(0)
    present = n_k > 0
    hit = torch.diagonal(conf)
    sum_p = conf.sum(1)
    neg = labels.numel() - n_k
    terms = torch.zeros_like(hit)
    ok_p = present & (sum_p > 0)
    terms = terms + torch.where(ok_p, -torch.log(hit / sum_p.clamp_min(1e-30)).clamp_max(100), 0)
    terms = terms + torch.where(present, -torch.log(hit / n_k.clamp_min(1)).clamp_max(100), 0)
    spec = (neg - (sum_p - hit)) / neg.clamp_min(1)
    terms = terms + torch.where(present & (neg > 0), -torch.log(spec).clamp_max(100), 0)
    return terms.sum() / present.sum()


def geometric_scal(logits, target):
    prob = F.softmax(logits, dim=1)
    known = target != 255
    p_empty = prob[:, 0][known]
    p_occ = 1.0 - p_empty
    occ = (target[known] != 0).float()
    inter = (occ * p_occ).sum()
    precision = inter / p_occ.sum()
    recall = inter / occ.sum()
    spec = ((1.0 - occ) * p_empty).sum() / (1.0 - occ).sum()
    return bce_to_one(precision) + bce_to_one(recall) + bce_to_one(spec)


def kl_on_present(q, t):
    keep = t != 0
    return F.kl_div(torch.log(q[keep]), t[keep], reduction="sum")


def frustum_loop(logits, masks, counts):
    """Frustum by frustum on masked probability volumes, as the reference step."""
    bs, n_cls = logits.shape[:2]
    prob = F.softmax(logits, dim=1)
    batch_counts = counts.sum(0)
    acc, used = 0.0, 0
    for f in range(masks.shape[1]):
        m = masks[:, f].unsqueeze(1).float()
        masked = (m * prob).reshape(bs, n_cls, -1).permute(1, 0, 2).reshape(n_cls, -1)
        per_class = masked.sum(1)
        n_total = batch_counts[f].sum()
        p_total = masked.sum()
        if p_total > 0 and n_total > 0:
            acc = acc + kl_on_present(per_class / p_total, batch_counts[f] / n_total)
            used += 1
    return acc / used


def frustum_einsum(logits, masks, counts):
    """The same loss with one masked reduction for all frustums."""
    prob = F.softmax(logits, dim=1).flatten(2)  # B, C, V
    per_class = torch.einsum("bcv,bfv->fc", prob, masks.flatten(2).to(prob.dtype))
    batch_counts = counts.sum(0)
    n_total = batch_counts.sum(1)
    p_total = per_class.sum(1)
    acc, used = 0.0, 0
    for f in range(per_class.shape[0]):
        if p_total[f] > 0 and n_total[f] > 0:
            acc = acc + kl_on_present(per_class[f] / p_total[f], batch_counts[f] / n_total[f])
            used += 1
    return acc / used


def relation_bce(p_logits, cp):
    n_rel = p_logits.shape[1]
    x = p_logits.permute(0, 1, 3, 2).permute(1, 0, 2, 3).reshape(n_rel, -1).T
    y = cp.permute(1, 0, 2, 3).reshape(n_rel, -1).T
    n_pos = y.sum(0)
    n_neg = (y == 0).sum(0)
    crit = torch.nn.BCEWithLogitsLoss(pos_weight=n_neg / n_pos)
    return crit(x, y.float())


def make_inputs():
    g = torch.Generator().manual_seed(7)
    v = X * Y * Z
    u = torch.rand(v, generator=g)
    target = torch.randint(1, C, (v,), generator=g, dtype=torch.uint8)
    target[u < 0.8] = 255
    target[u < 0.65] = 0
    target = target.reshape(1, X, Y, Z)
    xs, ys, zs = torch.meshgrid(torch.arange(X), torch.arange(Y), torch.arange(Z), indexing="ij")
    fid = (zs * SIDE // Z) * SIDE + ys * SIDE // Y
    in_view = (xs >= 32) & (target[0] != 255)
    masks = torch.stack([(fid == f) & in_view for f in range(SIDE * SIDE)]).unsqueeze(0)
    masks = masks.to(torch.uint8)
    counts = torch.zeros(1, SIDE * SIDE, C)
    for f in range(SIDE * SIDE):
        sel = target[0][masks[0, f].bool()].long()
        counts[0, f] = torch.bincount(sel, minlength=C).float()
    return dict(
        logits=torch.randn(1, C, X, Y, Z, generator=g),
        target=target,
        weights=0.2 + 0.07 * torch.arange(C, dtype=torch.float32),
        masks=masks,
        counts=counts,
        p_logits=torch.randn(1, R, N_SUPER, N_VOX, generator=g),
        cp=(torch.rand(1, R, N_VOX, N_SUPER, generator=g) < 0.2).to(torch.uint8),
    )


SELECTED = set()


def timed(case, runs, fn):
    if SELECTED and case not in SELECTED:
        return
    fn()
    ms = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        ms.append((time.perf_counter() - t0) * 1e3)
    ms.sort()
    print(json.dumps({"case": case, "median_ms": round(ms[len(ms) // 2], 2),
                      "min_ms": round(ms[0], 2), "runs": runs}), flush=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--cases", default="", help="comma-separated case names (default: all)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    SELECTED.update(c for c in args.cases.split(",") if c)
    d = make_inputs()

    def run(loss_fn, *extra, leaf="logits"):
        def go():
            x = d[leaf].clone().requires_grad_(True)
            loss = loss_fn(x, *extra)
            loss.backward()
            assert torch.isfinite(loss)
        return go

    r = args.runs
    timed("ce_ssc+backward", r, run(weighted_ce, d["target"], d["weights"]))
    timed("sem_scal+backward", r, run(semantic_scal, d["target"]))
    timed("sem_scal_vectorized+backward", r, run(semantic_scal_vectorized, d["target"]))
    timed("geo_scal+backward", r, run(geometric_scal, d["target"]))
    timed("frustum_proportion+backward", r, run(frustum_loop, d["masks"], d["counts"]))
    timed("frustum_proportion_einsum+backward", r,
          run(frustum_einsum, d["masks"], d["counts"]))
    timed("relation_bce+backward", r, run(relation_bce, d["cp"], leaf="p_logits"))

    def total(backward, sem, frustum):
        def go():
            x = d["logits"].clone().requires_grad_(backward)
            p = d["p_logits"].clone().requires_grad_(backward)
            loss = (relation_bce(p, d["cp"]) + weighted_ce(x, d["target"], d["weights"])
                    + sem(x, d["target"]) + geometric_scal(x, d["target"])
                    + frustum(x, d["masks"], d["counts"]))
            if backward:
                loss.backward()
        return go

    with torch.no_grad():
        timed("total_forward", r, total(False, semantic_scal, frustum_loop))
    timed("total+backward", r, total(True, semantic_scal, frustum_loop))
    # The same total with the vectorized SCAL and frustum variants.
    with torch.no_grad():
        timed("total_vectorized_forward", r,
              total(False, semantic_scal_vectorized, frustum_einsum))
    timed("total_vectorized+backward", r,
          total(True, semantic_scal_vectorized, frustum_einsum))


if __name__ == "__main__":
    main()
