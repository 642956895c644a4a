//! A dense 3D voxel grid stored in row-major (C) order, the layout numpy uses.

use crate::error::{DataError, Result};

/// A dense `X x Y x Z` grid in row-major order: the element `[x, y, z]` is at
/// `(x * Y + y) * Z + z`, as in a C-contiguous numpy array of that shape.
#[derive(Debug, Clone, PartialEq)]
pub struct Grid<T> {
    dims: [usize; 3],
    data: Vec<T>,
}

impl<T: Copy> Grid<T> {
    /// A grid of `dims` filled with `value`.
    pub fn filled(dims: [usize; 3], value: T) -> Self {
        Grid {
            dims,
            data: vec![value; dims[0] * dims[1] * dims[2]],
        }
    }

    /// Wraps `data` (row-major) as a grid of `dims`; fails when the length does not match.
    pub fn from_vec(dims: [usize; 3], data: Vec<T>) -> Result<Self> {
        let n = dims[0]
            .checked_mul(dims[1])
            .and_then(|n| n.checked_mul(dims[2]));
        if n != Some(data.len()) {
            return Err(DataError::Invalid(format!(
                "grid of {}x{}x{} does not hold {} values",
                dims[0],
                dims[1],
                dims[2],
                data.len()
            )));
        }
        Ok(Grid { dims, data })
    }

    /// The grid's shape `[X, Y, Z]`.
    pub fn dims(&self) -> [usize; 3] {
        self.dims
    }

    /// The number of voxels.
    pub fn len(&self) -> usize {
        self.data.len()
    }

    /// True for a grid without voxels.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// The flat index of `[x, y, z]`.
    #[inline]
    pub fn index(&self, x: usize, y: usize, z: usize) -> usize {
        (x * self.dims[1] + y) * self.dims[2] + z
    }

    /// The value at `[x, y, z]` (panics when out of range, like slice indexing).
    #[inline]
    pub fn get(&self, x: usize, y: usize, z: usize) -> T {
        self.data[self.index(x, y, z)]
    }

    /// Sets the value at `[x, y, z]`.
    #[inline]
    pub fn set(&mut self, x: usize, y: usize, z: usize, value: T) {
        let i = self.index(x, y, z);
        self.data[i] = value;
    }

    /// The values in row-major order.
    pub fn as_slice(&self) -> &[T] {
        &self.data
    }

    /// The values in row-major order, mutable.
    pub fn as_mut_slice(&mut self) -> &mut [T] {
        &mut self.data
    }

    /// Takes the values out.
    pub fn into_vec(self) -> Vec<T> {
        self.data
    }

    /// The grid with its axes permuted: `out[i0, i1, i2] = self[...]` where output axis `k`
    /// is input axis `axes[k]` (numpy `transpose(axes)`).
    pub fn permuted(&self, axes: [usize; 3]) -> Result<Self> {
        let mut seen = [false; 3];
        for &a in &axes {
            if a > 2 || seen[a] {
                return Err(DataError::Invalid(format!(
                    "axes {axes:?} are not a permutation of [0, 1, 2]"
                )));
            }
            seen[a] = true;
        }
        let d = self.dims;
        let out_dims = [d[axes[0]], d[axes[1]], d[axes[2]]];
        let in_strides = [d[1] * d[2], d[2], 1];
        let s = [
            in_strides[axes[0]],
            in_strides[axes[1]],
            in_strides[axes[2]],
        ];
        let mut data = Vec::with_capacity(self.data.len());
        for i in 0..out_dims[0] {
            for j in 0..out_dims[1] {
                for k in 0..out_dims[2] {
                    data.push(self.data[i * s[0] + j * s[1] + k * s[2]]);
                }
            }
        }
        Ok(Grid {
            dims: out_dims,
            data,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn permute_like_numpy_transpose() {
        let g = Grid::from_vec([2, 3, 4], (0..24).collect::<Vec<u32>>()).unwrap();
        let p = g.permuted([0, 2, 1]).unwrap();
        assert_eq!(p.dims(), [2, 4, 3]);
        for x in 0..2 {
            for y in 0..3 {
                for z in 0..4 {
                    assert_eq!(p.get(x, z, y), g.get(x, y, z));
                }
            }
        }
        assert!(g.permuted([0, 0, 1]).is_err());
        assert!(Grid::from_vec([2, 2, 2], vec![0u8; 7]).is_err());
    }
}
