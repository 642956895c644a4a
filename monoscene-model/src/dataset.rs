//! The dataset a network is built for: its 3D UNet, its output grid and the order in which
//! FLoSP fills the projected voxels.

use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};

/// The dataset a MonoScene network is built for (it picks the 3D UNet and the voxel layout).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Dataset {
    /// NYUv2 (indoor, 60x36x60 output at 1:4).
    #[serde(rename = "NYU")]
    Nyu,
    /// SemanticKITTI (outdoor, 256x256x32 output at 1:1).
    #[serde(rename = "kitti")]
    Kitti,
}

impl Dataset {
    /// The reference's name (`"NYU"`, `"kitti"`).
    pub fn name(self) -> &'static str {
        match self {
            Dataset::Nyu => "NYU",
            Dataset::Kitti => "kitti",
        }
    }
}

impl std::str::FromStr for Dataset {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "nyu" | "nyuv2" => Ok(Dataset::Nyu),
            "kitti" | "semantic_kitti" | "semantickitti" | "kitti360" | "kitti-360" => {
                Ok(Dataset::Kitti)
            }
            _ => Err(Error::Config(format!(
                "unknown dataset {} (NYU or kitti)",
                crate::error::brief(&s)
            ))),
        }
    }
}
