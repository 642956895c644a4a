//! Writes synthetic scenes for a look: `cargo run --release -p monoscene-data --example
//! synthetic_preview -- OUT_DIR [COUNT] [SEED]` writes `OUT_DIR/NYUtrain/SYN*.bin`,
//! `SYN*_color.jpg` and, for each scene, `SYN*_classes.png` (the class each pixel sees, in
//! the NYUv2 colours) and `SYN*_target.png` (the 1:4 labels projected into the image).
use monoscene_data::nyu::{NyuDataset, NyuOptions};
use monoscene_data::rng::Rng;
use monoscene_data::synthetic;

const COLORS: [[u8; 3]; 12] = [
    [0, 0, 0],
    [214, 38, 40],
    [43, 160, 4],
    [158, 216, 229],
    [114, 158, 206],
    [204, 204, 91],
    [255, 186, 119],
    [147, 102, 188],
    [30, 119, 181],
    [160, 188, 33],
    [255, 127, 12],
    [196, 175, 214],
];

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let out = std::path::PathBuf::from(
        args.get(1)
            .map(String::as_str)
            .unwrap_or("synthetic_preview"),
    );
    let count: usize = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(4);
    let seed: u64 = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(7);
    let t0 = std::time::Instant::now();
    synthetic::write_split(&out, "train", count, seed)?;
    println!("wrote {count} scenes in {:.2?}", t0.elapsed());
    let ds = NyuDataset::open(&out, "train", NyuOptions::eval())?;
    for i in 0..ds.len() {
        let scene = synthetic::generate(synthetic::scene_seed(seed, i));
        let classes = synthetic::render_classes(&scene);
        let mut img = image::RgbImage::new(640, 480);
        for (p, &c) in img.pixels_mut().zip(&classes) {
            p.0 = if c == 255 {
                [255, 255, 255]
            } else {
                COLORS[c as usize]
            };
        }
        img.save(out.join(format!("{}_classes.png", ds.scans[i].0)))?;
        // March each pixel's ray through the 1:4 labels the reader decoded from the .bin.
        let s = ds.sample(i, &mut Rng::new(0))?;
        let t = s
            .target
            .as_ref()
            .ok_or_else(|| anyhow::anyhow!("no target"))?;
        let o = scene.voxel_origin;
        let cam = scene.camera_position();
        let mut lab = vec![255u8; 640 * 480];
        for v in 0..480 {
            for u in 0..640 {
                let (x, y) = ((u as f64 - 320.0) / 518.8579, (v as f64 - 240.0) / 518.8579);
                let m = &scene.cam_pose;
                let d: Vec<f64> = (0..3)
                    .map(|r| m[r][0] as f64 * x + m[r][1] as f64 * y + m[r][2] as f64)
                    .collect();
                for step in 0..600 {
                    let tt = step as f64 * 0.01;
                    let p = [cam[0] + tt * d[0], cam[1] + tt * d[1], cam[2] + tt * d[2]];
                    let a = ((p[0] - o[0] as f64) / 0.08).floor();
                    let c = ((p[1] - o[1] as f64) / 0.08).floor();
                    let b = ((p[2] - o[2] as f64) / 0.08).floor();
                    if a < 0.0 || b < 0.0 || c < 0.0 || a >= 60.0 || b >= 36.0 || c >= 60.0 {
                        continue;
                    }
                    let l = t.get(a as usize, b as usize, c as usize);
                    if l != 0 {
                        lab[v * 640 + u] = l;
                        break;
                    }
                }
            }
        }
        synthetic::render(&scene).to_png(&out.join(format!("{}_color.png", ds.scans[i].0)))?;
        let mut img = image::RgbImage::new(640, 480);
        for (px, &c) in img.pixels_mut().zip(&lab) {
            px.0 = if c == 255 {
                [255, 255, 255]
            } else {
                COLORS[c as usize]
            };
        }
        img.save(out.join(format!("{}_target.png", ds.scans[i].0)))?;
    }
    Ok(())
}
