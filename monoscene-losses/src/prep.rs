//! Host-side preparation of the integer inputs (labels, masks, counts): validation and the index
//! tensors the differentiable reductions use.

use std::sync::Arc;

use candle_core::{DType, Storage, Tensor, WithDType};

use crate::error::{Error, Result};
use crate::reduce::BLOCK;

/// Label value of an unknown voxel in the targets.
pub const UNKNOWN: u32 = 255;

/// Internal marker of an unknown (255) voxel in [`Labels::y`].
pub(crate) const IGNORED: u32 = u32::MAX;

/// The dimensions of a logits tensor `(B, C, spatial...)`.
#[derive(Debug, Clone)]
pub(crate) struct LogitDims {
    pub b: usize,
    pub c: usize,
    /// Voxels per batch item (product of the spatial dims).
    pub v: usize,
    pub spatial: Vec<usize>,
}

impl LogitDims {
    pub fn of(logits: &Tensor) -> Result<Self> {
        let dims = logits.dims();
        if dims.len() < 3 || dims.contains(&0) {
            return Err(Error::Shape {
                arg: "logits",
                expected: "(B, C, X, Y, Z) (or any (B, C, spatial...)) with no empty dim".into(),
                got: dims.to_vec(),
            });
        }
        if !logits.dtype().is_float() {
            return Err(Error::DType {
                arg: "logits",
                got: logits.dtype(),
                expected: "a float dtype",
            });
        }
        Ok(Self {
            b: dims[0],
            c: dims[1],
            v: dims[2..].iter().product(),
            spatial: dims[2..].to_vec(),
        })
    }

    /// Total voxels over the batch.
    pub fn n(&self) -> usize {
        self.b * self.v
    }

    fn target_shape(&self) -> Vec<usize> {
        let mut s = vec![self.b];
        s.extend_from_slice(&self.spatial);
        s
    }

    fn target_words(&self) -> String {
        format!(
            "(B, spatial...) = {:?} matching the logits",
            self.target_shape()
        )
    }
}

/// Runs `f` on the row-major elements of `t` (dtype `T`), borrowing the storage of a contiguous
/// CPU tensor and copying otherwise.
pub(crate) fn with_slice<T: WithDType, R>(
    t: &Tensor,
    f: impl FnOnce(&[T]) -> Result<R>,
) -> Result<R> {
    {
        let (storage, layout) = t.storage_and_layout();
        if let (Storage::Cpu(cpu), Some((a, b))) = (&*storage, layout.contiguous_offsets()) {
            return f(&cpu.as_slice::<T>()?[a..b]);
        }
    }
    let v = t.flatten_all()?.to_vec1::<T>()?;
    f(&v)
}

/// Calls `f(flat_index, value)` for every element of an integer tensor, row-major.
pub(crate) fn for_each_int(
    t: &Tensor,
    arg: &'static str,
    mut f: impl FnMut(usize, i64) -> Result<()>,
) -> Result<()> {
    macro_rules! visit {
        ($ty:ty) => {
            with_slice::<$ty, ()>(t, |xs| {
                for (i, &x) in xs.iter().enumerate() {
                    f(i, x as i64)?;
                }
                Ok(())
            })
        };
    }
    match t.dtype() {
        DType::U8 => visit!(u8),
        DType::U32 => visit!(u32),
        DType::I16 => visit!(i16),
        DType::I32 => visit!(i32),
        DType::I64 => visit!(i64),
        other => Err(Error::DType {
            arg,
            got: other,
            expected: "an integer dtype (u8, u32, i16, i32, i64)",
        }),
    }
}

/// Reads a float (or integer) tensor to the host as `f64` values, row-major.
pub(crate) fn to_f64_vec(t: &Tensor) -> Result<Vec<f64>> {
    Ok(t.flatten_all()?.to_dtype(DType::F64)?.to_vec1::<f64>()?)
}

/// The target labels on the host, validated, in the order `u = b * V + v` of the class-major
/// probabilities.
#[derive(Debug, Clone)]
pub(crate) struct Labels {
    /// `B * V` labels, [`IGNORED`] for unknown voxels (shared with the fused kernels).
    pub y: Arc<Vec<u32>>,
    /// Voxels of each class.
    pub counts: Vec<u64>,
    /// Voxels with a known label.
    pub n_valid: u64,
}

impl Labels {
    /// Validates `target` against the logits' dims and reads it.
    pub fn read(target: &Tensor, dims: &LogitDims) -> Result<Self> {
        if target.dims() != dims.target_shape().as_slice() {
            return Err(Error::Shape {
                arg: "target",
                expected: dims.target_words(),
                got: target.dims().to_vec(),
            });
        }
        let c = dims.c;
        let mut y = Vec::with_capacity(dims.n());
        let mut counts = vec![0u64; c];
        let mut n_valid = 0u64;
        for_each_int(target, "target", |i, value| {
            if value == UNKNOWN as i64 {
                y.push(IGNORED);
            } else if value >= 0 && (value as usize) < c {
                y.push(value as u32);
                counts[value as usize] += 1;
                n_valid += 1;
            } else {
                return Err(Error::Label {
                    arg: "target",
                    value,
                    index: i,
                    n_classes: c,
                    unknown_allowed: true,
                });
            }
            Ok(())
        })?;
        Ok(Self {
            y: Arc::new(y),
            counts,
            n_valid,
        })
    }

    /// Each voxel's class, `n_classes` for unknown voxels.
    pub fn classes_or_unknown(&self, n_classes: usize) -> impl Iterator<Item = u32> + '_ {
        let unknown = n_classes as u32;
        self.y
            .iter()
            .map(move |&y| if y == IGNORED { unknown } else { y })
    }

    /// Bin ids for [`crate::reduce::binned_sum`] with `C + 1` bins per block: the class, or
    /// `C` for unknown voxels.
    pub fn class_bins(&self, n_classes: usize) -> Vec<u32> {
        let k = n_classes + 1;
        self.classes_or_unknown(n_classes)
            .enumerate()
            .map(|(u, bin)| ((u / BLOCK) * k) as u32 + bin)
            .collect()
    }
}

/// Checks that the `n` voxels fit the `u32` indices of candle's index operations.
pub(crate) fn check_index_range(n: usize, bins: usize, arg: &'static str) -> Result<()> {
    if n >= u32::MAX as usize || bins >= u32::MAX as usize {
        return Err(Error::Value {
            arg,
            msg: format!("{n} voxels ({bins} bins) exceed the u32 index range"),
        });
    }
    Ok(())
}
