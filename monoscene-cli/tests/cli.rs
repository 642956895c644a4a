//! The `monoscene` binary driven as a user would: predict, eval, convert on the NYUv2 sample
//! with a small checkpoint; bad input gives a one-line error and exit code 2.

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use monoscene::data::nyu::{self, NyuOptions, NyuScan};
use monoscene::data::rng::Rng;
use monoscene::infer::{predict, score};
use monoscene::model::{Backbone, Config, MonoScene};
use monoscene::train::{init_weights, save_weights};
use std::path::{Path, PathBuf};

mod common;
use common::*;

#[test]
fn predict_eval_and_errors_on_the_nyu_sample() {
    let tmp = tempfile::tempdir().unwrap();
    let ck = small_checkpoint(tmp.path());
    let (img, scan) = nyu_sample();
    let out = tmp.path().join("pred");
    let st = predict_command(
        &["--quiet", "predict", "--preset", "nyu", "--save-logits"],
        &ck,
        &img,
        &scan,
        &out,
    )
    .output()
    .unwrap();
    assert_success(&st);
    for f in [
        "NYU0001_0000_color.labels.npy",
        "NYU0001_0000_color.png",
        "NYU0001_0000_color.ply",
        "NYU0001_0000_color.logits.npy",
    ] {
        assert!(out.join(f).exists(), "{f}");
    }
    // The labels equal the library's forward on the same inputs.
    let dev = Device::Cpu;
    let model = MonoScene::load(&ck, &dev).unwrap();
    let targets = NyuScan::read(&scan).unwrap().targets();
    let image = monoscene::data::image::RgbImage::open(&img).unwrap();
    let sample = nyu::build_sample(
        "s",
        &targets,
        image,
        &img,
        &NyuOptions::eval(),
        &mut Rng::new(0),
    )
    .unwrap();
    let pred = predict(&model, &sample, &dev).unwrap();
    let cli_labels = read_npy_u8(&out.join("NYU0001_0000_color.labels.npy"));
    assert_eq!(cli_labels, pred.labels);

    // --bf16: the logits move by bf16 rounding only, the labels barely.
    let out16 = tmp.path().join("pred16");
    let st = predict_command(
        &["--quiet", "predict", "--bf16", "--save-logits"],
        &ck,
        &img,
        &scan,
        &out16,
    )
    .output()
    .unwrap();
    assert_success(&st);
    let f32s = |p: &Path| -> Vec<f32> {
        Tensor::read_npy(p)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    };
    let (l32, l16) = (
        f32s(&out.join("NYU0001_0000_color.logits.npy")),
        f32s(&out16.join("NYU0001_0000_color.logits.npy")),
    );
    assert_eq!(l32.len(), l16.len());
    let scale = l32.iter().fold(0f32, |m, v| m.max(v.abs()));
    let err = l32
        .iter()
        .zip(&l16)
        .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
    assert!(
        err <= 0.05 * scale,
        "bf16 logits: max error {err} of {scale}"
    );
    // Where the CPU has no bf16 products, --bf16 says so in one line (and runs f32).
    let note = String::from_utf8_lossy(&st.stderr).contains("note: --bf16");
    if monoscene::model::ops::bf16_available() {
        assert!(err > 0.0, "--bf16 gave bit-identical logits");
        assert!(!note);
    } else {
        assert!(note, "{}", String::from_utf8_lossy(&st.stderr));
        assert_eq!(err, 0.0);
    }
    let labels16 = read_npy_u8(&out16.join("NYU0001_0000_color.labels.npy"));
    let same = labels16
        .iter()
        .zip(&cli_labels)
        .filter(|(a, b)| a == b)
        .count();
    assert!(
        same as f64 >= 0.98 * cli_labels.len() as f64,
        "{same} of {}",
        cli_labels.len()
    );

    // eval reproduces SscMetrics on the same prediction.
    let json = tmp.path().join("m.json");
    let st = bin()
        .args(["--quiet", "eval", "--preset", "nyu", "--split", "test"])
        .arg("--checkpoint")
        .arg(&ck)
        .arg("--data-root")
        .arg(nyu_dir())
        .arg("--json")
        .arg(&json)
        .output()
        .unwrap();
    assert_success(&st);
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let mut m = monoscene::losses::SscMetrics::nyu();
    score(&mut m, &pred, &sample).unwrap();
    let s = m.stats(monoscene::losses::Scope::Whole).unwrap();
    assert_eq!(v["scenes"], 1);
    for (k, x) in [
        ("precision", s.precision),
        ("recall", s.recall),
        ("iou", s.iou),
        ("miou", s.miou),
    ] {
        assert!(
            (v[k].as_f64().unwrap() - x).abs() < 1e-12,
            "{k}: {} vs {x}",
            v[k]
        );
    }
    assert!(v["in_fov"]["iou"].is_number() && v["out_fov"]["miou"].is_number());
    assert_eq!(v["iou_per_class"].as_object().unwrap().len(), 11);
    // Beside it, the per-class IoU bars: one bar per class in its colour, as long as its IoU.
    let chart = image::open(tmp.path().join("m.iou.png")).unwrap().to_rgb8();
    let info = monoscene::classes::classes(monoscene::model::Dataset::Nyu);
    for (c, color) in info.colors.iter().enumerate().skip(1) {
        let px = chart.pixels().filter(|p| p.0 == *color).count();
        let iou = s.iou_per_class[c];
        // Bars are 28 pixels high on a 100 % axis of about 700 pixels.
        if iou > 0.02 {
            assert!(
                px as f64 > 0.5 * iou * 700.0 * 28.0,
                "class {c}: {px} pixels for {iou}"
            );
        } else if iou == 0.0 {
            assert!(px < 100, "class {c}: {px} pixels for an IoU of 0");
        }
    }

    // convert round-trips a safetensors checkpoint: same tensors, same config.
    let conv = tmp.path().join("conv.safetensors");
    let st = bin()
        .args(["--quiet", "convert"])
        .arg("--checkpoint")
        .arg(&ck)
        .arg("--out")
        .arg(&conv)
        .output()
        .unwrap();
    assert_success(&st);
    let a = candle_core::safetensors::load(&ck, &dev).unwrap();
    let b = candle_core::safetensors::load(&conv, &dev).unwrap();
    assert_eq!(a.len(), b.len());
    for (k, t) in &a {
        let d: f32 = (t - &b[k])
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar()
            .unwrap();
        assert_eq!(d, 0.0, "{k}");
    }
    assert_eq!(
        MonoScene::load(&conv, &dev).unwrap().config(),
        model.config()
    );

    // Bad input: one line naming the file, exit 2, nothing written in --out.
    let bad_out = tmp.path().join("bad");
    let missing = predict_command(
        &["predict", "--preset", "nyu"],
        &ck,
        tmp.path().join("nope.jpg"),
        &scan,
        &bad_out,
    )
    .output()
    .unwrap();
    assert_one_line_error(&missing, "nope.jpg");
    let junk = tmp.path().join("junk.safetensors");
    std::fs::write(&junk, b"this is not a checkpoint").unwrap();
    let corrupt = predict_command(
        &["predict", "--preset", "nyu"],
        &junk,
        &img,
        &scan,
        &bad_out,
    )
    .output()
    .unwrap();
    assert_one_line_error(&corrupt, "junk.safetensors");
    let small_img = tmp.path().join("small.png");
    image::RgbImage::new(64, 48).save(&small_img).unwrap();
    let wrong_size = predict_command(
        &["predict", "--preset", "nyu"],
        &ck,
        &small_img,
        &scan,
        &bad_out,
    )
    .output()
    .unwrap();
    assert_one_line_error(&wrong_size, "small.png");
    let not_scan = predict_command(&["predict", "--preset", "nyu"], &ck, &img, &img, &bad_out)
        .output()
        .unwrap();
    assert_one_line_error(&not_scan, "NYU0001_0000_color.jpg");
    let preset_mismatch = predict_command(
        &["predict", "--preset", "kitti"],
        &ck,
        &img,
        &scan,
        &bad_out,
    )
    .output()
    .unwrap();
    assert_one_line_error(&preset_mismatch, "small.safetensors");
    assert!(
        !bad_out.exists() || std::fs::read_dir(&bad_out).unwrap().next().is_none(),
        "nothing half-written"
    );
    let _ = Tensor::zeros(1, DType::F32, &dev);
}

/// predict and eval check their other arguments before they load the weights: with a checkpoint
/// whose configuration reads but whose weights are incomplete, the arguments' error comes
/// first, and the checkpoint's only once they are right.
#[test]
fn arguments_are_checked_before_the_weights_load() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = Config {
        backbone: Backbone::B0,
        feature: 8,
        ..Config::nyu()
    };
    let vm = VarMap::new();
    MonoScene::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    init_weights(&vm, 7).unwrap();
    let key = {
        let mut data = vm.data().lock().unwrap();
        let key = data.keys().max().unwrap().clone();
        data.remove(&key);
        key
    };
    let ck = tmp.path().join("partial.safetensors");
    save_weights(&vm, &cfg, &ck).unwrap();
    let (img, scan) = nyu_sample();
    let predict = |extra: &[&std::ffi::OsStr]| {
        bin()
            .args(["--quiet", "predict", "--checkpoint"])
            .arg(&ck)
            .arg("--image")
            .arg(&img)
            .args(extra)
            .arg("--out")
            .arg(tmp.path().join("out"))
            .output()
            .unwrap()
    };
    // Without --scan the image's NAME.bin beside it is read: here none.
    let alone = tmp.path().join("alone_color.jpg");
    std::fs::copy(&img, &alone).unwrap();
    let st = bin()
        .args(["--quiet", "predict", "--checkpoint"])
        .arg(&ck)
        .arg("--image")
        .arg(&alone)
        .arg("--out")
        .arg(tmp.path().join("out"))
        .output()
        .unwrap();
    assert_one_line_error(&st, "alone.bin: no such NYUv2 scan");
    assert_one_line_error(&st, "--intrinsics");
    assert_one_line_error(&predict(&[]), &key);
    let file = tmp.path().join("a-file");
    std::fs::write(&file, b"x").unwrap();
    let st = predict_command(&["--quiet", "predict"], &ck, &img, &scan, &file)
        .output()
        .unwrap();
    assert_one_line_error(&st, "is not a folder");
    assert_one_line_error(&predict(&["--scan".as_ref(), scan.as_os_str()]), &key);
    let eval = |root: &Path| {
        bin()
            .args(["--quiet", "eval", "--split", "test", "--checkpoint"])
            .arg(&ck)
            .arg("--data-root")
            .arg(root)
            .output()
            .unwrap()
    };
    assert_one_line_error(&eval(&tmp.path().join("no-data")), "no-data");
    assert_one_line_error(&eval(&nyu_dir()), &key);
}

/// Errors stay on one line with each cause once, also with `RUST_BACKTRACE=1` (candle then
/// captures backtraces into its errors).
#[test]
fn errors_are_one_line_under_rust_backtrace() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("data");
    monoscene::data::synthetic::write_split(&root, "train", 1, 1).unwrap();
    monoscene::data::synthetic::write_split(&root, "test", 1, 2).unwrap();
    let out = bin()
        .env("RUST_BACKTRACE", "1")
        .args(["--quiet", "train", "--preset", "nyu", "--backbone", "b0"])
        .args(["--feature", "6", "--max-steps", "1", "--data-root"])
        .arg(&root)
        .arg("--out")
        .arg(tmp.path().join("run"))
        .output()
        .unwrap();
    assert_one_line_error(&out, "multiple of 4");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!err.contains("candle_core::"), "{err}");
    let missing = bin()
        .args(["--quiet", "train", "--preset", "nyu", "--data-root"])
        .arg(tmp.path().join("nowhere"))
        .arg("--out")
        .arg(tmp.path().join("run"))
        .output()
        .unwrap();
    assert_one_line_error(&missing, "nowhere");
    let err = String::from_utf8_lossy(&missing.stderr);
    assert_eq!(err.matches("os error 2").count(), 1, "{err}");
}

/// A failed write leaves no temporary file behind: here the point cloud's name is taken by a
/// folder, so its final rename fails.
#[test]
fn a_failed_write_leaves_no_temporary_file() {
    let tmp = tempfile::tempdir().unwrap();
    let ck = small_checkpoint(tmp.path());
    let out = tmp.path().join("out");
    std::fs::create_dir_all(out.join("NYU0001_0000_color.ply")).unwrap();
    let (img, scan) = nyu_sample();
    let st = predict_command(&["--quiet", "predict"], &ck, &img, &scan, &out)
        .output()
        .unwrap();
    assert_one_line_error(&st, "NYU0001_0000_color.ply");
    let left: Vec<String> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with('.') || n.contains("tmp"))
        .collect();
    assert!(left.is_empty(), "{left:?}");
}

/// `train` refuses settings it cannot honour, each with a one-line error: unknown or
/// non-finite `--config` options, a non-finite or non-positive learning rate, downscaling 0,
/// flags given with `--resume`, and an `--out` that already holds a run.
#[test]
fn train_refuses_bad_settings() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    monoscene::data::synthetic::write_split(&data, "train", 1, 5).unwrap();
    monoscene::data::synthetic::write_split(&data, "test", 1, 6).unwrap();
    let train = |extra: &[&str]| {
        bin()
            .args(["--quiet", "train", "--preset", "nyu", "--backbone", "b0"])
            .args(["--feature", "8", "--max-steps", "1", "--data-root"])
            .arg(&data)
            .args(extra)
            .output()
            .unwrap()
    };
    let run = tmp.path().join("run");
    let run_s = run.to_str().unwrap();
    let toml = tmp.path().join("c.toml");
    std::fs::write(&toml, "learning_rate = 5.0\n").unwrap();
    let toml_s = toml.to_str().unwrap();
    assert_one_line_error(
        &train(&["--config", toml_s, "--out", run_s]),
        "unknown field `learning_rate`",
    );
    std::fs::write(&toml, "feature = \"wide\"\n").unwrap();
    let st = train(&["--config", toml_s, "--out", run_s]);
    assert_one_line_error(&st, "c.toml");
    assert_one_line_error(&st, "feature");
    assert_one_line_error(&st, "invalid type");
    std::fs::write(&toml, "lr = nan\n").unwrap();
    assert_one_line_error(&train(&["--config", toml_s, "--out", run_s]), "c.toml");
    assert_one_line_error(&train(&["--lr", "NaN", "--out", run_s]), "--lr");
    assert_one_line_error(&train(&["--lr=-1", "--out", run_s]), "must be positive");
    assert_one_line_error(&train(&["--downscale", "0", "--out", run_s]), "downscaling");
    let st = train(&["--checkpointing", "most", "--out", run_s]);
    assert_one_line_error(&st, "--checkpointing");
    assert_one_line_error(&st, "off, blocks or all");
    assert!(!run.join("train.json").exists(), "nothing written");
    std::fs::create_dir_all(&run).unwrap();
    std::fs::write(run.join("train.json"), "{}").unwrap();
    // A folder with a checkpoint holds a run to resume (one without is started again).
    std::fs::write(run.join("checkpoint.safetensors"), "x").unwrap();
    assert_one_line_error(&train(&["--out", run_s]), "--resume");
    let resume = bin()
        .args(["--quiet", "train", "--resume", run_s, "--feature", "16"])
        .output()
        .unwrap();
    assert_one_line_error(&resume, "--feature");
}

/// `--backbone-weights` starts a run from a backbone's own state dict (its keys without the
/// network's prefix, as geffnet and timm write them), stored in the run's settings; one that
/// lacks a weight is refused naming it and leaves no run, and so is one beside `--init`.
#[test]
fn train_starts_from_backbone_weights() {
    use monoscene::train::BACKBONE_PREFIX;
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    monoscene::data::synthetic::write_split(&data, "train", 1, 5).unwrap();
    monoscene::data::synthetic::write_split(&data, "test", 1, 6).unwrap();
    // The backbone of the small NYUv2 network (B0, feature 8), under its own keys.
    let network = candle_core::safetensors::load(small_checkpoint(tmp.path()), &Device::Cpu);
    let mut backbone: std::collections::HashMap<String, Tensor> = network
        .unwrap()
        .into_iter()
        .filter_map(|(k, v)| Some((k.strip_prefix(BACKBONE_PREFIX)?.to_string(), v)))
        .collect();
    let good = tmp.path().join("b0.safetensors");
    candle_core::safetensors::save(&backbone, &good).unwrap();
    backbone.remove("conv_head.weight");
    let short = tmp.path().join("short.safetensors");
    candle_core::safetensors::save(&backbone, &short).unwrap();
    let train = |out: &Path, extra: &[&std::ffi::OsStr]| {
        bin()
            .args(["--quiet", "train", "--preset", "nyu", "--backbone", "b0"])
            .args([
                "--feature",
                "8",
                "--max-steps",
                "1",
                "--downscale",
                "4",
                "--data-root",
            ])
            .arg(&data)
            .arg("--out")
            .arg(out)
            .args(extra)
            .output()
            .unwrap()
    };
    let flag = std::ffi::OsStr::new("--backbone-weights");
    let run = tmp.path().join("run");
    let st = train(&run, &[flag, short.as_os_str()]);
    assert_one_line_error(&st, "short.safetensors");
    assert_one_line_error(&st, "conv_head.weight");
    assert!(!run.exists(), "a refused start leaves no run");
    let st = train(
        &run,
        &[flag, good.as_os_str(), "--init".as_ref(), short.as_os_str()],
    );
    assert_one_line_error(&st, "backbone_weights");
    let st = train(&run, &[flag, good.as_os_str()]);
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    let settings = std::fs::read_to_string(run.join("train.json")).unwrap();
    assert!(settings.contains("b0.safetensors"), "{settings}");
    // A run stopped before its first checkpoint starts again from step 0 on --resume, from the
    // backbone's weights again: here those of the short file, refused.
    for f in [
        "checkpoint.safetensors",
        "last.safetensors",
        "best.safetensors",
    ] {
        let _ = std::fs::remove_file(run.join(f));
    }
    std::fs::copy(&short, &good).unwrap();
    let resumed = bin()
        .args(["--quiet", "train", "--resume"])
        .arg(&run)
        .output()
        .unwrap();
    assert_one_line_error(&resumed, "b0.safetensors");
    assert_one_line_error(&resumed, "conv_head.weight");
}

/// `MONOSCENE_ISA` forces each kernel path the CPU runs (the labels stay those of the default
/// path); a path it cannot run, or a name that is none, is refused in one line; `--verbose`
/// prints the stages' seconds.
#[test]
fn kernel_paths_forced_from_the_environment() {
    use monoscene::model::ops::Isa;
    let tmp = tempfile::tempdir().unwrap();
    let ck = small_checkpoint(tmp.path());
    let (img, scan) = nyu_sample();
    let run = |isa: Option<&str>, out: &Path| {
        let mut c = bin();
        if let Some(i) = isa {
            c.env("MONOSCENE_ISA", i);
        }
        c.args(["--quiet", "predict", "--verbose"])
            .arg("--checkpoint")
            .arg(&ck)
            .arg("--image")
            .arg(&img)
            .arg("--scan")
            .arg(&scan)
            .arg("--out")
            .arg(out)
            .output()
            .unwrap()
    };
    let base = tmp.path().join("default");
    let st = run(None, &base);
    assert_success(&st);
    let err = String::from_utf8_lossy(&st.stderr);
    assert!(
        err.contains("times: checkpoint header") && err.contains("s outside the forward"),
        "{err}"
    );
    let want = read_npy_u8(&base.join("NYU0001_0000_color.labels.npy"));
    for isa in Isa::ALL {
        let out = tmp.path().join(isa.name());
        let st = run(Some(isa.name()), &out);
        if !isa.supported() {
            assert_one_line_error(&st, "this CPU cannot run it");
            assert!(!out.exists());
            continue;
        }
        assert_success(&st);
        let got = read_npy_u8(&out.join("NYU0001_0000_color.labels.npy"));
        let same = got.iter().zip(&want).filter(|(a, b)| a == b).count();
        assert!(
            same * 1000 >= 999 * want.len(),
            "{isa}: {same} of {}",
            want.len()
        );
    }
    let st = run(Some("sse9"), &tmp.path().join("bad"));
    assert_one_line_error(
        &st,
        "MONOSCENE_ISA=\"sse9\" is not one of avx512, avx2, generic",
    );
}

/// `--device`: the CPU compositions of candle ops (the path of a GPU) predict the kernels'
/// labels through the binary, and a device this build or machine cannot open is a one-line
/// error before anything is written.
#[test]
fn devices_are_chosen_or_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let ck = small_checkpoint(tmp.path());
    let (img, scan) = nyu_sample();
    let run = |composed: bool, device: &str, out: &Path| {
        let mut c = bin();
        if composed {
            c.env("MONOSCENE_COMPOSED", "1");
        }
        c.args(["--quiet", "predict", "--no-html", "--device", device])
            .arg("--checkpoint")
            .arg(&ck)
            .arg("--image")
            .arg(&img)
            .arg("--scan")
            .arg(&scan)
            .arg("--out")
            .arg(out)
            .output()
            .unwrap()
    };
    let (kernels, composed) = (tmp.path().join("kernels"), tmp.path().join("composed"));
    assert_success(&run(false, "cpu", &kernels));
    assert_success(&run(true, "cpu", &composed));
    let want = read_npy_u8(&kernels.join("NYU0001_0000_color.labels.npy"));
    let got = read_npy_u8(&composed.join("NYU0001_0000_color.labels.npy"));
    let same = got.iter().zip(&want).filter(|(a, b)| a == b).count();
    assert!(same * 1000 >= 999 * want.len(), "{same} of {}", want.len());
    for (device, why) in [
        ("cuda", "CUDA"),
        ("cuda:3", "cuda:3"),
        (
            "tpu",
            "unknown device \"tpu\": expected cpu, cuda or cuda:N",
        ),
    ] {
        let out = tmp.path().join(format!("out-{device}"));
        assert_one_line_error(&run(false, device, &out), why);
        assert!(!out.exists(), "{device}: {} was made", out.display());
    }
    // train, eval and submit refuse it too, before anything is written.
    let run_dir = tmp.path().join("run");
    let st = bin()
        .args([
            "--quiet",
            "train",
            "--preset",
            "nyu",
            "--max-steps",
            "1",
            "--device",
            "cuda",
        ])
        .arg("--data-root")
        .arg(nyu_dir())
        .arg("--out")
        .arg(&run_dir)
        .output()
        .unwrap();
    assert_one_line_error(&st, "CUDA");
    assert!(!run_dir.exists());
    for cmd in ["eval", "submit"] {
        let mut c = bin();
        c.args(["--quiet", cmd, "--device", "cuda", "--checkpoint"])
            .arg(&ck)
            .arg("--data-root")
            .arg(nyu_dir());
        if cmd == "submit" {
            c.arg("--out").arg(tmp.path().join("sub"));
        }
        assert_one_line_error(&c.output().unwrap(), "CUDA");
    }
    assert!(!tmp.path().join("sub").exists());
    let out = tmp.path().join("demo");
    let st = bin()
        .args(["--quiet", "demo", "--minutes", "0.01", "--device", "cuda"])
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert_one_line_error(&st, "CUDA");
    assert!(!out.exists());
}

#[test]
fn predict_with_a_custom_camera() {
    let tmp = tempfile::tempdir().unwrap();
    let ck = small_checkpoint(tmp.path());
    let img = tmp.path().join("room.png");
    image::RgbImage::from_fn(320, 240, |x, y| {
        image::Rgb([(x % 256) as u8, (y % 256) as u8, 90])
    })
    .save(&img)
    .unwrap();
    let out = tmp.path().join("o");
    // predict with the camera `intrinsics` (quietly unless told otherwise).
    let predict = |intrinsics: &str, image: &Path, out: &Path, extra: &[&str]| {
        bin()
            .args(["predict", "--intrinsics", intrinsics])
            .arg("--checkpoint")
            .arg(&ck)
            .arg("--image")
            .arg(image)
            .args(extra)
            .arg("--out")
            .arg(out)
            .output()
            .unwrap()
    };
    let k = "260,260,160,120";
    assert_success(&predict(k, &img, &out, &["--quiet"]));
    let labels = read_npy_u8(&out.join("room.labels.npy"));
    assert_eq!(labels.len(), 60 * 36 * 60);
    // An image of more than 4x NYUv2's pixels is scaled down (with its intrinsics).
    let big = tmp.path().join("big.png");
    image::RgbImage::from_pixel(1400, 1000, image::Rgb([90, 100, 110]))
        .save(&big)
        .unwrap();
    let st = predict(k, &big, &out, &[]);
    assert_success(&st);
    let err = String::from_utf8_lossy(&st.stderr);
    assert!(err.contains("from 1400x1000 to"), "{err}");
    assert_eq!(read_npy_u8(&out.join("big.labels.npy")).len(), 60 * 36 * 60);
    let tiny = tmp.path().join("tiny.png");
    image::RgbImage::from_pixel(16, 12, image::Rgb([1, 2, 3]))
        .save(&tiny)
        .unwrap();
    assert_one_line_error(&predict(k, &tiny, &out, &["--quiet"]), "too small");
    // The rendering would replace the PNG input in its own folder.
    assert_one_line_error(&predict(k, &img, tmp.path(), &["--quiet"]), "would replace");
    // predict with the pose file `name` holding `text`.
    let with_pose = |name: &str, text: &str| {
        let pose = tmp.path().join(name);
        std::fs::write(&pose, text).unwrap();
        predict(
            k,
            &img,
            &out,
            &["--quiet", "--pose", pose.to_str().unwrap()],
        )
    };
    // Poses that are not rigid are refused, naming the file.
    let st = with_pose("scaled_pose.txt", "2 0 0 0\n0 0 2 0\n0 -2 0 0\n0 0 0 1\n");
    assert_one_line_error(&st, "scaled_pose.txt");
    assert_one_line_error(&st, "orthonormal");
    // A pose as numpy writes it (np.savetxt's header, print's brackets, a BOM) reads as the
    // plain one; spaces around the intrinsics are allowed; a bad number is quoted.
    let plain = tmp.path().join("plain_pose.txt");
    std::fs::write(&plain, "1 0 0 0\n0 0 1 0\n0 -1 0 1.5\n0 0 0 1\n").unwrap();
    let numpy = tmp.path().join("numpy_pose.txt");
    let text = "\u{feff}# camera to scene\n[[1. 0. 0. 0.]\n [0., 0., 1., 0.]\n [0 -1 0 1.5]\n [0 0 0 1]]\n";
    std::fs::write(&numpy, text).unwrap();
    let (o1, o2) = (tmp.path().join("o1"), tmp.path().join("o2"));
    for (k, pose, o) in [(k, &plain, &o1), (" 260, 260,160 , 120", &numpy, &o2)] {
        let pose = pose.to_str().unwrap();
        assert_success(&predict(
            k,
            &img,
            o,
            &["--quiet", "--no-html", "--pose", pose],
        ));
    }
    let labels = |o: &Path| read_npy_u8(&o.join("room.labels.npy"));
    assert_eq!(labels(&o1), labels(&o2));
    let st = with_pose("bad_pose.txt", "1 0 0 0\n0 0 1 0\n0 -1 0 1,5x\n0 0 0 1\n");
    assert_one_line_error(&st, "\"5x\" is not a number");
    // A camera whose image sees none of the volume.
    let st = predict("260,260,90000,120", &img, &out, &["--quiet"]);
    assert_one_line_error(&st, "in view");
    // An output folder that is a link to nothing.
    #[cfg(unix)]
    {
        let dangling = tmp.path().join("dangling");
        std::os::unix::fs::symlink(tmp.path().join("gone"), &dangling).unwrap();
        let st = predict(k, &img, &dangling, &["--quiet"]);
        assert_one_line_error(&st, "dangling: a link to");
        assert_one_line_error(&st, "which does not exist");
    }
}

#[test]
fn train_lowers_the_loss_logs_every_field_and_resumes_after_a_kill() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    monoscene::data::synthetic::write_split(&data, "train", 2, 5).unwrap();
    monoscene::data::synthetic::write_split(&data, "test", 1, 6).unwrap();
    let args = |run: &Path, steps: &str| {
        let mut c = bin();
        c.args([
            "--quiet",
            "train",
            "--preset",
            "nyu",
            "--backbone",
            "b0",
            "--feature",
            "16",
            "--lr",
            "2e-3",
        ])
        .args([
            "--downscale",
            "4",
            "--checkpoint-every",
            "1",
            "--max-val-scenes",
            "1",
            "--epochs",
            "50",
        ])
        .args(["--max-steps", steps])
        // A data root relative to the working directory: train.json stores it absolute, so
        // the resume below (from another directory) finds it.
        .current_dir(tmp.path())
        .args(["--data-root", "data"])
        .arg("--out")
        .arg(run);
        c
    };
    // Uninterrupted.
    let a = tmp.path().join("a");
    let st = args(&a, "6").output().unwrap();
    assert_success(&st);
    let text = std::fs::read_to_string(a.join("metrics.jsonl")).unwrap();
    let first: serde_json::Value = serde_json::from_str(text.lines().next().unwrap()).unwrap();
    for k in [
        "step",
        "epoch",
        "lr",
        "loss",
        "ce",
        "sem_scal",
        "geo_scal",
        "frustum",
        "relation",
        "peak_rss_mb",
    ] {
        assert!(first[k].is_number(), "{k} in {first}");
    }
    // The peak memory of the process, in MiB: a trained network's weights at the least.
    assert!(first["peak_rss_mb"].as_u64().unwrap() > 10, "{first}");
    assert!(text
        .lines()
        .any(|l| l.contains("\"validation\"") && l.contains("miou")));
    // The run folder holds its files and nothing else: no temporary file, no lock.
    let mut names: Vec<String> = std::fs::read_dir(&a)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    names.sort();
    assert_eq!(
        names,
        [
            "best.safetensors",
            "checkpoint.safetensors",
            "curves.png",
            "last.safetensors",
            "metrics.jsonl",
            "train.json"
        ]
    );
    for f in [
        "checkpoint.safetensors",
        "last.safetensors",
        "best.safetensors",
        "curves.png",
    ] {
        assert!(a.join(f).exists(), "{f}");
        // Readable like every output (safetensors writes 0600 temporary files).
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = std::fs::metadata(a.join(f)).unwrap().permissions().mode();
            assert_eq!(mode & 0o044, 0o044, "{f}: mode {mode:o}");
        }
    }
    // The curves: a line per loss term in its colour, drawn by the binary after validation.
    let curves = image::open(a.join("curves.png")).unwrap().to_rgb8();
    for (i, c) in [[20u8, 20, 20], [214, 39, 40], [31, 119, 180]]
        .iter()
        .enumerate()
    {
        let n = curves.pixels().filter(|p| p.0 == *c).count();
        assert!(n > 100, "line {i} of curves.png: {n} pixels");
    }
    let la = step_losses(&a);
    assert_eq!(la.len(), 6);
    // The same two scenes alternate: compare each scene's loss with its value an epoch later.
    assert!(
        la[4].1 < la[0].1 && la[5].1 < la[1].1,
        "loss goes down: {la:?}"
    );

    // Killed after a few steps, then resumed.
    let b = tmp.path().join("b");
    let mut child = args(&b, "6").spawn().unwrap();
    let t0 = std::time::Instant::now();
    loop {
        std::thread::sleep(std::time::Duration::from_millis(100));
        let n = std::fs::read_to_string(b.join("metrics.jsonl"))
            .map(|t| t.lines().count())
            .unwrap_or(0);
        if n >= 3 || t0.elapsed().as_secs() > 600 {
            break;
        }
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let st = bin()
        .args(["--quiet", "train"])
        .arg("--resume")
        .arg(&b)
        .output()
        .unwrap();
    assert_success(&st);
    let lb = step_losses(&b);
    assert_eq!(la, lb, "resumed run equals the uninterrupted one");

    // Gradient accumulation over both scenes: a step per epoch, resumed step for step too.
    let c = tmp.path().join("c");
    assert_success(&args(&c, "3").args(["--accumulate", "2"]).output().unwrap());
    let lc = step_losses(&c);
    assert_eq!(lc.len(), 3, "one step per epoch of two scenes: {lc:?}");
    let d = tmp.path().join("d");
    assert_success(&args(&d, "1").args(["--accumulate", "2"]).output().unwrap());
    let st = bin()
        .args(["--quiet", "train", "--max-steps", "3", "--resume"])
        .arg(&d)
        .output()
        .unwrap();
    assert_success(&st);
    assert_eq!(step_losses(&d), lc, "an accumulating run resumes exactly");

    // A run stopped inside an epoch validates where it stops; resumed, that validation stays
    // in the log, and the best mIoU is the best of the validations the log holds.
    let g = tmp.path().join("g");
    assert_success(&args(&g, "3").output().unwrap());
    let st = bin()
        .args(["--quiet", "train", "--max-steps", "4", "--resume"])
        .arg(&g)
        .output()
        .unwrap();
    assert_success(&st);
    let log = std::fs::read_to_string(g.join("metrics.jsonl")).unwrap();
    let vals: Vec<serde_json::Value> = log
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|v| v["kind"] == "validation")
        .collect();
    let at: Vec<u64> = vals.iter().map(|v| v["step"].as_u64().unwrap()).collect();
    assert_eq!(at, [2, 3, 4], "{log}");
    let best = vals
        .iter()
        .map(|v| v["miou"].as_f64().unwrap())
        .fold(f64::MIN, f64::max);
    let state = run_state(&g);
    assert!(
        (state["best_miou"].as_f64().unwrap() - best).abs() < 1e-12,
        "{state}"
    );
    // Stopped on an epoch's last batch, the epoch is complete: resumed, it is not validated
    // a second time.
    let h = tmp.path().join("h");
    assert_success(&args(&h, "2").output().unwrap());
    let st = bin()
        .args(["--quiet", "train", "--max-steps", "4", "--resume"])
        .arg(&h)
        .output()
        .unwrap();
    assert_success(&st);
    let log = std::fs::read_to_string(h.join("metrics.jsonl")).unwrap();
    let at: Vec<u64> = log
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|v| v["kind"] == "validation")
        .map(|v| v["step"].as_u64().unwrap())
        .collect();
    assert_eq!(at, [2, 4], "{log}");

    // Without activation checkpointing (the default is `blocks`): the same first step, the
    // saved activations reported by block on stdout (asked for, so even with --quiet), and a
    // resumed run may change the mode.
    let e = tmp.path().join("e");
    let st = args(&e, "1")
        .args(["--checkpointing", "off", "--memory-report"])
        .output()
        .unwrap();
    assert_success(&st);
    let report = String::from_utf8_lossy(&st.stdout);
    assert!(
        report.starts_with("memory report: the training forward keeps"),
        "{report}"
    );
    for block in [
        "net_rgb.decoder.up1",
        "flosp",
        "net_3d_decoder.ssc_head_1_4",
    ] {
        assert!(report.contains(block), "{block} not in {report}");
    }
    let le = step_losses(&e);
    assert_eq!(le[0], la[0], "checkpointing changes no forward");
    let st = bin()
        .args([
            "--quiet",
            "train",
            "--max-steps",
            "2",
            "--checkpointing",
            "all",
            "--resume",
        ])
        .arg(&e)
        .output()
        .unwrap();
    assert_success(&st);
    assert_eq!(step_losses(&e).len(), 2);

    // Mixed precision: recorded in train.json; bf16 products move the losses by rounding
    // only, and where the CPU has none the run says so in one line and is f32's to the bit.
    let f = tmp.path().join("f");
    let st = args(&f, "2").arg("--bf16").output().unwrap();
    assert_success(&st);
    let settings = std::fs::read_to_string(f.join("train.json")).unwrap();
    assert!(settings.contains("\"bf16\": true"), "{settings}");
    let lf = step_losses(&f);
    let note = String::from_utf8_lossy(&st.stderr);
    if monoscene::model::ops::bf16_available() {
        assert!(!note.contains("note: --bf16"), "{note}");
        assert_ne!(lf, la[..2], "--bf16 gave f32's losses to the bit");
        // The first loss differs by the forward's rounding; the second also by AdamW's first
        // update, whose signs rounding may flip (`tests/train_step.rs`).
        for ((b, f), tol) in lf.iter().zip(&la).zip([0.01, 0.05]) {
            assert!(
                (b.1 - f.1).abs() <= tol * f.1,
                "bf16 {lf:?} against f32 {la:?}"
            );
        }
    } else {
        assert_eq!(note.matches("note: --bf16").count(), 1, "{note}");
        assert_eq!(lf, la[..2]);
    }
}

#[test]
fn export_writes_an_onnx_model_and_its_sidecar() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = Config {
        backbone: Backbone::B0,
        feature: 16,
        full_scene_size: [16, 8, 16],
        ..Config::nyu()
    };
    let vm = VarMap::new();
    MonoScene::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    init_weights(&vm, 1).unwrap();
    let ck = tmp.path().join("tiny.safetensors");
    save_weights(&vm, &cfg, &ck).unwrap();
    let out = tmp.path().join("m/model.onnx");
    let st = bin()
        .args([
            "--quiet",
            "export",
            "--preset",
            "nyu",
            "--image-size",
            "64,96",
        ])
        .arg("--checkpoint")
        .arg(&ck)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert_success(&st);
    assert!(std::fs::metadata(&out).unwrap().len() > 100_000);
    let sidecar = std::fs::read_dir(out.parent().unwrap())
        .unwrap()
        .filter_map(|e| e.ok())
        .any(|e| e.path().extension().is_some_and(|x| x == "json"));
    assert!(sidecar, "sidecar json written");
    let bad = bin()
        .args(["export", "--preset", "kitti"])
        .arg("--checkpoint")
        .arg(&ck)
        .arg("--out")
        .arg(tmp.path().join("x.onnx"))
        .output()
        .unwrap();
    assert_one_line_error(&bad, "tiny.safetensors");
    // A failed export removes the folders it created for its output.
    let bad = bin()
        .args(["export", "--checkpoint"])
        .arg(&ck)
        .arg("--out")
        .arg(tmp.path().join("new/sub/x.json"))
        .output()
        .unwrap();
    assert_one_line_error(&bad, "x.json");
    assert!(!tmp.path().join("fresh").exists());
    let small = bin()
        .args(["export", "--image-size", "16,16", "--checkpoint"])
        .arg(&ck)
        .arg("--out")
        .arg(tmp.path().join("small.onnx"))
        .output()
        .unwrap();
    assert_one_line_error(&small, "at least 32");
    let huge = bin()
        .args(["export", "--image-size", "100000,100000", "--checkpoint"])
        .arg(&ck)
        .arg("--out")
        .arg(tmp.path().join("huge.onnx"))
        .output()
        .unwrap();
    assert_one_line_error(&huge, "at most 16384");
    let folder = bin()
        .args(["export", "--checkpoint"])
        .arg(&ck)
        .arg("--out")
        .arg(format!("{}/", tmp.path().join("dir_out").display()))
        .output()
        .unwrap();
    assert_one_line_error(&folder, "a folder; name the file to write");
    let bad = bin()
        .current_dir(tmp.path())
        .args(["export", "--checkpoint"])
        .arg(&ck)
        .args(["--out", "rel/sub/x.json"])
        .output()
        .unwrap();
    assert_one_line_error(&bad, "x.json");
    assert!(!tmp.path().join("rel").exists());
}

#[test]
fn predict_on_the_semantic_kitti_sample() {
    let Some(fx) = fixtures() else {
        eprintln!("SKIPPED: predict_on_the_semantic_kitti_sample: fixture dir not found, set MONOSCENE_FIXTURES");
        return;
    };
    let seq = fx.join("samples/semantic_kitti/dataset/sequences/08");
    let tmp = tempfile::tempdir().unwrap();
    // The sample holds one frame of sequence 08 only: preprocess caches what is there.
    let cache = tmp.path().join("kcache");
    let st = bin()
        .args(["--quiet", "preprocess", "--preset", "kitti", "--data-root"])
        .arg(fx.join("samples/semantic_kitti"))
        .arg("--out")
        .arg(&cache)
        .output()
        .unwrap();
    assert_success(&st);
    assert!(cache.join("08/000000.safetensors").exists());
    let ck = kitti_checkpoint(tmp.path());
    let out = tmp.path().join("k");
    let img = seq.join("image_2/000000.png");
    let st = bin()
        .args(["--quiet", "predict", "--preset", "kitti"])
        .arg("--checkpoint")
        .arg(&ck)
        .arg("--image")
        .arg(&img)
        .arg("--calib")
        .arg(seq.join("calib.txt"))
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert_success(&st);
    let labels = read_npy_u8(&out.join("000000.labels.npy"));
    // The library's forward on the same inputs.
    let dev = Device::Cpu;
    let model = MonoScene::load(&ck, &dev).unwrap();
    let calib = monoscene::data::kitti::KittiCalib::read(&seq.join("calib.txt")).unwrap();
    let image = monoscene::data::image::RgbImage::open(&img).unwrap();
    let sample = monoscene::data::kitti::build_sample(
        "s",
        &calib.spec(),
        None,
        image,
        &img,
        &monoscene::data::kitti::KittiOptions::eval(),
        &mut Rng::new(0),
    )
    .unwrap();
    assert_eq!(labels, predict(&model, &sample, &dev).unwrap().labels);
    assert!(out.join("000000.png").exists() && out.join("000000.ply").exists());
    // eval scores SemanticKITTI's val split by default (sequence 08, the sample's frame);
    // its test sequences have no labels, which is said before anything loads.
    let eval = |extra: &[&str]| {
        bin()
            .args(["--quiet", "eval", "--checkpoint"])
            .arg(&ck)
            .arg("--data-root")
            .arg(fx.join("samples/semantic_kitti"))
            .args(extra)
            .output()
            .unwrap()
    };
    let st = eval(&[]);
    assert_success(&st);
    assert!(
        String::from_utf8_lossy(&st.stdout).contains("over 1 batch,"),
        "{st:?}"
    );
    assert_one_line_error(&eval(&["--split", "test"]), "no public labels");
    // calib.txt without P2: a one-line error naming it.
    let bad = tmp.path().join("calib.txt");
    std::fs::write(
        &bad,
        "P0: 1 0 0 0 0 1 0 0 0 0 1 0\nTr: 1 0 0 0 0 1 0 0 0 0 1 0\n",
    )
    .unwrap();
    let e = bin()
        .args(["predict", "--preset", "kitti"])
        .arg("--checkpoint")
        .arg(&ck)
        .arg("--image")
        .arg(&img)
        .arg("--calib")
        .arg(&bad)
        .arg("--out")
        .arg(tmp.path().join("bad"))
        .output()
        .unwrap();
    assert_one_line_error(&e, "calib.txt");
}

#[test]
fn preprocess_caches_labels_that_eval_then_uses() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let st = bin()
        .args(["--quiet", "preprocess", "--preset", "nyu"])
        .arg("--data-root")
        .arg(nyu_dir())
        .arg("--out")
        .arg(&cache)
        .output()
        .unwrap();
    assert_success(&st);
    let cached = cache.join("NYUtest/NYU0001_0000.safetensors");
    assert!(cached.exists());
    let t = candle_core::safetensors::load(&cached, &Device::Cpu).unwrap();
    assert!(
        t.values().any(|v| v.dims() == [60, 36, 60]),
        "1:4 labels cached"
    );
    let ck = small_checkpoint(tmp.path());
    // (b's folder does not exist yet: eval creates it.)
    let (a, b) = (tmp.path().join("a.json"), tmp.path().join("new/dir/b.json"));
    for (json, cache_arg) in [(&a, None), (&b, Some(&cache))] {
        let mut c = bin();
        c.args(["--quiet", "eval", "--preset", "nyu"])
            .arg("--checkpoint")
            .arg(&ck)
            .arg("--data-root")
            .arg(nyu_dir())
            .arg("--json")
            .arg(json);
        if let Some(p) = cache_arg {
            c.arg("--preprocess-root").arg(p);
        }
        let st = c.output().unwrap();
        assert_success(&st);
    }
    assert_eq!(
        std::fs::read(&a).unwrap(),
        std::fs::read(&b).unwrap(),
        "same metrics with the cache"
    );
    // Per-class IoU in the classes' (logit) order.
    let text = std::fs::read_to_string(&a).unwrap();
    let at = |k: &str| text.find(&format!("\"{k}\"")).unwrap();
    assert!(
        at("ceiling") < at("window") && at("window") < at("bed"),
        "{text}"
    );
    let eval = |extra: &[&str]| {
        bin()
            .args(["--quiet", "eval", "--preset", "nyu", "--checkpoint"])
            .arg(&ck)
            .arg("--data-root")
            .arg(nyu_dir())
            .args(extra)
            .output()
            .unwrap()
    };
    assert_one_line_error(&eval(&["--max-scenes", "0"]), "--max-scenes");
    assert_one_line_error(&eval(&["--split", "bogus"]), "unknown NYUv2 split");
    let folder = tmp.path().to_str().unwrap();
    assert_one_line_error(&eval(&["--json", folder]), "a folder; name the file");
    // A path ending in '/' names a folder, existing or not.
    let slash = format!("{folder}/fresh/");
    assert_one_line_error(&eval(&["--json", &slash]), "a folder; name the file");
    assert!(!tmp.path().join("fresh").exists());
    // The cache the evaluation fills is an input: no output may go in it, new or not.
    let cache = tmp.path().join("cache2");
    let cache_s = cache.to_str().unwrap();
    let json = format!("{cache_s}/NYUtest/NYU0001_0000.safetensors");
    assert_one_line_error(
        &eval(&["--preprocess-root", cache_s, "--json", &json]),
        "is an input of this command",
    );
    assert!(!cache.exists());
}

#[test]
fn demo_writes_its_summary() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("demo");
    let st = bin()
        .args([
            "--quiet",
            "demo",
            "--minutes",
            "0.05",
            "--train-scenes",
            "2",
            "--test-scenes",
            "1",
        ])
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert_success(&st);
    let v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    for k in ["model", "baseline_empty", "baseline_majority"] {
        assert!(
            v[k]["iou"].is_number() && v[k]["miou"].is_number(),
            "{k}: {v}"
        );
    }
    assert!(v["steps"].as_u64().unwrap() >= 1 && v["train_seconds"].is_number());
    // The run's log holds this run's steps alone: a demo run again starts a fresh run.
    let steps = |text: &str| {
        text.lines()
            .filter(|l| l.contains("\"loss\""))
            .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["step"].clone())
            .collect::<Vec<_>>()
    };
    let log = std::fs::read_to_string(out.join("run/metrics.jsonl")).unwrap();
    let n = steps(&log).len();
    assert!(n >= 1, "{log}");
    let want: Vec<serde_json::Value> = (1..=n).map(|i| i.into()).collect();
    assert_eq!(steps(&log), want, "{log}");
    let files = v["files"].as_array().unwrap();
    assert!(
        files
            .iter()
            .all(|f| Path::new(f.as_str().unwrap()).exists()),
        "{files:?}"
    );
    // eval and predict run the checkpoint at the scale it was trained at (the demo's 1:4,
    // recorded in it): they reproduce the demo's metrics and its prediction.
    let best = out.join("run/best.safetensors");
    let json = tmp.path().join("m.json");
    let st = bin()
        .args(["--quiet", "eval", "--checkpoint"])
        .arg(&best)
        .arg("--data-root")
        .arg(out.join("data"))
        .arg("--json")
        .arg(&json)
        .output()
        .unwrap();
    assert_success(&st);
    let m: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    for k in ["iou", "miou"] {
        assert_eq!(m[k], v["model"][k], "{k}: eval {m} against the demo's {v}");
    }
    let labels = files
        .iter()
        .map(|f| PathBuf::from(f.as_str().unwrap()))
        .find(|f| f.to_string_lossy().ends_with(".labels.npy"))
        .unwrap();
    let stem = labels
        .file_name()
        .unwrap()
        .to_string_lossy()
        .replace(".labels.npy", "");
    let st = bin()
        .args(["--quiet", "predict", "--no-html", "--checkpoint"])
        .arg(&best)
        .arg("--image")
        .arg(out.join(format!("data/NYUtest/{stem}_color.jpg")))
        .arg("--out")
        .arg(tmp.path().join("p"))
        .output()
        .unwrap();
    assert_success(&st);
    assert_eq!(
        read_npy_u8(&tmp.path().join(format!("p/{stem}_color.labels.npy"))),
        read_npy_u8(&labels)
    );
    // So does the library's front door.
    let predictor = monoscene::infer::Predictor::load(&best, &Device::Cpu).unwrap();
    let scan = monoscene::infer::Camera::NyuScan(out.join(format!("data/NYUtest/{stem}.bin")));
    let pred = predictor
        .predict_image(out.join(format!("data/NYUtest/{stem}_color.jpg")), &scan)
        .unwrap();
    assert_eq!(pred.labels, read_npy_u8(&labels));
    assert!(files
        .iter()
        .any(|f| f.as_str().unwrap().ends_with("prediction_vs_truth.png")));
    // The held-out room's interactive view: prediction and ground truth side by side, the
    // prediction's grid the one in its labels file.
    let page = files
        .iter()
        .map(|f| PathBuf::from(f.as_str().unwrap()))
        .find(|f| f.to_string_lossy().ends_with("prediction_vs_truth.html"))
        .expect("the side-by-side view");
    let data = page_data(&std::fs::read_to_string(&page).unwrap());
    let names: Vec<&str> = data["scenes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["prediction", "ground truth"]);
    let labels_file = page
        .to_string_lossy()
        .replace(".prediction_vs_truth.html", ".labels.npy");
    assert_eq!(
        page_labels(&data["scenes"][0]),
        read_npy_u8(Path::new(&labels_file))
    );
    let truth = page_labels(&data["scenes"][1]);
    assert!(
        truth.iter().any(|&l| l > 1 && l < 12),
        "the room has furniture"
    );
    match chromium() {
        Some(browser) => {
            let colors: Vec<[u8; 3]> = data["classes"]
                .as_array()
                .unwrap()
                .iter()
                .map(|c| serde_json::from_value(c["color"].clone()).unwrap())
                .collect();
            check_in_browser(&browser, &page, &colors, tmp.path());
        }
        None => eprintln!("SKIPPED: the demo's view in a browser: no chromium on the PATH"),
    }
    // Budgets and sizes it cannot run.
    for (flag, value, what) in [
        ("--minutes", "NaN", "--minutes"),
        ("--minutes", "0", "--minutes"),
        ("--minutes", "1e308", "--minutes"),
        ("--test-scenes", "0", "--test-scenes"),
        ("--train-scenes", "18446744073709551615", "--train-scenes"),
        ("--downscale", "0", "--downscale"),
    ] {
        let st = bin()
            .args(["--quiet", "demo", flag, value, "--out"])
            .arg(tmp.path().join("bad"))
            .output()
            .unwrap();
        assert_one_line_error(&st, what);
    }
    // A data folder it did not make is left alone.
    let proj = tmp.path().join("proj");
    std::fs::create_dir_all(proj.join("data/mine")).unwrap();
    let st = bin()
        .args(["--quiet", "demo", "--minutes", "0.01", "--out"])
        .arg(&proj)
        .output()
        .unwrap();
    assert_one_line_error(&st, "not made by a demo");
    assert!(proj.join("data/mine").exists());
    // Run again in its folder, a demo replaces its run.
    let st = bin()
        .args([
            "--quiet",
            "demo",
            "--minutes",
            "0.02",
            "--train-scenes",
            "2",
        ])
        .args(["--test-scenes", "1", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert_success(&st);
    let log = std::fs::read_to_string(out.join("run/metrics.jsonl")).unwrap();
    let n = steps(&log).len();
    assert!(n >= 1, "{log}");
    let want: Vec<serde_json::Value> = (1..=n).map(|i| i.into()).collect();
    assert_eq!(steps(&log), want, "{log}");
}

/// `monoscene train` at full size, end to end: the official NYUv2 network (B7, feature 200)
/// on two 640x480 synthetic rooms, two steps and a validation with the default
/// checkpointing, within 12 GiB (10,254 MiB measured on a Zen 3 machine, with `train`'s
/// one-second purge of freed memory; the bench's step: 7.9 GiB in the first step, 9.7 from
/// the second with AdamW's two moments of 298 M parameters, 19.8 without checkpointing).
/// About 4 minutes on two cores:
/// `cargo test --release -p monoscene-cli --test cli -- --ignored train_at_full_size`.
#[test]
#[ignore]
fn train_at_full_size_fits_in_12_gib() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    monoscene::data::synthetic::write_split(&data, "train", 2, 5).unwrap();
    monoscene::data::synthetic::write_split(&data, "test", 1, 6).unwrap();
    let run = tmp.path().join("run");
    let st = bin()
        .args(["--quiet", "train", "--preset", "nyu", "--max-steps", "2"])
        .args(["--max-val-scenes", "1", "--data-root"])
        .arg(&data)
        .arg("--out")
        .arg(&run)
        .output()
        .unwrap();
    assert_success(&st);
    let steps: Vec<serde_json::Value> = std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let peak = steps
        .iter()
        .filter_map(|s| s["peak_rss_mb"].as_u64())
        .max()
        .unwrap();
    eprintln!("peak {peak} MiB");
    assert_eq!(steps.iter().filter(|s| s["loss"].is_number()).count(), 2);
    assert!(steps.iter().any(|s| s["kind"] == "validation"));
    assert!(peak <= 12 * 1024, "peak {peak} MiB");
    let cfg = monoscene::model::MonoScene::load(run.join("last.safetensors"), &Device::Cpu)
        .unwrap()
        .config()
        .clone();
    assert_eq!((cfg.backbone, cfg.feature), (Backbone::B7, 200));
}

/// Ctrl-C (SIGINT) or SIGTERM during a batch: `--strict` leaves no output, not even its
/// staging folder; without it each image's files are all there or none of them; the process
/// ends by the signal, as the shell expects; an ignored signal (`nohup`'s) stays ignored.
#[cfg(unix)]
#[test]
fn a_stopped_predict_leaves_whole_outputs_or_none() {
    use std::time::{Duration, Instant};
    let tmp = tempfile::tempdir().unwrap();
    let ck = small_checkpoint(tmp.path());
    monoscene::data::synthetic::write_split(tmp.path(), "test", 16, 3).unwrap();
    let images = tmp.path().join("NYUtest");
    // Every entry under `dir`, hidden ones and those of subfolders included.
    fn entries(dir: &Path) -> Vec<PathBuf> {
        let Ok(read) = std::fs::read_dir(dir) else {
            return Vec::new();
        };
        let mut all = Vec::new();
        for e in read.flatten() {
            let p = e.path();
            if p.is_dir() {
                all.extend(entries(&p));
            }
            all.push(p);
        }
        all
    }
    for (signal, strict) in [("-INT", true), ("-TERM", false)] {
        let out = tmp.path().join(format!("out{signal}"));
        let mut cmd = bin();
        cmd.args(["--quiet", "predict", "--checkpoint"])
            .arg(&ck)
            .arg("--image")
            .arg(&images)
            .arg("--out")
            .arg(&out)
            .stdout(std::process::Stdio::null());
        if strict {
            cmd.arg("--strict");
        }
        let mut child = cmd.spawn().unwrap();
        // Stopped once the first image's files are written (staged, with --strict).
        let start = Instant::now();
        while entries(&out).iter().filter(|p| p.is_file()).count() < 4 {
            assert!(start.elapsed() < Duration::from_secs(120), "no output came");
            std::thread::sleep(Duration::from_millis(10));
        }
        let killed = std::process::Command::new("kill")
            .args([signal, &child.id().to_string()])
            .status()
            .unwrap();
        assert!(killed.success());
        let status = child.wait().unwrap();
        use std::os::unix::process::ExitStatusExt;
        let number = if signal == "-INT" { 2 } else { 15 };
        assert_eq!(status.signal(), Some(number), "{signal}: {status:?}");
        let left = entries(&out);
        if strict {
            assert!(left.is_empty(), "--strict left {left:?}");
            continue;
        }
        let stems: std::collections::BTreeSet<String> = left
            .iter()
            .map(|p| {
                let name = p.file_name().unwrap().to_string_lossy().to_string();
                assert!(!name.starts_with('.') && p.is_file(), "left {p:?}");
                name.split('.').next().unwrap().to_string()
            })
            .collect();
        assert!(!stems.is_empty() && stems.len() < 16, "{stems:?}");
        for stem in &stems {
            for ext in ["labels.npy", "png", "ply", "html"] {
                assert!(out.join(format!("{stem}.{ext}")).is_file(), "{stem}.{ext}");
            }
        }
    }
    // SIGHUP ignored at the start, as nohup leaves it, stays ignored.
    let out = tmp.path().join("out-nohup");
    let mut child = std::process::Command::new("sh")
        .arg("-c")
        .arg("trap '' HUP; exec \"$0\" \"$@\"")
        .arg(env!("CARGO_BIN_EXE_monoscene"))
        .args(["--quiet", "predict", "--no-html", "--checkpoint"])
        .arg(&ck)
        .arg("--image")
        .arg(&images)
        .arg("--out")
        .arg(&out)
        .stdout(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let start = Instant::now();
    while entries(&out).iter().filter(|p| p.is_file()).count() < 3 {
        assert!(start.elapsed() < Duration::from_secs(120), "no output came");
        std::thread::sleep(Duration::from_millis(10));
    }
    let hup = std::process::Command::new("kill")
        .args(["-HUP", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(hup.success());
    assert!(
        child.wait().unwrap().success(),
        "an ignored SIGHUP stopped it"
    );
}

/// A file that does not say FLoSP's 2D scales (weights without hyper-parameters) runs with
/// the preset's and says so, quiet or not; `convert --project-res` writes a file that says
/// them, and predictions follow it.
#[test]
fn weights_without_their_scales_are_warned_about_and_convert_gives_them() {
    let tmp = tempfile::tempdir().unwrap();
    let (image, scan) = nyu_sample();
    let ck = small_checkpoint(tmp.path());
    let bare = tmp.path().join("bare.safetensors");
    let tensors = candle_core::safetensors::load(&ck, &Device::Cpu).unwrap();
    candle_core::safetensors::save(&tensors, &bare).unwrap();
    let predict = |ck: &Path, out: &str| {
        let out = tmp.path().join(out);
        let st = predict_command(
            &["--quiet", "predict", "--no-html"],
            ck,
            &image,
            &scan,
            &out,
        )
        .output()
        .unwrap();
        assert_success(&st);
        (
            String::from_utf8_lossy(&st.stderr).into_owned(),
            read_npy_u8(&out.join("NYU0001_0000_color.labels.npy")),
        )
    };
    let (said, with_config) = predict(&ck, "with-config");
    assert!(said.is_empty(), "{said}");
    let (said, bare_labels) = predict(&bare, "bare");
    assert!(
        said.starts_with("warning: ")
            && said.contains("project_res [1, 2, 4, 8]")
            && said.contains("convert --project-res"),
        "{said}"
    );
    assert_eq!(bare_labels, with_config);

    let convert = |res: &str, out: &Path| {
        bin()
            .args(["convert", "--project-res", res, "--checkpoint"])
            .arg(&bare)
            .arg("--out")
            .arg(out)
            .output()
            .unwrap()
    };
    let one = tmp.path().join("one.safetensors");
    let st = convert("1", &one);
    assert_success(&st);
    assert!(
        String::from_utf8_lossy(&st.stderr).contains("project_res [1]"),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    let model = MonoScene::load(&one, &Device::Cpu).unwrap();
    assert_eq!(model.config().project_res, [1]);
    let (said, one_labels) = predict(&one, "one");
    assert!(said.is_empty(), "{said}");
    assert_ne!(one_labels, bare_labels, "one scale, not four");
    let st = convert("1,3", &tmp.path().join("bad.safetensors"));
    assert_one_line_error(&st, "--project-res");
    assert!(!tmp.path().join("bad.safetensors").exists());
}
