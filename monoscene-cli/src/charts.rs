//! The charts people read: the training curves (`curves.png`) and the per-class IoU bars of
//! `eval --json`, drawn with plotters in an embedded font (no system fonts needed).
//!
//! Each chart is drawn on any plotters backend (`draw_*`), so the tests can record what is
//! drawn; `*_png` draws it into a bitmap.

use anyhow::{anyhow, Result};
use image::RgbImage;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use std::collections::BTreeMap;

/// The font family the charts name; [`font`] registers it.
const FONT: &str = "sans-serif";

/// Line colours of the loss terms (the first, the total, in black).
pub const PALETTE: [RGBColor; 8] = [
    RGBColor(20, 20, 20),
    RGBColor(214, 39, 40),
    RGBColor(31, 119, 180),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
];

/// Registers the embedded font (egui's Ubuntu Light) once per process.
fn font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        // The font is a constant of a crate; it parses, and a failure would leave the charts
        // without text, not fail them.
        let _ = plotters::style::register_font(
            FONT,
            FontStyle::Normal,
            epaint_default_fonts::UBUNTU_LIGHT,
        );
    });
}

/// A result of plotters as one of ours.
type Drawn<DB> = Result<(), DrawingAreaErrorKind<<DB as DrawingBackend>::ErrorType>>;

/// Draws into an RGB bitmap of `width` x `height`.
fn bitmap(
    width: u32,
    height: u32,
    draw: impl for<'b> FnOnce(&DrawingArea<BitMapBackend<'b>, Shift>) -> Drawn<BitMapBackend<'b>>,
) -> Result<RgbImage> {
    font();
    let mut buf = vec![255u8; width as usize * height as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (width, height)).into_drawing_area();
        draw(&root).map_err(|e| anyhow!("drawing a chart: {e}"))?;
        root.present()
            .map_err(|e| anyhow!("drawing a chart: {e}"))?;
    }
    RgbImage::from_raw(width, height, buf).ok_or_else(|| anyhow!("drawing a chart: buffer size"))
}

/// A tick value with three significant digits and no trailing zeros (0.0123, 1.5, 20).
fn significant(v: f64) -> String {
    if v == 0.0 || !v.is_finite() {
        return format!("{v}");
    }
    let digits = (2 - v.abs().log10().floor() as i32).max(0) as usize;
    let s = format!("{v:.digits$}");
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    }
}

/// How many step ticks an axis up to `xmax` gets: one a step for short runs, else ten.
fn step_labels(xmax: f64) -> usize {
    (xmax.floor() as usize + 1).clamp(2, 10)
}

/// A step tick's label: steps are whole numbers, so a tick between two is left blank.
fn step_label(v: &f64) -> String {
    if (v - v.round()).abs() < 1e-6 {
        format!("{v:.0}")
    } else {
        String::new()
    }
}

/// An exponential moving average (0.9), so that a trend reads through per-step noise.
fn smoothed(points: &[(usize, f64)]) -> Vec<(f64, f64)> {
    let mut ema: Option<f64> = None;
    points
        .iter()
        .filter(|(_, v)| v.is_finite() && *v > 0.0)
        .map(|&(s, v)| {
            let e = ema.map_or(v, |e| 0.9 * e + 0.1 * v);
            ema = Some(e);
            (s as f64, e)
        })
        .collect()
}

/// The loss terms (`total` first) over steps on a log scale, above the validation IoU and
/// mIoU (in %) over steps.
pub fn draw_curves<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    losses: &BTreeMap<String, Vec<(usize, f64)>>,
    val: &[(usize, f64, f64)],
) -> Drawn<DB> {
    root.fill(&WHITE)?;
    let (_, h) = root.dim_in_pixel();
    let (top, bottom) = root.split_vertically((h as f64 * 0.6) as i32);
    let xmax = losses
        .values()
        .flat_map(|v| v.iter().map(|p| p.0))
        .chain(val.iter().map(|v| v.0))
        .max()
        .unwrap_or(1)
        .max(1) as f64;
    let names: Vec<&String> = losses
        .keys()
        .filter(|k| k.as_str() == "total")
        .chain(losses.keys().filter(|k| k.as_str() != "total"))
        .collect();
    let series: Vec<Vec<(f64, f64)>> = names.iter().map(|n| smoothed(&losses[*n])).collect();
    let (lo, hi) = series
        .iter()
        .flatten()
        .fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.1), b.max(p.1)));
    let (lo, hi) = if lo <= hi {
        (lo / 1.5, hi * 1.5)
    } else {
        (1e-3, 1.0)
    };
    let mut chart = ChartBuilder::on(&top)
        .caption("training losses", (FONT, 24))
        .margin(16)
        .x_label_area_size(44)
        .y_label_area_size(80)
        .build_cartesian_2d(0f64..xmax, (lo..hi).log_scale())?;
    chart
        .configure_mesh()
        .x_desc("step")
        .y_desc("loss (log scale)")
        .label_style((FONT, 16))
        .axis_desc_style((FONT, 18))
        .y_label_formatter(&|v| significant(*v))
        .x_labels(step_labels(xmax))
        .x_label_formatter(&step_label)
        .light_line_style(TRANSPARENT)
        .draw()?;
    for (i, (name, points)) in names.iter().zip(series).enumerate() {
        let color = PALETTE[i % PALETTE.len()];
        // A single step draws no line: its point is marked.
        if points.len() == 1 {
            chart.draw_series(points.iter().map(|&p| Circle::new(p, 4, color.filled())))?;
        }
        chart
            .draw_series(LineSeries::new(points, color.stroke_width(2)))?
            .label(name.as_str())
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 24, y)], color.stroke_width(3)));
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .label_font((FONT, 16))
        .background_style(WHITE.mix(0.85))
        .border_style(RGBColor(160, 160, 160))
        .draw()?;

    let top_pct = val
        .iter()
        .map(|v| v.1.max(v.2) * 100.0)
        .fold(10.0, f64::max);
    let ymax = (top_pct * 1.15 / 10.0).ceil() * 10.0;
    let caption = if val.is_empty() {
        "validation (none yet)"
    } else {
        "validation"
    };
    let mut chart = ChartBuilder::on(&bottom)
        .caption(caption, (FONT, 24))
        .margin(16)
        .x_label_area_size(44)
        .y_label_area_size(80)
        .build_cartesian_2d(0f64..xmax, 0f64..ymax.min(100.0))?;
    chart
        .configure_mesh()
        .x_desc("step")
        .y_desc("%")
        .label_style((FONT, 16))
        .axis_desc_style((FONT, 18))
        .x_labels(step_labels(xmax))
        .x_label_formatter(&step_label)
        .y_label_formatter(&|v| format!("{v:.0}"))
        .light_line_style(TRANSPARENT)
        .draw()?;
    for (k, (label, color)) in [("IoU", PALETTE[2]), ("mIoU", PALETTE[1])]
        .into_iter()
        .enumerate()
    {
        let points: Vec<(f64, f64)> = val
            .iter()
            .map(|v| (v.0 as f64, 100.0 * if k == 0 { v.1 } else { v.2 }))
            .collect();
        chart
            .draw_series(LineSeries::new(points.clone(), color.stroke_width(2)))?
            .label(label)
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 24, y)], color.stroke_width(3)));
        chart.draw_series(
            points
                .into_iter()
                .map(|p| Circle::new(p, 4, color.filled())),
        )?;
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .label_font((FONT, 16))
        .background_style(WHITE.mix(0.85))
        .border_style(RGBColor(160, 160, 160))
        .draw()?;
    Ok(())
}

/// `curves.png`: [`draw_curves`] at 1000 x 760.
pub fn curves_png(
    losses: &BTreeMap<String, Vec<(usize, f64)>>,
    val: &[(usize, f64, f64)],
) -> Result<RgbImage> {
    bitmap(1000, 760, |root| draw_curves(root, losses, val))
}

/// Horizontal bars of the IoU (in %) of each class but empty (id 0), in the class colours,
/// each with its value; the title carries the mean.
pub fn draw_class_iou<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    title: &str,
    names: &[String],
    iou: &[f64],
    colors: &[[u8; 3]],
) -> Drawn<DB> {
    root.fill(&WHITE)?;
    let bars: Vec<(&str, f64, RGBColor)> = names
        .iter()
        .zip(iou)
        .enumerate()
        .skip(1)
        .map(|(i, (n, v))| {
            let c = colors.get(i).copied().unwrap_or([128, 128, 128]);
            (n.as_str(), 100.0 * v, RGBColor(c[0], c[1], c[2]))
        })
        .collect();
    let n = bars.len().max(1) as i32;
    let mut chart = ChartBuilder::on(root)
        .caption(title, (FONT, 24))
        .margin(16)
        .x_label_area_size(44)
        .y_label_area_size(140)
        .build_cartesian_2d(0f64..100f64, (0..n - 1).into_segmented())?;
    chart
        .configure_mesh()
        .disable_y_mesh()
        .x_desc("IoU (%)")
        .x_label_formatter(&|v| format!("{v:.0}"))
        .label_style((FONT, 16))
        .axis_desc_style((FONT, 18))
        .y_labels(n as usize)
        .y_label_formatter(&|v| match v {
            // The first bar at the top.
            SegmentValue::CenterOf(i) => bars
                .get((n - 1 - *i) as usize)
                .map(|b| b.0.to_string())
                .unwrap_or_default(),
            _ => String::new(),
        })
        .light_line_style(TRANSPARENT)
        .draw()?;
    for (k, (_, v, color)) in bars.iter().enumerate() {
        let row = n - 1 - k as i32;
        let mut bar = Rectangle::new(
            [
                (0.0, SegmentValue::Exact(row)),
                (*v, SegmentValue::Exact(row + 1)),
            ],
            color.filled(),
        );
        bar.set_margin(3, 3, 0, 0);
        chart.draw_series([bar])?;
        chart.draw_series([Text::new(
            format!("{v:.1}"),
            (v + 1.0, SegmentValue::CenterOf(row)),
            TextStyle::from((FONT, 15).into_font()).pos(Pos::new(HPos::Left, VPos::Center)),
        )])?;
    }
    Ok(())
}

/// Height of the strip [`titled`] adds above an image.
const TITLE_STRIP: u32 = 40;

/// `img` below a strip holding `title` (the renderings side by side say which is which).
pub fn titled(img: &RgbImage, title: &str) -> Result<RgbImage> {
    let strip = bitmap(img.width(), TITLE_STRIP, |root| {
        root.draw(&Text::new(
            title.to_string(),
            (img.width() as i32 / 2, TITLE_STRIP as i32 / 2),
            TextStyle::from((FONT, 24).into_font()).pos(Pos::new(HPos::Center, VPos::Center)),
        ))
    })?;
    let mut out = RgbImage::from_pixel(
        img.width(),
        img.height() + TITLE_STRIP,
        image::Rgb([255; 3]),
    );
    image::imageops::overlay(&mut out, &strip, 0, 0);
    image::imageops::overlay(&mut out, img, 0, i64::from(TITLE_STRIP));
    Ok(out)
}

/// The per-class IoU chart as a bitmap: [`draw_class_iou`], 900 wide, 34 pixels a class.
pub fn class_iou_png(
    title: &str,
    names: &[String],
    iou: &[f64],
    colors: &[[u8; 3]],
) -> Result<RgbImage> {
    let h = 140 + 34 * names.len().saturating_sub(1) as u32;
    bitmap(900, h, |root| {
        draw_class_iou(root, title, names, iou, colors)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use plotters_backend::{
        BackendColor, BackendCoord, BackendStyle, BackendTextStyle, DrawingErrorKind,
    };
    use std::cell::RefCell;
    use std::rc::Rc;

    /// What a [`Recorder`] saw: texts, paths (with their colours) and filled rectangles.
    #[derive(Default)]
    struct Records {
        texts: Vec<String>,
        paths: Vec<((u8, u8, u8), Vec<BackendCoord>)>,
        bars: Vec<((u8, u8, u8), BackendCoord, BackendCoord)>,
        circles: usize,
    }

    /// A backend that records what is drawn (the drawing area owns its backend, so the
    /// records are shared).
    #[derive(Default)]
    struct Recorder(Rc<RefCell<Records>>);

    type Failed = DrawingErrorKind<std::io::Error>;

    impl DrawingBackend for Recorder {
        type ErrorType = std::io::Error;
        fn get_size(&self) -> (u32, u32) {
            (1000, 760)
        }
        fn ensure_prepared(&mut self) -> Result<(), Failed> {
            Ok(())
        }
        fn present(&mut self) -> Result<(), Failed> {
            Ok(())
        }
        fn draw_pixel(&mut self, _: BackendCoord, _: BackendColor) -> Result<(), Failed> {
            Ok(())
        }
        fn draw_path<S: BackendStyle, I: IntoIterator<Item = BackendCoord>>(
            &mut self,
            path: I,
            style: &S,
        ) -> Result<(), Failed> {
            let path = path.into_iter().collect();
            self.0.borrow_mut().paths.push((style.color().rgb, path));
            Ok(())
        }
        fn draw_rect<S: BackendStyle>(
            &mut self,
            a: BackendCoord,
            b: BackendCoord,
            style: &S,
            fill: bool,
        ) -> Result<(), Failed> {
            if fill {
                self.0.borrow_mut().bars.push((style.color().rgb, a, b));
            }
            Ok(())
        }
        fn draw_circle<S: BackendStyle>(
            &mut self,
            _: BackendCoord,
            _: u32,
            _: &S,
            _: bool,
        ) -> Result<(), Failed> {
            self.0.borrow_mut().circles += 1;
            Ok(())
        }
        fn draw_text<T: BackendTextStyle>(
            &mut self,
            text: &str,
            _: &T,
            _: BackendCoord,
        ) -> Result<(), Failed> {
            self.0.borrow_mut().texts.push(text.to_string());
            Ok(())
        }
    }

    /// A recording drawing area and its records.
    fn recorder() -> (DrawingArea<Recorder, Shift>, Rc<RefCell<Records>>) {
        let rec = Recorder::default();
        let seen = rec.0.clone();
        (rec.into_drawing_area(), seen)
    }

    #[test]
    fn ticks_read_short() {
        assert_eq!(significant(20.0), "20");
        assert_eq!(significant(0.0123456), "0.0123");
        assert_eq!(significant(1.5), "1.5");
        assert_eq!(significant(300.0), "300");
    }

    fn rgb(c: RGBColor) -> (u8, u8, u8) {
        (c.0, c.1, c.2)
    }

    #[test]
    fn the_curves_have_axes_titles_and_one_line_per_loss() {
        font();
        let mut losses = BTreeMap::new();
        for (k, name) in ["total", "ce_ssc", "fp_loss", "relation"]
            .iter()
            .enumerate()
        {
            let pts: Vec<(usize, f64)> = (1..=50).map(|s| (s, (k + 1) as f64 / s as f64)).collect();
            losses.insert(name.to_string(), pts);
        }
        let val = [(25, 0.2, 0.05), (50, 0.3, 0.1)];
        let (area, rec) = recorder();
        draw_curves(&area, &losses, &val).unwrap();
        let rec = rec.borrow();
        let t = &rec.texts;
        for want in [
            "training losses",
            "validation",
            "step",
            "loss (log scale)",
            "%",
            "total",
            "ce_ssc",
            "fp_loss",
            "relation",
            "IoU",
            "mIoU",
        ] {
            assert!(t.iter().any(|s| s == want), "{want:?} in {t:?}");
        }
        // Numbered ticks on the step axis.
        assert!(
            t.iter().any(|s| s == "50") && t.iter().any(|s| s == "0"),
            "{t:?}"
        );
        // One line of 50 points per loss, in its colour (total first, in black), and the
        // IoU and mIoU lines.
        let total = rgb(PALETTE[0]);
        for (i, c) in PALETTE[..4].iter().enumerate() {
            let lines: Vec<_> = rec
                .paths
                .iter()
                .filter(|(col, p)| *col == rgb(*c) && p.len() >= 50)
                .collect();
            assert_eq!(lines.len(), 1, "loss {i}");
        }
        // The total (1/s) falls from left to right.
        let line = &rec
            .paths
            .iter()
            .find(|(c, p)| *c == total && p.len() >= 50)
            .unwrap()
            .1;
        assert!(line[0].0 < line[49].0 && line[0].1 < line[49].1);
        assert!(rec
            .paths
            .iter()
            .any(|(c, p)| *c == rgb(PALETTE[2]) && p.len() == 2));
    }

    #[test]
    fn a_short_run_has_whole_step_ticks_and_its_one_step_marked() {
        font();
        let mut losses = BTreeMap::new();
        losses.insert("total".to_string(), vec![(1, 2.0), (2, 1.5)]);
        let (area, rec) = recorder();
        draw_curves(&area, &losses, &[]).unwrap();
        let rec = rec.borrow();
        // The step ticks, drawn after the axis title: each whole step once (not "0 0 0 1 1").
        let t = &rec.texts;
        let at = t.iter().position(|s| s == "step").unwrap();
        let ticks: Vec<&str> = t[at + 1..]
            .iter()
            .take_while(|s| s.parse::<f64>().is_ok())
            .map(String::as_str)
            .collect();
        assert_eq!(ticks, ["0", "1", "2"], "{t:?}");
        // One step: no line, a marked point.
        let mut one = BTreeMap::new();
        one.insert("total".to_string(), vec![(1, 2.0)]);
        let (area, rec) = recorder();
        draw_curves(&area, &one, &[]).unwrap();
        assert_eq!(rec.borrow().circles, 1);
    }

    #[test]
    fn a_title_is_drawn_above_the_image() {
        let img = RgbImage::from_pixel(300, 100, image::Rgb([0, 0, 255]));
        let out = titled(&img, "prediction").unwrap();
        assert_eq!(out.dimensions(), (300, 100 + TITLE_STRIP));
        // The image below, untouched; dark text in the strip above.
        assert!((0..100).all(|y| out.get_pixel(150, y + TITLE_STRIP).0 == [0, 0, 255]));
        let dark = (0..TITLE_STRIP)
            .flat_map(|y| (0..300).map(move |x| (x, y)))
            .filter(|&(x, y)| out.get_pixel(x, y).0[0] < 128)
            .count();
        assert!(dark > 50, "{dark} dark pixels in the title strip");
    }

    #[test]
    fn the_class_chart_has_one_bar_per_class_in_its_colour() {
        font();
        let names: Vec<String> = ["empty", "ceiling", "floor", "wall"]
            .map(String::from)
            .into();
        let colors = [[0, 0, 0], [200, 0, 0], [0, 200, 0], [0, 0, 200]];
        let (area, rec) = recorder();
        draw_class_iou(
            &area,
            "per-class IoU",
            &names,
            &[0.9, 0.1, 0.5, 0.25],
            &colors,
        )
        .unwrap();
        let rec = rec.borrow();
        for want in [
            "per-class IoU",
            "IoU (%)",
            "ceiling",
            "floor",
            "wall",
            "10.0",
            "50.0",
            "25.0",
        ] {
            assert!(
                rec.texts.iter().any(|s| s == want),
                "{want:?} in {:?}",
                rec.texts
            );
        }
        assert!(!rec.texts.iter().any(|s| s == "empty"));
        let width = |c: (u8, u8, u8)| -> i32 {
            rec.bars
                .iter()
                .filter(|b| b.0 == c)
                .map(|b| (b.2 .0 - b.1 .0).abs())
                .sum()
        };
        let (ceiling, floor, wall) = (width((200, 0, 0)), width((0, 200, 0)), width((0, 0, 200)));
        assert!(ceiling > 0 && floor > 4 * ceiling && (2 * wall - floor).abs() <= 2);
        // A real bitmap comes out too.
        let png = class_iou_png("t", &names, &[0.9, 0.1, 0.5, 0.25], &colors).unwrap();
        assert_eq!(png.width(), 900);
        assert!(png.pixels().any(|p| p.0 == [0, 200, 0]));
    }
}
