//! The preprocess cache: downsampled labels stored as safetensors (written atomically) so that
//! training does not decode the NYUv2 run-length files or remap SemanticKITTI labels every
//! epoch; plus a reader for the reference's own `.npy` label files.

use crate::error::{brief, prefix, write_atomic, DataError, Result};
use crate::grid::Grid;
use candle_core::{DType, Device, Tensor};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// The cache file of NYUv2 scan `name` of `split` in `dir`: `dir/NYU{split}/NAME.safetensors`
/// (`dir/NAME.safetensors` for a dataset opened without a split). Each split has its own folder,
/// as in the reference's preprocess layout: two splits may hold scans of the same name.
pub fn nyu_cache_path(dir: &Path, split: &str, name: &str) -> PathBuf {
    let file = format!("{name}.safetensors");
    if split.is_empty() {
        dir.join(file)
    } else {
        dir.join(format!("NYU{split}")).join(file)
    }
}

/// Whether the cache file `cached` may stand for `source`: it exists and is not older than
/// `source` (a source that is gone leaves the cache valid).
pub(crate) fn fresh(cached: &Path, source: &Path) -> bool {
    let modified = |p: &Path| std::fs::metadata(p).and_then(|m| m.modified()).ok();
    match (modified(cached), modified(source)) {
        (Some(c), Some(s)) => c >= s,
        (Some(_), None) => true,
        (None, _) => false,
    }
}

/// The cache file of SemanticKITTI frame `sequence/frame_id` in `dir`.
pub fn kitti_cache_path(dir: &Path, sequence: &str, frame_id: &str) -> PathBuf {
    dir.join(sequence).join(format!("{frame_id}.safetensors"))
}

pub(crate) fn grid_tensor(g: &Grid<u8>) -> Result<Tensor> {
    let d = g.dims();
    Ok(Tensor::from_vec(
        g.as_slice().to_vec(),
        (d[0], d[1], d[2]),
        &Device::Cpu,
    )?)
}

pub(crate) fn save(path: &Path, tensors: HashMap<String, Tensor>) -> Result<()> {
    let bytes = safetensors::serialize(tensors.iter(), None)
        .map_err(|e| DataError::format(path, format!("cannot write the cache file: {e}")))?;
    write_atomic(path, &bytes)
}

pub(crate) fn load(path: &Path) -> Result<HashMap<String, Tensor>> {
    // A cache holds a scene's downsampled labels and frustum ids: a few MiB.
    let bytes = crate::error::read_bounded(path, 1 << 28)?;
    candle_core::safetensors::load_buffer(&bytes, &Device::Cpu).map_err(|e| {
        DataError::format(
            path,
            format!(
                "cannot read cache file: {}",
                crate::error::prefix(&e.to_string())
            ),
        )
    })
}

fn take<'a>(m: &'a HashMap<String, Tensor>, key: &str, path: &Path) -> Result<&'a Tensor> {
    m.get(key)
        .ok_or_else(|| DataError::format(path, format!("cache file has no tensor {key:?}")))
}

/// The label grid `key` of the shape `dims`, every label a class below `n_classes` or 255
/// (unknown).
pub(crate) fn grid_from(
    m: &HashMap<String, Tensor>,
    key: &str,
    dims: [usize; 3],
    n_classes: usize,
    path: &Path,
) -> Result<Grid<u8>> {
    let t = take(m, key, path)?;
    if t.dtype() != DType::U8 || t.dims() != dims {
        return Err(DataError::format(
            path,
            format!(
                "tensor {key:?} is {:?} {:?}, expected u8 {dims:?}",
                t.dtype(),
                t.dims()
            ),
        ));
    }
    let v = t
        .flatten_all()
        .and_then(|t| t.to_vec1::<u8>())
        .map_err(|e| DataError::format(path, crate::error::prefix(&e.to_string())))?;
    if let Some(l) = v.iter().find(|&&l| l != 255 && l as usize >= n_classes) {
        return Err(DataError::format(
            path,
            format!("tensor {key:?} holds label {l}, beyond the {n_classes} classes"),
        ));
    }
    Grid::from_vec(dims, v)
}

pub(crate) fn f32s(
    m: &HashMap<String, Tensor>,
    key: &str,
    n: usize,
    path: &Path,
) -> Result<Vec<f32>> {
    let t = take(m, key, path)?;
    if t.dtype() != DType::F32 || t.elem_count() != n {
        return Err(DataError::format(
            path,
            format!(
                "tensor {key:?} is {:?} {:?}, expected {n} f32",
                t.dtype(),
                t.dims()
            ),
        ));
    }
    t.flatten_all()
        .and_then(|t| t.to_vec1::<f32>())
        .map_err(|e| DataError::format(path, crate::error::prefix(&e.to_string())))
}

/// The element type of a label grid written by [`write_npy_labels`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NpyLabelType {
    /// `<f4`, as the reference writes its 1:1 labels.
    F32,
    /// `|u1`, as it writes the downsampled ones.
    U8,
}

/// Writes a label grid as a C-ordered `.npy` file (format 1.0) of `dtype`, atomically: what
/// the reference's preprocessing writes with `np.save`, read back by [`read_npy_labels`].
pub fn write_npy_labels(path: &Path, grid: &Grid<u8>, dtype: NpyLabelType) -> Result<()> {
    let [a, b, c] = grid.dims();
    let descr = match dtype {
        NpyLabelType::F32 => "<f4",
        NpyLabelType::U8 => "|u1",
    };
    let mut header =
        format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': ({a}, {b}, {c}), }}");
    // numpy pads the header with spaces so that the data starts at a multiple of 64 bytes.
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let hlen = u16::try_from(header.len())
        .map_err(|_| DataError::Invalid("a .npy header over 65535 bytes".into()))?;
    let values = grid.as_slice();
    let mut out = Vec::with_capacity(10 + header.len() + 4 * values.len());
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&hlen.to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    match dtype {
        NpyLabelType::F32 => {
            for &v in values {
                out.extend_from_slice(&(v as f32).to_le_bytes());
            }
        }
        NpyLabelType::U8 => out.extend_from_slice(values),
    }
    write_atomic(path, &out)
}

/// Reads a label grid from a `.npy` file (the reference's preprocessed SemanticKITTI labels:
/// `float32` for 1:1, `uint8` for 1:8). Values must be whole numbers in `0..=255`.
pub fn read_npy_labels(path: &Path) -> Result<Grid<u8>> {
    // The reference's largest label grid is 256x256x32 float32 (8 MiB).
    let bytes = crate::error::read_bounded(path, 1 << 28)?;
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err(DataError::format(path, "not a .npy file (bad magic)"));
    }
    let (hlen, start) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 if bytes.len() >= 12 => (
            u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
            12,
        ),
        v => {
            return Err(DataError::format(
                path,
                format!("unsupported .npy version {v}"),
            ))
        }
    };
    let header = bytes
        .get(start..start + hlen)
        .and_then(|h| std::str::from_utf8(h).ok())
        .ok_or_else(|| DataError::format(path, "truncated .npy header"))?;
    let field = |key: &str| -> Option<&str> {
        let i = header.find(&format!("'{key}'"))?;
        let rest = header[i + key.len() + 2..].trim_start().strip_prefix(':')?;
        Some(rest.trim_start())
    };
    let descr = field("descr")
        .and_then(|r| r.strip_prefix('\''))
        .and_then(|r| r.split('\'').next())
        .ok_or_else(|| DataError::format(path, "no dtype in .npy header"))?;
    if field("fortran_order").is_some_and(|r| r.starts_with("True")) {
        return Err(DataError::format(
            path,
            "Fortran-ordered .npy is not supported",
        ));
    }
    let shape_txt = field("shape")
        .and_then(|r| r.strip_prefix('('))
        .and_then(|r| r.split(')').next())
        .ok_or_else(|| DataError::format(path, "no shape in .npy header"))?;
    let shape: Vec<usize> = shape_txt
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<usize>())
        .collect::<std::result::Result<_, _>>()
        .map_err(|_| {
            let shape = prefix(shape_txt);
            DataError::format(path, format!("bad shape ({shape}) in .npy header"))
        })?;
    if shape.len() != 3 {
        return Err(DataError::format(
            path,
            format!(
                "expected a 3D label grid, the .npy has shape {}",
                brief(&shape)
            ),
        ));
    }
    let n = shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d));
    let data = &bytes[start + hlen..];
    let to_u8 = |v: f64, i: usize| -> Result<u8> {
        if v.fract() == 0.0 && (0.0..=255.0).contains(&v) {
            Ok(v as u8)
        } else {
            Err(DataError::format(
                path,
                format!("value {v} at {i} is not a label"),
            ))
        }
    };
    let size = match descr {
        "|u1" | "<u1" => 1,
        "<f4" => 4,
        "<f8" => 8,
        other => {
            return Err(DataError::format(
                path,
                format!("unsupported .npy dtype {:?} for labels", prefix(other)),
            ))
        }
    };
    // A dimension of 0 would leave the others unbounded by the data.
    if shape.contains(&0) || n.and_then(|n| n.checked_mul(size)) != Some(data.len()) {
        return Err(DataError::format(
            path,
            format!(
                "{} data bytes, but shape {shape:?} of {descr} needs {}",
                data.len(),
                n.and_then(|n| n.checked_mul(size))
                    .map_or("more than memory holds".to_string(), |b| b.to_string())
            ),
        ));
    }
    let values: Vec<u8> = match size {
        1 => data.to_vec(),
        4 => data
            .chunks_exact(4)
            .enumerate()
            .map(|(i, c)| to_u8(f32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f64, i))
            .collect::<Result<_>>()?,
        _ => data
            .chunks_exact(8)
            .enumerate()
            .map(|(i, c)| {
                let mut b = [0u8; 8];
                b.copy_from_slice(c);
                to_u8(f64::from_le_bytes(b), i)
            })
            .collect::<Result<_>>()?,
    };
    Grid::from_vec([shape[0], shape[1], shape[2]], values)
}
