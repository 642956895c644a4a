//! The official NYUv2 network (B7, feature 200, scales 1, 2, 4, 8, CRP with 4 relations,
//! 60x36x60 output, 299 M parameters) with the reference's synthetic weights, exported at
//! 480x640 and run in onnxruntime on the NYU sample of the fixtures, against candle's
//! forward on the same inputs (argmax >= 99.9 % equal, logits within 1e-3 relative) and
//! against the PyTorch reference's `eval.ssc_logit`; then the fp16 export against the f32
//! one (argmax agreement reported). Prints the timings of both runtimes.
//!
//! Heavy (about 3.5 GB of memory at peak and about 6 minutes on 2 cores), so ignored by
//! default:
//!
//! ```text
//! ORT_DYLIB_PATH=.../onnxruntime/capi/libonnxruntime.so.1.31.1 \
//!   cargo test --release -p monoscene-export --test nyu_full -- --ignored --nocapture
//! ```
//!
//! (`MONOSCENE_FIXTURES` points at the fixtures when they are not in `../shared/reference`
//! beside the workspace.)

mod common;

use candle_core::{DType, Device, Tensor};
use common::*;
use monoscene_export::{export_onnx, ExportOptions};
use monoscene_model::Config;
use std::time::Instant;

/// "peak RSS so far / current RSS" of this process (Linux), for the memory report.
fn memory() -> String {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let field = |k: &str| {
        status
            .lines()
            .find(|l| l.starts_with(k))
            .and_then(|l| l.split_whitespace().nth(1))
            .and_then(|v| v.parse::<f64>().ok())
            .map(|kb| format!("{:.2} GB", kb / 1e6))
            .unwrap_or_else(|| "?".into())
    };
    format!("[peak RSS {}, RSS {}]", field("VmHWM:"), field("VmRSS:"))
}

fn out_of(t: &Tensor) -> Out {
    Out {
        shape: t.dims().to_vec(),
        data: t
            .to_dtype(DType::F32)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap(),
    }
}

/// Asserts the whole-network bar: argmax >= 99.9 % equal and max |a-b| <= 1e-3 max(1, max |b|).
fn assert_network_close(what: &str, a: &Out, b: &Out) {
    let (d, m) = max_diff(a, b);
    let agree = agreement(&argmax_c(a), &argmax_c(b));
    let bound = 1e-3 * m.max(1.0);
    eprintln!("{what}: max |a - b| = {d:.3e} (bound {bound:.3e}, max |b| = {m:.3e}), argmax agreement {:.4} %", 100.0 * agree);
    assert!(agree >= 0.999, "{what}: argmax agreement {agree}");
    assert!(d <= bound, "{what}: max |a - b| = {d} > {bound}");
}

#[test]
#[ignore = "official NYUv2 network (299 M parameters): run with --ignored, see the file's doc"]
fn official_nyu_network_matches_candle_and_pytorch() {
    let test = "official_nyu";
    let Some(env) = ort_env(test) else { return };
    let Some(fixtures) = fixtures_dir(test) else {
        return;
    };
    let dev = Device::Cpu;
    let full =
        candle_core::safetensors::load(fixtures.join("monoscene_nyu_full.safetensors"), &dev)
            .unwrap();
    let data = candle_core::safetensors::load(fixtures.join("data_nyu.safetensors"), &dev).unwrap();
    let img = &full["img"];
    let (_, _, h, w) = img.dims4().unwrap();
    let pix = &data["projected_pix_1"];
    let fov = &data["fov_mask_1"];
    let inp = Inputs {
        h,
        w,
        img: img.flatten_all().unwrap().to_vec1().unwrap(),
        pix: pix.flatten_all().unwrap().to_vec1().unwrap(),
        fov: fov
            .to_vec1::<u8>()
            .unwrap()
            .into_iter()
            .map(|v| v != 0)
            .collect(),
    };
    let cfg = Config::nyu();
    let dir = scratch(test);
    let model = synthetic_model(&cfg).unwrap();
    let opts = ExportOptions {
        image_size: [h, w],
        with_relations: true,
        ..ExportOptions::for_dataset(cfg.dataset)
    };
    let t = Instant::now();
    let path = dir.join("monoscene_nyu.onnx");
    let report = export_onnx(&model, &opts, &path).unwrap();
    eprintln!(
        "export: {:.1} s, {} nodes, {} parameters, {:.0} MB{}",
        t.elapsed().as_secs_f64(),
        report.node_count,
        report.parameter_count,
        report.model_bytes as f64 / 1e6,
        if report.external_data.is_some() {
            " + external data"
        } else {
            ""
        }
    );
    eprintln!("after export {}", memory());

    let (onnx, ort_load, ort_runs) = {
        let t = Instant::now();
        let mut session = OrtModel::load(env, &path).unwrap();
        let load = t.elapsed().as_secs_f64();
        let mut runs = Vec::new();
        let mut first = None;
        for _ in 0..2 {
            let t = Instant::now();
            let out = session.run(&inp).unwrap();
            runs.push(t.elapsed().as_secs_f64());
            match &first {
                None => first = Some(out),
                Some(f) => {
                    let (d, _) = max_diff(&out["ssc_logit"], &f["ssc_logit"]);
                    assert!(d <= 1e-5, "onnxruntime is not repeatable: {d}");
                }
            }
        }
        (first.unwrap(), load, runs)
    };
    eprintln!(
        "onnxruntime f32 (2 threads): session {ort_load:.1} s, runs {:?} s {}",
        ort_runs
            .iter()
            .map(|r| format!("{r:.1}"))
            .collect::<Vec<_>>(),
        memory()
    );

    let (want, candle_s) = {
        let t = Instant::now();
        let want = run_candle(&model, &inp).unwrap();
        (want, t.elapsed().as_secs_f64())
    };
    eprintln!("candle forward: {candle_s:.1} s {}", memory());
    eprintln!(
        "speed: candle forward / onnxruntime run = {:.2} (this machine, 2 threads each)",
        candle_s / ort_runs[ort_runs.len() - 1]
    );
    assert_network_close(
        "NYUv2 ssc_logit onnxruntime vs candle",
        &onnx["ssc_logit"],
        &want["ssc_logit"],
    );
    let (d, m) = max_diff(&onnx["p_logits"], &want["p_logits"]);
    eprintln!("NYUv2 p_logits onnxruntime vs candle: max |a - b| = {d:.3e}, max |b| = {m:.3e}");
    assert!(d <= 1e-3 * m.max(1.0));
    // The reference's own output on this sample.
    let torch = out_of(&full["eval.ssc_logit"]);
    assert_network_close(
        "NYUv2 ssc_logit onnxruntime vs PyTorch",
        &onnx["ssc_logit"],
        &torch,
    );
    let torch_p = out_of(&full["eval.P_logits"]);
    let (d, m) = max_diff(&onnx["p_logits"], &torch_p);
    eprintln!("NYUv2 p_logits onnxruntime vs PyTorch: max |a - b| = {d:.3e}, max |b| = {m:.3e}");
    assert!(d <= 1e-3 * m.max(1.0));
    std::fs::remove_file(&path).ok();

    // fp16: weights and activations in half precision.
    let opts16 = ExportOptions { fp16: true, ..opts };
    let path16 = dir.join("monoscene_nyu_fp16.onnx");
    let r16 = export_onnx(&model, &opts16, &path16).unwrap();
    let t = Instant::now();
    let half = run_ort(env, &path16, &inp).unwrap();
    eprintln!(
        "onnxruntime fp16 ({:.0} MB; session + run on the CPU provider): {:.1} s",
        r16.model_bytes as f64 / 1e6,
        t.elapsed().as_secs_f64()
    );
    eprintln!("after fp16 {}", memory());
    let (a, b) = (&half["ssc_logit"], &onnx["ssc_logit"]);
    let (d, m) = max_diff(a, b);
    let agree = agreement(&argmax_c(a), &argmax_c(b));
    eprintln!(
        "NYUv2 fp16 vs f32: argmax agreement {:.4} %, max |f16 - f32| = {d:.3e} (max |f32| = {m:.3e})",
        100.0 * agree
    );
    assert!(agree >= 0.99, "fp16 argmax agreement {agree}");
    std::fs::remove_dir_all(&dir).ok();
}
