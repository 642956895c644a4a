//! The exported model in onnxruntime against candle's forward (`MonoScene::forward_t(..,
//! false)`) on the same inputs, for small configurations with the reference's synthetic
//! weights: max |a - b| <= 1e-4 * max(1, max |b|) (the bar of layers and blocks).
//!
//! The library comes from `ORT_DYLIB_PATH` (or the `onnxruntime` package of
//! `$MONOSCENE_PYTHON` / `python3`); without one the tests print SKIPPED and pass.

mod common;

use common::*;
use monoscene_export::{export_onnx, ExportOptions, ExternalData};
use monoscene_model::{Backbone, Config};

const REL: f32 = 1e-4;

/// NYUv2 layout: B0, the f16 3D UNet of the fixtures (16x8x16, CRP, 4 relations), all four
/// 2D scales.
fn nyu_small() -> Config {
    Config {
        backbone: Backbone::B0,
        feature: 16,
        full_scene_size: [16, 8, 16],
        ..Config::nyu()
    }
}

/// SemanticKITTI layout: B0, feature 8, projection scale 2 (16x16x8 grid, 32x32x16 output).
fn kitti_small() -> Config {
    Config {
        backbone: Backbone::B0,
        feature: 8,
        full_scene_size: [32, 32, 16],
        ..Config::kitti()
    }
}

/// Exports `cfg` with synthetic weights, runs it in onnxruntime and candle on random inputs
/// of size `h` x `w`, compares every output.
fn check(name: &str, cfg: &Config, opts: &ExportOptions, seed: u64) -> Option<()> {
    let env = ort_env(name)?;
    let dir = scratch(name);
    let path = dir.join("model.onnx");
    let model = synthetic_model(cfg).unwrap();
    let report = export_onnx(&model, opts, &path).unwrap();
    eprintln!(
        "{name}: {} nodes, {} initializers, {} parameters, {} bytes",
        report.node_count, report.initializer_count, report.parameter_count, report.model_bytes
    );
    let [h, w] = opts.image_size;
    let inp = random_inputs(cfg, h, w, seed);
    let onnx = run_ort(env, &path, &inp).unwrap();
    let want = run_candle(&model, &inp).unwrap();
    let names: Vec<&str> = if opts.with_relations {
        vec!["ssc_logit", "p_logits"]
    } else {
        vec!["ssc_logit"]
    };
    assert_eq!(
        onnx.len(),
        names.len(),
        "outputs: {:?}",
        onnx.keys().collect::<Vec<_>>()
    );
    for out in names {
        let a = &onnx[out];
        let b = &want[out];
        assert_eq!(a.shape, b.shape, "{out}");
        assert_eq!(
            report
                .outputs
                .iter()
                .find(|s| s.name == out)
                .map(|s| s.shape.clone()),
            Some(b.shape.clone())
        );
        assert_close(&format!("{name} {out}"), a, b, REL);
    }
    // The outputs depend on the image and on which voxels are in view (no constant graph).
    let ssc = &want["ssc_logit"].data;
    let spread =
        ssc.iter().fold(f32::MIN, |m, v| m.max(*v)) - ssc.iter().fold(f32::MAX, |m, v| m.min(*v));
    assert!(spread > 1e-3, "{name}: degenerate output (spread {spread})");
    std::fs::remove_dir_all(&dir).ok();
    Some(())
}

#[test]
fn nyu_small_matches_candle() {
    let cfg = nyu_small();
    // Odd sizes: asymmetric "same" pads and non-trivial resizes at every level.
    let opts = ExportOptions {
        image_size: [61, 83],
        with_relations: true,
        ..ExportOptions::for_dataset(cfg.dataset)
    };
    check("nyu_small", &cfg, &opts, 1);
}

#[test]
fn kitti_small_matches_candle() {
    let cfg = kitti_small();
    let opts = ExportOptions {
        image_size: [47, 150],
        with_relations: true,
        ..ExportOptions::for_dataset(cfg.dataset)
    };
    check("kitti_small", &cfg, &opts, 2);
}

#[test]
fn nyu_without_crp_coarse_scales_and_other_opsets_match_candle() {
    // No context prior, only the 1:2 and 1:8 features (the decoder stops at 1:2), opsets at
    // both ends of the supported range.
    let cfg = Config {
        context_prior: false,
        project_res: vec![2, 8],
        feature: 8,
        full_scene_size: [8, 12, 8],
        n_classes: 5,
        ..nyu_small()
    };
    for (opset, seed) in [(13, 3), (21, 4)] {
        let opts = ExportOptions {
            image_size: [40, 56],
            opset,
            ..ExportOptions::for_dataset(cfg.dataset)
        };
        check(&format!("nyu_nocrp_opset{opset}"), &cfg, &opts, seed);
    }
}

#[test]
fn kitti_projection_scale_one_matches_candle() {
    // SemanticKITTI's UNet with the projection at full scale and a B1 backbone (depth 1.1:
    // other stage repeats), scales 1 and 4.
    let cfg = Config {
        backbone: Backbone::B1,
        project_scale: 1,
        full_scene_size: [16, 8, 8],
        project_res: vec![4, 1],
        n_relations: 2,
        ..kitti_small()
    };
    let opts = ExportOptions {
        image_size: [33, 64],
        with_relations: true,
        ..ExportOptions::for_dataset(cfg.dataset)
    };
    check("kitti_scale1_b1", &cfg, &opts, 5);
}

#[test]
fn external_data_model_runs_like_the_inline_one() {
    let Some(env) = ort_env("external_data") else {
        return;
    };
    let cfg = nyu_small();
    let dir = scratch("external_data");
    let model = synthetic_model(&cfg).unwrap();
    let base = ExportOptions {
        image_size: [32, 40],
        ..ExportOptions::for_dataset(cfg.dataset)
    };
    let inline = dir.join("inline.onnx");
    let r1 = export_onnx(&model, &base, &inline).unwrap();
    assert!(r1.external_data.is_none());
    let ext = dir.join("external.onnx");
    let opts = ExportOptions {
        external_data: ExternalData::Always,
        ..base
    };
    let r2 = export_onnx(&model, &opts, &ext).unwrap();
    let (data_path, data_len) = r2.external_data.clone().unwrap();
    assert_eq!(data_path, dir.join("external.onnx.data"));
    assert_eq!(std::fs::metadata(&data_path).unwrap().len(), data_len);
    // Most of the weights moved out of the protobuf.
    assert!(
        r2.model_bytes * 4 < r1.model_bytes,
        "{} vs {}",
        r2.model_bytes,
        r1.model_bytes
    );
    let json: monoscene_export::ModelJson =
        serde_json::from_slice(&std::fs::read(dir.join("external.json")).unwrap()).unwrap();
    assert_eq!(json.external_data.as_deref(), Some("external.onnx.data"));
    let inp = random_inputs(&cfg, 32, 40, 6);
    let a = run_ort(env, &inline, &inp).unwrap();
    let b = run_ort(env, &ext, &inp).unwrap();
    let (d, _) = max_diff(&b["ssc_logit"], &a["ssc_logit"]);
    assert!(d <= 1e-6, "external-data model differs by {d}");
    // And the files are complete without the temporaries.
    let leftovers: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().ends_with(".tmp"))
        .collect();
    assert!(leftovers.is_empty());
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn fp16_export_agrees_with_f32() {
    let Some(env) = ort_env("fp16") else { return };
    let cfg = nyu_small();
    let dir = scratch("fp16");
    let model = synthetic_model(&cfg).unwrap();
    let base = ExportOptions {
        image_size: [61, 83],
        ..ExportOptions::for_dataset(cfg.dataset)
    };
    let f32_path = dir.join("f32.onnx");
    let r32 = export_onnx(&model, &base, &f32_path).unwrap();
    let f16_path = dir.join("f16.onnx");
    let opts = ExportOptions { fp16: true, ..base };
    let r16 = export_onnx(&model, &opts, &f16_path).unwrap();
    assert!(r16.fp16);
    // Half the weight bytes (the int64 constants stay).
    assert!((r16.model_bytes as f64) < 0.55 * r32.model_bytes as f64);
    let mut agree = Vec::new();
    let mut rel = Vec::new();
    for seed in [7, 8, 9] {
        let inp = random_inputs(&cfg, 61, 83, seed);
        let a = run_ort(env, &f32_path, &inp).unwrap();
        let b = run_ort(env, &f16_path, &inp).unwrap();
        let (x, y) = (&a["ssc_logit"], &b["ssc_logit"]);
        assert_eq!(x.shape, y.shape);
        let (d, m) = max_diff(y, x);
        rel.push(d / m.max(1.0));
        agree.push(agreement(&argmax_c(x), &argmax_c(y)));
    }
    eprintln!(
        "fp16 vs f32 (NYU-layout B0, f16 UNet, 61x83, 3 inputs): argmax agreement {:?}, max |f16 - f32| / max(1, max |f32|) {:?}",
        agree, rel
    );
    let mean = agree.iter().sum::<f64>() / agree.len() as f64;
    assert!(mean >= 0.99, "fp16 argmax agreement {mean}");
    assert!(rel.iter().all(|r| *r < 0.01), "fp16 relative error {rel:?}");
    std::fs::remove_dir_all(&dir).ok();
}
