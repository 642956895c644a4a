//! Parity of the NYUv2 and SemanticKITTI 3D UNets with the reference (`unet3d_nyu_f16`,
//! shipped; `unet3d_kitti_f8`, read from `$MONOSCENE_FIXTURES`): eval outputs, and train
//! outputs with the gradients of the input and of every parameter, synthetic weights, within
//! max|a-b| <= 1e-4 * max(1, max|b|).

mod common;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarBuilder;
use common::*;
use monoscene_model::unet3d::{UNet3dKitti, UNet3dNyu};
use monoscene_model::weights::{
    check_shapes, expected_shapes, synthetic_var_builder, synthetic_varmap,
};
use monoscene_model::Output;
use std::path::PathBuf;

const REL: f32 = 1e-4;

fn run_case(
    path: PathBuf,
    build: impl Fn(
        VarBuilder<'static>,
    )
        -> candle_core::Result<Box<dyn Fn(&Tensor, bool) -> candle_core::Result<Output>>>,
) {
    let f = Fixture::open(path.clone());
    let shapes = f.state_dict_shapes();
    let expected = expected_shapes(&build).unwrap();
    check_shapes(&path, &expected, &shapes).unwrap();
    let x3d = f.get("x3d");

    // Eval, constant synthetic weights.
    let net = build(synthetic_var_builder(DType::F32, &Device::Cpu)).unwrap();
    let out = net(&x3d, false).unwrap();
    close(
        "eval ssc_logit",
        &out.ssc_logit,
        &f.get("eval.ssc_logit"),
        REL,
    );
    close(
        "eval P_logits",
        out.p_logits.as_ref().unwrap(),
        &f.get("eval.P_logits"),
        REL,
    );

    // Train: variables, BatchNorm batch statistics, gradients of sum(out * outgrad).
    let vm = synthetic_varmap(shapes.iter(), DType::F32, &Device::Cpu).unwrap();
    let net = build(VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    let x = Var::from_tensor(&x3d).unwrap();
    let out = net(x.as_tensor(), true).unwrap();
    let p = out.p_logits.as_ref().unwrap();
    close(
        "train ssc_logit",
        &out.ssc_logit,
        &f.get("train.ssc_logit"),
        REL,
    );
    close("train P_logits", p, &f.get("train.P_logits"), REL);
    let g_ssc = f.get("train.outgrad.ssc_logit");
    let g_p = f.get("train.outgrad.P_logits");
    let grads = weighted_sum(&[(&out.ssc_logit, &g_ssc), (p, &g_p)])
        .backward()
        .unwrap();
    close(
        "grad x3d",
        grads.get(x.as_tensor()).unwrap(),
        &f.get("train.grad.x3d"),
        REL,
    );
    let mut grads_ref = f.with_prefix("train.grad.");
    grads_ref.remove("x3d");
    let n_params = shapes
        .keys()
        .filter(|k| !k.contains("running_") && !k.ends_with("num_batches_tracked"))
        .count();
    assert_eq!(grads_ref.len(), n_params, "a gradient for every parameter");
    check_param_grads("unet3d", &vm, &grads, &grads_ref, REL);
}

#[test]
fn unet3d_nyu_f16_eval_and_train_match_reference() {
    run_case(local("unet3d_nyu_f16.safetensors"), |vb| {
        let u = UNet3dNyu::new(12, 16, [16, 8, 16], 4, true, vb)?;
        Ok(Box::new(move |x, t| u.forward_t(x, t)))
    });
}

/// Reads `unet3d_kitti_f8.safetensors` (17 MB) from `$MONOSCENE_FIXTURES`.
#[test]
fn unet3d_kitti_f8_eval_and_train_match_reference() {
    let Some(path) = shared("unet3d_kitti_f8.safetensors") else {
        return;
    };
    run_case(path, |vb| {
        let u = UNet3dKitti::new(20, 8, [64, 64, 16], 2, 4, true, vb)?;
        Ok(Box::new(move |x, t| u.forward_t(x, t)))
    });
}

#[test]
fn crp_off_drops_the_relation_logits_and_keys() {
    let dev = Device::Cpu;
    let on = expected_shapes(|vb| UNet3dNyu::new(12, 8, [16, 8, 16], 4, true, vb)).unwrap();
    let off = expected_shapes(|vb| UNet3dNyu::new(12, 8, [16, 8, 16], 4, false, vb)).unwrap();
    assert!(on.keys().any(|k| k.starts_with("CP_mega_voxels.")));
    assert!(!off.keys().any(|k| k.starts_with("CP_mega_voxels.")));
    let u = UNet3dNyu::new(
        12,
        8,
        [16, 8, 16],
        2,
        false,
        synthetic_var_builder(DType::F32, &dev),
    )
    .unwrap();
    let x = Tensor::ones((1, 8, 16, 8, 16), DType::F32, &dev).unwrap();
    let out = u.forward_t(&x, false).unwrap();
    assert_eq!(out.ssc_logit.dims(), &[1, 12, 16, 8, 16]);
    assert!(out.p_logits.is_none());
    // Two relations: (N, 2, supervoxels 2*1*2, voxels 4*2*4).
    let u = UNet3dNyu::new(
        12,
        8,
        [16, 8, 16],
        2,
        true,
        synthetic_var_builder(DType::F32, &dev),
    )
    .unwrap();
    let out = u.forward_t(&x, false).unwrap();
    assert_eq!(out.p_logits.unwrap().dims(), &[1, 2, 4, 32]);
}
