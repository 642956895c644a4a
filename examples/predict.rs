//! A complete program on the library's front door: one image and its camera to labels, the
//! voxels per class printed and the label grid written as `.npy`.
//!
//! ```text
//! cargo run --release --example predict -- CHECKPOINT IMAGE --scan NYU.bin [--out labels.npy]
//! cargo run --release --example predict -- CHECKPOINT IMAGE --calib calib.txt
//! cargo run --release --example predict -- CHECKPOINT IMAGE --kitti360
//! cargo run --release --example predict -- CHECKPOINT IMAGE --intrinsics fx,fy,cx,cy
//! ```

use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use monoscene::data::camera::Intrinsics;
use monoscene::data::kitti::KittiCalib;
use monoscene::infer::{Camera, Predictor};
use std::path::PathBuf;

fn camera(flag: &str, value: Option<&str>) -> Result<Camera> {
    let value = || value.with_context(|| format!("{flag} needs a value"));
    Ok(match flag {
        "--scan" => Camera::NyuScan(PathBuf::from(value()?)),
        "--calib" => Camera::Kitti(KittiCalib::read(value()?.as_ref())?),
        "--kitti360" => Camera::Kitti360,
        "--intrinsics" => {
            let k: Vec<f64> = value()?
                .split(',')
                .map(str::parse)
                .collect::<Result<_, _>>()
                .context("--intrinsics fx,fy,cx,cy")?;
            let [fx, fy, cx, cy] = k[..] else {
                bail!("--intrinsics takes four numbers fx,fy,cx,cy")
            };
            Camera::Pinhole {
                intrinsics: Intrinsics { fx, fy, cx, cy },
                pose: None,
            }
        }
        other => bail!("unknown camera {other}: --scan, --calib, --kitti360 or --intrinsics"),
    })
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [checkpoint, image, flag, rest @ ..] = &args[..] else {
        bail!("usage: predict CHECKPOINT IMAGE (--scan S | --calib C | --kitti360 | --intrinsics K) [--out F.npy]");
    };
    let takes_value = flag != "--kitti360";
    let camera = camera(flag, rest.first().map(String::as_str))?;
    let rest = if takes_value {
        rest.get(1..).unwrap_or(&[])
    } else {
        rest
    };
    let out = match rest {
        [o, f] if o == "--out" => Some(PathBuf::from(f)),
        [] => None,
        _ => bail!("unexpected arguments {rest:?}"),
    };

    let predictor = Predictor::load(checkpoint, &Device::Cpu)?;
    let pred = predictor.predict_image(image, &camera)?;
    let names = monoscene::classes::classes(predictor.dataset()).names;
    for (class, name) in names.iter().enumerate().skip(1) {
        let n = pred.labels.iter().filter(|&&l| l as usize == class).count();
        println!("{name:>14}: {n} voxels");
    }
    if let Some(out) = out {
        let d = pred.dims;
        Tensor::from_vec(pred.labels, (d[0], d[1], d[2]), &Device::Cpu)?.write_npy(&out)?;
        println!("labels ({}x{}x{}, u8): {}", d[0], d[1], d[2], out.display());
    }
    Ok(())
}
