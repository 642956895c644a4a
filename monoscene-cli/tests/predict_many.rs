//! `predict` as people run it on their photos: the interactive view (`STEM.html`) in a real
//! browser, folders of NYUv2 images, SemanticKITTI and KITTI-360 sequences; one model load,
//! one complete output set per input, unreadable inputs skipped.

use candle_core::Device;
use monoscene::data::rng::Rng;
use monoscene::infer::predict;
use monoscene::model::MonoScene;
use std::ffi::OsStr;
use std::path::Path;
use std::process::Output;

mod common;
use common::*;

fn run_predict(ck: &Path, args: &[&OsStr]) -> Output {
    bin()
        .args(["predict", "--checkpoint"])
        .arg(ck)
        .args(args)
        .output()
        .unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn files_in(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .map(|r| {
            r.map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

#[test]
fn the_view_of_a_prediction_is_self_contained_and_renders_in_a_browser() {
    let tmp = tempfile::tempdir().unwrap();
    let ck = small_checkpoint(tmp.path());
    let img = nyu_dir().join("NYUtest/NYU0001_0000_color.jpg");
    let out = tmp.path().join("out");
    // No --scan: the scan NYU0001_0000.bin beside the image is read.
    let st = run_predict(
        &ck,
        &[
            "--quiet".as_ref(),
            "--image".as_ref(),
            img.as_os_str(),
            "--out".as_ref(),
            out.as_os_str(),
        ],
    );
    assert_success(&st);
    let html = std::fs::read_to_string(out.join("NYU0001_0000_color.html")).unwrap();
    // Nothing to fetch: no address, and a policy that forbids loading anything.
    assert!(!html.contains("http://") && !html.contains("https://"));
    assert!(html.contains("Content-Security-Policy") && html.contains("default-src 'none'"));
    let data = page_data(&html);
    let scene = &data["scenes"][0];
    let labels = read_npy_u8(&out.join("NYU0001_0000_color.labels.npy"));
    assert_eq!(
        page_labels(scene),
        labels,
        "the page holds the predicted grid"
    );
    assert_eq!(scene["dims"], serde_json::json!([60, 36, 60]));
    for (c, n) in scene["counts"].as_array().unwrap().iter().enumerate() {
        let count = labels.iter().filter(|&&l| l as usize == c).count();
        assert_eq!(n.as_u64(), Some(count as u64), "class {c}");
    }
    assert!(scene["fov"].is_string() && scene["frustum"]["corners"].is_array());
    assert!(data["image"]
        .as_str()
        .unwrap()
        .starts_with("data:image/jpeg;base64,"));
    let classes = data["classes"].as_array().unwrap();
    assert_eq!(classes.len(), 12);
    assert_eq!(classes[1]["name"], "ceiling");
    assert_eq!(
        data["hidden"],
        serde_json::json!([1]),
        "the ceiling starts hidden"
    );
    let colors: Vec<[u8; 3]> = classes
        .iter()
        .map(|c| serde_json::from_value(c["color"].clone()).unwrap())
        .collect();
    assert!(
        labels.iter().any(|&l| l > 1 && l < 12),
        "the test model predicts some visible class"
    );

    // --no-html leaves the page out.
    let out2 = tmp.path().join("no-html");
    let st = run_predict(
        &ck,
        &[
            "--quiet".as_ref(),
            "--no-html".as_ref(),
            "--image".as_ref(),
            img.as_os_str(),
            "--out".as_ref(),
            out2.as_os_str(),
        ],
    );
    assert_success(&st);
    assert_eq!(
        files_in(&out2),
        [
            "NYU0001_0000_color.labels.npy",
            "NYU0001_0000_color.ply",
            "NYU0001_0000_color.png"
        ]
    );

    let Some(browser) = chromium() else {
        eprintln!(
            "SKIPPED: the browser half of the viewer test: no chromium on the PATH (apt-get \
             install chromium, or set MONOSCENE_CHROMIUM)"
        );
        return;
    };
    check_in_browser(
        &browser,
        &out.join("NYU0001_0000_color.html"),
        &colors,
        tmp.path(),
    );
}

#[test]
fn a_folder_of_nyu_images_is_predicted_with_one_model_load() {
    let tmp = tempfile::tempdir().unwrap();
    let ck = small_checkpoint(tmp.path());
    let src = nyu_dir().join("NYUtest");
    let dir = tmp.path().join("photos");
    std::fs::create_dir_all(&dir).unwrap();
    for name in ["a", "b", "c"] {
        std::fs::copy(
            src.join("NYU0001_0000.bin"),
            dir.join(format!("{name}.bin")),
        )
        .unwrap();
    }
    std::fs::copy(src.join("NYU0001_0000_color.jpg"), dir.join("a_color.jpg")).unwrap();
    std::fs::write(dir.join("b_color.jpg"), b"not a JPEG at all").unwrap();
    std::fs::copy(src.join("NYU0001_0000_color.jpg"), dir.join("c_color.jpg")).unwrap();
    // Not NYUv2 colour images: left alone.
    std::fs::copy(src.join("NYU0001_0000_color.jpg"), dir.join("depth.png")).unwrap();
    std::fs::write(dir.join("notes.txt"), b"x").unwrap();

    let out = tmp.path().join("out");
    let st = run_predict(
        &ck,
        &[
            "--image".as_ref(),
            dir.as_os_str(),
            "--out".as_ref(),
            out.as_os_str(),
        ],
    );
    // The unreadable image is reported and skipped, the others predicted; exit code 2.
    assert_eq!(st.status.code(), Some(2), "{}", stderr(&st));
    let err = stderr(&st);
    assert!(
        err.contains("skipped") && err.contains("b_color.jpg"),
        "{err}"
    );
    assert!(err.contains("predicted 2 of 3 images"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    let sets = |stem: &str| ["html", "labels.npy", "ply", "png"].map(|e| format!("{stem}.{e}"));
    let mut want: Vec<String> = sets("a_color").into_iter().chain(sets("c_color")).collect();
    want.sort();
    assert_eq!(
        files_in(&out),
        want,
        "complete sets for a and c, nothing of b"
    );
    let stdout = String::from_utf8_lossy(&st.stdout);
    assert_eq!(
        stdout.lines().count(),
        8,
        "each written file on stdout: {stdout}"
    );
    // The same labels as a run on the image alone, and as the library's forward.
    let a = read_npy_u8(&out.join("a_color.labels.npy"));
    assert_eq!(a, read_npy_u8(&out.join("c_color.labels.npy")));
    let single = tmp.path().join("single");
    let st = run_predict(
        &ck,
        &[
            "--quiet".as_ref(),
            "--image".as_ref(),
            src.join("NYU0001_0000_color.jpg").as_os_str(),
            "--out".as_ref(),
            single.as_os_str(),
        ],
    );
    assert_success(&st);
    assert_eq!(
        a,
        read_npy_u8(&single.join("NYU0001_0000_color.labels.npy"))
    );

    // --strict finds the unreadable image before the first forward and writes nothing: the
    // outputs of all images or of none.
    let strict = tmp.path().join("strict");
    let run_strict = |images: &Path, out: &Path| {
        run_predict(
            &ck,
            &[
                "--quiet".as_ref(),
                "--strict".as_ref(),
                "--image".as_ref(),
                images.as_os_str(),
                "--out".as_ref(),
                out.as_os_str(),
            ],
        )
    };
    let st = run_strict(&dir, &strict);
    assert_one_line_error(&st, "b_color.jpg");
    assert!(!strict.exists(), "{:?}", files_in(&strict));
    let good = tmp.path().join("good");
    std::fs::create_dir_all(&good).unwrap();
    for name in ["a", "c"] {
        for f in [format!("{name}.bin"), format!("{name}_color.jpg")] {
            std::fs::copy(dir.join(&f), good.join(&f)).unwrap();
        }
    }
    // A failure after the first image's forward (c's point cloud cannot replace a folder)
    // leaves a's outputs unwritten too, and no staging folder behind.
    std::fs::create_dir_all(strict.join("c_color.ply")).unwrap();
    let st = run_strict(&good, &strict);
    assert_one_line_error(&st, "c_color.ply");
    assert_eq!(files_in(&strict), ["c_color.ply"]);
    std::fs::remove_dir(strict.join("c_color.ply")).unwrap();
    let st = run_strict(&good, &strict);
    assert_success(&st);
    assert_eq!(files_in(&strict), want, "both sets, nothing else");
    assert_eq!(String::from_utf8_lossy(&st.stdout).lines().count(), 8);

    // Predicted into its own folder twice: the second run reads the images, not the first
    // run's renderings beside their labels.
    for _ in 0..2 {
        let st = run_strict(&good, &good);
        assert_success(&st);
        assert_eq!(String::from_utf8_lossy(&st.stdout).lines().count(), 8);
    }
    assert_eq!(files_in(&good).len(), 4 + want.len());
    assert_eq!(read_npy_u8(&good.join("a_color.labels.npy")), a);

    // With a camera of its own (--intrinsics), a folder's every PNG and JPEG is an input.
    let custom = tmp.path().join("custom");
    let st = run_predict(
        &ck,
        &[
            "--quiet".as_ref(),
            "--no-html".as_ref(),
            "--image".as_ref(),
            dir.as_os_str(),
            "--intrinsics".as_ref(),
            "518.9,519.5,320,240".as_ref(),
            "--out".as_ref(),
            custom.as_os_str(),
        ],
    );
    assert_eq!(st.status.code(), Some(2), "{}", stderr(&st));
    assert!(stderr(&st).contains("b_color.jpg"), "{}", stderr(&st));
    let stems: std::collections::BTreeSet<String> = files_in(&custom)
        .iter()
        .map(|f| f.split('.').next().unwrap().to_string())
        .collect();
    assert_eq!(
        stems.into_iter().collect::<Vec<_>>(),
        ["a_color", "c_color", "depth"]
    );

    // Refused before anything is loaded or written: two images that would write the same
    // files, --scan for several images, a folder without NYUv2 images.
    let other = tmp.path().join("other");
    std::fs::create_dir_all(&other).unwrap();
    std::fs::copy(
        src.join("NYU0001_0000_color.jpg"),
        other.join("a_color.jpg"),
    )
    .unwrap();
    std::fs::create_dir_all(other.join("none")).unwrap();
    std::fs::write(other.join("none/notes.txt"), b"x").unwrap();
    let refused = tmp.path().join("refused");
    let st = run_predict(
        &ck,
        &[
            "--quiet".as_ref(),
            "--image".as_ref(),
            dir.join("a_color.jpg").as_os_str(),
            other.join("a_color.jpg").as_os_str(),
            "--out".as_ref(),
            refused.as_os_str(),
        ],
    );
    assert_one_line_error(&st, "would both write a_color.*");
    let st = run_predict(
        &ck,
        &[
            "--quiet".as_ref(),
            "--image".as_ref(),
            dir.join("a_color.jpg").as_os_str(),
            dir.join("c_color.jpg").as_os_str(),
            "--scan".as_ref(),
            dir.join("a.bin").as_os_str(),
            "--out".as_ref(),
            refused.as_os_str(),
        ],
    );
    assert_one_line_error(&st, "--scan gives the camera of one image");
    let st = run_predict(
        &ck,
        &[
            "--quiet".as_ref(),
            "--image".as_ref(),
            other.join("none").as_os_str(),
            "--out".as_ref(),
            refused.as_os_str(),
        ],
    );
    assert_one_line_error(&st, "no NYUv2 images");
    assert!(!refused.exists());
}

#[test]
fn a_kitti_360_sequence_with_its_fixed_calibration() {
    let tmp = tempfile::tempdir().unwrap();
    let ck = kitti_checkpoint(tmp.path());
    let seq = tmp.path().join("data_2d_raw/2013_05_28_drive_0009_sync");
    let frames = seq.join("image_00/data_rect");
    std::fs::create_dir_all(&frames).unwrap();
    let mut rng = Rng::new(5);
    for name in ["0000000000.png", "0000000001.png"] {
        let img = image::RgbImage::from_fn(1408, 376, |x, y| {
            let n = rng.below(40) as u32;
            image::Rgb([
                ((x / 8 + n) % 256) as u8,
                ((y / 2 + n) % 256) as u8,
                (n * 5) as u8,
            ])
        });
        img.save(frames.join(name)).unwrap();
    }
    let out = tmp.path().join("out");
    let st = run_predict(
        &ck,
        &[
            "--quiet".as_ref(),
            "--sequence".as_ref(),
            seq.as_os_str(),
            "--out".as_ref(),
            out.as_os_str(),
        ],
    );
    assert_success(&st);
    let dev = Device::Cpu;
    let model = MonoScene::load(&ck, &dev).unwrap();
    for id in ["0000000000", "0000000001"] {
        let path = frames.join(format!("{id}.png"));
        let image = monoscene::data::image::RgbImage::open(&path).unwrap();
        let sample = monoscene::data::kitti360::build_sample(id, image, &path).unwrap();
        let want = predict(&model, &sample, &dev).unwrap().labels;
        assert_eq!(
            read_npy_u8(&out.join(format!("{id}.labels.npy"))),
            want,
            "{id}"
        );
        assert!(out.join(format!("{id}.html")).exists());
    }
    // A NYUv2 model has no sequences; a folder that is no sequence is named.
    let nyu = small_checkpoint(tmp.path());
    let st = run_predict(
        &nyu,
        &[
            "--quiet".as_ref(),
            "--sequence".as_ref(),
            seq.as_os_str(),
            "--out".as_ref(),
            out.as_os_str(),
        ],
    );
    assert_one_line_error(&st, "NYUv2 model");
    let st = run_predict(
        &ck,
        &[
            "--quiet".as_ref(),
            "--sequence".as_ref(),
            tmp.path().as_os_str(),
            "--out".as_ref(),
            out.as_os_str(),
        ],
    );
    assert_one_line_error(&st, "neither a SemanticKITTI sequence");
}

#[test]
fn a_semantic_kitti_sequence_equals_its_frames_one_by_one() {
    let Some(fx) = fixtures() else {
        eprintln!("SKIPPED: a_semantic_kitti_sequence_equals_its_frames_one_by_one: fixture dir not found, set MONOSCENE_FIXTURES");
        return;
    };
    let seq = fx.join("samples/semantic_kitti/dataset/sequences/08");
    let tmp = tempfile::tempdir().unwrap();
    let ck = kitti_checkpoint(tmp.path());
    let out = tmp.path().join("seq");
    let st = run_predict(
        &ck,
        &[
            "--quiet".as_ref(),
            "--sequence".as_ref(),
            seq.as_os_str(),
            "--out".as_ref(),
            out.as_os_str(),
        ],
    );
    assert_success(&st);
    let one = tmp.path().join("one");
    let st = run_predict(
        &ck,
        &[
            "--quiet".as_ref(),
            "--image".as_ref(),
            seq.join("image_2/000000.png").as_os_str(),
            "--calib".as_ref(),
            seq.join("calib.txt").as_os_str(),
            "--out".as_ref(),
            one.as_os_str(),
        ],
    );
    assert_success(&st);
    assert_eq!(
        read_npy_u8(&out.join("000000.labels.npy")),
        read_npy_u8(&one.join("000000.labels.npy"))
    );
}
