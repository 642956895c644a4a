//! A prepared sample (plain Rust arrays) and its conversion to a batch of candle tensors.

use crate::camera::{Intrinsics, Projection};
use crate::error::{DataError, Result};
use crate::grid::Grid;
use crate::supervision::{Frustums, RelationMatrix};
use candle_core::{DType, Device, Tensor};

/// A voxel projection at one 3D scale (1 = the finest grid of the dataset's output volume;
/// SemanticKITTI also projects at scale 2 for FLoSP).
#[derive(Debug, Clone, PartialEq)]
pub struct ScaledProjection {
    /// Voxel edge multiplier relative to the dataset's base voxel.
    pub scale: usize,
    /// The projection of that grid's centroids.
    pub projection: Projection,
}

/// One input (and, with labels, its supervision) ready for the network and the losses.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// Scan / frame name.
    pub name: String,
    /// Normalized image, `(3, img_h, img_w)` row-major.
    pub image: Vec<f32>,
    /// Image width.
    pub img_w: usize,
    /// Image height.
    pub img_h: usize,
    /// Voxel projections (pixels, depth, field of view) per 3D scale, in the reference's
    /// meshgrid voxel order of the projected volume.
    pub projections: Vec<ScaledProjection>,
    /// How the label grid's axes map onto the projected volume's axes (see
    /// [`crate::supervision::local_frustums`]): `[0, 2, 1]` for NYUv2, `[0, 1, 2]` for KITTI.
    pub target_axes: [usize; 3],
    /// Labels at the output resolution (absent for inference-only data).
    pub target: Option<Grid<u8>>,
    /// CRP relation matrices.
    pub relations: Option<RelationMatrix>,
    /// Local frustums of the output grid.
    pub frustums: Option<Frustums>,
    /// Camera intrinsics.
    pub intrinsics: Intrinsics,
    /// Scene-to-camera transform.
    pub extrinsics: [[f64; 4]; 4],
    /// Whether the image (and projections) were flipped left-right.
    pub flipped: bool,
    /// The key of the network's random draws for this sample (drop-connect's masks): set by
    /// the loader from the run's seed, the epoch and the sample's index, so that whichever
    /// data-parallel rank trains it draws the same; `None` elsewhere (fresh draws).
    pub draw_key: Option<u64>,
}

impl Sample {
    /// The projection at `scale`, if the sample has one.
    pub fn projection(&self, scale: usize) -> Option<&Projection> {
        self.projections
            .iter()
            .find(|p| p.scale == scale)
            .map(|p| &p.projection)
    }

    /// This sample as a batch of one.
    pub fn to_batch(&self, device: &Device) -> Result<Batch> {
        Batch::collate(std::slice::from_ref(self), device)
    }
}

/// Samples stacked along a leading batch dimension, as candle tensors.
#[derive(Debug, Clone)]
pub struct Batch {
    /// Sample names.
    pub names: Vec<String>,
    /// The samples' [`Sample::draw_key`]s, where every sample has one.
    pub draw_keys: Option<Vec<u64>>,
    /// `(B, 3, H, W)` f32 normalized images.
    pub img: Tensor,
    /// Per 3D scale: `(B, N, 2)` i64 pixel coordinates `[u, v]`.
    pub projected_pix: Vec<(usize, Tensor)>,
    /// Per 3D scale: `(B, N)` u8 field-of-view masks (1 = visible).
    pub fov_mask: Vec<(usize, Tensor)>,
    /// Per 3D scale: `(B, N)` f32 centroid depths.
    pub pix_z: Vec<(usize, Tensor)>,
    /// `(B, X, Y, Z)` u8 labels (255 unknown).
    pub target: Option<Tensor>,
    /// `(B, X, Y, Z)` u8 frustum index per voxel (255 none).
    pub frustum_ids: Option<Tensor>,
    /// Number of frustums `F`.
    pub n_frustums: usize,
    /// `(B, F, C)` f32 class counts per frustum.
    pub frustums_class_dists: Option<Tensor>,
    /// `(B, R, N, S)` u8 CRP relation matrices.
    pub cp_matrices: Option<Tensor>,
    /// `(B, 3, 3)` f64 intrinsics.
    pub cam_k: Tensor,
    /// `(B, 4, 4)` f64 scene-to-camera transforms.
    pub extrinsics: Tensor,
}

impl Batch {
    /// Stacks `samples`; they must share shapes (image, grids, scales).
    pub fn collate(samples: &[Sample], device: &Device) -> Result<Batch> {
        let first = samples
            .first()
            .ok_or_else(|| DataError::Invalid("cannot collate an empty batch".into()))?;
        let b = samples.len();
        let (h, w) = (first.img_h, first.img_w);
        for s in samples {
            if s.img_h != h || s.img_w != w || s.image.len() != 3 * h * w {
                return Err(DataError::Invalid(format!(
                    "sample {} has a {}x{} image, the batch {}x{}",
                    s.name, s.img_w, s.img_h, w, h
                )));
            }
        }
        let img: Vec<f32> = samples
            .iter()
            .flat_map(|s| s.image.iter().copied())
            .collect();
        let img = Tensor::from_vec(img, (b, 3, h, w), device)?;

        let mut projected_pix = Vec::new();
        let mut fov_mask = Vec::new();
        let mut pix_z = Vec::new();
        for sp in &first.projections {
            let n = sp.projection.len();
            let mut pix = Vec::with_capacity(b * n * 2);
            let mut fov = Vec::with_capacity(b * n);
            let mut zs = Vec::with_capacity(b * n);
            for s in samples {
                let p = s
                    .projection(sp.scale)
                    .filter(|p| p.len() == n)
                    .ok_or_else(|| {
                        DataError::Invalid(format!(
                            "sample {} lacks a projection of {n} voxels at scale {}",
                            s.name, sp.scale
                        ))
                    })?;
                pix.extend(p.pix.iter().flat_map(|q| [q[0], q[1]]));
                fov.extend(p.fov_mask.iter().map(|&m| m as u8));
                zs.extend(p.pix_z.iter().map(|&z| z as f32));
            }
            projected_pix.push((sp.scale, Tensor::from_vec(pix, (b, n, 2), device)?));
            fov_mask.push((sp.scale, Tensor::from_vec(fov, (b, n), device)?));
            pix_z.push((sp.scale, Tensor::from_vec(zs, (b, n), device)?));
        }

        let target = stack_grids(samples, |s| s.target.as_ref(), "target", device)?;
        let frustum_ids = stack_grids(
            samples,
            |s| s.frustums.as_ref().map(|f| &f.ids),
            "frustum ids",
            device,
        )?;
        let n_frustums = first.frustums.as_ref().map(|f| f.count()).unwrap_or(0);
        let frustums_class_dists = match &first.frustums {
            None => None,
            Some(f0) => {
                let mut v = Vec::with_capacity(b * f0.class_counts.len());
                for s in samples {
                    let f = s
                        .frustums
                        .as_ref()
                        .filter(|f| f.size == f0.size && f.n_classes == f0.n_classes)
                        .ok_or_else(|| {
                            DataError::Invalid(format!("sample {} has other frustums", s.name))
                        })?;
                    v.extend_from_slice(&f.class_counts);
                }
                Some(Tensor::from_vec(v, (b, f0.count(), f0.n_classes), device)?)
            }
        };
        let cp_matrices = match &first.relations {
            None => None,
            Some(r0) => {
                let mut v = Vec::with_capacity(b * r0.data.len());
                for s in samples {
                    let r = s
                        .relations
                        .as_ref()
                        .filter(|r| {
                            r.n_relations == r0.n_relations
                                && r.n_voxels == r0.n_voxels
                                && r.n_mega == r0.n_mega
                        })
                        .ok_or_else(|| {
                            DataError::Invalid(format!(
                                "sample {} has other relation matrices",
                                s.name
                            ))
                        })?;
                    v.extend_from_slice(&r.data);
                }
                Some(Tensor::from_vec(
                    v,
                    (b, r0.n_relations, r0.n_voxels, r0.n_mega),
                    device,
                )?)
            }
        };
        let cam_k: Vec<f64> = samples
            .iter()
            .flat_map(|s| s.intrinsics.matrix().into_iter().flatten())
            .collect();
        let extrinsics: Vec<f64> = samples
            .iter()
            .flat_map(|s| s.extrinsics.into_iter().flatten())
            .collect();
        Ok(Batch {
            names: samples.iter().map(|s| s.name.clone()).collect(),
            draw_keys: samples.iter().map(|s| s.draw_key).collect(),
            img,
            projected_pix,
            fov_mask,
            pix_z,
            target,
            frustum_ids,
            n_frustums,
            frustums_class_dists,
            cp_matrices,
            cam_k: Tensor::from_vec(cam_k, (b, 3, 3), device)?,
            extrinsics: Tensor::from_vec(extrinsics, (b, 4, 4), device)?,
        })
    }

    /// Batch size.
    pub fn len(&self) -> usize {
        self.names.len()
    }

    /// True for an empty batch (never produced by [`Batch::collate`]).
    pub fn is_empty(&self) -> bool {
        self.names.is_empty()
    }

    /// The `(B, N, 2)` pixels at `scale`.
    pub fn projected_pix(&self, scale: usize) -> Option<&Tensor> {
        self.projected_pix
            .iter()
            .find(|(s, _)| *s == scale)
            .map(|(_, t)| t)
    }

    /// The `(B, N)` field-of-view mask at `scale`.
    pub fn fov_mask(&self, scale: usize) -> Option<&Tensor> {
        self.fov_mask
            .iter()
            .find(|(s, _)| *s == scale)
            .map(|(_, t)| t)
    }

    /// The reference's dense `(B, F, X, Y, Z)` u8 frustum masks, expanded from the ids on the
    /// batch's device (`None` without frustums).
    pub fn frustum_masks(&self) -> Result<Option<Tensor>> {
        let Some(ids) = &self.frustum_ids else {
            return Ok(None);
        };
        let f = self.n_frustums;
        let (b, x, y, z) = ids.dims4()?;
        let voxels = x * y * z;
        // One pass over the ids, each voxel setting its frustum's mask (a comparison per
        // frustum and voxel, on the broadcast ids, took a hundred times longer).
        let values = ids.flatten_all()?.to_dtype(DType::U8)?.to_vec1::<u8>()?;
        let mut masks = vec![0u8; b * f * voxels];
        if voxels > 0 {
            for (item, chunk) in values.chunks_exact(voxels).enumerate() {
                for (v, &id) in chunk.iter().enumerate() {
                    let id = id as usize;
                    if id < f {
                        masks[(item * f + id) * voxels + v] = 1;
                    }
                }
            }
        }
        Ok(Some(Tensor::from_vec(
            masks,
            (b, f, x, y, z),
            ids.device(),
        )?))
    }
}

fn stack_grids<'a>(
    samples: &'a [Sample],
    get: impl Fn(&'a Sample) -> Option<&'a Grid<u8>>,
    what: &str,
    device: &Device,
) -> Result<Option<Tensor>> {
    let Some(g0) = get(&samples[0]) else {
        return Ok(None);
    };
    let d = g0.dims();
    let mut v = Vec::with_capacity(samples.len() * g0.len());
    for s in samples {
        let g = get(s).filter(|g| g.dims() == d).ok_or_else(|| {
            DataError::Invalid(format!("sample {} lacks a {what} grid of {d:?}", s.name))
        })?;
        v.extend_from_slice(g.as_slice());
    }
    Ok(Some(Tensor::from_vec(
        v,
        (samples.len(), d[0], d[1], d[2]),
        device,
    )?))
}
