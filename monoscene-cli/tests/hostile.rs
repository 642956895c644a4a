//! The binary against files and options from strangers: each hostile input is built here;
//! none panics, aborts or hangs: a one-line error naming the file, exit code 2, and nothing
//! left in `--out`.

mod common;

use common::*;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// A torch zip checkpoint holding `pickle` as its `archive/data.pkl` and `blobs` as its
/// storages.
fn zip_ckpt(path: &Path, pickle: &[u8], blobs: &[(&str, &[u8])]) {
    let mut w = zip::ZipWriter::new(std::fs::File::create(path).unwrap());
    let opts =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    w.start_file("archive/data.pkl", opts).unwrap();
    w.write_all(pickle).unwrap();
    for (k, b) in blobs {
        w.start_file(format!("archive/data/{k}"), opts).unwrap();
        w.write_all(b).unwrap();
    }
    w.start_file("archive/version", opts).unwrap();
    w.write_all(b"3\n").unwrap();
    w.finish().unwrap();
}

/// `predict` on the NYUv2 sample with `checkpoint` into `out`, plus `extra` arguments.
fn predict(checkpoint: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    bin()
        .args(["--quiet", "predict", "--preset", "nyu", "--checkpoint"])
        .arg(checkpoint)
        .arg("--image")
        .arg(nyu_dir().join("NYUtest/NYU0001_0000_color.jpg"))
        .arg("--scan")
        .arg(nyu_dir().join("NYUtest/NYU0001_0000.bin"))
        .arg("--out")
        .arg(out)
        .args(extra)
        .output()
        .unwrap()
}

fn entries(dir: &Path) -> Vec<PathBuf> {
    match std::fs::read_dir(dir) {
        Ok(d) => d.map(|e| e.unwrap().path()).collect(),
        Err(_) => Vec::new(),
    }
}

#[test]
fn hostile_checkpoints_give_one_line_and_leave_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    // Nesting 200,000 deep (a stack overflow in a recursive reader).
    let mut deep = vec![0x80, 2];
    deep.extend(std::iter::repeat_n(b'(', 200_000));
    deep.extend(std::iter::repeat_n(b'l', 200_000));
    deep.push(b'.');
    // 322 bytes asking for 2^40 list elements.
    let mut dup = b"\x80\x02]".to_vec();
    dup.extend(b"2a".repeat(40));
    dup.push(b'.');
    // A length field of 2^64 - 1.
    let mut long = vec![0x80, 4, 0x8d];
    long.extend([0xff; 8]);
    long.extend(b"abc.");
    for (name, pickle, needle) in [
        ("deep.ckpt", deep, "deeper than"),
        ("dup.ckpt", dup, "MiB of values"),
        ("long.ckpt", long, "bytes wanted"),
    ] {
        let ck = tmp.path().join(name);
        zip_ckpt(&ck, &pickle, &[]);
        let t = Instant::now();
        let st = predict(&ck, &out, &[]);
        assert!(
            t.elapsed() < Duration::from_secs(30),
            "{name}: {:?}",
            t.elapsed()
        );
        assert_one_line_error(&st, name);
        assert_one_line_error(&st, needle);
        assert!(entries(&out).is_empty(), "{name}: {:?}", entries(&out));
    }
    // A converted file whose stored configuration asks for 4e9 features.
    let ck = small_checkpoint(tmp.path());
    let bytes = std::fs::read(&ck).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let mut meta = meta.metadata().clone().unwrap();
    let key = monoscene::model::weights::CONFIG_METADATA_KEY;
    let mut cfg: serde_json::Value = serde_json::from_str(&meta[key]).unwrap();
    cfg["feature"] = serde_json::json!(4_000_000_000u64);
    meta.insert(key.to_string(), cfg.to_string());
    let wide = tmp.path().join("wide.safetensors");
    safetensors::serialize_to_file(st.tensors(), Some(meta), &wide).unwrap();
    let st = predict(&wide, &out, &[]);
    assert_one_line_error(&st, "wide.safetensors");
    assert_one_line_error(&st, "feature 4000000000");
    assert!(entries(&out).is_empty());
}

#[test]
fn a_pickled_os_system_call_is_not_run_and_is_named() {
    let tmp = tempfile::tempdir().unwrap();
    let marker = tmp.path().join("pwned");
    let mut p = vec![0x80, 2, b'}', b'('];
    let s = |p: &mut Vec<u8>, t: &str| {
        p.push(b'X');
        p.extend((t.len() as u32).to_le_bytes());
        p.extend(t.as_bytes());
    };
    // {"w": a tensor of 4 floats in storage "0", "payload": os.system("touch ...")}
    s(&mut p, "w");
    p.extend(b"ctorch._utils\n_rebuild_tensor_v2\n((");
    s(&mut p, "storage");
    p.extend(b"ctorch\nFloatStorage\n");
    s(&mut p, "0");
    s(&mut p, "cpu");
    p.extend(b"K\x04tQK\x00(K\x04t(K\x01t\x89ccollections\nOrderedDict\n)RtR");
    s(&mut p, "payload");
    p.extend(b"cos\nsystem\n(");
    s(&mut p, &format!("touch {}", marker.display()));
    p.extend([b't', b'R', b'u', b'.']);
    let ck = tmp.path().join("system.ckpt");
    zip_ckpt(&ck, &p, &[("0", &[0u8; 16])]);
    let out = bin()
        .args(["convert", "--checkpoint"])
        .arg(&ck)
        .arg("--out")
        .arg(tmp.path().join("x.safetensors"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(!marker.exists(), "the pickle's call ran");
    assert!(
        err.contains("os.system") && err.contains("nothing was run"),
        "{err}"
    );
    assert!(!tmp.path().join("x.safetensors").exists());
}

#[test]
fn predict_writes_all_of_its_outputs_or_none() {
    let tmp = tempfile::tempdir().unwrap();
    let ck = small_checkpoint(tmp.path());
    let out = tmp.path().join("out");
    // A folder where the point cloud must go: the labels and rendering must not stay.
    std::fs::create_dir_all(out.join("NYU0001_0000_color.ply")).unwrap();
    let st = predict(&ck, &out, &[]);
    assert_one_line_error(&st, "NYU0001_0000_color.ply");
    assert_eq!(entries(&out), vec![out.join("NYU0001_0000_color.ply")]);
}

/// A valid 4x4 greyscale PNG whose header is patched to declare `w` x `h` pixels.
fn png_declaring(w: u32, h: u32) -> Vec<u8> {
    let mut png = Vec::new();
    image::ImageEncoder::write_image(
        image::codecs::png::PngEncoder::new(&mut png),
        &[0u8; 16],
        4,
        4,
        image::ExtendedColorType::L8,
    )
    .unwrap();
    // After the 8-byte signature, IHDR: length (4), "IHDR" (4), width (4), height (4), five
    // more bytes, then the CRC of type and data.
    png[16..20].copy_from_slice(&w.to_be_bytes());
    png[20..24].copy_from_slice(&h.to_be_bytes());
    let crc = crc32fast::hash(&png[12..29]);
    png[29..33].copy_from_slice(&crc.to_be_bytes());
    png
}

#[test]
fn an_image_declaring_gigapixels_is_refused_from_its_header() {
    let tmp = tempfile::tempdir().unwrap();
    let ck = small_checkpoint(tmp.path());
    let img = tmp.path().join("huge.png");
    std::fs::write(&img, png_declaring(22_000, 22_000)).unwrap();
    let out = tmp.path().join("out");
    let t = Instant::now();
    let st = bin()
        .args(["--quiet", "predict", "--preset", "nyu", "--checkpoint"])
        .arg(&ck)
        .arg("--image")
        .arg(&img)
        .args(["--intrinsics", "500,500,320,240", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(t.elapsed() < Duration::from_secs(20), "{:?}", t.elapsed());
    assert_one_line_error(&st, "huge.png");
    assert_one_line_error(&st, "22000x22000");
    assert!(entries(&out).is_empty());
}

fn train(data: &Path, run: &Path, extra: &[&str]) -> std::process::Output {
    bin()
        .args(["--quiet", "train", "--preset", "nyu", "--backbone", "b0"])
        .args(["--max-steps", "2", "--data-root"])
        .arg(data)
        .arg("--out")
        .arg(run)
        .args(extra)
        .output()
        .unwrap()
}

#[test]
fn train_checks_every_option_before_writing_and_stops_when_it_diverges() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    monoscene::data::synthetic::write_split(&data, "train", 1, 5).unwrap();
    monoscene::data::synthetic::write_split(&data, "test", 1, 6).unwrap();
    let run = tmp.path().join("run");
    for (args, needle) in [
        (&["--feature", "8", "--batch-size", "0"][..], "batch size"),
        (&["--feature", "8", "--frustum-size", "0"], "frustum size"),
        (
            &["--feature", "8", "--downscale", "1000000000"],
            "downscaling",
        ),
        (&["--feature", "1000000"], "feature 1000000"),
        (
            &["--feature", "8", "--checkpoint-every", "0"],
            "checkpoint interval",
        ),
    ] {
        let st = train(&data, &run, args);
        assert_one_line_error(&st, needle);
        assert!(!run.exists(), "{args:?} left {:?}", entries(&run));
    }
    // A learning rate that makes the weights overflow: the run stops, saving nothing
    // non-finite.
    let st = train(
        &data,
        &run,
        &["--feature", "8", "--lr", "1e308", "--checkpoint-every", "1"],
    );
    assert_one_line_error(&st, "diverged");
    for f in entries(&run) {
        if f.extension().is_some_and(|e| e == "safetensors") {
            let w = monoscene::model::weights::SafetensorsFile::open(&f).unwrap();
            for k in w.shapes().keys() {
                let t = w.tensor(k, &candle_core::Device::Cpu).unwrap();
                assert!(
                    monoscene::model::weights::all_finite(&t).unwrap(),
                    "{} holds a non-finite {k}",
                    f.display()
                );
            }
        }
    }
}

#[test]
fn camera_values_beyond_single_precision_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let ck = small_checkpoint(tmp.path());
    let out = tmp.path().join("out");
    let custom = |extra: &[&str]| {
        bin()
            .args(["--quiet", "predict", "--preset", "nyu", "--checkpoint"])
            .arg(&ck)
            .arg("--image")
            .arg(nyu_dir().join("NYUtest/NYU0001_0000_color.jpg"))
            .arg("--out")
            .arg(&out)
            .args(extra)
            .output()
            .unwrap()
    };
    assert_one_line_error(
        &custom(&["--intrinsics", "1e308,500,320,240"]),
        "--intrinsics",
    );
    // A pose file far larger than sixteen numbers.
    let pose = tmp.path().join("pose.txt");
    std::fs::write(&pose, "1 ".repeat(1 << 20)).unwrap();
    let st = custom(&[
        "--intrinsics",
        "500,500,320,240",
        "--pose",
        pose.to_str().unwrap(),
    ]);
    assert_one_line_error(&st, "pose.txt");
    assert!(entries(&out).is_empty());
}

#[test]
fn what_a_file_says_reaches_the_terminal_short_and_printable() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    let s = |p: &mut Vec<u8>, t: &str| {
        p.push(b'X');
        p.extend((t.len() as u32).to_le_bytes());
        p.extend(t.as_bytes());
    };
    // A 3 MB key whose storage is missing, and a call to a "module" with a newline and a
    // terminal escape in its name.
    let mut p = vec![0x80, 2, b'}', b'('];
    s(&mut p, &"K".repeat(3_000_000));
    p.extend(b"ctorch._utils\n_rebuild_tensor_v2\n((");
    s(&mut p, "storage");
    p.extend(b"ctorch\nFloatStorage\n");
    s(&mut p, "missing");
    s(&mut p, "cpu");
    p.extend(b"K\x04tQK\x00(K\x04t(K\x01t\x89ccollections\nOrderedDict\n)RtR");
    s(&mut p, "x");
    s(&mut p, "mod\nule\x1b[31m");
    s(&mut p, "na\nme");
    p.extend([0x93, b')', b'R', b'u', b'.']);
    let ck = tmp.path().join("long_key.ckpt");
    zip_ckpt(&ck, &p, &[]);
    let st = bin()
        .args(["predict", "--preset", "nyu", "--checkpoint"])
        .arg(&ck)
        .arg("--image")
        .arg(nyu_dir().join("NYUtest/NYU0001_0000_color.jpg"))
        .arg("--scan")
        .arg(nyu_dir().join("NYUtest/NYU0001_0000.bin"))
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&st.stderr);
    assert_eq!(st.status.code(), Some(2), "{}", &err[..err.len().min(2000)]);
    assert!(err.len() < 2000, "{} bytes of stderr", err.len());
    assert!(!err.contains('\x1b'), "a raw escape reached the terminal");
    assert_eq!(err.lines().count(), 1, "one line: {err}");
    assert!(
        err.contains("long_key.ckpt") && err.contains("missing"),
        "{err}"
    );
    assert!(entries(&out).is_empty());
}

#[test]
fn outputs_that_are_not_regular_files_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let ck = small_checkpoint(tmp.path());
    let fifo = tmp.path().join("fifo.safetensors");
    let made = std::process::Command::new("mkfifo").arg(&fifo).status();
    if !made.is_ok_and(|s| s.success()) {
        eprintln!("SKIPPED: mkfifo is not available");
        return;
    }
    let st = bin()
        .args(["convert", "--checkpoint"])
        .arg(&ck)
        .arg("--out")
        .arg(&fifo)
        .output()
        .unwrap();
    assert_one_line_error(&st, "not a regular file");
    use std::os::unix::fs::FileTypeExt;
    assert!(std::fs::symlink_metadata(&fifo)
        .unwrap()
        .file_type()
        .is_fifo());
}

#[test]
fn training_a_network_beyond_the_memory_is_refused_up_front() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    monoscene::data::synthetic::write_split(&data, "train", 1, 5).unwrap();
    monoscene::data::synthetic::write_split(&data, "test", 1, 6).unwrap();
    let run = tmp.path().join("run");
    let st = train(&data, &run, &["--feature", "4096", "--downscale", "8"]);
    assert_one_line_error(&st, "needs at least");
    assert!(!run.exists());
}
