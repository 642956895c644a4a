//! The whole official NYUv2 network (B7, feature 200, scales 1-2-4-8, 4 relations, CRP,
//! 60x36x60, 299 M parameters) with the reference's synthetic weights, on the NYU sample:
//! `monoscene_nyu_full.safetensors` and `data_nyu.safetensors` from `$MONOSCENE_FIXTURES`.
//!
//! The forward pass (3.25 TFLOP) is an ignored test; run it with
//! `cargo test --release -p monoscene-model --test monoscene_nyu_full -- --ignored --nocapture`

mod common;

use candle_core::{DType, Device, Tensor};
use common::*;
use monoscene_model::weights::{check_shapes, expected_shapes, synthetic_var_builder};
use monoscene_model::{Config, MonoScene};

#[test]
fn official_nyu_model_has_the_reference_keys_and_shapes() {
    let Some(path) = shared("monoscene_nyu_full.safetensors") else {
        return;
    };
    let f = Fixture::open(path.clone());
    let reference = f.state_dict_shapes();
    let ours = expected_shapes(|vb| MonoScene::new(&Config::nyu(), vb)).unwrap();
    check_shapes(&path, &ours, &reference).unwrap();
    let params: usize = ours
        .iter()
        .filter(|(k, _)| !k.contains("running_"))
        .map(|(_, s)| s.iter().product::<usize>())
        .sum();
    eprintln!("NYUv2 MonoScene: {params} parameters");
    assert!((298_000_000..300_000_000).contains(&params), "{params}");
    // The configuration inferred from the official key shapes is the preset.
    assert_eq!(
        Config::infer_from_shapes(&reference).unwrap(),
        Config::nyu()
    );
}

#[test]
#[ignore = "whole NYUv2 forward (3.25 TFLOP, ~20-60 s on 2 cores): run with --ignored"]
fn whole_nyu_network_matches_reference() {
    let (Some(net_path), Some(data_path)) = (
        shared("monoscene_nyu_full.safetensors"),
        shared("data_nyu.safetensors"),
    ) else {
        return;
    };
    let f = Fixture::open(net_path);
    let data = Fixture::open(data_path);
    let dev = Device::Cpu;
    let cfg = Config::nyu();
    let t0 = std::time::Instant::now();
    let model = MonoScene::new(&cfg, synthetic_var_builder(DType::F32, &dev)).unwrap();
    eprintln!("built in {:.1} s", t0.elapsed().as_secs_f64());
    let img = f.get("img");
    let pix = data.get("projected_pix_1");
    let fov = data.get("fov_mask_1");
    let t0 = std::time::Instant::now();
    let x_rgb = model.forward_2d_t(&img, false).unwrap();
    let out = model.forward_3d_t(&x_rgb, &pix, &fov, false).unwrap();
    eprintln!("forward in {:.1} s", t0.elapsed().as_secs_f64());

    for s in [1usize, 2, 4, 8, 16] {
        let x = x_rgb.scale(s).unwrap();
        let per_channel = x.mean_keepdim((0, 2, 3)).unwrap().flatten_all().unwrap();
        close(
            &format!("rgb 1_{s} channel means"),
            &per_channel,
            &f.get(&format!("eval.rgb.1_{s}.mean_per_channel")),
            1e-3,
        );
        let abs_mean = x.abs().unwrap().mean_all().unwrap().reshape(1).unwrap();
        close(
            &format!("rgb 1_{s} |x| mean"),
            &abs_mean,
            &f.get(&format!("eval.rgb.1_{s}.abs_mean")),
            1e-3,
        );
    }
    let ssc_ref = f.get("eval.ssc_logit");
    close("ssc_logit", &out.ssc_logit, &ssc_ref, 1e-3);
    close(
        "P_logits",
        out.p_logits.as_ref().unwrap(),
        &f.get("eval.P_logits"),
        1e-3,
    );
    let agree = argmax_agreement(&out.ssc_logit, &ssc_ref);
    eprintln!("argmax agreement {:.5} %", agree * 100.0);
    assert!(agree >= 0.999, "argmax agreement {agree}");
    let _: &Tensor = &out.ssc_logit;
}

/// The whole NYUv2 network with bf16 convolutions (`Precision::Bf16`) against the f32
/// reference: the labels barely change (PyTorch's own bf16 autocast keeps 99.6 % of them on
/// these weights).
#[test]
#[ignore = "whole NYUv2 forward in bf16 (~15-30 s on 2 cores): run with --ignored"]
fn whole_nyu_network_in_bf16_keeps_the_labels() {
    use monoscene_model::ops::{with_precision, Precision};
    let (Some(net_path), Some(data_path)) = (
        shared("monoscene_nyu_full.safetensors"),
        shared("data_nyu.safetensors"),
    ) else {
        return;
    };
    let f = Fixture::open(net_path);
    let data = Fixture::open(data_path);
    let dev = Device::Cpu;
    let model = MonoScene::new(&Config::nyu(), synthetic_var_builder(DType::F32, &dev)).unwrap();
    let (img, pix, fov) = (
        f.get("img"),
        data.get("projected_pix_1"),
        data.get("fov_mask_1"),
    );
    let t0 = std::time::Instant::now();
    let out = with_precision(Precision::Bf16, || {
        let x_rgb = model.forward_2d_t(&img, false)?;
        model.forward_3d_t(&x_rgb, &pix, &fov, false)
    })
    .unwrap();
    eprintln!("bf16 forward in {:.1} s", t0.elapsed().as_secs_f64());
    let ssc_ref = f.get("eval.ssc_logit");
    let (d, scale) = diff(&out.ssc_logit, &ssc_ref);
    eprintln!("bf16 ssc_logit: max|a-b| = {d:.3e} of max|b| = {scale:.3e}");
    assert!(d <= 5e-2 * scale, "bf16 logits drift: {d} of {scale}");
    let agree = argmax_agreement(&out.ssc_logit, &ssc_ref);
    eprintln!("bf16 argmax agreement {:.3} %", agree * 100.0);
    assert!(agree >= 0.99, "bf16 argmax agreement {agree}");
}
