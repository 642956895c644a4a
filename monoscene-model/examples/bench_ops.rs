//! Benchmark of the foundation ops: `cargo run --release -p monoscene-model --example bench_ops`
//! prints one JSON line per case and pass:
//! `{"op", "shape", "pass": "forward"|"backward", "median_ms", "gflops", "peak_rss_mb"}`.
//!
//! Each case runs in a child process of its own (`--case NAME`) so that its peak RSS is its own.
//! `MONOSCENE_ISA=avx512|avx2|generic` forces a kernel path (each line names the one it ran:
//! `"isa"`). `--list` prints the case names; `--runs N` sets the number of timed runs (default 5);
//! `--bf16` runs the forward passes with bf16 products (`ops::Precision::Bf16`; the backward
//! stays f32), adding `"precision": "Bf16"` to each line.
//!
//! `--device cuda[:N]` times the ops on that device (the compositions of candle ops, in bf16
//! with `--bf16`) and checks them against the CPU kernels: each line then has `"device"` and
//! `"parity"`, the largest error of the output and of both gradients over the largest
//! magnitude of the CPU's. `--device cpu --composed` runs the same on the CPU's compositions
//! (what a GPU runs), which is how the GPU check is tried here.

#[path = "support/alloc.rs"]
mod alloc;
use candle_core::{DType, Device, Result, Tensor, Var};
use monoscene_model::ops::*;
use std::time::Instant;

struct Case {
    op: &'static str,
    shape: &'static str,
    x: Vec<usize>,
    w: Vec<usize>,
    /// Multiply-accumulates of the forward pass.
    macs: f64,
    run: fn(&Tensor, &Tensor) -> Result<Tensor>,
}

fn conv_c64_d1(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    let cfg = Conv3dConfig {
        padding: [1; 3],
        ..Default::default()
    };
    conv3d(x, w, None, cfg)
}
fn conv_c64_d3(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    let cfg = Conv3dConfig {
        padding: [3; 3],
        dilation: [3; 3],
        ..Default::default()
    };
    conv3d(x, w, None, cfg)
}
fn conv_d2(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    let cfg = Conv3dConfig {
        padding: [2; 3],
        dilation: [2; 3],
        ..Default::default()
    };
    conv3d(x, w, None, cfg)
}
fn conv_t_s2(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    let cfg = ConvTranspose3dConfig {
        stride: [2; 3],
        padding: [1; 3],
        output_padding: [1; 3],
        ..Default::default()
    };
    conv_transpose3d(x, w, None, cfg)
}
fn dw_s1(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    conv2d_same(x, w, None, 1, 1, x.dim(1)?)
}
fn dw_s2(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    conv2d_same(x, w, None, 2, 1, x.dim(1)?)
}
fn conv2d_dec(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    conv2d(
        x,
        w,
        None,
        Conv2dConfig {
            padding: [1; 2],
            ..Default::default()
        },
    )
}

fn cases() -> Vec<Case> {
    let m = |a: &[usize]| a.iter().product::<usize>() as f64;
    vec![
        Case {
            op: "conv3d_c64_d1",
            shape: "1x64x128x128x16 k3 64->64 p1 d1",
            x: vec![1, 64, 128, 128, 16],
            w: vec![64, 64, 3, 3, 3],
            macs: m(&[64, 64, 27, 128, 128, 16]),
            run: conv_c64_d1,
        },
        Case {
            op: "conv3d_c64_d3",
            shape: "1x64x128x128x16 k3 64->64 p3 d3",
            x: vec![1, 64, 128, 128, 16],
            w: vec![64, 64, 3, 3, 3],
            macs: m(&[64, 64, 27, 128, 128, 16]),
            run: conv_c64_d3,
        },
        Case {
            op: "conv3d_c32_full",
            shape: "1x32x256x256x32 k3 32->32 p1",
            x: vec![1, 32, 256, 256, 32],
            w: vec![32, 32, 3, 3, 3],
            macs: m(&[32, 32, 27, 256, 256, 32]),
            run: conv_c64_d1,
        },
        Case {
            op: "conv3d_head_c200_d3",
            shape: "1x200x60x36x60 k3 200->200 p3 d3 (NYUv2 completion head)",
            x: vec![1, 200, 60, 36, 60],
            w: vec![200, 200, 3, 3, 3],
            macs: m(&[200, 200, 27, 60, 36, 60]),
            run: conv_c64_d3,
        },
        Case {
            op: "conv3d_crp_c800_d2",
            shape: "1x800x15x9x15 k3 800->800 p2 d2 (NYUv2 CRP ASPP)",
            x: vec![1, 800, 15, 9, 15],
            w: vec![800, 800, 3, 3, 3],
            macs: m(&[800, 800, 27, 15, 9, 15]),
            run: conv_d2,
        },
        Case {
            op: "conv_transpose3d_s2",
            shape: "1x64x128x128x16 -> 1x32x256x256x32 k3 s2 p1 op1",
            x: vec![1, 64, 128, 128, 16],
            w: vec![64, 32, 3, 3, 3],
            macs: m(&[64, 32, 27, 128, 128, 16]),
            run: conv_t_s2,
        },
        Case {
            op: "dw_k5_s1",
            shape: "1x384x120x160 depthwise k5 s1 same",
            x: vec![1, 384, 120, 160],
            w: vec![384, 1, 5, 5],
            macs: m(&[384, 25, 120, 160]),
            run: dw_s1,
        },
        Case {
            op: "dw_k3_s2",
            shape: "1x192x240x320 depthwise k3 s2 same",
            x: vec![1, 192, 240, 320],
            w: vec![192, 1, 3, 3],
            macs: m(&[192, 9, 120, 160]),
            run: dw_s2,
        },
        Case {
            op: "conv2d_decoder",
            shape: "1x2784x30x40 k3 2784->1280 p1",
            x: vec![1, 2784, 30, 40],
            w: vec![1280, 2784, 3, 3],
            macs: m(&[1280, 2784, 9, 30, 40]),
            run: conv2d_dec,
        },
        Case {
            op: "bn_train_relu",
            shape: "1x64x64x64x16 train, ReLU",
            x: vec![1, 64, 64, 64, 16],
            w: vec![64],
            macs: m(&[64, 64, 64, 16]),
            run: bn_train,
        },
    ]
}

/// Train-mode batch norm then ReLU, `w` its weight (the statistics, the running update and
/// the analytic backward of the device method on other devices).
fn bn_train(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    let c = w.dim(0)?;
    let zeros = Tensor::zeros(c, w.dtype(), w.device())?;
    let tensors = std::collections::HashMap::from([
        ("weight".to_string(), w.clone()),
        ("bias".to_string(), (&zeros + 0.1)?),
        ("running_mean".to_string(), zeros.clone()),
        ("running_var".to_string(), zeros.ones_like()?),
    ]);
    let vb = candle_nn::VarBuilder::from_tensors(tensors, w.dtype(), w.device());
    BatchNorm::new(c, 1e-5, 0.1, vb)?.forward_act_t(x, true, epilogue::Act::Relu)
}

fn peak_rss_mb() -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Where and how the timed passes run.
struct Target {
    device: Device,
    /// The compositions of candle ops on a CPU device (what other devices run).
    composed: bool,
    precision: Precision,
}

/// The output and the gradients of `x` and `w` of `sum(y * r)`, on `x`'s device.
fn pass(c: &Case, x: &Var, w: &Var, precision: Precision) -> Result<(Tensor, Tensor, Tensor)> {
    let y = with_precision(precision, || (c.run)(x.as_tensor(), w.as_tensor()))?;
    let n = y.elem_count() as u32;
    let r = (Tensor::arange(0u32, n, y.device())?.to_dtype(DType::F32)? * 0.37)?.sin()?;
    let r = r.reshape(y.shape())?.to_dtype(y.dtype())?;
    let grads = (&y * &r)?.sum_all()?.backward()?;
    let (gx, gw) = match (grads.get(x), grads.get(w)) {
        (Some(gx), Some(gw)) => (gx.clone(), gw.clone()),
        _ => candle_core::bail!("{}: no gradient", c.op),
    };
    Ok((y, gx, gw))
}

/// max |a - b| / max |b|, on the CPU in f32.
fn rel_err(a: &Tensor, b: &Tensor) -> Result<f64> {
    let a = a.to_device(&Device::Cpu)?.to_dtype(DType::F32)?;
    let b = b.to_device(&Device::Cpu)?.to_dtype(DType::F32)?;
    let err = (a - &b)?.abs()?.max_all()?.to_scalar::<f32>()?;
    let scale = b.abs()?.max_all()?.to_scalar::<f32>()?;
    Ok(f64::from(err) / f64::from(scale).max(1e-30))
}

fn run_case(c: &Case, runs: usize, target: &Target) -> Result<()> {
    let cpu = Device::Cpu;
    let x0 = Tensor::randn(0f32, 1.0, c.x.as_slice(), &cpu)?;
    let fan_in = c.w[1..].iter().product::<usize>() as f32;
    let w0 = (Tensor::randn(0f32, 1.0, c.w.as_slice(), &cpu)? / fan_in.sqrt() as f64)?;
    let on_device = !target.device.is_cpu() || target.composed;
    // The CPU kernels' values first, when another path is checked against them.
    let reference = match on_device {
        true => Some(with_composed(false, || {
            pass(
                c,
                &Var::from_tensor(&x0)?,
                &Var::from_tensor(&w0)?,
                Precision::F32,
            )
        })?),
        false => None,
    };
    // On a device, --bf16 runs the candle ops in bf16 (autocast's convolutions).
    let dtype = match (on_device, target.precision) {
        (true, Precision::Bf16) => DType::BF16,
        _ => DType::F32,
    };
    let dev = &target.device;
    let x = Var::from_tensor(&x0.to_dtype(dtype)?.to_device(dev)?)?;
    let w = Var::from_tensor(&w0.to_dtype(dtype)?.to_device(dev)?)?;
    let mut fwd = Vec::new();
    let mut bwd = Vec::new();
    let mut parity = None;
    with_composed(target.composed, || -> Result<()> {
        for i in 0..runs + 1 {
            let t = Instant::now();
            let y = with_precision(target.precision, || (c.run)(x.as_tensor(), w.as_tensor()))?;
            dev.synchronize()?;
            let tf = t.elapsed().as_secs_f64() * 1e3;
            let loss = y.sum_all()?;
            let t = Instant::now();
            let grads = loss.backward()?;
            dev.synchronize()?;
            let tb = t.elapsed().as_secs_f64() * 1e3;
            if grads.get(&w).is_none() || grads.get(&x).is_none() {
                candle_core::bail!("{}: no gradient", c.op)
            }
            if i > 0 {
                fwd.push(tf);
                bwd.push(tb);
            }
        }
        if let Some((y, gx, gw)) = &reference {
            let (yd, gxd, gwd) = pass(c, &x, &w, target.precision)?;
            parity = Some(format!(
                " \"device\": \"{}\", \"dtype\": \"{dtype:?}\", \"parity\": {{\"y\": {:.2e}, \"grad_x\": {:.2e}, \"grad_w\": {:.2e}}},",
                monoscene_model::device::name(dev),
                rel_err(&yd, y)?,
                rel_err(&gxd, gx)?,
                rel_err(&gwd, gw)?
            ));
        }
        Ok(())
    })?;
    let rss = peak_rss_mb();
    let bf16_fwd = target.precision == Precision::Bf16;
    let path = match on_device {
        true => "composed".to_string(),
        false => isa().name().to_string(),
    };
    for (pass, times, flops) in [
        ("forward", fwd, 2.0 * c.macs),
        ("backward", bwd, 4.0 * c.macs),
    ] {
        let ms = median(times);
        println!(
            "{{\"op\": \"{}\", \"shape\": \"{}\", \"pass\": \"{pass}\", \"isa\": \"{path}\",{}{} \"median_ms\": {ms:.2}, \"gflops\": {:.1}, \"peak_rss_mb\": {rss:.0}}}",
            c.op,
            c.shape,
            parity.as_deref().unwrap_or(""),
            if bf16_fwd && pass == "forward" {
                " \"precision\": \"Bf16\","
            } else {
                ""
            },
            flops / ms / 1e6
        );
    }
    Ok(())
}

fn main() -> Result<()> {
    alloc::keep_freed_memory();
    // `MONOSCENE_ISA` forces a kernel path; one this CPU cannot run is refused.
    Isa::from_env().map_err(|e| candle_core::Error::Msg(e.to_string()))?;
    let args: Vec<String> = std::env::args().collect();
    let flag = |name: &str| {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1))
    };
    let runs = flag("--runs").and_then(|v| v.parse().ok()).unwrap_or(5);
    let bf16 = args.iter().any(|a| a == "--bf16");
    let precision = if bf16 {
        Precision::Bf16
    } else {
        Precision::F32
    };
    let device_name = flag("--device").map_or("cpu", String::as_str);
    let target = Target {
        device: monoscene_model::device::parse(device_name)
            .map_err(|e| candle_core::Error::Msg(e.to_string()))?,
        composed: args.iter().any(|a| a == "--composed"),
        precision,
    };
    let all = cases();
    if args.iter().any(|a| a == "--list") {
        for c in &all {
            println!("{}", c.op);
        }
        return Ok(());
    }
    if let Some(name) = flag("--case") {
        let c = all
            .iter()
            .find(|c| c.op == name.as_str())
            .ok_or_else(|| candle_core::Error::Msg(format!("unknown case {name}; see --list")))?;
        return run_case(c, runs, &target);
    }
    let exe = std::env::current_exe()?;
    let only: Option<Vec<&str>> = flag("--only").map(|v| v.split(',').collect());
    for c in all
        .iter()
        .filter(|c| only.as_ref().is_none_or(|o| o.contains(&c.op)))
    {
        let out = std::process::Command::new(&exe)
            .args(["--case", c.op, "--runs", &runs.to_string()])
            .args(["--device", device_name])
            .args(bf16.then_some("--bf16"))
            .args(target.composed.then_some("--composed"))
            .output()?;
        print!("{}", String::from_utf8_lossy(&out.stdout));
        if !out.status.success() {
            eprintln!("{}: {}", c.op, String::from_utf8_lossy(&out.stderr));
        }
    }
    Ok(())
}
