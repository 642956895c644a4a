//! Activation checkpointing changes memory, not results: on reduced NYUv2 and SemanticKITTI
//! networks (context prior on), every weight's gradient and every batch-norm running
//! statistic after a training step with `Blocks` and `All` checkpointing equals the step
//! without it (1e-5 relative), and a plain `Tensor::backward` of a checkpointed forward fails.

mod common;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use common::{diff, weighted_sum};
use monoscene_model::recompute::{self, Checkpointing, SavedActivations};
use monoscene_model::{Backbone, Config, MonoScene};
use std::collections::BTreeMap;

struct Case {
    model: MonoScene,
    varmap: VarMap,
    img: Tensor,
    pix: Tensor,
    fov: Tensor,
    /// Fixed output gradients: the loss is sum(ssc_logit * w) + sum(p_logits * wp).
    w: (Tensor, Tensor),
}

fn case(cfg: Config, hw: (usize, usize)) -> Case {
    let dev = Device::Cpu;
    let varmap = VarMap::new();
    let model = MonoScene::new(&cfg, VarBuilder::from_varmap(&varmap, DType::F32, &dev)).unwrap();
    // Random weights (the builder's defaults are zeros for some of them); batch norm scales
    // around one, running statistics as PyTorch starts them.
    let mut names: Vec<(String, candle_core::Var)> = varmap
        .data()
        .lock()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    names.sort_by(|a, b| a.0.cmp(&b.0));
    for (i, (k, v)) in names.iter().enumerate() {
        let init = if k.ends_with("running_mean") || k.ends_with("running_var") {
            let value = if k.ends_with("running_var") { 1.0 } else { 0.0 };
            Tensor::full(value as f32, v.shape(), &dev).unwrap()
        } else {
            let fan: usize = v.dims().iter().skip(1).product::<usize>().max(1);
            let std = if v.rank() == 1 {
                0.1
            } else {
                (2.0 / fan as f64).sqrt()
            };
            let r = noise(i as u64 + 100, v.dims(), std);
            match k.ends_with(".weight") && v.rank() == 1 {
                true => (r + 1.0).unwrap(),
                false => r,
            }
        };
        v.set(&init.to_dtype(v.dtype()).unwrap()).unwrap();
    }
    let img = noise(1, &[1, 3, hw.0, hw.1], 1.0);
    let n = cfg.n_voxels();
    // Voxels spread over the image, a third of them outside the view.
    let px: Vec<i64> = (0..n)
        .flat_map(|i| [(i * 7 % hw.1) as i64, (i * 13 % hw.0) as i64])
        .collect();
    let pix = Tensor::from_vec(px, (1, n, 2), &dev).unwrap();
    let fov: Vec<u8> = (0..n).map(|i| u8::from(i % 3 != 0)).collect();
    let fov = Tensor::from_vec(fov, (1, n), &dev).unwrap();
    let out = model.forward_t(&img, &pix, &fov, false).unwrap();
    let w = (
        noise(2, out.ssc_logit.dims(), 1.0),
        noise(3, out.p_logits.as_ref().unwrap().dims(), 1.0),
    );
    Case {
        model,
        varmap,
        img,
        pix,
        fov,
        w,
    }
}

fn l2(t: &Tensor) -> f64 {
    let t = t.to_dtype(DType::F64).unwrap();
    t.sqr()
        .unwrap()
        .sum_all()
        .unwrap()
        .to_scalar::<f64>()
        .unwrap()
        .sqrt()
}

fn max_abs(t: &Tensor) -> f64 {
    let t = t.to_dtype(DType::F64).unwrap().flatten_all().unwrap();
    t.abs().unwrap().max(0).unwrap().to_scalar::<f64>().unwrap()
}

/// Deterministic normal-ish values (sum of four uniforms of a fixed LCG), mean 0, std `std`.
fn noise(seed: u64, shape: &[usize], std: f64) -> Tensor {
    let n: usize = shape.iter().product();
    let mut state = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    let mut u = || {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (state >> 40) as f64 / (1u64 << 24) as f64
    };
    let v: Vec<f32> = (0..n)
        .map(|_| ((u() + u() + u() + u() - 2.0) * (3f64).sqrt() * std) as f32)
        .collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

fn snapshot(vm: &VarMap) -> BTreeMap<String, Tensor> {
    vm.data()
        .lock()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().copy().unwrap()))
        .collect()
}

fn restore(vm: &VarMap, values: &BTreeMap<String, Tensor>) {
    for (k, v) in vm.data().lock().unwrap().iter() {
        v.set(&values[k]).unwrap();
    }
}

/// What a training step gave: the gradients, the variables after it and the bytes its graph
/// kept for the backward pass.
type Step = (BTreeMap<String, Tensor>, BTreeMap<String, Tensor>, u64);

/// One training step in `mode`, boundaries kept in `saved`, from the weights `start`.
fn step(
    c: &Case,
    start: &BTreeMap<String, Tensor>,
    mode: Checkpointing,
    saved: SavedActivations,
) -> Step {
    restore(&c.varmap, start);
    let out = recompute::with_saved(saved, || {
        recompute::with_mode(mode, || c.model.forward_t(&c.img, &c.pix, &c.fov, true))
    })
    .unwrap();
    let loss = weighted_sum(&[
        (&out.ssc_logit, &c.w.0),
        (out.p_logits.as_ref().unwrap(), &c.w.1),
    ]);
    let kept = recompute::kept_bytes(&loss);
    let grads = recompute::backward(&loss).unwrap();
    let mut g = BTreeMap::new();
    for (k, v) in c.varmap.data().lock().unwrap().iter() {
        if k.ends_with("running_mean") || k.ends_with("running_var") {
            continue;
        }
        // Some weights of the reference's blocks are never used (a stride-1 DDR block's
        // downsample branches): the set that has gradients must be the same in every mode.
        if let Some(gv) = grads.get(v.as_tensor()) {
            g.insert(k.clone(), gv.clone());
        }
    }
    (g, snapshot(&c.varmap), kept)
}

/// Per tensor, the relative differences of the gradients `g` from `g_off`, ||a - b|| / ||b||
/// (L2) and max|a - b| / max|b|: the worst of each, and the tensors past `limits` (L2, max).
/// A convolution bias ahead of a training-mode batch norm has an exact gradient of zero: both
/// computations give rounding noise of a sum of terms the size of the weight's gradient,
/// which sets its scale.
fn differences(
    label: &str,
    g: &BTreeMap<String, Tensor>,
    g_off: &BTreeMap<String, Tensor>,
    limits: (f64, f64),
) -> (f64, f64, Vec<String>) {
    let only = |a: &BTreeMap<String, Tensor>, b: &BTreeMap<String, Tensor>| {
        a.keys()
            .filter(|k| !b.contains_key(*k))
            .cloned()
            .collect::<Vec<_>>()
    };
    assert!(
        only(g, g_off).is_empty() && only(g_off, g).is_empty(),
        "{label}: gradients only with checkpointing {:?}, only without {:?}",
        only(g, g_off),
        only(g_off, g)
    );
    assert!(g.len() > 100, "{label}: only {} gradients", g.len());
    let (mut worst_l2, mut worst_max) = (0f64, 0f64);
    let mut bad = Vec::new();
    for (k, a) in g {
        let b = &g_off[k];
        let sibling = k
            .strip_suffix(".bias")
            .and_then(|p| g_off.get(&format!("{p}.weight")));
        let (mut n_b, mut m_b) = (l2(b), max_abs(b));
        if let Some(w) = sibling {
            n_b = n_b.max(l2(w));
            m_b = m_b.max(max_abs(w));
        }
        let d = (a - b).unwrap();
        let (rel_l2, rel_max) = (l2(&d) / n_b.max(1e-30), max_abs(&d) / m_b.max(1e-30));
        if rel_l2 > limits.0 || rel_max > limits.1 {
            bad.push(format!("{k}: {rel_l2:.1e} (L2), {rel_max:.1e} (max)"));
        }
        worst_l2 = worst_l2.max(rel_l2);
        worst_max = worst_max.max(rel_max);
    }
    (worst_l2, worst_max, bad)
}

/// The worst relative difference of the variables `after` a step from `after_off`.
fn worst_after(after: &BTreeMap<String, Tensor>, after_off: &BTreeMap<String, Tensor>) -> f64 {
    after
        .iter()
        .map(|(k, a)| {
            let (d, scale) = diff(a, &after_off[k]);
            f64::from(d / scale.max(1e-30))
        })
        .fold(0f64, f64::max)
}

fn check(label: &str, c: Case) {
    let start = snapshot(&c.varmap);
    let (g_off, after_off, kept_off) = step(&c, &start, Checkpointing::Off, SavedActivations::F32);
    let moved = start
        .keys()
        .filter(|k| k.ends_with("running_mean"))
        .any(|k| diff(&after_off[k], &start[k]).0 > 0.0);
    assert!(
        moved,
        "{label}: the step did not move the running statistics"
    );
    let mut kept_blocks = 0;
    for mode in [Checkpointing::Blocks, Checkpointing::All] {
        let (g, after, kept) = step(&c, &start, mode, SavedActivations::F32);
        if mode == Checkpointing::Blocks {
            kept_blocks = kept;
        }
        assert!(
            kept < kept_off,
            "{label} {mode}: kept {kept} of {kept_off} bytes"
        );
        let (worst_l2, worst_max, bad) = differences(label, &g, &g_off, (1e-5, 1e-4));
        assert!(
            bad.is_empty(),
            "{label} {mode}: {} gradients differ: {bad:?}",
            bad.len()
        );
        // Batch norm's running statistics were updated once, by the first forward.
        let worst = worst_after(&after, &after_off);
        assert!(
            worst <= 1e-6,
            "{label} {mode}: the variables after the step: {worst:e}"
        );
        eprintln!(
            "{label} {mode}: {} gradients, worst relative difference {worst_l2:.1e} (L2), \
             {worst_max:.1e} (max); the graph kept {kept} of {kept_off} bytes",
            g.len()
        );
    }
    // Boundaries in bf16. On these random networks, whose batch norms see a few values each,
    // rounding the image alone to bf16 moves the outputs by a tenth and more: the gradients
    // are compared with those of the same roundings in a plain graph in the unit tests of
    // `recompute.rs`, the training with f32's in `tests/bf16_curve.rs`. Here: the same weights
    // get gradients, all finite, and the graph keeps the bf16 boundaries, the f32 logits and
    // the context prior's f32 outputs (which the losses read).
    let (g, _, kept) = step(&c, &start, Checkpointing::Blocks, SavedActivations::Bf16);
    differences(label, &g, &g_off, (f64::INFINITY, f64::INFINITY));
    for (k, v) in &g {
        let finite = v
            .to_dtype(DType::F64)
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f64>();
        assert!(finite.unwrap().is_finite(), "{label}: {k} is not finite");
    }
    eprintln!("{label} blocks, bf16 boundaries: the graph kept {kept} of {kept_blocks} bytes");
    assert!(
        (kept as f64) < 0.8 * kept_blocks as f64,
        "{label}: bf16 boundaries kept {kept} of {kept_blocks} bytes"
    );
}

#[test]
fn checkpointed_gradients_equal_the_plain_ones_nyu() {
    let cfg = Config {
        backbone: Backbone::B0,
        feature: 16,
        full_scene_size: [16, 8, 16],
        project_res: vec![1, 2, 4, 8],
        drop_connect_rate: 0.0,
        image_downscale: 1,
        ..Config::nyu()
    };
    check("nyu", case(cfg, (64, 96)));
}

#[test]
fn checkpointed_gradients_equal_the_plain_ones_kitti() {
    let cfg = Config {
        backbone: Backbone::B0,
        feature: 16,
        full_scene_size: [32, 32, 16],
        ..Config::kitti()
    };
    check("kitti", case(cfg, (64, 96)));
}

#[test]
fn a_plain_backward_of_a_checkpointed_forward_fails() {
    let cfg = Config {
        backbone: Backbone::B0,
        feature: 8,
        full_scene_size: [16, 8, 16],
        project_res: vec![1, 2],
        ..Config::nyu()
    };
    let c = case(cfg, (64, 64));
    let out = recompute::with_mode(Checkpointing::Blocks, || {
        c.model.forward_t(&c.img, &c.pix, &c.fov, true)
    })
    .unwrap();
    let e = out
        .ssc_logit
        .sum_all()
        .unwrap()
        .backward()
        .unwrap_err()
        .to_string();
    assert!(e.contains("recompute::backward"), "{e}");
    // The mode ends with the closure.
    assert_eq!(recompute::mode(), Checkpointing::Off);
}
