//! Camera geometry: intrinsics, extrinsics, and `vox2pix`, the projection of voxel centroids
//! to pixels that FLoSP (the 2D-3D feature lifting) and the frustum supervision use.
//!
//! The arithmetic follows the reference pipeline step by step so that pixels round the same
//! way: voxel centroids are computed in `f64` from an `f32` origin and stored as `f32`; the
//! rigid transform runs in the precision of the extrinsics (`f32` for NYUv2, whose camera pose
//! is stored as `f32`; `f64` for SemanticKITTI's `Tr`); the pinhole projection uses `f32`
//! intrinsics and rounds half to even.

use crate::error::{DataError, Result};
use rayon::prelude::*;

/// Pinhole intrinsics. Only `fx`, `fy`, `cx`, `cy` of the 3x3 matrix are used, as in the
/// reference (skew is ignored).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    /// Focal length along x, in pixels.
    pub fx: f64,
    /// Focal length along y, in pixels.
    pub fy: f64,
    /// Principal point x, in pixels.
    pub cx: f64,
    /// Principal point y, in pixels.
    pub cy: f64,
}

impl Intrinsics {
    /// From a 3x3 matrix `K` (row-major), e.g. the left 3x3 block of KITTI's `P2`.
    pub fn from_matrix(k: &[[f64; 3]; 3]) -> Self {
        Intrinsics {
            fx: k[0][0],
            fy: k[1][1],
            cx: k[0][2],
            cy: k[1][2],
        }
    }

    /// From a pinhole camera's `K` (row-major, `[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`), what
    /// is wrong with it otherwise: a skew or a last row that the projection, which reads only
    /// fx, fy, cx and cy, would leave out unseen.
    pub fn from_pinhole_matrix(k: &[[f64; 3]; 3]) -> std::result::Result<Self, String> {
        let tol = 1e-9 * k[0][0].abs().max(k[1][1].abs()).max(1.0);
        for (i, j, want) in [
            (0, 1, 0.0),
            (1, 0, 0.0),
            (2, 0, 0.0),
            (2, 1, 0.0),
            (2, 2, 1.0),
        ] {
            let v = k[i][j];
            if v.is_nan() || (v - want).abs() > tol {
                return Err(format!(
                    "K[{i}][{j}] is {v}, not {want}: K must be [[fx, 0, cx], [0, fy, cy], [0, 0, \
                     1]] (a skew or another last row is not modelled)"
                ));
            }
        }
        Ok(Self::from_matrix(k))
    }

    /// The intrinsics of the image resampled by `sx` across and `sy` down (a resize, or a
    /// block average with `1 / factor`). Pixel centres sit at integer coordinates, as the
    /// projection rounds to them, so a centre maps as `u' + 0.5 = (u + 0.5) s`. The one
    /// convention for every rescaled image (custom cameras' large images, `--downscale`).
    pub fn scaled(&self, sx: f64, sy: f64) -> Self {
        Intrinsics {
            fx: self.fx * sx,
            fy: self.fy * sy,
            cx: (self.cx + 0.5) * sx - 0.5,
            cy: (self.cy + 0.5) * sy - 0.5,
        }
    }

    /// The 3x3 matrix `[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`.
    pub fn matrix(&self) -> [[f64; 3]; 3] {
        [
            [self.fx, 0.0, self.cx],
            [0.0, self.fy, self.cy],
            [0.0, 0.0, 1.0],
        ]
    }
}

/// A rigid transform from the scene frame (NYUv2 world, SemanticKITTI lidar) to the camera
/// frame (x right, y down, z forward), in the precision the dataset stores it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Extrinsics {
    /// Single precision: NYUv2, where the camera pose is `f32` and its inverse is rounded to
    /// `f32`, so the transform of the centroids runs in `f32`.
    F32([[f32; 4]; 4]),
    /// Double precision: SemanticKITTI `Tr`, KITTI-360.
    F64([[f64; 4]; 4]),
}

impl Extrinsics {
    /// The world-to-camera transform of a camera-to-world `pose` stored in `f32` (NYUv2):
    /// inverted in `f64` and rounded to `f32`, as `numpy.linalg.inv` does for `f32` input.
    pub fn from_f32_pose(pose: &[[f32; 4]; 4]) -> Result<Self> {
        let mut p = [[0.0f64; 4]; 4];
        for r in 0..4 {
            for c in 0..4 {
                p[r][c] = pose[r][c] as f64;
            }
        }
        let inv =
            invert4(&p).ok_or_else(|| DataError::Invalid("camera pose is singular".to_string()))?;
        let mut out = [[0.0f32; 4]; 4];
        for r in 0..4 {
            for c in 0..4 {
                out[r][c] = inv[r][c] as f32;
            }
        }
        Ok(Extrinsics::F32(out))
    }

    /// The matrix in `f64`.
    pub fn matrix_f64(&self) -> [[f64; 4]; 4] {
        match self {
            Extrinsics::F64(m) => *m,
            Extrinsics::F32(m) => {
                let mut out = [[0.0; 4]; 4];
                for r in 0..4 {
                    for c in 0..4 {
                        out[r][c] = m[r][c] as f64;
                    }
                }
                out
            }
        }
    }
}

/// The largest magnitude of an intrinsic (focal lengths and principal point, in pixels; the
/// datasets' are below 1e4): beyond it the projection's `f32` arithmetic loses the pixel.
pub const MAX_INTRINSIC: f64 = 1e7;

/// The largest translation a camera pose may have, in metres: far beyond any scene, and far
/// from where the projection's `f32` arithmetic overflows.
pub const MAX_TRANSLATION: f64 = 1e6;

/// Why `pose` is not a rigid transform (rotation and translation), or `None` when it is:
/// finite, last row `[0, 0, 0, 1]`, an orthonormal rotation part (1e-3) with determinant +1,
/// a translation of at most [`MAX_TRANSLATION`].
pub fn rigid_pose_error(pose: &[[f64; 4]; 4]) -> Option<String> {
    if pose.iter().flatten().any(|v| !v.is_finite()) {
        return Some("the pose is not finite".into());
    }
    if pose[3] != [0.0, 0.0, 0.0, 1.0] {
        return Some(format!("its last row is {:?}, not [0, 0, 0, 1]", pose[3]));
    }
    for i in 0..3 {
        for j in 0..3 {
            let dot: f64 = (0..3).map(|r| pose[r][i] * pose[r][j]).sum();
            let want = if i == j { 1.0 } else { 0.0 };
            if (dot - want).abs() > 1e-3 {
                return Some(
                    "its rotation part is not orthonormal (a rigid camera pose has no scale or shear)"
                        .into(),
                );
            }
        }
    }
    if rotation_det(pose) < 0.0 {
        return Some("its rotation part is a reflection (determinant -1)".into());
    }
    if (0..3).any(|r| pose[r][3].abs() > MAX_TRANSLATION) {
        return Some(format!("its translation is beyond {MAX_TRANSLATION} m"));
    }
    None
}

/// The determinant of the rotation (upper-left 3x3) part of a 4x4 transform.
pub fn rotation_det(m: &[[f64; 4]; 4]) -> f64 {
    m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
}

/// Inverts a 4x4 matrix by LU decomposition with partial pivoting (the LAPACK `gesv` route
/// `numpy.linalg.inv` takes). `None` when the matrix is singular.
#[allow(clippy::needless_range_loop)] // index loops read like the LU algorithm
pub fn invert4(m: &[[f64; 4]; 4]) -> Option<[[f64; 4]; 4]> {
    let mut a = *m;
    let mut perm = [0usize, 1, 2, 3];
    for k in 0..4 {
        let mut p = k;
        let mut best = a[k][k].abs();
        for (i, row) in a.iter().enumerate().skip(k + 1) {
            if row[k].abs() > best {
                best = row[k].abs();
                p = i;
            }
        }
        if best == 0.0 || !best.is_finite() {
            return None;
        }
        a.swap(k, p);
        perm.swap(k, p);
        let pivot = a[k][k];
        for i in k + 1..4 {
            a[i][k] /= pivot;
            let l = a[i][k];
            for j in k + 1..4 {
                a[i][j] -= l * a[k][j];
            }
        }
    }
    let mut inv = [[0.0f64; 4]; 4];
    for col in 0..4 {
        // b = P * e_col
        let mut b = [0.0f64; 4];
        for (i, &pi) in perm.iter().enumerate() {
            b[i] = if pi == col { 1.0 } else { 0.0 };
        }
        for i in 0..4 {
            for j in 0..i {
                b[i] -= a[i][j] * b[j];
            }
        }
        for i in (0..4).rev() {
            for j in i + 1..4 {
                b[i] -= a[i][j] * b[j];
            }
            b[i] /= a[i][i];
        }
        for (i, &bi) in b.iter().enumerate() {
            inv[i][col] = bi;
        }
    }
    Some(inv)
}

/// The voxel volume in the scene frame: origin of voxel `(0, 0, 0)`'s corner, voxel edge and
/// extent in metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VoxelVolume {
    /// Scene-frame coordinates of the volume's minimum corner.
    pub origin: [f64; 3],
    /// Voxel edge in metres.
    pub voxel_size: f64,
    /// Extent in metres along x, y, z.
    pub scene_size: [f64; 3],
}

impl VoxelVolume {
    /// The number of voxels along each axis: `ceil(((origin + size) - origin) / voxel)`,
    /// evaluated in `f64` as the reference does.
    pub fn dims(&self) -> [usize; 3] {
        let mut d = [0usize; 3];
        for (i, di) in d.iter_mut().enumerate() {
            let hi = self.origin[i] + self.scene_size[i];
            let n = ((hi - self.origin[i]) / self.voxel_size).ceil();
            *di = if n.is_finite() && n > 0.0 {
                n as usize
            } else {
                0
            };
        }
        d
    }

    /// The same volume with voxels `factor` times larger (KITTI's scale-2 projection).
    pub fn scaled(&self, factor: usize) -> Self {
        VoxelVolume {
            voxel_size: self.voxel_size * factor as f64,
            ..*self
        }
    }
}

/// The projection of every voxel centroid, in the order of the reference's
/// `meshgrid(range(X), range(Y), range(Z), indexing='ij')` flattening: x slowest, z fastest.
#[derive(Debug, Clone, PartialEq)]
pub struct Projection {
    /// Grid shape `[X, Y, Z]` of the projected volume (scene-frame axes).
    pub dims: [usize; 3],
    /// Pixel `[u, v]` of each voxel centroid (rounded half to even).
    pub pix: Vec<[i64; 2]>,
    /// Depth of each centroid along the camera's z axis, in metres.
    pub pix_z: Vec<f64>,
    /// Whether the centroid lies in front of the camera and inside the image.
    pub fov_mask: Vec<bool>,
    /// Image width used for the field-of-view test.
    pub img_w: usize,
    /// Image height used for the field-of-view test.
    pub img_h: usize,
}

impl Projection {
    /// Number of voxels.
    pub fn len(&self) -> usize {
        self.pix.len()
    }

    /// True when the volume has no voxels.
    pub fn is_empty(&self) -> bool {
        self.pix.is_empty()
    }

    /// Mirrors the projections for a horizontally flipped image: `u -> W - 1 - u`, as the
    /// reference's flip augmentation does (the field-of-view mask is unchanged, it is symmetric).
    pub fn flip_horizontal(&mut self) {
        let w = self.img_w as i64;
        for p in &mut self.pix {
            // Saturating: a voxel on the camera plane projects to i64's end.
            p[0] = (w - 1).saturating_sub(p[0]);
        }
    }

    /// The pixels as a flat `[u0, v0, u1, v1, ...]` vector (for an `(N, 2)` tensor).
    pub fn pix_flat(&self) -> Vec<i64> {
        self.pix.iter().flat_map(|p| [p[0], p[1]]).collect()
    }

    /// The field-of-view mask as `0` / `1` bytes.
    pub fn fov_u8(&self) -> Vec<u8> {
        self.fov_mask.iter().map(|&b| b as u8).collect()
    }
}

/// Projects the centroids of `volume`'s voxels into an `img_w x img_h` image through
/// `extrinsics` (scene -> camera) and `intrinsics`.
pub fn vox2pix(
    extrinsics: &Extrinsics,
    intrinsics: &Intrinsics,
    volume: &VoxelVolume,
    img_w: usize,
    img_h: usize,
) -> Projection {
    let dims = volume.dims();
    let n = dims[0] * dims[1] * dims[2];
    let origin32 = [
        volume.origin[0] as f32,
        volume.origin[1] as f32,
        volume.origin[2] as f32,
    ];
    let vs = volume.voxel_size;
    // Centroid coordinate along one axis: (origin + vs * i) + vs * 0.5 in f64, stored as f32.
    let centre = |axis: usize, i: usize| -> f32 {
        ((origin32[axis] as f64 + vs * (i as f32) as f64) + vs * 0.5) as f32
    };
    let cx_axis: Vec<f32> = (0..dims[0]).map(|i| centre(0, i)).collect();
    let cy_axis: Vec<f32> = (0..dims[1]).map(|i| centre(1, i)).collect();
    let cz_axis: Vec<f32> = (0..dims[2]).map(|i| centre(2, i)).collect();

    let mut pix = vec![[0i64; 2]; n];
    let mut pix_z = vec![0f64; n];
    let mut fov_mask = vec![false; n];
    let axes = Axes {
        x: &cx_axis,
        y: &cy_axis,
        z: &cz_axis,
    };
    let out = Outputs {
        pix: &mut pix,
        pix_z: &mut pix_z,
        fov: &mut fov_mask,
    };
    project_all(
        extrinsics,
        intrinsics,
        &axes,
        out,
        img_w as i64,
        img_h as i64,
    );
    Projection {
        dims,
        pix,
        pix_z,
        fov_mask,
        img_w,
        img_h,
    }
}

struct Axes<'a> {
    x: &'a [f32],
    y: &'a [f32],
    z: &'a [f32],
}

struct Outputs<'a> {
    pix: &'a mut [[i64; 2]],
    pix_z: &'a mut [f64],
    fov: &'a mut [bool],
}

/// Projects every voxel, one x-slab per task in parallel.
fn project_all(e: &Extrinsics, k: &Intrinsics, axes: &Axes, out: Outputs, w: i64, h: i64) {
    let slab = (axes.y.len() * axes.z.len()).max(1);
    let Outputs { pix, pix_z, fov } = out;
    pix.par_chunks_mut(slab)
        .zip(pix_z.par_chunks_mut(slab))
        .zip(fov.par_chunks_mut(slab))
        .zip(axes.x.par_iter())
        .for_each(|(((pix, pix_z), fov), &x)| {
            let out = Outputs { pix, pix_z, fov };
            project_slab(e, k, x, axes, out, w, h);
        });
}

/// Runs a slab with hardware FMA where the CPU has it (the results are identical: `mul_add`
/// is a fused operation either way, only its speed differs).
fn project_slab(e: &Extrinsics, k: &Intrinsics, x: f32, axes: &Axes, out: Outputs, w: i64, h: i64) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU supports FMA, checked just above.
            unsafe { project_slab_fma(e, k, x, axes, out, w, h) };
            return;
        }
    }
    project_slab_generic(e, k, x, axes, out, w, h);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "fma")]
unsafe fn project_slab_fma(
    e: &Extrinsics,
    k: &Intrinsics,
    x: f32,
    axes: &Axes,
    out: Outputs,
    w: i64,
    h: i64,
) {
    project_slab_generic(e, k, x, axes, out, w, h);
}

#[inline(always)]
fn project_slab_generic(
    e: &Extrinsics,
    k: &Intrinsics,
    x: f32,
    axes: &Axes,
    out: Outputs,
    w: i64,
    h: i64,
) {
    let fx = k.fx as f32;
    let fy = k.fy as f32;
    let cx = k.cx as f32;
    let cy = k.cy as f32;
    let mut n = 0usize;
    let Outputs { pix, pix_z, fov } = out;
    match e {
        Extrinsics::F32(t) => {
            for &y in axes.y {
                for &z in axes.z {
                    let p = [x, y, z, 1.0f32];
                    let c0 = dot4_f32(&t[0], &p);
                    let c1 = dot4_f32(&t[1], &p);
                    let c2 = dot4_f32(&t[2], &p);
                    let u = round_i64_f32(c0 * fx / c2 + cx);
                    let v = round_i64_f32(c1 * fy / c2 + cy);
                    pix[n] = [u, v];
                    pix_z[n] = c2 as f64;
                    fov[n] = u >= 0 && u < w && v >= 0 && v < h && c2 > 0.0;
                    n += 1;
                }
            }
        }
        Extrinsics::F64(t) => {
            let (fx, fy, cx, cy) = (fx as f64, fy as f64, cx as f64, cy as f64);
            for &y in axes.y {
                for &z in axes.z {
                    let p = [x as f64, y as f64, z as f64, 1.0f64];
                    let c0 = dot4_f64(&t[0], &p);
                    let c1 = dot4_f64(&t[1], &p);
                    let c2 = dot4_f64(&t[2], &p);
                    let u = round_i64_f64(c0 * fx / c2 + cx);
                    let v = round_i64_f64(c1 * fy / c2 + cy);
                    pix[n] = [u, v];
                    pix_z[n] = c2;
                    fov[n] = u >= 0 && u < w && v >= 0 && v < h && c2 > 0.0;
                    n += 1;
                }
            }
        }
    }
}

/// One row of the 4x4 transform times a homogeneous point, accumulated left to right with
/// fused multiply-adds (the order of an FMA GEMM kernel over k = 0..4).
#[inline(always)]
fn dot4_f32(r: &[f32; 4], p: &[f32; 4]) -> f32 {
    let mut acc = r[0] * p[0];
    acc = r[1].mul_add(p[1], acc);
    acc = r[2].mul_add(p[2], acc);
    r[3].mul_add(p[3], acc)
}

#[inline(always)]
fn dot4_f64(r: &[f64; 4], p: &[f64; 4]) -> f64 {
    let mut acc = r[0] * p[0];
    acc = r[1].mul_add(p[1], acc);
    acc = r[2].mul_add(p[2], acc);
    r[3].mul_add(p[3], acc)
}

#[inline(always)]
fn round_i64_f32(v: f32) -> i64 {
    v.round_ties_even() as i64
}

#[inline(always)]
fn round_i64_f64(v: f64) -> i64 {
    v.round_ties_even() as i64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scaling_maps_pixel_centres_to_pixel_centres() {
        let k = Intrinsics {
            fx: 500.0,
            fy: 400.0,
            cx: 319.5,
            cy: 239.5,
        };
        // Halved: the centre of pixels 0 and 1 (0.5) is the centre of block 0, and the
        // image centre stays the image centre.
        let h = k.scaled(0.5, 0.5);
        assert_eq!((h.fx, h.fy), (250.0, 200.0));
        assert_eq!((h.cx, h.cy), (159.5, 119.5));
        let back = h.scaled(2.0, 2.0);
        assert_eq!(back, k);
        let p = |k: &Intrinsics, x: f64| k.fx * x + k.cx;
        assert!(((p(&k, 0.1) + 0.5) * 0.5 - 0.5 - p(&h, 0.1)).abs() < 1e-12);
    }

    #[test]
    #[allow(clippy::needless_range_loop)]
    fn inverse_of_a_rigid_transform() {
        let m = [
            [0.0, -1.0, 0.0, 1.0],
            [0.0, 0.0, -1.0, 2.0],
            [1.0, 0.0, 0.0, 3.0],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let inv = invert4(&m).unwrap();
        for i in 0..4 {
            for j in 0..4 {
                let v: f64 = (0..4).map(|k| m[i][k] * inv[k][j]).sum();
                assert!((v - (i == j) as u8 as f64).abs() < 1e-12);
            }
        }
        assert!(invert4(&[[0.0; 4]; 4]).is_none());
    }

    #[test]
    fn volume_dims_round_up() {
        let v = VoxelVolume {
            origin: [-2.4, 0.2, 0.0],
            voxel_size: 0.08,
            scene_size: [4.8, 4.8, 2.88],
        };
        assert_eq!(v.dims(), [60, 60, 36]);
        assert_eq!(v.scaled(2).dims(), [30, 30, 18]);
        let v = VoxelVolume {
            origin: [0.0, 0.0, 0.0],
            voxel_size: 0.3,
            scene_size: [1.0, 0.9, 0.1],
        };
        assert_eq!(v.dims(), [4, 3, 1]);
    }

    #[test]
    fn projection_of_a_point_ahead_rounds_half_to_even() {
        // Identity extrinsics: one voxel centred at (0.5, 0.25, 2) with size 1 -> x at z = 2.
        let vol = VoxelVolume {
            origin: [0.0, -0.25, 1.5],
            voxel_size: 1.0,
            scene_size: [1.0, 1.0, 1.0],
        };
        let k = Intrinsics {
            fx: 1.0,
            fy: 2.0,
            cx: 10.0,
            cy: 20.0,
        };
        let mut id = [[0.0f64; 4]; 4];
        for (i, row) in id.iter_mut().enumerate() {
            row[i] = 1.0;
        }
        // u = 0.5 * 1 / 2 + 10 = 10.25 -> 10, v = 0.25 * 2 / 2 + 20 = 20.25 -> 20.
        let p = vox2pix(&Extrinsics::F64(id), &k, &vol, 11, 21);
        assert_eq!(p.pix, vec![[10, 20]]);
        assert_eq!(p.pix_z, vec![2.0]);
        assert_eq!(p.fov_mask, vec![true]);
        let p = vox2pix(&Extrinsics::F64(id), &k, &vol, 10, 21);
        assert_eq!(p.fov_mask, vec![false]);
        // Half-way cases round to even: x = 1 at z = 2 with fx = 1 -> 10.5 -> 10.
        let vol = VoxelVolume {
            origin: [0.5, -0.5, 1.5],
            ..vol
        };
        let p = vox2pix(&Extrinsics::F64(id), &k, &vol, 100, 100);
        assert_eq!(p.pix[0][0], 10);
        let mut flipped = p.clone();
        flipped.flip_horizontal();
        assert_eq!(flipped.pix[0][0], 89);
    }
}
