//! The training step across crates: a small MonoScene (B0 backbone, NYU layout) trained on a
//! fixed batch lowers its loss, and a run saved and restored mid-way continues step for step.

use candle_core::{DType, Device, Tensor};
use monoscene::data::Batch;
use monoscene::losses::Losses;
use monoscene::model::ops::Precision;
use monoscene::model::recompute::{Checkpointing, SavedActivations};
use monoscene::model::{Backbone, Config};
use monoscene::optim::AdamWConfig;
use monoscene::train::{TrainOptions, Trainer};

fn small_config() -> Config {
    Config {
        backbone: Backbone::B0,
        feature: 16,
        full_scene_size: [16, 8, 16],
        context_prior: true,
        n_relations: 4,
        ..Config::nyu()
    }
}

fn batch(cfg: &Config, dev: &Device) -> Batch {
    let (h, w) = (48usize, 64usize);
    let [x, y, z] = cfg.full_scene_size;
    let n = x * y * z;
    let img = Tensor::randn(0f32, 1.0, (1, 3, h, w), dev).unwrap();
    // Voxel (i, j, k) of the projection grid sees pixel (u, v) spread over the image.
    let pix: Vec<i64> = (0..n)
        .flat_map(|i| [((i * 7) % w) as i64, ((i / 3) % h) as i64])
        .collect();
    let pix = Tensor::from_vec(pix, (1, n, 2), dev).unwrap();
    let fov = Tensor::from_vec(
        (0..n).map(|i| (i % 5 != 0) as u8).collect::<Vec<_>>(),
        (1, n),
        dev,
    )
    .unwrap();
    // Labels: a floor, a wall and objects, some unknown.
    let t: Vec<u8> = (0..n)
        .map(|i| {
            let (a, b, c) = (i / (y * z), (i / z) % y, i % z);
            match (a, b, c) {
                (_, 0, _) => 2,
                (0, _, _) => 3,
                _ if (a + c) % 7 == 0 => 5,
                _ if i % 13 == 0 => 255,
                _ => 0,
            }
        })
        .collect();
    let target = Tensor::from_vec(t, (1, x, y, z), dev).unwrap();
    Batch {
        names: vec!["fixed".into()],
        draw_keys: None,
        img,
        projected_pix: vec![(1, pix)],
        fov_mask: vec![(1, fov)],
        pix_z: vec![],
        target: Some(target),
        frustum_ids: None,
        n_frustums: 0,
        frustums_class_dists: None,
        cp_matrices: None,
        cam_k: Tensor::zeros((1, 3, 3), DType::F64, dev).unwrap(),
        extrinsics: Tensor::zeros((1, 4, 4), DType::F64, dev).unwrap(),
    }
}

fn options() -> TrainOptions {
    TrainOptions {
        adamw: AdamWConfig {
            lr: 1e-3,
            ..Default::default()
        },
        milestones: vec![],
        gamma: 0.1,
        losses: Losses {
            frustum: false,
            relation: false,
            ..Losses::ALL
        },
        class_weights: vec![0.05, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0],
        seed: 3,
        checkpointing: Checkpointing::Off,
        precision: Precision::F32,
        saved: SavedActivations::F32,
    }
}

#[test]
fn training_lowers_the_loss_and_resumes_exactly() {
    let dev = Device::Cpu;
    let cfg = small_config();
    let b = batch(&cfg, &dev);
    let mut t = Trainer::new(&cfg, options(), None, &dev).unwrap();
    let first = t.step(&b).unwrap();
    assert!(
        first.terms.contains_key("ce")
            && first.terms.contains_key("sem_scal")
            && first.terms.contains_key("geo_scal")
    );
    let mut last = first.total;
    for _ in 0..5 {
        last = t.step(&b).unwrap().total;
    }
    assert!(last < first.total * 0.9, "loss {} -> {last}", first.total);

    // Save after 2 steps, restore into a fresh trainer, continue: equal to an uninterrupted run.
    let dir = std::env::temp_dir().join(format!("monoscene-train-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let w = dir.join("checkpoint.safetensors");
    let mut a = Trainer::new(&cfg, options(), None, &dev).unwrap();
    let mut straight = Vec::new();
    for i in 0..4 {
        if i == 2 {
            a.save_checkpoint(&w, &[("position", "2".into())]).unwrap();
        }
        straight.push(a.step(&b).unwrap().total);
    }
    let mut r = Trainer::new(
        &cfg,
        TrainOptions {
            seed: 99,
            ..options()
        },
        None,
        &dev,
    )
    .unwrap();
    let file = monoscene::model::weights::SafetensorsFile::open(&w).unwrap();
    assert_eq!(file.metadata()["position"], "2");
    r.restore_checkpoint(&file).unwrap();
    let resumed: Vec<f64> = (0..2).map(|_| r.step(&b).unwrap().total).collect();
    assert_eq!(&straight[2..], resumed.as_slice());
    // The checkpoint loads as a model on its own too (config in its metadata).
    let m = monoscene::model::MonoScene::load(&w, &dev).unwrap();
    assert_eq!(m.config(), &cfg);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The trainable weights of a trainer (batch-norm running statistics aside: they follow the
/// order in which the batches came).
fn trainable(t: &Trainer, dir: &std::path::Path, name: &str) -> Vec<(String, Vec<f32>)> {
    let p = dir.join(name);
    monoscene::train::save_weights_of(t, &p).unwrap();
    let mut w: Vec<(String, Vec<f32>)> = candle_core::safetensors::load(&p, &Device::Cpu)
        .unwrap()
        .into_iter()
        .filter(|(k, _)| !k.contains("running_") && !k.contains("num_batches"))
        .map(|(k, v)| (k, v.flatten_all().unwrap().to_vec1::<f32>().unwrap()))
        .collect();
    w.sort_by(|a, b| a.0.cmp(&b.0));
    w
}

#[test]
fn accumulation_steps_on_the_mean_of_the_batches() {
    let dev = Device::Cpu;
    let cfg = small_config();
    let (b1, b2) = (batch(&cfg, &dev), batch(&cfg, &dev));
    let fresh = || Trainer::new(&cfg, options(), None, &dev).unwrap();
    let dir = std::env::temp_dir().join(format!("monoscene-accumulate-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    // The loss reported is the mean of the two batches' losses.
    let probe = fresh();
    let (l1, l2) = (
        probe.losses(&b1).unwrap().1.total,
        probe.losses(&b2).unwrap().1.total,
    );
    let mut a = fresh();
    let la = a.step_accumulated(&[b1.clone(), b2.clone()]).unwrap();
    assert!(
        (la.total - (l1 + l2) / 2.0).abs() <= 1e-9 * la.total.abs(),
        "{la:?}"
    );
    // Both batches count alike: their order does not change the update.
    let mut b = fresh();
    b.step_accumulated(&[b2.clone(), b1.clone()]).unwrap();
    let (wa, wb) = (
        trainable(&a, &dir, "a.safetensors"),
        trainable(&b, &dir, "b.safetensors"),
    );
    assert_eq!(wa, wb);
    // And it is not the step of either batch alone.
    let mut c = fresh();
    c.step(&b2).unwrap();
    assert_ne!(wa, trainable(&c, &dir, "c.safetensors"));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn checkpointing_changes_memory_not_the_training() {
    let dev = Device::Cpu;
    let cfg = small_config();
    let b = batch(&cfg, &dev);
    let run = |checkpointing, saved| {
        let mut t = Trainer::new(
            &cfg,
            TrainOptions {
                checkpointing,
                saved,
                ..options()
            },
            None,
            &dev,
        )
        .unwrap();
        (0..3)
            .map(|_| t.step(&b).unwrap().total)
            .collect::<Vec<_>>()
    };
    let plain = run(Checkpointing::Off, SavedActivations::F32);
    // Without checkpointing there are no boundaries to keep in bf16.
    assert_eq!(run(Checkpointing::Off, SavedActivations::Bf16), plain);
    let bf16 = run(Checkpointing::Blocks, SavedActivations::Bf16);
    eprintln!("bf16 boundaries {bf16:?}, f32 {plain:?}");
    assert_ne!(
        bf16[0], plain[0],
        "bf16 boundaries gave f32's first loss to the bit"
    );
    assert!(
        (bf16[0] - plain[0]).abs() <= 1e-2 * plain[0],
        "{bf16:?} / {plain:?}"
    );
    assert!(
        bf16[2] < bf16[0],
        "bf16 boundaries: the loss did not go down: {bf16:?}"
    );
    for mode in [Checkpointing::Blocks, Checkpointing::All] {
        let got = run(mode, SavedActivations::F32);
        // The first forward is the same computation. The gradients differ by rounding only
        // (1e-5, `monoscene-model/tests/recompute.rs`), but AdamW's first updates move each
        // weight by about lr * sign(g), so a gradient of rounding size (a bias ahead of a
        // batch norm) may flip: the next losses agree to 1e-2.
        assert_eq!(got[0], plain[0], "{mode}");
        for i in 1..3 {
            let d = (got[i] - plain[i]).abs();
            assert!(d <= 1e-2 * plain[i], "{mode}: {got:?} / {plain:?}");
        }
    }
}

/// Mixed precision: bf16 products in the convolutions' forward and backward maps move a few
/// steps' losses by rounding only; without AVX512-BF16 `Precision::Bf16` runs f32, to the bit.
#[test]
fn bf16_training_follows_f32() {
    let dev = Device::Cpu;
    let cfg = small_config();
    let b = batch(&cfg, &dev);
    let run = |precision| {
        let options = TrainOptions {
            precision,
            ..options()
        };
        let mut t = Trainer::new(&cfg, options, None, &dev).unwrap();
        (0..3)
            .map(|_| t.step(&b).unwrap().total)
            .collect::<Vec<_>>()
    };
    let f32 = run(Precision::F32);
    let bf16 = run(Precision::Bf16);
    if !monoscene::model::ops::bf16_available() {
        eprintln!("no AVX512-BF16 on this CPU: bf16 runs as f32");
        assert_eq!(bf16, f32);
        return;
    }
    assert_ne!(bf16, f32, "bf16 gave f32's losses to the bit");
    // The first loss is the forward's rounding alone. AdamW's first updates move each weight
    // by about lr * sign(g), so gradients that differ by rounding flip some of them and the
    // next losses drift further (measured: 0.3 % at the first step, 2.4 % at the third); the
    // demo's curve over 100 steps is compared in `tests/bf16_curve.rs`.
    let rel = |i: usize| (bf16[i] - f32[i]).abs() / f32[i];
    assert!(rel(0) <= 1e-2, "bf16 {bf16:?} against f32 {f32:?}");
    assert!(
        (1..3).all(|i| rel(i) <= 5e-2),
        "bf16 {bf16:?} against f32 {f32:?}"
    );
    assert!(bf16[2] < bf16[0], "bf16 training lowers the loss: {bf16:?}");
}

#[test]
fn the_memory_report_names_the_blocks_and_changes_nothing() {
    let dev = Device::Cpu;
    let cfg = small_config();
    let b = batch(&cfg, &dev);
    let mut t = Trainer::new(&cfg, options(), None, &dev).unwrap();
    let saved = t.memory_report(&b).unwrap();
    let names: Vec<&str> = saved.iter().map(|s| s.name.as_str()).collect();
    for want in [
        "net_rgb.encoder.original_model.blocks.1",
        "net_rgb.decoder.up1._net.0",
        "flosp.scales_1_2_4",
        "flosp.scales_8",
        "net_3d_decoder.process_1_4.0.main.0",
        "net_3d_decoder.process_1_4.1",
        "net_3d_decoder.CP_mega_voxels",
        "net_3d_decoder.ssc_head_1_4.conv0",
        "net_3d_decoder.ssc_head_1_4.aspp.2",
    ] {
        assert!(names.contains(&want), "{want} not in {names:?}");
    }
    assert!(saved.windows(2).all(|w| w[0].bytes >= w[1].bytes));
    assert!(saved.iter().all(|s| s.bytes > 0));
    // The head keeps at least the outputs of its convolutions but the last: 16 channels x
    // 2048 voxels x 4 bytes each.
    let head: u64 = saved
        .iter()
        .filter(|s| s.name.starts_with("net_3d_decoder.ssc_head_1_4."))
        .map(|s| s.bytes)
        .sum();
    assert!(head >= 6 * 16 * 2048 * 4, "{head}");
    // The report changed nothing, running statistics included: the weights are a fresh
    // trainer's, value for value, and so is the next step.
    let mut fresh = Trainer::new(&cfg, options(), None, &dev).unwrap();
    let dir = std::env::temp_dir().join(format!("monoscene-report-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (a, f) = (dir.join("a.safetensors"), dir.join("f.safetensors"));
    monoscene::train::save_weights_of(&t, &a).unwrap();
    monoscene::train::save_weights_of(&fresh, &f).unwrap();
    let (wa, wf) = (
        candle_core::safetensors::load(&a, &dev).unwrap(),
        candle_core::safetensors::load(&f, &dev).unwrap(),
    );
    assert_eq!(wa.len(), wf.len());
    for (k, v) in &wa {
        let flat = |t: &Tensor| -> Vec<f32> {
            let t = t.to_dtype(DType::F32).unwrap().flatten_all().unwrap();
            t.to_vec1().unwrap()
        };
        assert!(flat(v) == flat(&wf[k]), "{k} changed");
    }
    std::fs::remove_dir_all(&dir).unwrap();
    assert_eq!(t.step(&b).unwrap().total, fresh.step(&b).unwrap().total);
}

/// One forward and backward of a small network with the CRP on the path `composed` (else on
/// the kernels of `isa`): the eval logits, the training losses and every parameter's gradient.
type Run = (Vec<f32>, Vec<f32>, Vec<(String, Vec<f32>)>);

fn network_run(b: &Batch, composed: bool, isa: monoscene::model::ops::Isa) -> Run {
    use candle_nn::{VarBuilder, VarMap};
    use monoscene::model::ops::{with_composed, with_isa};
    let dev = Device::Cpu;
    let cfg = small_config();
    let (pix, fov) = (&b.projected_pix[0].1, &b.fov_mask[0].1);
    let target = b.target.as_ref().unwrap();
    let weights = Tensor::new(options().class_weights.as_slice(), &dev).unwrap();
    let values = |t: &Tensor| -> Vec<f32> {
        let t = t.to_dtype(DType::F32).unwrap();
        t.flatten_all().unwrap().to_vec1().unwrap()
    };
    let run = || {
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let model = monoscene::model::MonoScene::new(&cfg, vb).unwrap();
        monoscene::train::init_weights(&vm, 5).unwrap();
        let eval = model.forward_t(&b.img, pix, fov, false).unwrap();
        let out = model.forward_t(&b.img, pix, fov, true).unwrap();
        let l = &out.ssc_logit;
        let terms = [
            monoscene::losses::ce_ssc(l, target, &weights).unwrap(),
            monoscene::losses::sem_scal(l, target).unwrap(),
            monoscene::losses::geo_scal(l, target).unwrap(),
        ];
        let total = (&terms[0] + (&terms[1] + &terms[2]).unwrap()).unwrap();
        let grads = total.backward().unwrap();
        let mut named: Vec<(String, Vec<f32>)> = vm
            .data()
            .lock()
            .unwrap()
            .iter()
            .filter_map(|(k, v)| grads.get(v.as_tensor()).map(|g| (k.clone(), values(g))))
            .collect();
        named.sort_by(|a, b| a.0.cmp(&b.0));
        let losses: Vec<f32> = terms.iter().map(|t| values(t)[0]).collect();
        (values(&eval.ssc_logit), losses, named)
    };
    with_isa(isa, || with_composed(composed, run)).unwrap()
}

/// On the path of a `cudnn` build on a GPU (each convolution one op, everything else composed
/// of candle ops), no parameter's gradient keeps a graph: one that did would keep what it was
/// computed from (whole activation gradients) alive to the end of the backward pass.
#[test]
fn device_path_gradients_keep_no_graph() {
    use candle_nn::{VarBuilder, VarMap};
    use monoscene::model::ops::{with_composed, with_kernel_convolutions};
    let dev = Device::Cpu;
    let cfg = small_config();
    let b = batch(&cfg, &dev);
    let (pix, fov) = (&b.projected_pix[0].1, &b.fov_mask[0].1);
    let target = b.target.as_ref().unwrap();
    let weights = Tensor::new(options().class_weights.as_slice(), &dev).unwrap();
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
    let model = monoscene::model::MonoScene::new(&cfg, vb).unwrap();
    monoscene::train::init_weights(&vm, 5).unwrap();
    let grads = with_composed(true, || {
        with_kernel_convolutions(true, || {
            let l = model.forward_t(&b.img, pix, fov, true).unwrap().ssc_logit;
            let terms = [
                monoscene::losses::ce_ssc(&l, target, &weights).unwrap(),
                monoscene::losses::sem_scal(&l, target).unwrap(),
                monoscene::losses::geo_scal(&l, target).unwrap(),
            ];
            let total = (&terms[0] + (&terms[1] + &terms[2]).unwrap()).unwrap();
            total.backward().unwrap()
        })
    });
    let vars = vm.data().lock().unwrap();
    let mut seen = 0;
    for (k, v) in vars.iter() {
        if let Some(g) = grads.get(v.as_tensor()) {
            assert!(!g.track_op(), "the gradient of {k} keeps a graph");
            seen += 1;
        }
    }
    assert!(seen > 100, "gradients of {seen} parameters");
}

/// The relative L2 distance of two sets of gradients, all tensors together.
fn l2(a: &[(String, Vec<f32>)], b: &[(String, Vec<f32>)]) -> f64 {
    let (mut d, mut n) = (0f64, 0f64);
    for ((_, x), (_, y)) in a.iter().zip(b) {
        for (p, q) in x.iter().zip(y) {
            d += ((p - q) as f64).powi(2);
            n += (*q as f64).powi(2);
        }
    }
    (d / n.max(f64::MIN_POSITIVE)).sqrt()
}

/// max |a - b| and max |b|.
fn spread(a: &[f32], b: &[f32]) -> (f32, f32) {
    assert_eq!(a.len(), b.len());
    let err = a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs()));
    (err, b.iter().fold(0f32, |m, v| m.max(v.abs())))
}

/// The network's ops composed of candle ops (the path every other device takes) against the
/// CPU kernels, on a small network with the CRP: the eval logits and the training losses to
/// 1e-5 relative; the gradients of all parameters, together, within ten times the distance
/// between two of the kernels' own instruction sets (a training forward that normalises
/// small grids in batch norm amplifies the rounding of any summation order: on this network
/// the kernels' instruction sets give gradients a few per cent apart in L2). Then three
/// training steps (AdamW included) on each path.
#[test]
fn composed_paths_equal_the_kernels_on_a_network() {
    use monoscene::model::ops::{with_composed, Isa};
    let dev = Device::Cpu;
    let cfg = small_config();
    let mut b = batch(&cfg, &dev);
    // A fixed image: how much the rounding of a summation order is amplified depends on it.
    let n = b.img.elem_count() as u32;
    let img = (Tensor::arange(0u32, n, &dev)
        .unwrap()
        .to_dtype(DType::F32)
        .unwrap()
        * 0.731)
        .unwrap()
        .cos()
        .unwrap();
    b.img = img.reshape(b.img.shape()).unwrap();
    let best = Isa::detected();
    let kernels = network_run(&b, false, best);
    let composed = network_run(&b, true, best);
    // The rounding spread of the kernels: two instruction sets every CPU runs.
    let other = network_run(&b, false, Isa::Generic);
    let emulated = network_run(&b, false, Isa::Avx512Emulated);
    for (what, c, k) in [
        ("eval logits", &composed.0, &kernels.0),
        ("losses", &composed.1, &kernels.1),
    ] {
        let (err, scale) = spread(c, k);
        assert!(
            err <= 1e-5 * scale.max(1.0),
            "{what}: error {err} of {scale}"
        );
    }
    assert_eq!(composed.2.len(), kernels.2.len());
    assert!(
        kernels.2.len() > 100,
        "gradients of {} tensors",
        kernels.2.len()
    );
    for ((n, c), (m, k)) in composed.2.iter().zip(&kernels.2) {
        assert_eq!((n, c.len()), (m, k.len()));
    }
    let (c, g, e) = (
        l2(&composed.2, &kernels.2),
        l2(&other.2, &kernels.2),
        l2(&emulated.2, &kernels.2),
    );
    eprintln!("gradients, relative L2 from the {best:?} kernels: composed {c:.2e}, generic {g:.2e}, avx512-emulated {e:.2e}");
    let spread_of_kernels = g.max(e).max(1e-6);
    assert!(
        c <= 5.0 * spread_of_kernels,
        "composed {c}, the kernels' own spread {g}, {e}"
    );
    let steps = |composed: bool, isa: Isa| {
        let run = || {
            let mut t = Trainer::new(&cfg, options(), None, &dev).unwrap();
            let losses = (0..3)
                .map(|_| t.step(&b).unwrap().total)
                .collect::<Vec<_>>();
            // A device's AdamW runs in buckets of every variable with a gradient (the
            // encoder's unused `bn2` has none), the CPU's kernel each alone.
            let bucketed = t.optimizer().bucketed_variables();
            assert_eq!(bucketed, if composed { kernels.2.len() } else { 0 });
            losses
        };
        monoscene::model::ops::with_isa(isa, || with_composed(composed, run)).unwrap()
    };
    let (k, c, o) = (
        steps(false, best),
        steps(true, best),
        steps(false, Isa::Generic),
    );
    assert!((c[0] - k[0]).abs() <= 1e-5 * k[0], "{c:?} / {k:?}");
    for i in 1..3 {
        // AdamW moves a weight by about lr * sign(g), so the rounding of a gradient may flip a
        // step: the later losses as far from the kernels' as five times their own spread.
        let spread = (o[i] - k[i]).abs().max(1e-3 * k[i]);
        assert!(
            (c[i] - k[i]).abs() <= 5.0 * spread,
            "{c:?} / {k:?}, generic {o:?}"
        );
    }
    assert!(c[2] < c[0], "the composed step lowers the loss: {c:?}");
}

/// `Trainer::gradient_norms`: one per variable by name, the same for the same weights and
/// batch, and unchanged by checkpointing (the composed paths' gradients against the kernels'
/// are `composed_paths_equal_the_kernels_on_a_network`'s).
#[test]
fn gradient_norms_name_every_variable_and_ignore_checkpointing() {
    let dev = Device::Cpu;
    let cfg = small_config();
    let b = batch(&cfg, &dev);
    let norms = |checkpointing| {
        let t = Trainer::new(
            &cfg,
            TrainOptions {
                checkpointing,
                ..options()
            },
            None,
            &dev,
        )
        .unwrap();
        t.gradient_norms(&b).unwrap()
    };
    let plain = norms(Checkpointing::Off);
    assert!(plain.windows(2).all(|w| w[0].0 < w[1].0), "sorted by name");
    assert!(plain.iter().all(|(_, n)| n.is_finite()));
    // Most variables get a gradient (not those without a path to the enabled losses, nor a
    // convolution's bias that batch norm cancels).
    let nonzero = plain.iter().filter(|(_, n)| *n > 0.0).count();
    assert!(
        nonzero * 5 > plain.len() * 4,
        "{nonzero} of {}",
        plain.len()
    );
    assert_eq!(
        norms(Checkpointing::Off),
        plain,
        "the same weights and batch"
    );
    let total = |v: &[(String, f64)]| v.iter().map(|(_, n)| n * n).sum::<f64>().sqrt();
    let blocks = norms(Checkpointing::Blocks);
    assert_eq!(blocks.len(), plain.len());
    let (a, c) = (total(&plain), total(&blocks));
    assert!(
        (a - c).abs() <= 1e-5 * a,
        "{a} against {c} with checkpointing"
    );
}

/// ImageNet weights of the backbone (geffnet's / timm's own keys, with the classifier and the
/// batch-norm counters they carry) replace the backbone's initial values and nothing else; a
/// file of another shape, with a key missing, or of a whole network is refused.
#[test]
fn backbone_weights_set_the_backbone_only() {
    use monoscene::model::weights::WeightFile;
    use monoscene::train::BACKBONE_PREFIX;
    use std::collections::HashMap;
    let dev = Device::Cpu;
    let cfg = small_config();
    let dir = tempfile::tempdir().unwrap();
    let file = |name: &str| dir.path().join(name);
    let flat = |t: &Tensor| -> Vec<f32> {
        let t = t.to_dtype(DType::F32).unwrap().flatten_all().unwrap();
        t.to_vec1().unwrap()
    };
    let weights = |t: &Trainer, name: &str| {
        monoscene::train::save_weights_of(t, &file(name)).unwrap();
        candle_core::safetensors::load(file(name), &dev).unwrap()
    };
    // The "ImageNet" weights: another initialisation's backbone, under the backbone's own keys.
    let source = weights(
        &Trainer::new(
            &cfg,
            TrainOptions {
                seed: 11,
                ..options()
            },
            None,
            &dev,
        )
        .unwrap(),
        "source.safetensors",
    );
    let mut own: HashMap<String, Tensor> = source
        .iter()
        .filter_map(|(k, v)| Some((k.strip_prefix(BACKBONE_PREFIX)?.to_string(), v.clone())))
        .collect();
    assert!(own.contains_key("conv_stem.weight") && own.contains_key("blocks.0.0.conv_dw.weight"));
    own.insert(
        "classifier.weight".into(),
        Tensor::zeros((1000, 1280), DType::F32, &dev).unwrap(),
    );
    own.insert(
        "bn1.num_batches_tracked".into(),
        Tensor::new(7i64, &dev).unwrap(),
    );
    let write = |name: &str, tensors: &HashMap<String, Tensor>| {
        candle_core::safetensors::save(tensors, file(name)).unwrap();
        WeightFile::open(file(name)).unwrap()
    };
    let backbone = write("backbone.safetensors", &own);

    let mut t = Trainer::new(&cfg, options(), None, &dev).unwrap();
    let before = weights(&t, "before.safetensors");
    t.load_backbone(&backbone).unwrap();
    let after = weights(&t, "after.safetensors");
    let mut loaded = 0;
    for (k, v) in &after {
        let want = match k.starts_with(BACKBONE_PREFIX) {
            true => &source[k],
            false => &before[k],
        };
        assert!(flat(v) == flat(want), "{k}");
        loaded += k.starts_with(BACKBONE_PREFIX) as usize;
    }
    assert!(loaded > 100, "{loaded} backbone tensors");
    // The same weights in torch's format before 1.6 (as geffnet's release holds them), written
    // by the fixture script of the model crate: the same backbone.
    let python = std::env::var("MONOSCENE_PYTHON").unwrap_or_else(|_| "python3".into());
    let script = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/monoscene-model/tests/make_legacy_fixture.py"
    );
    let pth = file("backbone.pth");
    let made = std::process::Command::new(&python)
        .args([script, "--from-safetensors"])
        .arg(file("backbone.safetensors"))
        .arg(&pth)
        .status();
    match made {
        Ok(s) if s.success() => {
            let mut legacy = Trainer::new(&cfg, options(), None, &dev).unwrap();
            legacy
                .load_backbone(&WeightFile::open(&pth).unwrap())
                .unwrap();
            let got = weights(&legacy, "legacy.safetensors");
            assert!(got.iter().all(|(k, v)| flat(v) == flat(&after[k])));
        }
        other => eprintln!("SKIPPED LOUDLY: no {python} to write a torch < 1.6 file: {other:?}"),
    }
    assert!(
        before
            .iter()
            .any(|(k, v)| k.starts_with(BACKBONE_PREFIX) && flat(v) != flat(&source[k])),
        "the two initialisations differ"
    );

    // Refused, naming what is wrong, and nothing of the backbone is changed.
    let refused = |name: &str, tensors: &HashMap<String, Tensor>| {
        let mut t = Trainer::new(&cfg, options(), None, &dev).unwrap();
        let e = t
            .load_backbone(&write(name, tensors))
            .unwrap_err()
            .to_string();
        let now = weights(&t, "now.safetensors");
        assert!(
            now.iter().all(|(k, v)| flat(v) == flat(&before[k])),
            "{name}"
        );
        e
    };
    let mut missing = own.clone();
    missing.remove("blocks.1.0.conv_pw.weight");
    let e = refused("missing.safetensors", &missing);
    assert!(e.contains("blocks.1.0.conv_pw.weight"), "{e}");
    let mut reshaped = own.clone();
    reshaped.insert(
        "conv_stem.weight".into(),
        Tensor::zeros((64, 3, 3, 3), DType::F32, &dev).unwrap(),
    );
    let e = refused("reshaped.safetensors", &reshaped);
    assert!(e.contains("conv_stem.weight"), "{e}");
    let mut foreign = own.clone();
    foreign.insert(
        "head.fc.weight".into(),
        Tensor::zeros(3, DType::F32, &dev).unwrap(),
    );
    let e = refused("foreign.safetensors", &foreign);
    assert!(e.contains("head.fc.weight"), "{e}");
    let e = refused("network.safetensors", &source);
    assert!(
        e.contains("whole MonoScene network") && e.contains("--init"),
        "{e}"
    );
}
