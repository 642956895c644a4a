//! `STEM.html`: an interactive 3D view of voxel grids in one self-contained file.
//!
//! The page (`viewer.html`, our own WebGL2 viewer) needs nothing but a browser: the grids are
//! embedded run-length coded and base64'd, the input image as a JPEG data URL, and its
//! content security policy forbids every load from outside the file. Several grids (a
//! prediction and its ground truth) are shown side by side under one camera.

use super::{bail, Result, ViewError, VoxelScene};
use base64::Engine;
use serde_json::{json, Value};

const TEMPLATE: &str = include_str!("viewer.html");

/// Longest side of the embedded input image (the page shows it in a 310-pixel column).
const IMAGE_SIDE: u32 = 640;

/// One grid of the page and the name over it.
pub struct Panel<'a> {
    /// Shown over the panel and at the head of its legend column.
    pub name: &'a str,
    /// The grid, placed in the world, with its colours, FOV mask and camera.
    pub scene: &'a VoxelScene<'a>,
}

/// Runs of equal bytes: each run is its value then its length in LEB128.
pub fn rle(values: impl IntoIterator<Item = u8>) -> Vec<u8> {
    let mut out = Vec::new();
    let mut push = |v: u8, mut n: u64| {
        out.push(v);
        loop {
            let b = (n & 127) as u8;
            n >>= 7;
            if n == 0 {
                out.push(b);
                break;
            }
            out.push(b | 128);
        }
    };
    let mut run: Option<(u8, u64)> = None;
    for v in values {
        run = match run {
            Some((u, n)) if u == v => Some((u, n + 1)),
            Some((u, n)) => {
                push(u, n);
                Some((v, 1))
            }
            None => Some((v, 1)),
        };
    }
    if let Some((u, n)) = run {
        push(u, n);
    }
    out
}

fn b64(bytes: &[u8]) -> String {
    base64::engine::general_purpose::STANDARD.encode(bytes)
}

/// Voxels per class id (ids beyond `classes` are not counted).
pub fn class_counts(labels: &[u8], classes: usize) -> Vec<usize> {
    let mut counts = vec![0usize; classes];
    for &l in labels {
        if let Some(c) = counts.get_mut(l as usize) {
            *c += 1;
        }
    }
    counts
}

fn panel_json(p: &Panel, classes: usize) -> Result<Value> {
    let s = p.scene;
    let n: usize = s.dims.iter().product();
    if s.labels.len() != n || s.fov.is_some_and(|f| f.len() != n) {
        bail!(
            "viewer: the grid of {:?} has {} labels",
            s.dims,
            s.labels.len()
        );
    }
    Ok(json!({
        "name": p.name,
        "dims": s.dims,
        "axes": s.axes,
        "origin": s.origin,
        "voxel": s.voxel_size,
        "labels": b64(&rle(s.labels.iter().copied())),
        "fov": s.fov.map(|f| b64(&rle(f.iter().map(|&v| v as u8)))),
        "counts": class_counts(s.labels, classes),
        "frustum": s.frustum.map(|f| json!({"center": f.center, "corners": f.corners})),
    }))
}

/// The input image as a JPEG data URL, at most [`IMAGE_SIDE`] pixels a side.
fn image_url(image: &image::RgbImage) -> Result<String> {
    let (w, h) = image.dimensions();
    let f = (IMAGE_SIDE as f64 / w.max(h).max(1) as f64).min(1.0);
    let small = if f < 1.0 {
        let (nw, nh) = (
            ((w as f64 * f).round() as u32).max(1),
            ((h as f64 * f).round() as u32).max(1),
        );
        image::imageops::resize(image, nw, nh, image::imageops::FilterType::Triangle)
    } else {
        image.clone()
    };
    let mut jpeg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 85)
        .encode_image(&small)
        .map_err(|e| ViewError::Encode("the input image as JPEG", e))?;
    Ok(format!("data:image/jpeg;base64,{}", b64(&jpeg)))
}

/// HTML-escapes text for an element's content.
fn escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

/// The page: `title`, the class `names` (colours from the panels' scenes), the panels side by
/// side, and the input image beside them.
pub fn page(
    title: &str,
    names: &[String],
    panels: &[Panel],
    image: Option<&image::RgbImage>,
) -> Result<String> {
    let Some(first) = panels.first() else {
        bail!("viewer: no grid to show");
    };
    let colors = first.scene.colors;
    if colors.len() < names.len() {
        bail!(
            "viewer: {} colours for {} classes",
            colors.len(),
            names.len()
        );
    }
    let classes: Vec<Value> = names
        .iter()
        .zip(colors)
        .map(|(n, c)| json!({"name": n, "color": c}))
        .collect();
    let scenes = panels
        .iter()
        .map(|p| panel_json(p, names.len()))
        .collect::<Result<Vec<_>>>()?;
    let data = json!({
        "title": title,
        "classes": classes,
        "hidden": first.scene.hidden,
        "up": first.scene.up,
        "scenes": scenes,
        "image": image.map(image_url).transpose()?,
    });
    // `<` occurs in JSON only inside strings, where `\u003c` means the same: no text from a
    // file name can close the script element.
    let data = serde_json::to_string(&data)?.replace('<', "\\u003c");
    // One pass over the template: a placeholder's name inside the title is only text.
    let (head, rest) = TEMPLATE
        .split_once("__TITLE__")
        .ok_or_else(|| ViewError::Invalid("viewer: the page template has no title".into()))?;
    let (middle, tail) = rest
        .split_once("__DATA__")
        .ok_or_else(|| ViewError::Invalid("viewer: the page template has no data".into()))?;
    Ok([head, &escape(title), middle, &data, tail].concat())
}

/// The network's input image back in bytes, from the sample's normalized `(3, H, W)` floats.
pub fn input_image(sample: &monoscene_data::Sample) -> Option<image::RgbImage> {
    use monoscene_data::image::{IMAGENET_MEAN, IMAGENET_STD};
    let (w, h) = (sample.img_w, sample.img_h);
    let n = w.checked_mul(h)?;
    if sample.image.len() != 3 * n {
        return None;
    }
    let mut img = image::RgbImage::new(w as u32, h as u32);
    for (i, p) in img.pixels_mut().enumerate() {
        for c in 0..3 {
            let v = (sample.image[c * n + i] * IMAGENET_STD[c] + IMAGENET_MEAN[c]) * 255.0;
            p.0[c] = v.round().clamp(0.0, 255.0) as u8;
        }
    }
    Some(img)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The page's decoder, in Rust: (value, LEB128 run) pairs.
    fn unrle(b: &[u8]) -> Vec<u8> {
        let mut out = Vec::new();
        let mut i = 0;
        while i < b.len() {
            let v = b[i];
            i += 1;
            let (mut n, mut shift) = (0u64, 0);
            loop {
                let c = b[i];
                i += 1;
                n |= ((c & 127) as u64) << shift;
                shift += 7;
                if c & 128 == 0 {
                    break;
                }
            }
            out.extend(std::iter::repeat_n(v, n as usize));
        }
        out
    }

    #[test]
    fn run_length_code_round_trips() {
        let mut v = vec![0u8; 300];
        v.extend([3, 3, 7]);
        v.extend(vec![255u8; 20000]);
        let code = rle(v.iter().copied());
        assert_eq!(unrle(&code), v);
        // 300 = 0b10_0101100: two bytes of run.
        assert_eq!(&code[..3], &[0, 0b1010_1100, 0b10]);
        assert!(rle([]).is_empty());
    }

    /// A 2x2x2 scene of `labels`.
    fn cube<'a>(labels: &'a [u8], colors: &'a [[u8; 3]]) -> VoxelScene<'a> {
        VoxelScene {
            labels,
            dims: [2, 2, 2],
            axes: [0, 1, 2],
            origin: [0.0; 3],
            voxel_size: 0.1,
            up: [0.0, 0.0, 1.0],
            colors,
            fov: None,
            frustum: None,
            hidden: &[],
        }
    }

    #[test]
    fn a_page_holds_its_data_and_no_address() {
        let labels = vec![0u8, 1, 1, 2, 0, 0, 2, 1];
        let colors = [[0, 0, 0], [200, 10, 10], [10, 200, 10]];
        let scene = cube(&labels, &colors);
        let names: Vec<String> = ["empty", "a", "b"].map(String::from).into();
        let html = page(
            "x</script><b>",
            &names,
            &[Panel {
                name: "prediction",
                scene: &scene,
            }],
            Some(&image::RgbImage::new(800, 400)),
        )
        .unwrap();
        assert!(!html.contains("__DATA__") && !html.contains("__TITLE__"));
        assert!(
            !html.contains("x</script>"),
            "the title cannot end the script"
        );
        assert!(html.contains("<title>x&lt;/script&gt;&lt;b&gt;</title>"));
        assert!(!html.contains("http://") && !html.contains("https://"));
        assert!(html.contains("data:image/jpeg;base64,"));
        let start = html.find("id=\"data\">").unwrap() + 10;
        let end = start + html[start..].find("</script>").unwrap();
        let data: Value = serde_json::from_str(&html[start..end]).unwrap();
        assert_eq!(data["scenes"][0]["counts"], json!([3, 3, 2]));
        let code = base64::engine::general_purpose::STANDARD
            .decode(data["scenes"][0]["labels"].as_str().unwrap())
            .unwrap();
        assert_eq!(unrle(&code), labels);
        assert_eq!(data["classes"][1]["color"], json!([200, 10, 10]));
    }

    #[test]
    fn a_title_naming_the_placeholders_is_only_text() {
        let labels = vec![1u8; 8];
        let colors = [[0, 0, 0], [200, 10, 10]];
        let scene = cube(&labels, &colors);
        let names: Vec<String> = ["empty", "a"].map(String::from).into();
        let title = "room__DATA__x__TITLE__";
        let panel = Panel {
            name: "prediction",
            scene: &scene,
        };
        let html = page(title, &names, &[panel], None).unwrap();
        assert!(html.contains(&format!("<title>{title}</title>")));
        let start = html.find("id=\"data\">").unwrap() + 10;
        let end = start + html[start..].find("</script>").unwrap();
        let data: Value = serde_json::from_str(&html[start..end]).unwrap();
        assert_eq!(data["title"], json!(title));
        assert_eq!(data["scenes"][0]["counts"], json!([0, 8]));
    }
}
