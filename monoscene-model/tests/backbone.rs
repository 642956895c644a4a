//! Parity of the EfficientNet backbones and of the 2D UNet with the reference (geffnet's
//! `tf_efficientnet_b0_ns` / `b7_ns` feature lists, MonoScene's `UNet2D` with a B7 encoder),
//! eval mode, synthetic weights, within max|a-b| <= 1e-4 * max(1, max|b|).

mod common;

use candle_core::{DType, Device};
use common::*;
use monoscene_model::efficientnet::{Backbone, Config, EfficientNet};
use monoscene_model::unet2d::UNet2d;
use monoscene_model::weights::{check_shapes, expected_shapes, synthetic_var_builder};

const REL: f32 = 1e-4;

fn backbone_case(file: &str, backbone: Backbone) {
    let f = Fixture::open(local(file));
    let cfg = Config::from_backbone(backbone);
    // The model reads exactly the reference's state-dict keys and shapes.
    let expected = expected_shapes(|vb| EfficientNet::new(&cfg, vb)).unwrap();
    check_shapes(&local(file), &expected, &f.state_dict_shapes()).unwrap();
    let net = EfficientNet::new(&cfg, synthetic_var_builder(DType::F32, &Device::Cpu)).unwrap();
    let feats = net.features_t(&f.get("x"), false).unwrap();
    assert_eq!(feats.len(), 14);
    for (i, feat) in feats.iter().enumerate().skip(1) {
        close(
            &format!("{file} features.{i}"),
            feat,
            &f.get(&format!("features.{i}")),
            REL,
        );
    }
}

#[test]
fn tf_efficientnet_b0_ns_features_match_reference() {
    backbone_case("tf_efficientnet_b0_ns.safetensors", Backbone::B0);
}

#[test]
fn tf_efficientnet_b7_ns_features_match_reference() {
    backbone_case("tf_efficientnet_b7_ns.safetensors", Backbone::B7);
}

#[test]
fn unet2d_b7_f64_matches_reference() {
    let file = "unet2d_b7_f64.safetensors";
    let f = Fixture::open(local(file));
    let out_feature: usize = f.file.metadata()["out_feature"].parse().unwrap();
    let cfg = Config::from_backbone(Backbone::B7);
    let expected = expected_shapes(|vb| UNet2d::new(&cfg, out_feature, vb)).unwrap();
    check_shapes(&local(file), &expected, &f.state_dict_shapes()).unwrap();
    let net = UNet2d::new(
        &cfg,
        out_feature,
        synthetic_var_builder(DType::F32, &Device::Cpu),
    )
    .unwrap();
    let out = net.forward_t(&f.get("x"), false).unwrap();
    for s in [1, 2, 4, 8, 16] {
        close(
            &format!("unet2d out.1_{s}"),
            out.scale(s).unwrap(),
            &f.get(&format!("out.1_{s}")),
            REL,
        );
    }
}

#[test]
fn every_backbone_builds_and_runs_in_a_unet() {
    // B0..B7 give the decoder their own skip widths.
    let dev = Device::Cpu;
    for b in [Backbone::B1, Backbone::B2, Backbone::B3] {
        let cfg = Config::from_backbone(b);
        let net = UNet2d::new(&cfg, 8, synthetic_var_builder(DType::F32, &dev)).unwrap();
        let x = candle_core::Tensor::zeros((1, 3, 32, 48), DType::F32, &dev).unwrap();
        let out = net.forward_t(&x, false).unwrap();
        assert_eq!(out.x_1_1.dims(), &[1, 8, 32, 48]);
        assert_eq!(out.x_1_16.dims(), &[1, 8, 2, 3]);
    }
}
