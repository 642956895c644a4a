//! Supervision targets derived from the labels: local frustums (for the frustum proportion
//! loss) and the 3D context relation matrices (for the CRP relation loss).

use crate::camera::Projection;
use crate::error::{DataError, Result};
use crate::grid::Grid;
use crate::labels::{EMPTY, UNKNOWN};
use rayon::prelude::*;

/// The id stored in [`Frustums::ids`] for voxels in no frustum (outside the image, behind the
/// camera, or of unknown label).
pub const NO_FRUSTUM: u8 = 255;

/// The largest frustum size, per image side (the reference uses 8): each voxel's frustum id
/// is a byte and [`NO_FRUSTUM`] means none, so at most 15 x 15 frustums.
pub const MAX_FRUSTUM_SIZE: usize = 15;
const _: () = assert!(
    MAX_FRUSTUM_SIZE * MAX_FRUSTUM_SIZE <= NO_FRUSTUM as usize
        && (MAX_FRUSTUM_SIZE + 1) * (MAX_FRUSTUM_SIZE + 1) > NO_FRUSTUM as usize
);

/// Local frustums: the image is cut into `size x size` equal tiles and each tile's viewing
/// frustum collects the voxels whose centroid projects into it (row-major tile order: tile
/// `fy * size + fx`, `fx` along the image width). Only voxels of known label count.
#[derive(Debug, Clone, PartialEq)]
pub struct Frustums {
    /// Tiles per image side.
    pub size: usize,
    /// Number of classes counted.
    pub n_classes: usize,
    /// For each voxel of the target grid, its frustum's index, or [`NO_FRUSTUM`].
    pub ids: Grid<u8>,
    /// `size * size` rows of `n_classes` voxel counts: the class distribution of each frustum.
    pub class_counts: Vec<f32>,
}

impl Frustums {
    /// Number of frustums (`size * size`).
    pub fn count(&self) -> usize {
        self.size * self.size
    }

    /// The reference's dense masks: `count()` rows of one byte per voxel (`1` = in that frustum),
    /// in the target grid's order; shape `(F, X, Y, Z)`.
    pub fn masks(&self) -> Vec<u8> {
        let n = self.ids.len();
        let f = self.count();
        let mut out = vec![0u8; f * n];
        for (i, &id) in self.ids.as_slice().iter().enumerate() {
            if (id as usize) < f {
                out[id as usize * n + i] = 1;
            }
        }
        out
    }
}

/// Computes the local frustums of `target` from its voxels' projections, as the reference's
/// `compute_local_frustums`.
///
/// `projection` enumerates the voxels of the projected volume (scene-frame axes); `axes` says
/// how the target grid's axes map onto it: target axis `k` is projection axis `axes[k]`
/// (`[0, 1, 2]` for SemanticKITTI, `[0, 2, 1]` for NYUv2, whose labels are stored
/// x-height-depth while the volume is x-y-z with z up).
pub fn local_frustums(
    projection: &Projection,
    target: &Grid<u8>,
    axes: [usize; 3],
    n_classes: usize,
    size: usize,
) -> Result<Frustums> {
    if !(1..=MAX_FRUSTUM_SIZE).contains(&size) {
        return Err(DataError::Invalid(format!(
            "frustum size {size} out of range 1..={MAX_FRUSTUM_SIZE}"
        )));
    }
    let pd = projection.dims;
    let td = target.dims();
    if [pd[axes[0]], pd[axes[1]], pd[axes[2]]] != td {
        return Err(DataError::Invalid(format!(
            "target grid {td:?} does not match the projected volume {pd:?} with axes {axes:?}"
        )));
    }
    // Tile bounds exactly as the reference: (i / size) * W and ((i + 1) / size) * W in f64.
    let bounds = |extent: usize| -> Vec<(f64, f64)> {
        (0..size)
            .map(|i| {
                let lo = (i as f64 * 1.0 / size as f64) * extent as f64;
                let hi = ((i as f64 * 1.0 + 1.0) / size as f64) * extent as f64;
                (lo, hi)
            })
            .collect()
    };
    // Pixel coordinates are integers, so the tile of each in-image column / row can be
    // tabulated with the reference's float comparisons.
    let table = |extent: usize| -> Vec<u8> {
        let b = bounds(extent);
        (0..extent)
            .map(|p| {
                let p = p as f64;
                b.iter()
                    .position(|&(lo, hi)| p >= lo && p < hi)
                    .map_or(NO_FRUSTUM, |i| i as u8)
            })
            .collect()
    };
    let tx = table(projection.img_w);
    let ty = table(projection.img_h);
    let tile = |t: &[u8], p: i64| -> Option<usize> {
        usize::try_from(p)
            .ok()
            .and_then(|p| t.get(p))
            .filter(|&&i| i != NO_FRUSTUM)
            .map(|&i| i as usize)
    };
    let pstride = [pd[1] * pd[2], pd[2], 1];
    let s = [pstride[axes[0]], pstride[axes[1]], pstride[axes[2]]];
    let mut ids = Grid::filled(td, NO_FRUSTUM);
    let f = size * size;
    let mut class_counts = vec![0f32; f * n_classes];
    let tv = target.as_slice();
    let mut bad_label = None;
    {
        let out = ids.as_mut_slice();
        let mut t = 0usize;
        for i in 0..td[0] {
            for j in 0..td[1] {
                for k in 0..td[2] {
                    let label = tv[t];
                    if label != UNKNOWN {
                        let pi = i * s[0] + j * s[1] + k * s[2];
                        let [u, v] = projection.pix[pi];
                        if projection.pix_z[pi] > 0.0 {
                            if let (Some(fx), Some(fy)) = (tile(&tx, u), tile(&ty, v)) {
                                let id = fy * size + fx;
                                out[t] = id as u8;
                                if (label as usize) < n_classes {
                                    class_counts[id * n_classes + label as usize] += 1.0;
                                } else {
                                    bad_label = Some(label);
                                }
                            }
                        }
                    }
                    t += 1;
                }
            }
        }
    }
    if let Some(l) = bad_label {
        return Err(DataError::Invalid(format!(
            "target holds class {l}, but there are only {n_classes} classes"
        )));
    }
    Ok(Frustums {
        size,
        n_classes,
        ids,
        class_counts,
    })
}

/// The context-prior relation matrices of the reference's `compute_CP_mega_matrix`, computed
/// from a low-resolution label grid (1:16 for NYUv2, 1:8 for SemanticKITTI).
///
/// Rows are the grid's voxels (row-major), columns the "mega voxels" (2x2x2 blocks, grid shape
/// `dims / 2`, row-major). Entry `[r, i, j]` is `1` when voxel `i` has relation `r` with at
/// least one known voxel of block `j`. With 4 relations: 0 both non-empty and the same class,
/// 1 both non-empty and different, 2 both empty, 3 exactly one empty. With 2 relations
/// (binary): 0 different, 1 same. Voxels of unknown label have no relation.
#[derive(Debug, Clone, PartialEq)]
pub struct RelationMatrix {
    /// 4 or 2.
    pub n_relations: usize,
    /// Rows: voxels of the label grid.
    pub n_voxels: usize,
    /// Columns: mega voxels.
    pub n_mega: usize,
    /// Shape of the mega-voxel grid.
    pub mega_dims: [usize; 3],
    /// `n_relations * n_voxels * n_mega` bytes, `0` or `1`.
    pub data: Vec<u8>,
}

impl RelationMatrix {
    /// Computes the matrices; `n_relations` must be 4 or 2.
    pub fn compute(target: &Grid<u8>, n_relations: usize) -> Result<Self> {
        if n_relations != 4 && n_relations != 2 {
            return Err(DataError::Invalid(format!(
                "relation count must be 4 or 2, got {n_relations}"
            )));
        }
        let d = target.dims();
        let m = [d[0] / 2, d[1] / 2, d[2] / 2];
        let n_mega = m[0] * m[1] * m[2];
        let n = target.len();
        // For each mega voxel: the set of known labels among its 8 voxels, as a 256-bit set.
        let mut sets = vec![[0u64; 4]; n_mega];
        for xx in 0..m[0] {
            for yy in 0..m[1] {
                for zz in 0..m[2] {
                    let col = (xx * m[1] + yy) * m[2] + zz;
                    let set = &mut sets[col];
                    for (dx, dy, dz) in [
                        (0, 0, 0),
                        (1, 0, 0),
                        (0, 1, 0),
                        (0, 0, 1),
                        (1, 1, 0),
                        (1, 0, 1),
                        (0, 1, 1),
                        (1, 1, 1),
                    ] {
                        let l = target.get(xx * 2 + dx, yy * 2 + dy, zz * 2 + dz);
                        if l != UNKNOWN {
                            set[l as usize / 64] |= 1u64 << (l % 64);
                        }
                    }
                }
            }
        }
        let has = |s: &[u64; 4], l: u8| s[l as usize / 64] >> (l % 64) & 1 == 1;
        let count = |s: &[u64; 4]| s.iter().map(|w| w.count_ones()).sum::<u32>();
        let labels = target.as_slice();
        let mut data = vec![0u8; n_relations * n * n_mega];
        for (rel, plane) in data.chunks_mut((n * n_mega).max(1)).enumerate() {
            plane
                .par_chunks_mut(n_mega.max(1))
                .enumerate()
                .for_each(|(i, row)| {
                    let r = labels[i];
                    if r == UNKNOWN {
                        return;
                    }
                    for (col, s) in sets.iter().enumerate() {
                        let total = count(s);
                        let has_r = has(s, r) as u32;
                        let has_empty = has(s, EMPTY) as u32;
                        let nonempty = total - has_empty;
                        let related = match (n_relations, rel) {
                            // non-empty, same class
                            (4, 0) => r != EMPTY && has_r == 1,
                            // both non-empty, different classes
                            (4, 1) => r != EMPTY && nonempty > has_r,
                            // both empty
                            (4, 2) => r == EMPTY && has_empty == 1,
                            // one empty, one not
                            (4, _) => {
                                if r == EMPTY {
                                    nonempty > 0
                                } else {
                                    has_empty == 1
                                }
                            }
                            // binary: different
                            (_, 0) => total > has_r,
                            // binary: same
                            _ => has_r == 1,
                        };
                        row[col] = related as u8;
                    }
                });
        }
        Ok(RelationMatrix {
            n_relations,
            n_voxels: n,
            n_mega,
            mega_dims: m,
            data,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::Projection;

    #[test]
    fn relations_of_a_single_mega_voxel() {
        // 2x2x2 grid = one mega voxel holding {0, 3, 5, 255}.
        let g = Grid::from_vec([2, 2, 2], vec![0, 3, 5, 255, 0, 3, 3, 255]).unwrap();
        let r = RelationMatrix::compute(&g, 4).unwrap();
        assert_eq!((r.n_voxels, r.n_mega), (8, 1));
        let rel = |k: usize, i: usize| r.data[k * 8 + i];
        // Voxel 0 (empty): empty-empty yes, empty/non-empty yes, no non-empty relations.
        assert_eq!([rel(0, 0), rel(1, 0), rel(2, 0), rel(3, 0)], [0, 0, 1, 1]);
        // Voxel 1 (class 3): same (3 present), different (5 present), one empty (0 present).
        assert_eq!([rel(0, 1), rel(1, 1), rel(2, 1), rel(3, 1)], [1, 1, 0, 1]);
        // Unknown voxels relate to nothing.
        assert_eq!([rel(0, 3), rel(1, 3), rel(2, 3), rel(3, 3)], [0, 0, 0, 0]);
        let b = RelationMatrix::compute(&g, 2).unwrap();
        // Binary: 0 = a different label present, 1 = the same label present.
        assert_eq!([b.data[0], b.data[8]], [1, 1]);
        assert_eq!([b.data[3], b.data[8 + 3]], [0, 0]);
        assert!(RelationMatrix::compute(&g, 3).is_err());
    }

    #[test]
    fn relations_only_see_known_labels_of_each_block() {
        // 4x2x2: block 0 all unknown, block 1 all class 2.
        let mut v = vec![255u8; 8];
        v.extend([2u8; 8]);
        let g = Grid::from_vec([4, 2, 2], v).unwrap();
        let r = RelationMatrix::compute(&g, 4).unwrap();
        assert_eq!(r.n_mega, 2);
        // A class-2 voxel (index 8): no relation with block 0, "same" with block 1.
        let at = |k: usize, i: usize, j: usize| r.data[(k * 16 + i) * 2 + j];
        assert_eq!(
            [at(0, 8, 0), at(1, 8, 0), at(2, 8, 0), at(3, 8, 0)],
            [0, 0, 0, 0]
        );
        assert_eq!(
            [at(0, 8, 1), at(1, 8, 1), at(2, 8, 1), at(3, 8, 1)],
            [1, 0, 0, 0]
        );
    }

    fn projection(pix: Vec<[i64; 2]>, z: Vec<f64>, dims: [usize; 3]) -> Projection {
        let n = pix.len();
        Projection {
            dims,
            fov_mask: vec![true; n],
            pix,
            pix_z: z,
            img_w: 8,
            img_h: 4,
        }
    }

    #[test]
    fn frustum_tiles_and_counts() {
        // 2x2 frustums on an 8x4 image: x tiles [0,4) [4,8), y tiles [0,2) [2,4).
        let p = projection(
            vec![[0, 0], [4, 0], [3, 3], [7, 2], [8, 0], [2, 1]],
            vec![1.0, 1.0, 1.0, 1.0, 1.0, -1.0],
            [1, 1, 6],
        );
        let t = Grid::from_vec([1, 1, 6], vec![1, 2, 255, 1, 1, 1]).unwrap();
        let f = local_frustums(&p, &t, [0, 1, 2], 3, 2).unwrap();
        // Voxel 2 is unknown, 4 projects outside, 5 is behind the camera.
        assert_eq!(f.ids.as_slice(), &[0, 1, 255, 3, 255, 255]);
        assert_eq!(
            f.class_counts,
            vec![0., 1., 0., 0., 0., 1., 0., 0., 0., 0., 1., 0.]
        );
        let masks = f.masks();
        assert_eq!(masks.len(), 4 * 6);
        assert_eq!(&masks[6..12], &[0, 1, 0, 0, 0, 0]);
        // A label beyond the class count is refused, a bad size too.
        let t = Grid::from_vec([1, 1, 6], vec![7, 2, 255, 1, 1, 1]).unwrap();
        assert!(local_frustums(&p, &t, [0, 1, 2], 3, 2).is_err());
        assert!(local_frustums(&p, &t, [0, 1, 2], 8, 0).is_err());
    }

    #[test]
    fn frustums_follow_the_axis_permutation() {
        // Projected volume 1x2x3 (x, y, z); labels stored 1x3x2 (x, z, y) as NYU.
        let pix: Vec<[i64; 2]> = (0..6).map(|i| [i as i64, 0]).collect();
        let p = Projection {
            img_w: 6,
            img_h: 1,
            ..projection(pix, vec![1.0; 6], [1, 2, 3])
        };
        let labels = Grid::from_vec([1, 3, 2], vec![1; 6]).unwrap();
        let f = local_frustums(&p, &labels, [0, 2, 1], 2, 6).unwrap();
        // Label [0, z, y] is projection voxel y * 3 + z, in tile x = y * 3 + z.
        for z in 0..3 {
            for y in 0..2 {
                assert_eq!(f.ids.get(0, z, y) as usize, y * 3 + z);
            }
        }
    }
}
