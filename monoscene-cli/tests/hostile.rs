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
fn predict_sample(checkpoint: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    let (img, scan) = nyu_sample();
    predict_command(
        &["--quiet", "predict", "--preset", "nyu"],
        checkpoint,
        &img,
        &scan,
        out,
    )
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
        let st = predict_sample(&ck, &out, &[]);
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
    let st_tensors = st.tensors();
    safetensors::serialize_to_file(st_tensors.clone(), Some(meta.clone()), &wide).unwrap();
    let st = predict_sample(&wide, &out, &[]);
    assert_one_line_error(&st, "wide.safetensors");
    assert_one_line_error(&st, "feature 4000000000");
    assert!(entries(&out).is_empty());
    // A scene of its own, which NYUv2's cameras and grids do not make: refused before the
    // weights are read.
    cfg["feature"] = serde_json::json!(8);
    cfg["full_scene_size"] = serde_json::json!([64, 36, 60]);
    meta.insert(key.to_string(), cfg.to_string());
    let odd = tmp.path().join("odd.safetensors");
    safetensors::serialize_to_file(st_tensors, Some(meta), &odd).unwrap();
    let st = predict_sample(&odd, &out, &[]);
    assert_one_line_error(
        &st,
        "odd.safetensors: its configuration's scene is [64, 36, 60]",
    );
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
    let st = predict_sample(&ck, &out, &[]);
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
    // Where no terminal shows the progress bar (here a pipe), a line says how far it is.
    let st = bin()
        .args([
            "train",
            "--preset",
            "nyu",
            "--backbone",
            "b0",
            "--feature",
            "8",
        ])
        .args(["--downscale", "4", "--max-steps", "1", "--data-root"])
        .arg(&data)
        .arg("--out")
        .arg(tmp.path().join("logged"))
        .output()
        .unwrap();
    assert_success(&st);
    let err = String::from_utf8_lossy(&st.stderr);
    assert!(
        err.lines().any(|l| l.starts_with("step 1/1 epoch 0 loss")),
        "{err}"
    );
    // A run that fails before its first checkpoint leaves no folder behind.
    let fresh = tmp.path().join("fresh");
    let st = train(&data, &fresh, &["--feature", "8", "--lr", "1e308"]);
    assert_one_line_error(&st, "diverged");
    assert!(!fresh.exists(), "{:?}", entries(&fresh));
    // Its files are checked before the work: a folder where the checkpoint goes is refused
    // before a step is trained, and nothing is written beside it.
    let rx = tmp.path().join("rx");
    std::fs::create_dir_all(rx.join("checkpoint.safetensors")).unwrap();
    let st = train(&data, &rx, &["--feature", "8"]);
    assert_one_line_error(&st, "checkpoint.safetensors");
    assert_eq!(entries(&rx), [rx.join("checkpoint.safetensors")]);
    // Nor does a run write over its own --init (or --config).
    let own = tmp.path().join("own");
    std::fs::create_dir_all(&own).unwrap();
    let init = own.join("best.safetensors");
    std::fs::copy(small_checkpoint(tmp.path()), &init).unwrap();
    let before = std::fs::read(&init).unwrap();
    let config = own.join("metrics.jsonl");
    std::fs::write(&config, "feature = 8\n").unwrap();
    for extra in [
        &["--feature", "8", "--init", init.to_str().unwrap()][..],
        &["--config", config.to_str().unwrap()],
    ] {
        let st = train(&data, &own, extra);
        assert_one_line_error(&st, "is an input of this command");
    }
    assert_eq!(std::fs::read(&init).unwrap(), before);
    assert_eq!(entries(&own).len(), 2, "{:?}", entries(&own));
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
    for bad in ["1e308,500,320,240", "-500,500,320,240"] {
        assert_one_line_error(&custom(&["--intrinsics", bad]), "--intrinsics");
    }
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
    let (img, scan) = nyu_sample();
    let st = predict_command(&["predict", "--preset", "nyu"], &ck, &img, &scan, &out)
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

/// Runs `cmd`, failing the test if it has not ended after `secs` (it is killed then).
fn bounded_run(mut cmd: std::process::Command, secs: u64) -> std::process::Output {
    use std::process::Stdio;
    let mut child = cmd
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let t = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if t.elapsed() > Duration::from_secs(secs) {
            let _ = child.kill();
            panic!("{cmd:?} still ran after {secs} s");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    child.wait_with_output().unwrap()
}

/// An output that is one of the command's inputs (here through a link) is refused before
/// anything is read or written, and the input stays as it was.
#[cfg(unix)]
#[test]
fn no_command_writes_over_its_own_input() {
    let tmp = tempfile::tempdir().unwrap();
    let ck = small_checkpoint(tmp.path());
    let before = std::fs::read(&ck).unwrap();
    let link = tmp.path().join("link.safetensors");
    std::os::unix::fs::symlink(&ck, &link).unwrap();
    let data = tmp.path().join("data");
    monoscene::data::synthetic::write_split(&data, "test", 1, 6).unwrap();
    let (ck, link, data) = (
        ck.to_str().unwrap(),
        link.to_str().unwrap(),
        data.to_str().unwrap(),
    );
    let json = link.replace(".safetensors", ".iou.png");
    std::fs::copy(ck, &json).unwrap();
    let scene = entries(&Path::new(data).join("NYUtest"))
        .into_iter()
        .find(|p| p.extension().is_some_and(|e| e == "bin"))
        .unwrap();
    let scene_before = std::fs::read(&scene).unwrap();
    let scene = scene.to_str().unwrap();
    for args in [
        vec![
            "eval",
            "--checkpoint",
            ck,
            "--data-root",
            data,
            "--json",
            scene,
        ],
        vec!["convert", "--checkpoint", ck, "--out", link],
        vec![
            "eval",
            "--checkpoint",
            ck,
            "--data-root",
            data,
            "--json",
            link,
        ],
        vec!["export", "--checkpoint", ck, "--out", link],
        vec!["export", "--checkpoint", link, "--out", ck],
    ] {
        let st = bin().arg("--quiet").args(&args).output().unwrap();
        assert_one_line_error(&st, "is an input of this command");
    }
    assert_eq!(std::fs::read(ck).unwrap(), before);
    assert_eq!(std::fs::read(scene).unwrap(), scene_before);
}

/// An output that is a symbolic link is replaced by a file of the default permissions (not
/// the link's own 0777); what it pointed to stays as it was.
#[cfg(unix)]
#[test]
fn an_output_that_is_a_link_becomes_an_ordinary_file() {
    use std::os::unix::fs::PermissionsExt;
    let tmp = tempfile::tempdir().unwrap();
    let ck = small_checkpoint(tmp.path());
    let target = tmp.path().join("elsewhere.txt");
    std::fs::write(&target, b"keep").unwrap();
    let link = tmp.path().join("out.safetensors");
    std::os::unix::fs::symlink(&target, &link).unwrap();
    let plain = tmp.path().join("plain.safetensors");
    for out in [&link, &plain] {
        let st = bin()
            .args(["--quiet", "convert", "--checkpoint"])
            .arg(&ck)
            .arg("--out")
            .arg(out)
            .output()
            .unwrap();
        assert_success(&st);
    }
    let meta = std::fs::symlink_metadata(&link).unwrap();
    assert!(meta.is_file());
    let mode = |p: &Path| std::fs::metadata(p).unwrap().permissions().mode() & 0o7777;
    assert_eq!(mode(&link), mode(&plain), "the default permissions");
    assert_ne!(mode(&link), 0o777);
    assert_eq!(std::fs::read(&target).unwrap(), b"keep");
    assert!(meta.len() > 0);
}

/// A file name is a stranger's too: one holding a newline and terminal escapes is reported on
/// one line, its control characters replaced, in the warnings and in the progress lines.
#[cfg(unix)]
#[test]
fn control_characters_in_file_names_never_reach_the_terminal() {
    let tmp = tempfile::tempdir().unwrap();
    let ck = small_checkpoint(tmp.path());
    let dir = tmp.path().join("cc");
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::copy(
        nyu_dir().join("NYUtest/NYU0001_0000_color.jpg"),
        dir.join("good.jpg"),
    )
    .unwrap();
    std::fs::write(dir.join("bad\nline2\x1b[31mRED_x.png"), b"not a PNG").unwrap();
    let st = bin()
        .args([
            "predict",
            "--no-html",
            "--intrinsics",
            "518.9,519.5,320,240",
            "--checkpoint",
        ])
        .arg(&ck)
        .arg("--image")
        .arg(&dir)
        .arg("--out")
        .arg(tmp.path().join("out"))
        .output()
        .unwrap();
    assert_eq!(st.status.code(), Some(2));
    let err = String::from_utf8_lossy(&st.stderr);
    assert!(!err.contains('\x1b'), "{err:?}");
    let skipped: Vec<&str> = err.lines().filter(|l| l.contains("bad")).collect();
    assert!(
        skipped.iter().all(|l| l.contains("line2")) && skipped.len() >= 2,
        "{err:?}"
    );
    assert!(!err.lines().any(|l| l.starts_with("line2")), "{err:?}");
}

/// A NYUv2 image whose name is not UTF-8 finds the scan beside it by the name's bytes.
#[cfg(unix)]
#[test]
fn an_image_named_in_no_encoding_finds_its_scan() {
    use std::os::unix::ffi::OsStrExt;
    let tmp = tempfile::tempdir().unwrap();
    let ck = small_checkpoint(tmp.path());
    let dir = tmp.path().join("nu");
    std::fs::create_dir_all(&dir).unwrap();
    let src = nyu_dir().join("NYUtest");
    let name = |tail: &[u8]| dir.join(std::ffi::OsStr::from_bytes(&[b"a\xff\xfe", tail].concat()));
    std::fs::copy(src.join("NYU0001_0000_color.jpg"), name(b"_color.jpg")).unwrap();
    std::fs::copy(src.join("NYU0001_0000.bin"), name(b".bin")).unwrap();
    let out = tmp.path().join("out");
    let st = bin()
        .args(["--quiet", "predict", "--no-html", "--checkpoint"])
        .arg(&ck)
        .arg("--image")
        .arg(&dir)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert_success(&st);
    assert_eq!(entries(&out).len(), 3, "{:?}", entries(&out));
}

/// A FIFO (or a device) given as an input file is refused at once: opening one for reading
/// would wait for a writer, forever.
#[cfg(unix)]
#[test]
fn fifos_given_as_inputs_are_refused_not_waited_on() {
    let tmp = tempfile::tempdir().unwrap();
    let ck = small_checkpoint(tmp.path());
    let fifo = tmp.path().join("fifo.safetensors");
    let made = std::process::Command::new("mkfifo").arg(&fifo).status();
    assert!(made.unwrap().success());
    let image = nyu_dir().join("NYUtest/NYU0001_0000_color.jpg");
    let out = tmp.path().join("out");
    let predict = |checkpoint: &Path, extra: &[&std::ffi::OsStr]| {
        let mut c = bin();
        c.args([
            "--quiet",
            "predict",
            "--preset",
            "nyu",
            "--intrinsics",
            "518,519,320,240",
        ])
        .arg("--checkpoint")
        .arg(checkpoint)
        .arg("--out")
        .arg(&out)
        .args(extra);
        bounded_run(c, 60)
    };
    let st = predict(&fifo, &["--image".as_ref(), image.as_os_str()]);
    assert_one_line_error(&st, "fifo.safetensors: not a regular file");
    let st = predict(&ck, &["--image".as_ref(), fifo.as_os_str()]);
    assert_one_line_error(&st, "not a regular file");
    let st = predict(
        &ck,
        &[
            "--image".as_ref(),
            image.as_os_str(),
            "--pose".as_ref(),
            fifo.as_os_str(),
        ],
    );
    assert_one_line_error(&st, "not a regular file");
    let mut c = bin();
    c.args([
        "--quiet",
        "train",
        "--preset",
        "nyu",
        "--data-root",
        "x",
        "--config",
    ])
    .arg(&fifo)
    .arg("--out")
    .arg(tmp.path().join("run"));
    assert_one_line_error(&bounded_run(c, 60), "not a regular file");
    assert!(entries(&out).is_empty());
}

/// A command that fails leaves no folder it made: the demo with a downscaling no image
/// survives, an evaluation whose scene is broken.
#[test]
fn failed_commands_leave_no_folders_behind() {
    let tmp = tempfile::tempdir().unwrap();
    let demo = tmp.path().join("demo");
    let st = bin()
        .args(["--quiet", "demo", "--downscale", "1000", "--out"])
        .arg(&demo)
        .output()
        .unwrap();
    assert_one_line_error(&st, "--downscale 1000");
    assert!(!demo.exists(), "{:?}", entries(&demo));
    let ck = small_checkpoint(tmp.path());
    let data = tmp.path().join("data");
    monoscene::data::synthetic::write_split(&data, "test", 1, 6).unwrap();
    for bin_file in entries(&data.join("NYUtest")) {
        if bin_file.extension().is_some_and(|e| e == "bin") {
            std::fs::write(&bin_file, b"short").unwrap();
        }
    }
    let json = tmp.path().join("o/sub/m.json");
    let st = bin()
        .args(["--quiet", "eval", "--checkpoint"])
        .arg(&ck)
        .arg("--data-root")
        .arg(&data)
        .arg("--json")
        .arg(&json)
        .arg("--preprocess-root")
        .arg(tmp.path().join("pc/cache"))
        .output()
        .unwrap();
    assert_one_line_error(&st, "truncated");
    assert!(!tmp.path().join("o").exists());
    assert!(!tmp.path().join("pc").exists(), "the cache folder it made");
    // A folder chain that fails half-way (its last name is too long for any file system) is
    // undone too: `half` was made before the long name failed.
    let long = tmp
        .path()
        .join("half")
        .join("n".repeat(300))
        .join("w.safetensors");
    let st = bin()
        .args(["--quiet", "convert", "--checkpoint"])
        .arg(&ck)
        .arg("--out")
        .arg(&long)
        .output()
        .unwrap();
    assert_eq!(st.status.code(), Some(2), "{st:?}");
    assert!(!tmp.path().join("half").exists());
}

/// `preprocess` caches every scene or none: a scene that cannot be read after others were
/// cached leaves the cache folder as it was (absent, or with only what it held).
#[test]
fn preprocess_caches_all_scenes_or_none() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    monoscene::data::synthetic::write_split(&data, "test", 3, 6).unwrap();
    let mut bins: Vec<_> = entries(&data.join("NYUtest"))
        .into_iter()
        .filter(|f| f.extension().is_some_and(|e| e == "bin"))
        .collect();
    bins.sort();
    let last = bins.last().unwrap().clone();
    let whole = std::fs::read(&last).unwrap();
    std::fs::write(&last, &whole[..whole.len() / 2]).unwrap();
    let preprocess = |out: &Path| {
        bin()
            .args(["--quiet", "preprocess", "--preset", "nyu", "--data-root"])
            .arg(&data)
            .arg("--out")
            .arg(out)
            .output()
            .unwrap()
    };
    let fresh = tmp.path().join("new/cache");
    let st = preprocess(&fresh);
    assert_one_line_error(&st, &last.file_name().unwrap().to_string_lossy());
    assert!(!tmp.path().join("new").exists());
    let kept = tmp.path().join("kept");
    std::fs::create_dir_all(&kept).unwrap();
    std::fs::write(kept.join("mine.txt"), b"x").unwrap();
    assert_eq!(preprocess(&kept).status.code(), Some(2));
    assert_eq!(entries(&kept), [kept.join("mine.txt")]);
    std::fs::write(&last, &whole).unwrap();
    assert_success(&preprocess(&kept));
    let mut cached = entries(&kept.join("NYUtest"));
    cached.sort();
    assert_eq!(cached.len(), 3, "{cached:?}");
    assert!(cached
        .iter()
        .all(|f| f.extension().is_some_and(|e| e == "safetensors")));
    let mut top = entries(&kept);
    top.sort();
    assert_eq!(
        top,
        [kept.join("NYUtest"), kept.join("mine.txt")],
        "no staging folder left"
    );
}

/// A run folder comes from strangers too: `--resume` refuses a state whose counts no run
/// reaches (a skip of 10^18 batches would run for years) before training a step.
#[test]
fn resume_refuses_states_no_run_reaches() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    monoscene::data::synthetic::write_split(&data, "train", 1, 5).unwrap();
    monoscene::data::synthetic::write_split(&data, "test", 1, 6).unwrap();
    let run = tmp.path().join("run");
    // One scene, two batches of it: fewer scenes than a batch is refused before writing.
    let st = train(&data, &run, &["--feature", "8", "--batch-size", "2"]);
    assert_one_line_error(&st, "fewer than one batch of 2");
    assert!(!run.exists(), "{:?}", entries(&run));
    let st = train(&data, &run, &["--feature", "8", "--downscale", "4"]);
    assert_success(&st);
    let state = |step: &str, batch: &str, miou: &str| {
        format!(
            r#"{{"step":{step},"epoch":0,"batch_in_epoch":{batch},"best_miou":{miou},"train_seconds":1.0}}"#
        )
    };
    let checkpoint = run.join("checkpoint.safetensors");
    for (text, needle) in [
        (state("1", "1000000000000000000", "0.1"), "not a run state"),
        (state("18446744073709551615", "0", "0.1"), "not a run state"),
        (state("1", "0", "7"), "not a run state"),
        (
            format!("{:9000}", state("1", "0", "0.1")),
            "not a run state",
        ),
        (state("1", "5", "0.1"), "batch 5 of an epoch of 1 batches"),
    ] {
        forge_run_state(&checkpoint, &text);
        let log = std::fs::read(run.join("metrics.jsonl")).unwrap();
        let mut c = bin();
        c.args(["--quiet", "train", "--max-steps", "3", "--resume"])
            .arg(&run);
        let st = bounded_run(c, 120);
        assert_one_line_error(&st, "checkpoint.safetensors");
        assert_one_line_error(&st, needle);
        // Refused, the run is as it was: its log is not cut back.
        assert_eq!(std::fs::read(run.join("metrics.jsonl")).unwrap(), log);
    }
    forge_run_state(&checkpoint, &state("1", "0", "0.1"));
    let whole = std::fs::read(&checkpoint).unwrap();
    // The run's files as FIFOs: refused, not waited on.
    #[cfg(unix)]
    for name in ["checkpoint.safetensors", "metrics.jsonl"] {
        let f = run.join(name);
        let kept = std::fs::read(&f).unwrap();
        std::fs::remove_file(&f).unwrap();
        let made = std::process::Command::new("mkfifo").arg(&f).status();
        assert!(made.unwrap().success());
        let mut c = bin();
        c.args(["--quiet", "train", "--max-steps", "3", "--resume"])
            .arg(&run);
        let st = bounded_run(c, 120);
        assert_one_line_error(&st, &format!("{name}: exists and is not a regular file"));
        std::fs::remove_file(&f).unwrap();
        std::fs::write(&f, kept).unwrap();
    }
    // A checkpoint cut short (a copy that stopped) is refused as such.
    std::fs::write(&checkpoint, &whole[..whole.len() - 100]).unwrap();
    let mut c = bin();
    c.args(["--quiet", "train", "--max-steps", "3", "--resume"])
        .arg(&run);
    assert_one_line_error(&bounded_run(c, 120), "checkpoint.safetensors");
    // The checkpoint of a network other than the one train.json describes.
    std::fs::write(&checkpoint, &whole).unwrap();
    let other = tmp.path().join("other");
    let st = train(&data, &other, &["--feature", "16", "--downscale", "4"]);
    assert_success(&st);
    std::fs::copy(other.join("checkpoint.safetensors"), &checkpoint).unwrap();
    let mut c = bin();
    c.args(["--quiet", "train", "--max-steps", "3", "--resume"])
        .arg(&run);
    assert_one_line_error(&bounded_run(c, 120), "not a checkpoint of the network");
    // A run folder of the layout before checkpoints were one file says what to do.
    std::fs::remove_file(&checkpoint).unwrap();
    std::fs::write(run.join("state.json"), state("1", "0", "0.1")).unwrap();
    let mut c = bin();
    c.args(["--quiet", "train", "--max-steps", "3", "--resume"])
        .arg(&run);
    assert_one_line_error(&bounded_run(c, 120), "--init");
}

/// Writes `state` as the run state of the checkpoint at `path` (its header's metadata),
/// as a stranger editing a run folder would.
fn forge_run_state(path: &Path, state: &str) {
    let bytes = std::fs::read(path).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let mut header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    header["__metadata__"]["monoscene_run_state"] = state.into();
    let mut text = serde_json::to_vec(&header).unwrap();
    while !text.len().is_multiple_of(8) {
        text.push(b' ');
    }
    let mut out = (text.len() as u64).to_le_bytes().to_vec();
    out.extend(text);
    out.extend(&bytes[8 + n..]);
    std::fs::write(path, out).unwrap();
}

/// `predict` of one NYUv2 image, the sample's pixels under the name `name`, into `out`.
fn predict_named(dir: &Path, name: &str, out: &Path, extra: &[&str]) -> std::process::Output {
    let img = dir.join(name);
    std::fs::copy(nyu_dir().join("NYUtest/NYU0001_0000_color.jpg"), &img).unwrap();
    let ck = small_checkpoint(dir);
    bin()
        .args([
            "predict",
            "--intrinsics",
            "518.9,519.5,320,240",
            "--checkpoint",
        ])
        .arg(&ck)
        .arg("--image")
        .arg(&img)
        .arg("--out")
        .arg(out)
        .args(extra)
        .output()
        .unwrap()
}

/// The paths `predict` prints on stdout are cleaned as its messages are: an escape sequence,
/// a bell, a newline or a bidirectional override in a name reaches neither stream.
#[test]
fn file_names_reach_stdout_printable() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    let name = "a\x1b]0;pwned\x07\nfake\u{202e}gpj.x\u{200b}y\u{2066}.jpg";
    let st = predict_named(tmp.path(), name, &out, &["--quiet"]);
    assert_success(&st);
    let stdout = String::from_utf8(st.stdout).unwrap();
    let stderr = String::from_utf8(st.stderr).unwrap();
    for text in [&stdout, &stderr] {
        for c in ['\x1b', '\x07', '\u{202e}', '\u{200b}', '\u{2066}'] {
            assert!(!text.contains(c), "{c:?} in {text:?}");
        }
    }
    // One line per file written, each naming it.
    let written = entries(&out).len();
    assert_eq!(stdout.lines().count(), written, "{stdout:?}");
    assert!(stdout
        .lines()
        .all(|l| l.contains("fake") && l.contains("pwned")));
}

/// A name holding the viewer's placeholders is only text in its page: the grid stays in its
/// data element and the title in `<title>`.
#[test]
fn a_name_holding_the_page_s_placeholders_draws_its_page() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    let stem = "room__DATA__x__TITLE__";
    let st = predict_named(tmp.path(), &format!("{stem}.jpg"), &out, &["--quiet"]);
    assert_success(&st);
    let html = std::fs::read_to_string(out.join(format!("{stem}.html"))).unwrap();
    assert!(html.contains(&format!("<title>{stem}")), "{:.400}", html);
    let data = page_data(&html);
    assert!(data["title"].as_str().unwrap().contains(stem));
    assert_eq!(page_labels(&data["scenes"][0]).len(), 60 * 36 * 60);
}

/// A single-image `predict` that fails while writing (a name too long for the file system)
/// leaves no `--out` folder it made.
#[test]
fn a_single_prediction_that_cannot_be_written_leaves_no_folder() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("new/out");
    // 250 bytes is a name; with `.labels.npy` after it, it is none.
    let name = format!("{}.jpg", "n".repeat(246));
    let st = predict_named(tmp.path(), &name, &out, &["--quiet"]);
    assert_one_line_error(&st, "name");
    assert!(!tmp.path().join("new").exists(), "{:?}", entries(&out));
}

/// Settings `train` accepts always make a run it can resume: a config whose `train.json`
/// would be more than a resume reads is refused before anything is written.
#[test]
fn settings_beyond_what_a_resume_reads_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    monoscene::data::synthetic::write_split(&data, "train", 1, 5).unwrap();
    let config = tmp.path().join("big.toml");
    // A 400 KB file, within what a settings file may be; pretty-printed, 1.4 MB.
    let milestones = vec!["1"; 200_000].join(",");
    std::fs::write(&config, format!("milestones = [{milestones}]\n")).unwrap();
    let run = tmp.path().join("run");
    let st = train(
        &data,
        &run,
        &["--feature", "8", "--config", config.to_str().unwrap()],
    );
    assert_one_line_error(&st, "train.json");
    assert!(!run.exists(), "{:?}", entries(&run));
}
