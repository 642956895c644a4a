//! Parity of the 3D blocks with the reference modules (`blocks.safetensors`): DDR
//! `Bottleneck3D`, `Process`, `Downsample`, `Upsample`, `ASPP`, `SegmentationHead`, the 3D CRP
//! on even, odd and KITTI-like sizes, and FLoSP. Eval outputs; train outputs, input and
//! parameter gradients of sum(out * outgrad), and running statistics after the step; all
//! within max|a-b| <= 1e-4 * max(1, max|b|).

mod common;

use candle_core::{DType, Device, Result, Tensor, Var};
use candle_nn::{ModuleT, VarBuilder};
use common::*;
use monoscene_model::aspp::{Aspp, SegmentationHead};
use monoscene_model::crp::CpMegaVoxels;
use monoscene_model::ddr::{Bottleneck3d, Bottleneck3dConfig, Downsample, Process, Upsample};
use monoscene_model::flosp::FLoSP;
use monoscene_model::weights::synthetic_tensor;
use monoscene_model::Dataset;
use std::collections::HashMap;

const REL: f32 = 1e-4;

type Runner = Box<dyn Fn(&Tensor, bool) -> Result<Vec<Tensor>>>;

/// The module of each case, as the reference fixture constructed it (BatchNorm momentum 0.1
/// everywhere, as the UNets pass it).
fn build(case: &str, vb: VarBuilder) -> Result<Runner> {
    let m = 0.1;
    Ok(match case {
        "bottleneck_d2" => {
            let b = Bottleneck3d::new(
                Bottleneck3dConfig {
                    inplanes: 16,
                    planes: 4,
                    stride: 1,
                    dilation: [2; 3],
                    expansion: 4,
                    downsample: false,
                    bn_momentum: m,
                },
                vb,
            )?;
            Box::new(move |x, t| Ok(vec![b.forward_t(x, t)?]))
        }
        "process" => {
            let p = Process::new(16, &[1, 2, 3], m, vb)?;
            Box::new(move |x, t| Ok(vec![p.forward_t(x, t)?]))
        }
        "downsample" => {
            let d = Downsample::new(16, m, vb)?;
            Box::new(move |x, t| Ok(vec![d.forward_t(x, t)?]))
        }
        "upsample" => {
            let u = Upsample::new(16, 8, m, vb)?;
            Box::new(move |x, t| Ok(vec![u.forward_t(x, t)?]))
        }
        "aspp" => {
            let a = Aspp::new(8, &[1, 2, 3], vb)?;
            Box::new(move |x, t| Ok(vec![a.forward_t(x, t)?]))
        }
        "seg_head" => {
            let h = SegmentationHead::new(8, 8, 12, &[1, 2, 3], vb)?;
            Box::new(move |x, t| Ok(vec![h.forward_t(x, t)?]))
        }
        "crp_even" | "crp_odd" | "crp_kitti_like" => {
            let size = match case {
                "crp_even" => [4, 4, 4],
                "crp_odd" => [5, 3, 5],
                _ => [8, 8, 2],
            };
            let c = CpMegaVoxels::new(16, size, 4, m, vb)?;
            Box::new(move |x, t| {
                let o = c.forward_t(x, t)?;
                Ok(vec![o.x, o.p_logits])
            })
        }
        other => panic!("unknown case {other}"),
    })
}

fn outputs(case: &str) -> &'static [&'static str] {
    if case.starts_with("crp") {
        &["x", "P_logits"]
    } else {
        &["y"]
    }
}

fn eval_case(f: &Fixture, case: &str) {
    let state: HashMap<String, Tensor> = f
        .with_prefix(&format!("{case}.eval.state."))
        .into_iter()
        .collect();
    let vb = VarBuilder::from_tensors(state, DType::F32, &Device::Cpu);
    let run = build(case, vb).unwrap();
    let out = run(&f.get(&format!("{case}.eval.in0")), false).unwrap();
    for (o, name) in out.iter().zip(outputs(case)) {
        close(
            &format!("{case} eval {name}"),
            o,
            &f.get(&format!("{case}.eval.out.{name}")),
            REL,
        );
    }
}

fn train_case(f: &Fixture, case: &str) {
    let state = f.with_prefix(&format!("{case}.train.state."));
    let vm = varmap_of(&state);
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let run = build(case, vb).unwrap();
    let x = Var::from_tensor(&f.get(&format!("{case}.train.in0"))).unwrap();
    if case.starts_with("crp") {
        // The fixture's CRP modules went through two training-mode forwards on this input:
        // every running statistic of `state_after` moved by 1 - 0.9^2 = 0.19 towards the
        // batch statistic (the other blocks by 0.1). Outputs and gradients are those of one
        // pass (the batch statistics do not depend on the running ones).
        run(x.as_tensor(), true).unwrap();
    }
    let out = run(x.as_tensor(), true).unwrap();
    let mut pairs = Vec::new();
    let grads_out: Vec<Tensor> = outputs(case)
        .iter()
        .map(|n| f.get(&format!("{case}.train.outgrad.{n}")))
        .collect();
    for ((o, name), g) in out.iter().zip(outputs(case)).zip(&grads_out) {
        close(
            &format!("{case} train {name}"),
            o,
            &f.get(&format!("{case}.train.out.{name}")),
            REL,
        );
        pairs.push((o, g));
    }
    let grads = weighted_sum(&pairs).backward().unwrap();
    close(
        &format!("{case} grad in0"),
        grads.get(x.as_tensor()).unwrap(),
        &f.get(&format!("{case}.train.grad.in0")),
        REL,
    );
    let mut grads_ref = f.with_prefix(&format!("{case}.train.grad."));
    grads_ref.remove("in0");
    check_param_grads(case, &vm, &grads, &grads_ref, REL);
    check_running_stats(
        case,
        &vm,
        &f.with_prefix(&format!("{case}.train.state_after.")),
        REL,
    );
}

const CASES: [&str; 9] = [
    "bottleneck_d2",
    "process",
    "downsample",
    "upsample",
    "aspp",
    "seg_head",
    "crp_even",
    "crp_odd",
    "crp_kitti_like",
];

fn fixture() -> Fixture {
    Fixture::open(local("blocks.safetensors"))
}

#[test]
fn blocks_eval_match_reference() {
    let f = fixture();
    for case in CASES {
        eval_case(&f, case);
    }
}

#[test]
fn blocks_train_outputs_grads_and_running_stats_match_reference() {
    let f = fixture();
    for case in CASES {
        train_case(&f, case);
    }
}

#[test]
fn fixture_states_are_the_synthetic_weights() {
    // The blocks' stored parameters are the reference README's synthetic values of their
    // module-relative keys, which is what the synthetic generator must reproduce.
    let f = fixture();
    let mut n = 0;
    for case in CASES {
        for (k, t) in f.with_prefix(&format!("{case}.eval.state.")) {
            let s = synthetic_tensor(&k, t.dims(), t.dtype(), &Device::Cpu).unwrap();
            let (d, _) = diff(
                &s.to_dtype(DType::F32).unwrap(),
                &t.to_dtype(DType::F32).unwrap(),
            );
            assert!(d <= 1e-7, "{case}.{k}: synthetic differs by {d}");
            n += 1;
        }
    }
    assert!(n > 300, "only {n} state tensors checked");
}

#[test]
fn flosp_matches_reference() {
    let f = fixture();
    for (case, layout, ps) in [
        ("flosp_NYU", Dataset::Nyu, 1),
        ("flosp_kitti", Dataset::Kitti, 2),
    ] {
        let flosp = FLoSP::new([8, 6, 4], ps, layout);
        let y = flosp
            .forward(
                &f.get(&format!("{case}.x2d")),
                &f.get(&format!("{case}.projected_pix")),
                &f.get(&format!("{case}.fov_mask")),
            )
            .unwrap();
        close(case, &y, &f.get(&format!("{case}.y")), REL);
    }
}

#[test]
fn flosp_rejects_pixels_outside_the_map() {
    let flosp = FLoSP::new([2, 2, 2], 1, Dataset::Kitti);
    let x2d = Tensor::zeros((1, 2, 2), DType::F32, &Device::Cpu).unwrap();
    let mut pix = vec![0i64; 16];
    pix[0] = 5; // x = 5, y = 1 -> index 7 > 4
    pix[1] = 1;
    let pix = Tensor::from_vec(pix, (8, 2), &Device::Cpu).unwrap();
    let fov = Tensor::ones(8, DType::U8, &Device::Cpu).unwrap();
    let err = flosp.forward(&x2d, &pix, &fov).unwrap_err().to_string();
    assert!(err.contains("outside"), "{err}");
    // Outside the field of view the same pixel is ignored.
    let fov = Tensor::from_vec(vec![0u8, 1, 1, 1, 1, 1, 1, 1], 8, &Device::Cpu).unwrap();
    flosp.forward(&x2d, &pix, &fov).unwrap();
}

#[test]
fn flosp_gradient_scatters_back_to_the_pixels() {
    // The gather's backward equals that of the reference formulation (a zero column and
    // index_select), repeated pixels summed and out-of-view voxels dropped.
    let dev = Device::Cpu;
    let flosp = FLoSP::new([4, 6, 2], 1, Dataset::Nyu);
    let n = 48;
    let x2d = Var::from_tensor(&Tensor::randn(0f32, 1.0, (3, 5, 7), &dev).unwrap()).unwrap();
    let pix: Vec<i64> = (0..n)
        .flat_map(|i| [((i * 5) % 7) as i64, ((i * 3) % 5) as i64])
        .collect();
    let pix = Tensor::from_vec(pix, (n, 2), &dev).unwrap();
    let fov: Vec<u8> = (0..n).map(|i| u8::from(i % 4 != 0)).collect();
    let fov_t = Tensor::from_vec(fov.clone(), n, &dev).unwrap();
    let y = flosp.forward(x2d.as_tensor(), &pix, &fov_t).unwrap();
    let g = Tensor::randn(0f32, 1.0, y.dims(), &dev).unwrap();
    let grads = (&y * &g).unwrap().sum_all().unwrap().backward().unwrap();
    // Reference: src (3, 36) with a zero column, gather in the NYU (X, Z, Y) order.
    let p: Vec<i64> = pix.flatten_all().unwrap().to_vec1().unwrap();
    let idx: Vec<u32> = (0..n)
        .map(|v| {
            if fov[v] == 0 {
                35
            } else {
                (p[2 * v + 1] * 7 + p[2 * v]) as u32
            }
        })
        .collect();
    let src = Tensor::cat(
        &[
            &x2d.as_tensor().reshape((3, 35)).unwrap(),
            &Tensor::zeros((3, 1), DType::F32, &dev).unwrap(),
        ],
        1,
    )
    .unwrap();
    let idx = Tensor::from_vec(idx, n, &dev).unwrap();
    let r = src
        .index_select(&idx, 1)
        .unwrap()
        .reshape((3, 4, 2, 6))
        .unwrap()
        .permute((0, 1, 3, 2))
        .unwrap();
    close("flosp forward", &y, &r, 1e-6);
    let grads_r = (&r * &g).unwrap().sum_all().unwrap().backward().unwrap();
    close(
        "flosp backward",
        grads.get(x2d.as_tensor()).unwrap(),
        grads_r.get(x2d.as_tensor()).unwrap(),
        1e-6,
    );
}
