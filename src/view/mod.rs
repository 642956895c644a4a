//! Pictures of a predicted grid: an oblique rendering ([`render`]) and the interactive page
//! ([`viewer`]), both drawn in a sample's [`GridView`] (where the grid lies in the scene,
//! what the camera sees of it, the camera, the dataset's classes).

pub mod render;
pub mod viewer;

pub use render::{png, side_by_side, Frustum, VoxelScene};
pub use viewer::{class_counts, input_image, Panel};

use crate::classes::{classes, ClassInfo};
use crate::infer::output_fov;
use crate::scene::GridPlacement;
use monoscene_data::Sample;
use monoscene_model::Dataset;

/// Errors of the pictures.
#[derive(Debug, thiserror::Error)]
pub enum ViewError {
    /// The grid, mask or sample do not fit together.
    #[error("{0}")]
    Invalid(String),
    /// An image could not be encoded.
    #[error("encoding {0}: {1}")]
    Encode(&'static str, #[source] image::ImageError),
    /// The page's data could not be serialized.
    #[error("viewer: {0}")]
    Json(#[from] serde_json::Error),
    /// The sample's field of view could not be computed.
    #[error(transparent)]
    Train(#[from] monoscene_train::train::TrainError),
}

/// The result of the pictures.
pub type Result<T> = std::result::Result<T, ViewError>;

/// `bail!` of the pictures: returns a [`ViewError::Invalid`] of the formatted message.
macro_rules! bail {
    ($($t:tt)*) => {
        return Err($crate::view::ViewError::Invalid(format!($($t)*)))
    };
}
use bail;

/// Classes the renderings leave out: NYUv2's ceiling (it would cover the room, as in the
/// paper's figures).
pub fn hidden_classes(dataset: Dataset) -> &'static [u8] {
    match dataset {
        Dataset::Nyu => &[1],
        Dataset::Kitti | Dataset::Kitti360 => &[],
    }
}

/// The output grid of a sample in the scene: where it lies, what of it the camera sees, the
/// camera, and the dataset's classes; every picture of a grid of that sample is drawn in it.
pub struct GridView {
    dataset: Dataset,
    dims: [usize; 3],
    place: GridPlacement,
    fov: Option<Vec<bool>>,
    frustum: Frustum,
    classes: ClassInfo,
}

impl GridView {
    /// The view of the `dims` output grid of `sample`, whose volume starts at `origin`.
    pub fn new(
        dataset: Dataset,
        sample: &Sample,
        origin: [f64; 3],
        dims: [usize; 3],
    ) -> Result<Self> {
        let place = GridPlacement::of(dataset, sample, origin)
            .ok_or_else(|| ViewError::Invalid("the camera pose is not invertible".into()))?;
        let fov = output_fov(sample, dims)?.map(|f| f.into_iter().map(|v| v != 0).collect());
        let k = &sample.intrinsics;
        let far = match dataset {
            Dataset::Nyu => 4.0,
            Dataset::Kitti | Dataset::Kitti360 => 35.0,
        };
        let frustum = Frustum::pinhole(
            [k.fx, k.fy, k.cx, k.cy],
            (sample.img_w as u32, sample.img_h as u32),
            &place.cam_pose,
            far,
        );
        Ok(Self {
            dataset,
            dims,
            place,
            fov,
            frustum,
            classes: classes(dataset),
        })
    }

    /// `labels` (over this grid) with the dataset's colours, the FOV mask and the camera.
    pub fn scene<'a>(&'a self, labels: &'a [u8]) -> VoxelScene<'a> {
        VoxelScene {
            labels,
            dims: self.dims,
            axes: self.place.axes,
            origin: self.place.origin,
            voxel_size: self.place.voxel_size,
            up: self.place.up,
            colors: &self.classes.colors,
            fov: self.fov.as_deref(),
            frustum: Some(self.frustum),
            hidden: hidden_classes(self.dataset),
        }
    }

    /// The oblique rendering of `labels`.
    pub fn render(&self, labels: &[u8]) -> Result<image::RgbImage> {
        self.scene(labels).render(960, 720)
    }

    /// The interactive page of the named grids side by side, the input image beside them.
    pub fn page(&self, title: &str, grids: &[(&str, &[u8])], sample: &Sample) -> Result<String> {
        let scenes: Vec<VoxelScene> = grids.iter().map(|(_, l)| self.scene(l)).collect();
        let panels: Vec<Panel> = grids
            .iter()
            .zip(&scenes)
            .map(|((name, _), scene)| Panel { name, scene })
            .collect();
        viewer::page(
            title,
            &self.classes.names,
            &panels,
            input_image(sample).as_ref(),
        )
    }
}
