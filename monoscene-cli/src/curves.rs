//! Training progress: a progress bar over steps, and after each validation `curves.png`
//! (loss terms and validation IoU / mIoU over steps) redrawn in the run folder.

use crate::common::Ui;
use crate::render::save_png;
use image::{Rgb, RgbImage};
use indicatif::ProgressBar;
use monoscene::fit::{Observer, RunState};
use monoscene::losses::{Scope, SscMetrics};
use monoscene::train::{StepLosses, Trainer};
use std::collections::BTreeMap;
use std::path::PathBuf;

/// Observer of a training run.
pub struct Curves {
    dir: PathBuf,
    bar: ProgressBar,
    losses: BTreeMap<String, Vec<(usize, f64)>>,
    val: Vec<(usize, f64, f64)>,
}

impl Curves {
    /// Observes a run writing into `dir`; `total` steps for the bar when known.
    pub fn new(dir: PathBuf, ui: &Ui, total: Option<usize>) -> Self {
        let bar = match total {
            Some(n) => ui.bar(n, "train"),
            None if ui.quiet => ProgressBar::hidden(),
            None => ProgressBar::new_spinner(),
        };
        Self {
            dir,
            bar,
            losses: BTreeMap::new(),
            val: Vec::new(),
        }
    }

    /// Ends the progress bar.
    pub fn finish(&self) {
        self.bar.finish_and_clear();
    }
}

impl Observer for Curves {
    fn step(&mut self, s: &RunState, lr: f64, l: &StepLosses) {
        self.bar.set_position(s.step as u64);
        let peak = monoscene::fit::peak_memory()
            .map(|b| format!(" peak {:.1} GiB", b as f64 / (1u64 << 30) as f64))
            .unwrap_or_default();
        self.bar.set_message(format!(
            "epoch {} step {} loss {:.4} lr {lr:.1e}{peak}",
            s.epoch, s.step, l.total
        ));
        self.bar.tick();
        self.losses
            .entry("total".into())
            .or_default()
            .push((s.step, l.total));
        for (k, v) in &l.terms {
            self.losses.entry(k.clone()).or_default().push((s.step, *v));
        }
    }

    fn validated(&mut self, s: &RunState, m: &SscMetrics, _t: &Trainer) {
        if let Some(st) = m.stats(Scope::Whole) {
            self.val.push((s.step, st.iou, st.miou));
        }
        let img = draw(&self.losses, &self.val);
        if let Err(e) = save_png(&img, &self.dir.join("curves.png")) {
            self.bar
                .println(format!("warning: cannot write curves.png: {e:#}"));
        }
    }
}

const PALETTE: [[u8; 3]; 8] = [
    [20, 20, 20],
    [214, 39, 40],
    [31, 119, 180],
    [44, 160, 44],
    [255, 127, 14],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
];

fn text(img: &mut RgbImage, x: i64, y: i64, s: &str, color: [u8; 3]) {
    use font8x8::UnicodeFonts;
    for (i, ch) in s.chars().enumerate() {
        let Some(glyph) = font8x8::BASIC_FONTS.get(ch) else {
            continue;
        };
        for (row, bits) in glyph.iter().enumerate() {
            for col in 0..8 {
                if bits >> col & 1 == 1 {
                    let (px, py) = (x + i as i64 * 8 + col, y + row as i64);
                    if px >= 0 && py >= 0 && (px as u32) < img.width() && (py as u32) < img.height()
                    {
                        img.put_pixel(px as u32, py as u32, Rgb(color));
                    }
                }
            }
        }
    }
}

fn line(img: &mut RgbImage, a: (f64, f64), b: (f64, f64), color: [u8; 3]) {
    let n = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).max(1);
    for k in 0..=n {
        let t = k as f64 / n as f64;
        let (x, y) = (a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1));
        if x >= 0.0 && y >= 0.0 && (x as u32) < img.width() && (y as u32) < img.height() {
            img.put_pixel(x as u32, y as u32, Rgb(color));
        }
    }
}

struct Panel {
    x0: f64,
    y0: f64,
    w: f64,
    h: f64,
    xmax: f64,
    ylo: f64,
    yhi: f64,
    log: bool,
}

impl Panel {
    fn map(&self, x: f64, y: f64) -> (f64, f64) {
        let f = |v: f64| if self.log { v.max(1e-8).log10() } else { v };
        let (lo, hi) = (f(self.ylo), f(self.yhi));
        let ty = if hi > lo {
            (f(y) - lo) / (hi - lo)
        } else {
            0.5
        };
        (
            self.x0 + x / self.xmax.max(1.0) * self.w,
            self.y0 + self.h - ty * self.h,
        )
    }

    fn frame(&self, img: &mut RgbImage, title: &str) {
        let g = [120, 120, 120];
        line(img, (self.x0, self.y0), (self.x0, self.y0 + self.h), g);
        line(
            img,
            (self.x0, self.y0 + self.h),
            (self.x0 + self.w, self.y0 + self.h),
            g,
        );
        text(img, self.x0 as i64, self.y0 as i64 - 14, title, [0, 0, 0]);
        for k in 0..=4 {
            let t = k as f64 / 4.0;
            let v = if self.log {
                10f64.powf(self.ylo.max(1e-8).log10() * (1.0 - t) + self.yhi.max(1e-8).log10() * t)
            } else {
                self.ylo + t * (self.yhi - self.ylo)
            };
            let (_, y) = self.map(0.0, v);
            line(img, (self.x0 - 4.0, y), (self.x0, y), g);
            text(
                img,
                self.x0 as i64 - 64,
                y as i64 - 4,
                &format!("{v:>7.3}"),
                [60, 60, 60],
            );
            let sx = self.xmax * t;
            let (x, _) = self.map(sx, self.ylo);
            line(img, (x, self.y0 + self.h), (x, self.y0 + self.h + 4.0), g);
            text(
                img,
                x as i64 - 12,
                (self.y0 + self.h + 8.0) as i64,
                &format!("{sx:.0}"),
                [60, 60, 60],
            );
        }
    }
}

/// Draws the loss terms (log scale) and the validation IoU / mIoU over steps.
pub fn draw(losses: &BTreeMap<String, Vec<(usize, f64)>>, val: &[(usize, f64, f64)]) -> RgbImage {
    let mut img = RgbImage::from_pixel(900, 640, Rgb([255, 255, 255]));
    let xmax = losses
        .values()
        .flat_map(|v| v.iter().map(|p| p.0))
        .chain(val.iter().map(|v| v.0))
        .max()
        .unwrap_or(1) as f64;
    let all: Vec<f64> = losses
        .values()
        .flat_map(|v| v.iter().map(|p| p.1))
        .filter(|v| *v > 0.0)
        .collect();
    let (lo, hi) = all
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), v| (a.min(*v), b.max(*v)));
    let top = Panel {
        x0: 80.0,
        y0: 30.0,
        w: 640.0,
        h: 330.0,
        xmax,
        ylo: if lo < hi { lo } else { 1e-3 },
        yhi: if lo < hi { hi } else { 1.0 },
        log: true,
    };
    top.frame(&mut img, "training losses (log scale) vs step");
    let names: Vec<&String> = std::iter::once("total")
        .filter_map(|n| losses.get_key_value(n).map(|(k, _)| k))
        .chain(losses.keys().filter(|k| k.as_str() != "total"))
        .collect();
    for (i, name) in names.iter().enumerate() {
        let color = PALETTE[i % PALETTE.len()];
        let pts = &losses[*name];
        // Light smoothing so that the trend reads through per-step noise.
        let mut ema = None;
        let smooth: Vec<(usize, f64)> = pts
            .iter()
            .map(|&(s, v)| {
                let e = match ema {
                    None => v,
                    Some(e) => 0.9 * e + 0.1 * v,
                };
                ema = Some(e);
                (s, e)
            })
            .collect();
        for w in smooth.windows(2) {
            line(
                &mut img,
                top.map(w[0].0 as f64, w[0].1),
                top.map(w[1].0 as f64, w[1].1),
                color,
            );
        }
        text(&mut img, 740, 40 + 14 * i as i64, name, color);
    }
    let bottom = Panel {
        x0: 80.0,
        y0: 420.0,
        w: 640.0,
        h: 170.0,
        xmax,
        ylo: 0.0,
        yhi: val.iter().map(|v| v.1.max(v.2)).fold(0.1, f64::max),
        log: false,
    };
    bottom.frame(&mut img, "validation IoU / mIoU vs step");
    for (k, (label, color)) in [("IoU", PALETTE[2]), ("mIoU", PALETTE[1])]
        .iter()
        .enumerate()
    {
        let pick = |v: &(usize, f64, f64)| if k == 0 { v.1 } else { v.2 };
        for w in val.windows(2) {
            line(
                &mut img,
                bottom.map(w[0].0 as f64, pick(&w[0])),
                bottom.map(w[1].0 as f64, pick(&w[1])),
                *color,
            );
        }
        for v in val {
            let (x, y) = bottom.map(v.0 as f64, pick(v));
            for d in -2i64..=2 {
                line(
                    &mut img,
                    (x + d as f64, y - 2.0),
                    (x + d as f64, y + 2.0),
                    *color,
                );
            }
        }
        text(&mut img, 740, 430 + 14 * k as i64, label, *color);
    }
    img
}
