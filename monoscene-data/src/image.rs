//! Images: decoding (PNG / JPEG), size checks, crop, horizontal flip, colour jitter and the
//! ImageNet normalization the backbone expects.

use crate::error::{DataError, Result};
use crate::rng::Rng;
use image::ImageEncoder;
use std::path::Path;

/// ImageNet channel means (RGB) used by the reference's `transforms.Normalize`.
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet channel standard deviations (RGB).
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// The longest image side [`RgbImage::decode`] accepts (the datasets' images are at most
/// 1241 pixels wide; a phone's 48-megapixel photo is 8000).
pub const MAX_IMAGE_SIDE: u32 = 16384;
/// The most pixels [`RgbImage::decode`] accepts (8192 x 8192): the decoded RGB takes 192 MiB.
pub const MAX_IMAGE_PIXELS: u64 = 1 << 26;

/// The sizes a dataset's camera takes, in pixels (width, height).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SizeRule {
    /// Exactly this size (a NYUv2 scan's 640x480, KITTI-360's 1408x376).
    Exact(usize, usize),
    /// At least this size (SemanticKITTI's images, cropped to 1220x370).
    AtLeast(usize, usize),
}

impl SizeRule {
    /// A [`DataError::ImageSize`] naming `path` when a `width x height` image breaks the rule.
    pub fn check(self, path: &Path, width: usize, height: usize) -> Result<()> {
        let expected = match self {
            SizeRule::Exact(w, h) if (width, height) != (w, h) => format!("{w}x{h}"),
            SizeRule::AtLeast(w, h) if width < w || height < h => format!("at least {w}x{h}"),
            _ => return Ok(()),
        };
        Err(DataError::ImageSize {
            path: path.to_path_buf(),
            width: width.min(u32::MAX as usize) as u32,
            height: height.min(u32::MAX as usize) as u32,
            expected,
        })
    }
}

/// An 8-bit RGB image, rows top to bottom, pixels interleaved `R, G, B`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RgbImage {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// `height * width * 3` bytes.
    pub data: Vec<u8>,
}

/// Whether the JPEG `bytes` reach their end-of-image marker (FF D9), walked from the start
/// marker segment by segment (an embedded thumbnail lies inside its segment), each scan's
/// entropy-coded data to the next marker (an FF there is followed by 00, fill or a restart
/// marker). What follows the marker is not the image's: phones append a motion photo's video.
/// A layout that is not a JPEG's is left to the decoder to refuse.
fn jpeg_complete(bytes: &[u8]) -> bool {
    let mut i = 2; // past the start marker
    loop {
        if bytes.get(i) != Some(&0xFF) {
            // Past the end: cut short. Else not a JPEG's layout, for the decoder to refuse.
            return i < bytes.len();
        }
        while bytes.get(i) == Some(&0xFF) {
            i += 1; // fill bytes before a marker
        }
        let Some(&marker) = bytes.get(i) else {
            return false;
        };
        i += 1;
        match marker {
            0xD9 => return true,
            0x01 | 0xD0..=0xD7 => continue, // markers without a segment
            0x00 | 0xD8 => return true,     // not a JPEG's layout: the decoder's to refuse
            _ => {}
        }
        let Some(len) = bytes
            .get(i..i + 2)
            .map(|b| usize::from(b[0]) << 8 | usize::from(b[1]))
        else {
            return false;
        };
        if len < 2 {
            return true; // a length shorter than its own two bytes: the decoder's to refuse
        }
        i += len;
        if i > bytes.len() {
            return false;
        }
        if marker == 0xDA {
            // The scan's data runs to the next FF that a 00 or restart marker does not follow.
            loop {
                let Some(at) = bytes[i..].iter().position(|&b| b == 0xFF) else {
                    return false;
                };
                let mut j = i + at;
                while bytes.get(j + 1) == Some(&0xFF) {
                    j += 1;
                }
                match bytes.get(j + 1) {
                    None => return false,
                    Some(0x00 | 0xD0..=0xD7) => i = j + 2,
                    Some(_) => {
                        i = j;
                        break;
                    }
                }
            }
        }
    }
}

impl RgbImage {
    /// Wraps interleaved RGB bytes; fails when the length is not `width * height * 3`.
    pub fn from_raw(width: usize, height: usize, data: Vec<u8>) -> Result<Self> {
        if data.len() != width * height * 3 {
            return Err(DataError::Invalid(format!(
                "RGB image {width}x{height} needs {} bytes, got {}",
                width * height * 3,
                data.len()
            )));
        }
        Ok(RgbImage {
            width,
            height,
            data,
        })
    }

    /// Decodes a PNG or JPEG file to 8-bit RGB (like PIL's `convert("RGB")`).
    pub fn open(path: &Path) -> Result<Self> {
        Self::open_if(path, None)
    }

    /// [`RgbImage::open`], refusing a size against `rule` before a pixel is decoded.
    fn open_if(path: &Path, rule: Option<SizeRule>) -> Result<Self> {
        // More than an accepted image needs: 16-bit RGBA stored uncompressed (8 bytes a pixel,
        // plus each row's filter byte and the chunks' headers), with room for metadata.
        let most = MAX_IMAGE_PIXELS * 8 + MAX_IMAGE_PIXELS / 4 + (64 << 20);
        let bytes = match crate::error::read_bounded(path, most) {
            Ok(b) => b,
            Err(DataError::Io { source, .. }) if source.kind() == std::io::ErrorKind::NotFound => {
                return Err(DataError::MissingImage {
                    path: path.to_path_buf(),
                })
            }
            Err(e) => return Err(e),
        };
        Self::decode_if(&bytes, path, rule)
    }

    /// Decodes PNG or JPEG bytes; `path` only names the source in errors. A JPEG must be
    /// whole: its decoder fills the missing rows of a truncated file without an error.
    pub fn decode(bytes: &[u8], path: &Path) -> Result<Self> {
        Self::decode_if(bytes, path, None)
    }

    fn decode_if(bytes: &[u8], path: &Path, rule: Option<SizeRule>) -> Result<Self> {
        if bytes.starts_with(&[0xFF, 0xD8]) && !jpeg_complete(bytes) {
            return Err(DataError::ImageDecode {
                path: path.to_path_buf(),
                reason: "truncated JPEG (no end-of-image marker after its last scan)".into(),
            });
        }
        let fail = |reason: String| DataError::ImageDecode {
            path: path.to_path_buf(),
            reason,
        };
        let reader = || {
            image::ImageReader::new(std::io::Cursor::new(bytes))
                .with_guessed_format()
                .map_err(|e| fail(e.to_string()))
        };
        // The size comes from the header, before a pixel is decoded: a small file can
        // declare an image of gigabytes.
        let (w, h) = reader()?
            .into_dimensions()
            .map_err(|e| fail(e.to_string()))?;
        if w.max(h) > MAX_IMAGE_SIDE || u64::from(w) * u64::from(h) > MAX_IMAGE_PIXELS {
            return Err(fail(format!(
                "the image is {w}x{h}; at most {MAX_IMAGE_SIDE} pixels a side and {} \
                 megapixels are read",
                MAX_IMAGE_PIXELS >> 20
            )));
        }
        if let Some(rule) = rule {
            rule.check(path, w as usize, h as usize)?;
        }
        let mut limits = image::Limits::default();
        limits.max_image_width = Some(MAX_IMAGE_SIDE);
        limits.max_image_height = Some(MAX_IMAGE_SIDE);
        // The decoder's own buffers: at most 8 bytes a pixel (16-bit RGBA).
        limits.max_alloc = Some(8 * MAX_IMAGE_PIXELS);
        let mut reader = reader()?;
        reader.limits(limits);
        let img = reader.decode().map_err(|e| fail(e.to_string()))?;
        // 16 bits a channel to 8 as PIL reads a 16-bit PNG for the reference (`image` would
        // round v / 257): colour by the high byte, grey (PIL's "I;16") clipped to 255.
        let grey = matches!(img, image::DynamicImage::ImageLuma16(_));
        let img = match img {
            image::DynamicImage::ImageRgb16(_)
            | image::DynamicImage::ImageRgba16(_)
            | image::DynamicImage::ImageLuma16(_)
            | image::DynamicImage::ImageLumaA16(_) => {
                let wide = img.to_rgb16();
                let (w, h) = wide.dimensions();
                let narrow = |v: &u16| {
                    if grey {
                        (*v).min(255) as u8
                    } else {
                        (v >> 8) as u8
                    }
                };
                let data: Vec<u8> = wide.as_raw().iter().map(narrow).collect();
                image::DynamicImage::ImageRgb8(image::ImageBuffer::from_fn(w, h, |x, y| {
                    let i = 3 * (y as usize * w as usize + x as usize);
                    image::Rgb([data[i], data[i + 1], data[i + 2]])
                }))
            }
            img => img,
        };
        let rgb = img.to_rgb8();
        let (w, h) = rgb.dimensions();
        Ok(RgbImage {
            width: w as usize,
            height: h as usize,
            data: rgb.into_raw(),
        })
    }

    /// The image resampled to `width x height` (bilinear: `image`'s triangle filter).
    pub fn resized(&self, width: usize, height: usize) -> Result<RgbImage> {
        let img =
            image::RgbImage::from_raw(self.width as u32, self.height as u32, self.data.clone())
                .ok_or_else(|| {
                    DataError::Invalid(format!(
                        "an RGB image of {}x{} holds {} bytes, not {}",
                        self.width,
                        self.height,
                        self.data.len(),
                        self.width * self.height * 3
                    ))
                })?;
        let out = image::imageops::resize(
            &img,
            width as u32,
            height as u32,
            image::imageops::FilterType::Triangle,
        );
        Ok(RgbImage {
            width,
            height,
            data: out.into_raw(),
        })
    }

    /// Decodes `path` and checks that it is exactly `width x height`.
    pub fn open_exact(path: &Path, width: usize, height: usize) -> Result<Self> {
        Self::open_if(path, Some(SizeRule::Exact(width, height)))
    }

    /// Decodes `path` and crops its top-left `width x height` (SemanticKITTI's 1220x370 crop);
    /// fails when the image is smaller.
    pub fn open_cropped(path: &Path, width: usize, height: usize) -> Result<Self> {
        let img = Self::open_if(path, Some(SizeRule::AtLeast(width, height)))?;
        img.crop(width, height)
    }

    /// Checks the image's size against `rule`; `path` names it in the error.
    pub fn check_size(&self, path: &Path, rule: SizeRule) -> Result<()> {
        rule.check(path, self.width, self.height)
    }

    /// The top-left `width x height` region (numpy `img[:height, :width]`).
    pub fn crop(&self, width: usize, height: usize) -> Result<Self> {
        if width > self.width || height > self.height {
            return Err(DataError::Invalid(format!(
                "cannot crop {width}x{height} from a {}x{} image",
                self.width, self.height
            )));
        }
        let mut data = Vec::with_capacity(width * height * 3);
        for y in 0..height {
            let row = y * self.width * 3;
            data.extend_from_slice(&self.data[row..row + width * 3]);
        }
        Ok(RgbImage {
            width,
            height,
            data,
        })
    }

    /// Writes the image as a PNG file (atomically).
    pub fn to_png(&self, path: &Path) -> Result<()> {
        let mut bytes = Vec::new();
        image::codecs::png::PngEncoder::new(&mut bytes)
            .write_image(
                &self.data,
                self.width as u32,
                self.height as u32,
                image::ExtendedColorType::Rgb8,
            )
            .map_err(|e| DataError::Invalid(format!("PNG encoding failed: {e}")))?;
        crate::error::write_atomic(path, &bytes)
    }

    /// Mirrors the image left-right in place.
    pub fn flip_horizontal(&mut self) {
        let w = self.width;
        for row in self.data.chunks_mut(w * 3) {
            for x in 0..w / 2 {
                for c in 0..3 {
                    row.swap(x * 3 + c, (w - 1 - x) * 3 + c);
                }
            }
        }
    }

    /// PIL's `convert("L")`: `(19595 R + 38470 G + 7471 B + 0x8000) >> 16` per pixel.
    pub fn luma(&self) -> Vec<u8> {
        self.data
            .chunks_exact(3)
            .map(|p| {
                ((p[0] as u32 * 19595 + p[1] as u32 * 38470 + p[2] as u32 * 7471 + 0x8000) >> 16)
                    as u8
            })
            .collect()
    }

    /// The normalized `(3, H, W)` float image the network takes: `(v / 255 - mean) / std` per
    /// channel, in `f32` as the reference computes it.
    pub fn normalized(&self) -> Vec<f32> {
        let n = self.width * self.height;
        let mut out = vec![0f32; 3 * n];
        for (i, p) in self.data.chunks_exact(3).enumerate() {
            for c in 0..3 {
                let v = p[c] as f32 / 255.0f32;
                out[c * n + i] = (v - IMAGENET_MEAN[c]) / IMAGENET_STD[c];
            }
        }
        out
    }
}

/// PIL's `Image.blend(degenerate, image, factor)` on one byte: `d + f * (v - d)` in `f32`,
/// truncated; clipped to `0..=255` when extrapolating (`f` outside `[0, 1]`).
#[inline]
fn blend(degenerate: u8, value: u8, factor: f32) -> u8 {
    let t = degenerate as i32 as f32 + factor * (value as i32 - degenerate as i32) as f32;
    if (0.0..=1.0).contains(&factor) {
        t as u8
    } else if t <= 0.0 {
        0
    } else if t >= 255.0 {
        255
    } else {
        t as u8
    }
}

/// Brightness (PIL `ImageEnhance.Brightness`): blend with black.
pub fn adjust_brightness(img: &mut RgbImage, factor: f32) {
    for v in &mut img.data {
        *v = blend(0, *v, factor);
    }
}

/// Contrast (PIL `ImageEnhance.Contrast`): blend with the mean grey level, rounded.
pub fn adjust_contrast(img: &mut RgbImage, factor: f32) {
    let luma = img.luma();
    let sum: u64 = luma.iter().map(|&l| l as u64).sum();
    let mean = if luma.is_empty() {
        0.0
    } else {
        sum as f64 / luma.len() as f64
    };
    let degenerate = (mean + 0.5) as i64 as u8;
    for v in &mut img.data {
        *v = blend(degenerate, *v, factor);
    }
}

/// Saturation (PIL `ImageEnhance.Color`): blend each pixel with its own grey level.
pub fn adjust_saturation(img: &mut RgbImage, factor: f32) {
    let luma = img.luma();
    for (p, &l) in img.data.chunks_exact_mut(3).zip(&luma) {
        for v in p {
            *v = blend(l, *v, factor);
        }
    }
}

/// torchvision's `ColorJitter(brightness, contrast, saturation)` (hue 0) on PIL images, the
/// reference's training augmentation (`(0.4, 0.4, 0.4)`): each factor is drawn uniformly from
/// `[max(0, 1 - s), 1 + s]` and the three adjustments run in a random order.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ColorJitter {
    /// Brightness strength.
    pub brightness: f64,
    /// Contrast strength.
    pub contrast: f64,
    /// Saturation strength.
    pub saturation: f64,
}

impl ColorJitter {
    /// The reference's training setting `(0.4, 0.4, 0.4)`.
    pub const REFERENCE: ColorJitter = ColorJitter {
        brightness: 0.4,
        contrast: 0.4,
        saturation: 0.4,
    };

    /// Applies a random jitter drawn from `rng`.
    pub fn apply(&self, img: &mut RgbImage, rng: &mut Rng) {
        let mut order = [0usize, 1, 2];
        rng.shuffle(&mut order);
        let draw = |rng: &mut Rng, s: f64| -> Option<f32> {
            if s > 0.0 {
                Some(rng.uniform((1.0 - s).max(0.0), 1.0 + s) as f32)
            } else {
                None
            }
        };
        let b = draw(rng, self.brightness);
        let c = draw(rng, self.contrast);
        let s = draw(rng, self.saturation);
        for op in order {
            match (op, b, c, s) {
                (0, Some(f), _, _) => adjust_brightness(img, f),
                (1, _, Some(f), _) => adjust_contrast(img, f),
                (2, _, _, Some(f)) => adjust_saturation(img, f),
                _ => {}
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pil_blend_truncates_and_clips() {
        assert_eq!(blend(0, 200, 0.5), 100);
        assert_eq!(blend(0, 201, 0.5), 100);
        assert_eq!(blend(100, 200, 1.4), 240);
        assert_eq!(blend(100, 250, 1.4), 255);
        assert_eq!(blend(200, 10, 1.4), 0);
        assert_eq!(blend(50, 10, 0.6), 26);
    }

    #[test]
    fn luma_matches_pil() {
        let img = RgbImage::from_raw(3, 1, vec![255, 0, 0, 0, 255, 0, 0, 0, 255]).unwrap();
        assert_eq!(img.luma(), vec![76, 150, 29]);
    }

    #[test]
    fn crop_flip_normalize() {
        let data: Vec<u8> = (0..2 * 3 * 3).map(|v| v as u8).collect();
        let img = RgbImage::from_raw(3, 2, data).unwrap();
        let c = img.crop(2, 1).unwrap();
        assert_eq!(c.data, vec![0, 1, 2, 3, 4, 5]);
        assert!(img.crop(4, 1).is_err());
        let mut f = img.clone();
        f.flip_horizontal();
        assert_eq!(&f.data[..9], &[6, 7, 8, 3, 4, 5, 0, 1, 2]);
        let n = img.normalized();
        assert_eq!(n.len(), 18);
        let want = (3.0f32 / 255.0 - IMAGENET_MEAN[0]) / IMAGENET_STD[0];
        assert_eq!(n[1], want);
    }

    #[test]
    fn jitter_is_seeded_and_bounded() {
        let data: Vec<u8> = (0..64 * 3).map(|v| (v * 7 % 256) as u8).collect();
        let img = RgbImage::from_raw(8, 8, data).unwrap();
        let (mut a, mut b) = (img.clone(), img.clone());
        ColorJitter::REFERENCE.apply(&mut a, &mut Rng::new(3));
        ColorJitter::REFERENCE.apply(&mut b, &mut Rng::new(3));
        assert_eq!(a, b);
        assert_ne!(a, img);
        let mut grey = img.clone();
        adjust_saturation(&mut grey, 0.0);
        let l = img.luma();
        for (p, &g) in grey.data.chunks_exact(3).zip(&l) {
            assert_eq!(p, [g, g, g]);
        }
    }
}
