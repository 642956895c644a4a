//! Benchmark of the foundation ops: `cargo run --release -p monoscene-model --example bench_ops`
//! prints one JSON line per case and pass:
//! `{"op", "shape", "pass": "forward"|"backward", "median_ms", "gflops", "peak_rss_mb"}`.
//!
//! Each case runs in a child process of its own (`--case NAME`) so that its peak RSS is its own.
//! `MONOSCENE_ISA=avx512|avx2|generic` forces a kernel path (each line names the one it ran:
//! `"isa"`). `--list` prints the case names; `--runs N` sets the number of timed runs (default 5);
//! `--bf16` runs the forward passes with bf16 products (`ops::Precision::Bf16`; the backward
//! stays f32), adding `"precision": "Bf16"` to each line.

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
    ]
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

fn run_case(c: &Case, runs: usize, precision: Precision) -> Result<()> {
    let dev = Device::Cpu;
    let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, c.x.as_slice(), &dev)?)?;
    let fan_in = c.w[1..].iter().product::<usize>() as f32;
    let w = Var::from_tensor(
        &(Tensor::randn(0f32, 1.0, c.w.as_slice(), &dev)? / fan_in.sqrt() as f64)?,
    )?;
    let mut fwd = Vec::new();
    let mut bwd = Vec::new();
    for i in 0..runs + 1 {
        let t = Instant::now();
        let y = with_precision(precision, || (c.run)(x.as_tensor(), w.as_tensor()))?;
        let tf = t.elapsed().as_secs_f64() * 1e3;
        let g = y.ones_like()?;
        let loss = (&y * &g)?.sum_all()?;
        let t = Instant::now();
        let grads = loss.backward()?;
        let tb = t.elapsed().as_secs_f64() * 1e3;
        assert!(grads.get(&w).is_some() && grads.get(&x).is_some());
        if i > 0 {
            fwd.push(tf);
            bwd.push(tb);
        }
    }
    let rss = peak_rss_mb();
    let bf16_fwd = precision == Precision::Bf16;
    for (pass, times, flops) in [
        ("forward", fwd, 2.0 * c.macs),
        ("backward", bwd, 4.0 * c.macs),
    ] {
        let ms = median(times);
        println!(
            "{{\"op\": \"{}\", \"shape\": \"{}\", \"pass\": \"{pass}\", \"isa\": \"{}\",{} \"median_ms\": {ms:.2}, \"gflops\": {:.1}, \"peak_rss_mb\": {rss:.0}}}",
            c.op,
            c.shape,
            isa(),
            if bf16_fwd && pass == "forward" {
                " \"precision\": \"Bf16\","
            } else {
                ""
            },
            flops / ms / 1e6
        );
    }
    let _ = DType::F32;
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
        return run_case(c, runs, precision);
    }
    let exe = std::env::current_exe()?;
    for c in &all {
        let out = std::process::Command::new(&exe)
            .args(["--case", c.op, "--runs", &runs.to_string()])
            .args(bf16.then_some("--bf16"))
            .output()?;
        print!("{}", String::from_utf8_lossy(&out.stdout));
        if !out.status.success() {
            eprintln!("{}: {}", c.op, String::from_utf8_lossy(&out.stderr));
        }
    }
    Ok(())
}
