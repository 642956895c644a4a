//! Per-sample preparation time of NYUv2 and SemanticKITTI samples, with a breakdown.
//!
//! `cargo run --release -p monoscene-data --example bench_data [-- FIXTURE_DIR [REPEATS]]`
//! reads the reference samples from FIXTURE_DIR (default `$MONOSCENE_FIXTURES`, else
//! `../shared/reference` from the workspace root) and, without them, times synthetic NYUv2
//! scenes only.
//!
//! Measured on the 2-core development machine (release build, 2 rayon threads), against the
//! reference's own functions (`vox2pix`, `compute_local_frustums`, `compute_CP_mega_matrix`,
//! `_rle2voxel`, `_downsample_label`; numpy 2 + numba, PIL) timed on the same samples:
//!
//! | step                                  | this crate | reference |
//! | ------------------------------------- | ---------: | --------: |
//! | NYU `.bin` decode + 1:4/1:16 labels    |   ~17 ms   |  ~1400 ms |
//! | NYU sample from the cache (total)      |   ~10 ms   |   ~190 ms |
//! | KITTI vox2pix, scale 1 (256x256x32)    |   ~20 ms   |   ~280 ms |
//! | KITTI local frustums 8x8               |    ~6 ms   |  ~1000 ms |
//! | KITTI CRP relations 4x4096x512         |    ~5 ms   |   ~210 ms |
//! | KITTI sample from the cache (total)    |   ~45 ms   |  ~2300 ms |
//!
//! A training step of the full network takes seconds on this machine, so one loader thread
//! with a bounded prefetch keeps it fed.
use monoscene_data::camera::vox2pix;
use monoscene_data::image::RgbImage;
use monoscene_data::kitti::{self, KittiCalib, KittiDataset, KittiOptions, KittiTargets};
use monoscene_data::loader::{Loader, LoaderConfig};
use monoscene_data::nyu::{self, NyuDataset, NyuOptions, NyuScan};
use monoscene_data::rng::Rng;
use monoscene_data::supervision::{local_frustums, RelationMatrix};
use monoscene_data::synthetic;
use std::path::PathBuf;
use std::time::Instant;

fn time<T>(label: &str, repeats: usize, mut f: impl FnMut() -> T) -> T {
    let mut out = f();
    let t0 = Instant::now();
    for _ in 0..repeats {
        out = f();
    }
    let ms = t0.elapsed().as_secs_f64() * 1e3 / repeats as f64;
    println!("  {label:<44} {ms:9.2} ms");
    out
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let dir = args
        .get(1)
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("MONOSCENE_FIXTURES").map(PathBuf::from))
        .unwrap_or_else(|| {
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/reference")
        });
    let repeats: usize = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(5);
    println!(
        "threads: {} (rayon), repeats: {repeats}",
        rayon::current_num_threads()
    );

    let nyu_dir = dir.join("samples/NYU/depthbin/NYUtest");
    let tmp = tempfile::tempdir()?;
    let nyu_root = if nyu_dir.is_dir() {
        nyu_dir
    } else {
        println!(
            "(reference samples not found in {}: synthetic NYUv2 scenes)",
            dir.display()
        );
        synthetic::write_split(tmp.path(), "test", 1, 1)?;
        tmp.path().join("NYUtest")
    };
    println!("NYUv2 ({}):", nyu_root.display());
    let ds = NyuDataset::open(&nyu_root, "", NyuOptions::eval())?;
    let (_, bin, jpg) = ds.scans[0].clone();
    let scan = time("read .bin + RLE decode (240x144x240)", repeats, || {
        NyuScan::read(&bin)
    })?;
    let targets = time("downsample 1:4 and 1:16 (preprocess)", repeats, || {
        scan.targets()
    });
    let img = time("decode 640x480 JPEG", repeats, || RgbImage::open(&jpg))?;
    let ext = monoscene_data::camera::Extrinsics::from_f32_pose(&targets.cam_pose)?;
    let proj = time("vox2pix (60x60x36)", repeats, || {
        vox2pix(
            &ext,
            &nyu::intrinsics(),
            &nyu::volume(targets.voxel_origin),
            640,
            480,
        )
    });
    time("local frustums 8x8", repeats, || {
        local_frustums(&proj, &targets.target_1_4, nyu::TARGET_AXES, 12, 8)
    })?;
    time("CRP relations 4 x 2025 x 196", repeats, || {
        RelationMatrix::compute(&targets.target_1_16, 4)
    })?;
    time("normalize image", repeats, || img.normalized());
    let cached = ds.clone().with_cache(&tmp.path().join("cache"));
    cached.targets(0)?;
    time("sample from the preprocess cache (total)", repeats, || {
        cached.sample(0, &mut Rng::new(0))
    })?;
    let mut train = cached.clone();
    train.options = NyuOptions::train();
    time("  ... with flip + colour jitter", repeats, || {
        train.sample(0, &mut Rng::new(1))
    })?;
    time("sample from the .bin (no cache, total)", repeats, || {
        ds.sample(0, &mut Rng::new(0))
    })?;
    time("synthetic scene: generate + render + JPEG", repeats, || {
        synthetic::generate(42).jpeg()
    })?;

    let kroot = dir.join("samples/semantic_kitti");
    if kroot.is_dir() {
        println!("SemanticKITTI ({}):", kroot.display());
        let seq = kroot.join("dataset/sequences/08");
        let calib = time("read calib.txt", repeats, || {
            KittiCalib::read(&seq.join("calib.txt"))
        })?;
        let vox = seq.join("voxels");
        let t = time("read .label + .invalid, remap, 1:8", repeats, || {
            KittiTargets::read(&vox.join("000000.label"), &vox.join("000000.invalid"))
        })?;
        let img = time("decode 1241x376 PNG", repeats, || {
            RgbImage::open(&seq.join("image_2/000000.png"))
        })?;
        let p1 = time("vox2pix scale 1 (256x256x32)", repeats, || {
            vox2pix(
                &calib.extrinsics(),
                &calib.intrinsics(),
                &kitti::volume(1),
                1220,
                370,
            )
        });
        time("vox2pix scale 2 (128x128x16)", repeats, || {
            vox2pix(
                &calib.extrinsics(),
                &calib.intrinsics(),
                &kitti::volume(2),
                1220,
                370,
            )
        });
        time("local frustums 8x8 (256x256x32)", repeats, || {
            local_frustums(&p1, &t.target_1_1, [0, 1, 2], 20, 8)
        })?;
        time("CRP relations 4 x 4096 x 512", repeats, || {
            RelationMatrix::compute(&t.target_1_8, 4)
        })?;
        time("crop + normalize image", repeats, || {
            img.crop(1220, 370).map(|i| i.normalized())
        })?;
        let ds = KittiDataset::open(&kroot, &["08"], KittiOptions::eval())?;
        time(
            "sample (total, labels from the voxel files)",
            repeats,
            || ds.sample(0, &mut Rng::new(0)),
        )?;
        let cached = ds.clone().with_cache(&tmp.path().join("kcache"));
        cached.targets(0)?;
        time("sample (total, from the preprocess cache)", repeats, || {
            cached.sample(0, &mut Rng::new(0))
        })?;
        let loader = Loader::new(cached, LoaderConfig::eval(1), candle_core::Device::Cpu)?;
        time("loader: one batch of 1 incl. tensors", repeats, || {
            loader.epoch(0).next().map(|b| b.map(|b| b.len()))
        });
    } else {
        println!(
            "SKIPPED SemanticKITTI: {} not found, set MONOSCENE_FIXTURES",
            kroot.display()
        );
    }
    Ok(())
}
