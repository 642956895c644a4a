//! Benchmark of the whole networks in eval mode, batch 1, with the reference's synthetic
//! weights: NYUv2 (480x640 image, 60x36x60 output) and SemanticKITTI (370x1220 image,
//! 256x256x32 output).
//!
//! `cargo run --release -p monoscene-model --example bench_model [-- --runs N] [--model nyu|kitti] [--bf16]`
//!
//! `MONOSCENE_ISA=avx512|avx2|generic` forces a kernel path (named in each line: `"isa"`).
//! `--bf16` runs the convolutions with bf16 products (`ops::Precision::Bf16`). Each model runs
//! one untimed warm-up forward, then N timed ones (default 3). `benches/torch_model.py` times
//! the PyTorch reference the same way.
//!
//! `--device cuda[:N]` runs the networks there (the compositions of candle ops; in bf16 with
//! `--bf16`), and also once on the CPU kernels with the same weights and image: each line then
//! has `"device"`, `"labels_equal"` (the fraction of voxels whose argmax class agrees) and
//! `"logits_rel_err"`, and on a GPU `"peak_device_mb"` (the most its tensors held at once).
//! `--device cpu --composed` does the same with the CPU's compositions.
//!
//! Each model runs in a child process of its own, so its peak RSS is its own. One JSON line per
//! model: `{"model", "precision", "input", "output", "threads", "runs", "median_s", "min_s", "times_s",
//! "median_2d_s", "median_3d_s", "build_s", "warmup_s", "peak_rss_mb"}` (`warmup_s`: the untimed first
//! forward, which pays for the allocator's first page faults as a one-image `predict` does). The thread count is rayon's
//! (`RAYON_NUM_THREADS`).

#[path = "support/alloc.rs"]
mod alloc;
use candle_core::{DType, Device, Result, Tensor};

use monoscene_model::ops::{with_composed, with_precision, Precision};
use monoscene_model::{weights, Config, MonoScene};
use std::time::Instant;

fn peak_rss_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|kb| kb.parse::<f64>().ok())
        })
        .map(|kb| kb / 1024.0)
        .unwrap_or(f64::NAN)
}

fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    let n = s.len();
    if n == 0 {
        f64::NAN
    } else if n % 2 == 1 {
        s[n / 2]
    } else {
        0.5 * (s[n / 2 - 1] + s[n / 2])
    }
}

/// A deterministic projection: every voxel's pixel spread over the image (a pseudo-random
/// permutation-like pattern), about 70 % of them in view.
fn projection(n: usize, h: usize, w: usize, dev: &Device) -> Result<(Tensor, Tensor)> {
    let mut pix = Vec::with_capacity(2 * n);
    let mut fov = Vec::with_capacity(n);
    for i in 0..n as u64 {
        let z = i.wrapping_mul(0x9E37_79B9_7F4A_7C15);
        let z = (z ^ (z >> 29)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        let z = z ^ (z >> 32);
        pix.push((z % w as u64) as i64);
        pix.push(((z >> 20) % h as u64) as i64);
        fov.push(u8::from((z >> 40) % 10 < 7));
    }
    Ok((
        Tensor::from_vec(pix, (1, n, 2), dev)?,
        Tensor::from_vec(fov, (1, n), dev)?,
    ))
}

/// Where the timed forwards run.
struct Target {
    device: Device,
    /// The compositions of candle ops on a CPU device (what other devices run).
    composed: bool,
}

fn run_model(name: &str, runs: usize, precision: Precision, target: &Target) -> Result<()> {
    let (cfg, (h, w)) = match name {
        "nyu" => (Config::nyu(), (480, 640)),
        "kitti" => (Config::kitti(), (370, 1220)),
        other => candle_core::bail!("unknown model {other} (nyu or kitti)"),
    };
    let on_device = !target.device.is_cpu() || target.composed;
    // On a device, bf16 runs the network's candle ops in bf16 (weights and activations).
    let dtype = match (on_device, precision) {
        (true, Precision::Bf16) => DType::BF16,
        _ => DType::F32,
    };
    let dev = target.device.clone();
    let t0 = Instant::now();
    let model = MonoScene::new(&cfg, weights::synthetic_var_builder(dtype, &dev))?;
    let build_s = t0.elapsed().as_secs_f64();
    let img_cpu = Tensor::randn(0f32, 1.0, (1, 3, h, w), &Device::Cpu)?;
    let img = img_cpu.to_dtype(dtype)?.to_device(&dev)?;
    let (pix, fov) = projection(cfg.n_voxels(), h, w, &dev)?;
    let mut last = None;
    let (mut total, mut t2d, mut t3d) = (Vec::new(), Vec::new(), Vec::new());
    let mut warmup_s = f64::NAN;
    // One untimed warm-up forward first (as benches/torch_model.py does): the first one also
    // pays for the allocator's first page faults.
    for run in 0..=runs {
        let t0 = Instant::now();
        let x_rgb = with_precision(precision, || model.forward_2d_t(&img, false))?;
        // A GPU runs asynchronously: the 2D half timed to its end.
        dev.synchronize()?;
        let t1 = Instant::now();
        let out = with_precision(precision, || model.forward_3d_t(&x_rgb, &pix, &fov, false))?;
        drop(x_rgb);
        // The result materialised.
        dev.synchronize()?;
        let t2 = Instant::now();
        last = Some(out.ssc_logit);
        if run == 0 {
            warmup_s = (t2 - t0).as_secs_f64();
            continue;
        }
        total.push((t2 - t0).as_secs_f64());
        t2d.push((t1 - t0).as_secs_f64());
        t3d.push((t2 - t1).as_secs_f64());
    }
    let fmt = |v: &[f64]| {
        v.iter()
            .map(|x| format!("{x:.3}"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    // The CPU kernels on the same weights and image, for the labels of another path.
    let parity = match (on_device, last) {
        (true, Some(logits)) => {
            drop(model);
            let cpu = Device::Cpu;
            let reference = with_composed(false, || -> Result<Tensor> {
                let m = MonoScene::new(&cfg, weights::synthetic_var_builder(DType::F32, &cpu))?;
                let (pix, fov) = projection(cfg.n_voxels(), h, w, &cpu)?;
                Ok(m.forward_t(&img_cpu, &pix, &fov, false)?.ssc_logit)
            })?;
            let logits = logits.to_device(&cpu)?.to_dtype(DType::F32)?;
            let (a, b) = (
                logits.argmax(1)?.flatten_all()?,
                reference.argmax(1)?.flatten_all()?,
            );
            let equal = a
                .eq(&b)?
                .to_dtype(DType::F32)?
                .mean_all()?
                .to_scalar::<f32>()?;
            let err = (&logits - &reference)?
                .abs()?
                .max_all()?
                .to_scalar::<f32>()?;
            let scale = reference.abs()?.max_all()?.to_scalar::<f32>()?;
            format!(
                " \"device\": \"{}\", \"dtype\": \"{dtype:?}\", \"labels_equal\": {equal:.6}, \"logits_rel_err\": {:.2e},",
                monoscene_model::device::name(&dev),
                err / scale.max(1e-30)
            )
        }
        _ => String::new(),
    };
    // The most the tensors held on the GPU at once (the CPU's labels above allocate none).
    let device_peak = monoscene_model::device::peak_memory(&dev)
        .map(|b| format!(" \"peak_device_mb\": {},", b >> 20))
        .unwrap_or_default();
    let g = cfg.full_scene_size;
    println!(
        "{{\"model\": \"{name}\", \"precision\": \"{precision:?}\",{parity}{device_peak} \"isa\": \"{}\", \"input\": [{h}, {w}], \"output\": [{}, {}, {}, {}], \
         \"threads\": {}, \"runs\": {runs}, \"median_s\": {:.3}, \"min_s\": {:.3}, \
         \"times_s\": [{}], \"median_2d_s\": {:.3}, \"median_3d_s\": {:.3}, \
         \"build_s\": {build_s:.3}, \"warmup_s\": {warmup_s:.3}, \"peak_rss_mb\": {:.0}}}",
        monoscene_model::ops::isa(),
        cfg.n_classes,
        g[0],
        g[1],
        g[2],
        rayon::current_num_threads(),
        median(&total),
        total.iter().cloned().fold(f64::INFINITY, f64::min),
        fmt(&total),
        median(&t2d),
        median(&t3d),
        peak_rss_mb()
    );
    Ok(())
}

fn main() -> Result<()> {
    alloc::keep_freed_memory();
    // `MONOSCENE_ISA` forces a kernel path; one this CPU cannot run is refused.
    monoscene_model::ops::Isa::from_env().map_err(|e| candle_core::Error::Msg(e.to_string()))?;
    let args: Vec<String> = std::env::args().collect();
    let arg = |flag: &str| {
        args.iter()
            .position(|a| a == flag)
            .and_then(|i| args.get(i + 1))
            .cloned()
    };
    let runs: usize = match arg("--runs") {
        Some(r) => r
            .parse()
            .map_err(|_| candle_core::Error::Msg(format!("--runs {r}: not a number")))?,
        None => 3,
    };
    let bf16 = args.iter().any(|a| a == "--bf16");
    let precision = if bf16 {
        Precision::Bf16
    } else {
        Precision::F32
    };
    let device_name = arg("--device").unwrap_or_else(|| "cpu".into());
    let target = Target {
        device: monoscene_model::device::parse(&device_name)
            .map_err(|e| candle_core::Error::Msg(e.to_string()))?,
        composed: args.iter().any(|a| a == "--composed"),
    };
    if let Some(model) = arg("--model") {
        return with_composed(target.composed, || {
            run_model(&model, runs.max(1), precision, &target)
        });
    }
    let exe = std::env::current_exe()?;
    for model in ["nyu", "kitti"] {
        let out = std::process::Command::new(&exe)
            .args(["--model", model, "--runs", &runs.to_string()])
            .args(["--device", &device_name])
            .args(bf16.then_some("--bf16"))
            .args(target.composed.then_some("--composed"))
            .output()?;
        print!("{}", String::from_utf8_lossy(&out.stdout));
        if !out.status.success() {
            eprint!("{}", String::from_utf8_lossy(&out.stderr));
            candle_core::bail!("benchmark of {model} failed ({})", out.status)
        }
    }
    Ok(())
}
