//! The settings of a training run, typed: what `monoscene train` reads from a `--config` TOML
//! file and its flags, and saves as `RUN/train.json` for `--resume`. Defaults live here, in
//! [`TrainConfig::default`], and only here; they are the reference's (MultiStepLR at epoch
//! 20 with gamma 0.1, AdamW 1e-4 / 1e-4, 30 epochs, frustum size 8).

use crate::fit::FitOptions;
use crate::optim::AdamWConfig;
use crate::train::TrainOptions;
use monoscene_data::SampleOptions;
use monoscene_losses::Losses;
use monoscene_model::ops::Precision;
use monoscene_model::recompute::{Checkpointing, SavedActivations};
use monoscene_model::{Backbone, Config, Dataset};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Errors of a training configuration.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file is no valid configuration (unknown option, wrong type, not TOML / JSON).
    #[error("{path}: {why}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// What is wrong, from the parser (at most a short quote of the file).
        why: String,
    },
    /// A value is out of range.
    #[error("{0}")]
    Invalid(String),
    /// Reading the file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
}

/// A dataset by the name users type (`nyu`, `kitti`, `kitti360`; any case), written lowercase.
mod preset {
    use monoscene_model::Dataset;
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(d: &Option<Dataset>, s: S) -> Result<S::Ok, S::Error> {
        match d {
            Some(d) => s.serialize_str(&d.name().to_ascii_lowercase()),
            None => s.serialize_none(),
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<Dataset>, D::Error> {
        let s: Option<String> = Option::deserialize(d)?;
        s.map(|s| s.parse().map_err(serde::de::Error::custom))
            .transpose()
    }
}

/// A backbone by the name users type (`b7`, `tf_efficientnet_b7_ns`), written `b7`.
mod backbone {
    use monoscene_model::Backbone;
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(b: &Backbone, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&format!("b{}", *b as usize))
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Backbone, D::Error> {
        String::deserialize(d)?
            .parse()
            .map_err(serde::de::Error::custom)
    }
}

/// Every setting of a training run. Unknown options are refused; an option left out takes
/// its default.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// The dataset (`nyu` or `kitti`).
    #[serde(with = "preset")]
    pub preset: Option<Dataset>,
    /// Dataset root.
    pub data_root: Option<PathBuf>,
    /// Preprocess cache folder (filled on first use).
    pub preprocess_root: Option<PathBuf>,
    /// Run folder.
    pub out: Option<PathBuf>,
    /// Epochs.
    pub epochs: usize,
    /// Batch size.
    pub batch_size: usize,
    /// Batches per optimisation step (gradient accumulation).
    pub accumulate: usize,
    /// Activation checkpointing (`off`, `blocks`, `all`). `blocks` by default: the full-size
    /// NYUv2 step in half the memory for about 1.3x the time, and the SemanticKITTI step at
    /// all on a 24 GB machine.
    pub checkpointing: Checkpointing,
    /// bf16 products (f32 sums) in the convolutions' forward and backward maps; the weights,
    /// gradients and optimizer state stay f32. Runs f32 on CPUs without AVX512-BF16.
    pub bf16: bool,
    /// AdamW learning rate.
    pub lr: f64,
    /// AdamW weight decay.
    pub weight_decay: f64,
    /// Epochs at which the learning rate is multiplied by 0.1.
    pub milestones: Vec<usize>,
    /// Stop after this many steps.
    pub max_steps: Option<usize>,
    /// Seed of the initialisation, augmentation and data order.
    pub seed: u64,
    /// Initial weights (`.ckpt` / `.safetensors` of the same architecture).
    pub init: Option<PathBuf>,
    /// ImageNet weights of the EfficientNet backbone (geffnet's or timm's state dict, a
    /// `.pth` or `.safetensors`), as the reference starts from; not with `init`.
    pub backbone_weights: Option<PathBuf>,
    /// The EfficientNet backbone.
    #[serde(with = "backbone")]
    pub backbone: Backbone,
    /// 3D feature channels (the preset's when left out: 200 NYUv2, 64 SemanticKITTI).
    pub feature: Option<usize>,
    /// Local frustums per image side.
    pub frustum_size: usize,
    /// Image downscaling factor (1 = full resolution).
    pub downscale: usize,
    /// Checkpoint every N steps.
    pub checkpoint_every: usize,
    /// Validation scenes per epoch (all when left out).
    pub max_val_scenes: Option<usize>,
    /// Without the cross-entropy.
    pub no_ce_loss: bool,
    /// Without the semantic SCAL loss.
    pub no_sem_scal_loss: bool,
    /// Without the geometric SCAL loss.
    pub no_geo_scal_loss: bool,
    /// Without the frustum proportion loss.
    pub no_fp_loss: bool,
    /// Without the relation loss.
    pub no_relation_loss: bool,
    /// Without the 3D context relation prior (and so without the relation loss).
    pub no_context_prior: bool,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            preset: None,
            data_root: None,
            preprocess_root: None,
            out: None,
            epochs: 30,
            batch_size: 1,
            accumulate: 1,
            checkpointing: Checkpointing::Blocks,
            bf16: false,
            lr: 1e-4,
            weight_decay: 1e-4,
            // The reference's MultiStepLR(milestones=[20], gamma=0.1).
            milestones: vec![20],
            max_steps: None,
            seed: 0,
            init: None,
            backbone_weights: None,
            backbone: Backbone::B7,
            feature: None,
            frustum_size: 8,
            downscale: 1,
            checkpoint_every: 100,
            max_val_scenes: None,
            no_ce_loss: false,
            no_sem_scal_loss: false,
            no_geo_scal_loss: false,
            no_fp_loss: false,
            no_relation_loss: false,
            no_context_prior: false,
        }
    }
}

/// The most bytes a configuration file may have (it holds a few dozen settings).
const MAX_FILE_BYTES: u64 = 1 << 20;

fn read_text(path: &Path) -> Result<String, ConfigError> {
    let io = |source| ConfigError::Io {
        path: path.to_path_buf(),
        source,
    };
    let bytes = monoscene_data::error::read_bounded(path, MAX_FILE_BYTES).map_err(|e| match e {
        monoscene_data::DataError::Io { source, .. } => io(source),
        monoscene_data::DataError::Format { reason, .. } => ConfigError::Parse {
            path: path.to_path_buf(),
            why: reason,
        },
        e => ConfigError::Parse {
            path: path.to_path_buf(),
            why: e.to_string(),
        },
    })?;
    String::from_utf8(bytes).map_err(|_| ConfigError::Parse {
        path: path.to_path_buf(),
        why: "not UTF-8 text".into(),
    })
}

/// A parser's message on one line, cut to a short prefix (it may quote the file).
fn brief(why: impl std::fmt::Display) -> String {
    let one: String = why
        .to_string()
        .split_whitespace()
        .collect::<Vec<_>>()
        .join(" ");
    match one.char_indices().nth(200) {
        Some((i, _)) => format!("{}...", &one[..i]),
        None => one,
    }
}

impl TrainConfig {
    /// Reads a TOML file of options (the flags' names with `_` for `-`); its values are
    /// checked as far as they can be without the rest (see [`TrainConfig::validate`]).
    pub fn from_toml_file(path: &Path) -> Result<Self, ConfigError> {
        let c: Self = toml::from_str(&read_text(path)?).map_err(|e| ConfigError::Parse {
            path: path.to_path_buf(),
            why: brief(e),
        })?;
        c.checked_in(path)
    }

    /// Reads a run's saved settings (`RUN/train.json`).
    pub fn from_json_file(path: &Path) -> Result<Self, ConfigError> {
        let c: Self = serde_json::from_str(&read_text(path)?).map_err(|e| ConfigError::Parse {
            path: path.to_path_buf(),
            why: brief(e),
        })?;
        c.checked_in(path)
    }

    /// `self` when its optimizer and loop settings are in range, else an error naming `path`.
    fn checked_in(self, path: &Path) -> Result<Self, ConfigError> {
        let checked = self.train_options(Vec::new()).and(self.fit_options());
        match checked {
            Ok(_) => Ok(self),
            Err(e) => Err(ConfigError::Parse {
                path: path.to_path_buf(),
                why: e.to_string(),
            }),
        }
    }

    /// The settings as pretty JSON (what `from_json_file` reads).
    pub fn to_json(&self) -> String {
        // A struct of plain fields always serializes.
        serde_json::to_string_pretty(self).unwrap_or_default()
    }

    /// The dataset, which a run must name.
    pub fn dataset(&self) -> Result<Dataset, ConfigError> {
        self.preset
            .ok_or_else(|| ConfigError::Invalid("--preset nyu|kitti|kitti360 is required".into()))
    }

    /// The network: the preset's, with this backbone, feature size and context prior.
    pub fn model(&self) -> Result<Config, ConfigError> {
        let mut cfg = Config::preset(self.dataset()?);
        cfg.backbone = self.backbone;
        if let Some(f) = self.feature {
            cfg.feature = f;
        }
        cfg.context_prior = !self.no_context_prior;
        // The training scale, checked as the samples' before the network records it.
        self.sample_options(&cfg)?;
        cfg.image_downscale = self.downscale;
        cfg.validate()
            .map_err(|e| ConfigError::Invalid(e.to_string()))?;
        Ok(cfg)
    }

    /// The enabled losses (the relation loss needs the context prior).
    pub fn losses(&self) -> Losses {
        Losses {
            ce: !self.no_ce_loss,
            sem_scal: !self.no_sem_scal_loss,
            geo_scal: !self.no_geo_scal_loss,
            frustum: !self.no_fp_loss,
            relation: !self.no_relation_loss && !self.no_context_prior,
        }
    }

    /// The trainer's options, with the dataset's class weights.
    pub fn train_options(&self, class_weights: Vec<f32>) -> Result<TrainOptions, ConfigError> {
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return Err(ConfigError::Invalid(format!(
                "the learning rate must be positive, got {}",
                self.lr
            )));
        }
        if !(self.weight_decay.is_finite() && self.weight_decay >= 0.0) {
            return Err(ConfigError::Invalid(format!(
                "the weight decay must be zero or positive, got {}",
                self.weight_decay
            )));
        }
        Ok(TrainOptions {
            adamw: AdamWConfig {
                lr: self.lr,
                weight_decay: self.weight_decay,
                ..Default::default()
            },
            milestones: self.milestones.clone(),
            gamma: 0.1,
            losses: self.losses(),
            class_weights,
            seed: self.seed,
            checkpointing: self.checkpointing,
            precision: if self.bf16 {
                Precision::Bf16
            } else {
                Precision::F32
            },
            // Not with `bf16`: the demo's loss curve leaves f32's by up to 3.3 % with the
            // boundaries in bf16 (`tests/bf16_curve.rs`), where bf16 products stay within 2 %.
            saved: SavedActivations::F32,
        })
    }

    /// The fit loop's options (checked).
    pub fn fit_options(&self) -> Result<FitOptions, ConfigError> {
        let f = FitOptions {
            epochs: self.epochs,
            max_steps: self.max_steps,
            max_seconds: None,
            batch_size: self.batch_size,
            accumulate: self.accumulate,
            seed: self.seed,
            checkpoint_every: self.checkpoint_every,
            max_val_scenes: self.max_val_scenes.unwrap_or(usize::MAX),
            memory_report: false,
        };
        f.validate()
            .map_err(|e| ConfigError::Invalid(e.to_string()))?;
        Ok(f)
    }

    /// The training samples' options for `model` (checked).
    pub fn sample_options(&self, model: &Config) -> Result<SampleOptions, ConfigError> {
        let s = SampleOptions {
            train: true,
            frustum_size: self.frustum_size,
            n_relations: model.n_relations,
            downscale: self.downscale,
        };
        s.validate(model.dataset)
            .map_err(|e| ConfigError::Invalid(e.to_string()))?;
        Ok(s)
    }

    /// Checks every setting, before a run writes anything; among them, that the run's saved
    /// settings ([`TrainConfig::to_json`]) stay within what a resume reads.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let saved = self.to_json().len();
        if saved as u64 > MAX_FILE_BYTES {
            return Err(ConfigError::Invalid(format!(
                "these settings take {saved} bytes as a run's train.json, more than a resume \
                 reads ({MAX_FILE_BYTES} at most); {} milestones are too many",
                self.milestones.len()
            )));
        }
        if self.init.is_some() && self.backbone_weights.is_some() {
            return Err(ConfigError::Invalid(
                "init and backbone_weights together: the weights of init hold the backbone too"
                    .into(),
            ));
        }
        let model = self.model()?;
        self.train_options(Vec::new())?;
        self.fit_options()?;
        self.sample_options(&model)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_reference_s_and_round_trip() {
        let c = TrainConfig::default();
        assert_eq!(
            (c.milestones.clone(), c.lr, c.weight_decay),
            (vec![20], 1e-4, 1e-4)
        );
        let t = TrainConfig {
            preset: Some(Dataset::Kitti),
            feature: Some(32),
            no_fp_loss: true,
            ..c
        };
        let back: TrainConfig = serde_json::from_str(&t.to_json()).unwrap();
        assert_eq!(back, t);
        assert!(t.to_json().contains("\"preset\": \"kitti\""));
        assert!(t.to_json().contains("\"backbone\": \"b7\""));
    }

    #[test]
    fn toml_is_typed_and_strict() {
        let t: TrainConfig =
            toml::from_str("preset = \"NYU\"\nbackbone = \"tf_efficientnet_b0_ns\"\nlr = 2e-3\nmilestones = [5, 8]")
                .unwrap();
        assert_eq!(t.preset, Some(Dataset::Nyu));
        assert_eq!(t.backbone, Backbone::B0);
        assert_eq!(t.milestones, [5, 8]);
        assert_eq!(t.epochs, 30, "left out: the default");
        for (bad, want) in [
            ("fetaure = 3", "unknown field"),
            ("feature = \"many\"", "feature"),
            ("feature = -1", "feature"),
            ("preset = \"mars\"", "unknown dataset"),
            ("backbone = \"b9\"", "unknown backbone"),
        ] {
            let e = toml::from_str::<TrainConfig>(bad).unwrap_err().to_string();
            assert!(e.contains(want), "{bad}: {e}");
        }
        // Old, sparse train.json files still read (everything left out takes its default).
        let j: TrainConfig = serde_json::from_str(r#"{"preset": "nyu", "max_steps": 2}"#).unwrap();
        assert_eq!((j.max_steps, j.batch_size), (Some(2), 1));
    }

    #[test]
    fn values_out_of_range_are_refused() {
        let base = TrainConfig {
            preset: Some(Dataset::Nyu),
            backbone: Backbone::B0,
            feature: Some(8),
            ..TrainConfig::default()
        };
        base.validate().unwrap();
        for (c, want) in [
            (
                TrainConfig {
                    lr: -1.0,
                    ..base.clone()
                },
                "learning rate",
            ),
            (
                TrainConfig {
                    lr: f64::NAN,
                    ..base.clone()
                },
                "learning rate",
            ),
            (
                TrainConfig {
                    weight_decay: -1.0,
                    ..base.clone()
                },
                "weight decay",
            ),
            (
                TrainConfig {
                    batch_size: 0,
                    ..base.clone()
                },
                "batch",
            ),
            (
                // 16 x 16 frustum ids do not fit the byte that holds them.
                TrainConfig {
                    frustum_size: 16,
                    ..base.clone()
                },
                "frustum size 16",
            ),
            (
                TrainConfig {
                    init: Some("a.ckpt".into()),
                    backbone_weights: Some("b.pth".into()),
                    ..base.clone()
                },
                "backbone_weights",
            ),
            (
                // A 1.4 MB train.json: a run that could not be resumed.
                TrainConfig {
                    milestones: (1..=200_000).collect(),
                    ..base.clone()
                },
                "train.json",
            ),
            (
                TrainConfig {
                    feature: Some(1 << 20),
                    ..base.clone()
                },
                "feature",
            ),
            (
                TrainConfig {
                    preset: None,
                    ..base.clone()
                },
                "--preset",
            ),
        ] {
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains(want), "{want}: {e}");
        }
        assert!(
            !TrainConfig {
                no_context_prior: true,
                ..base
            }
            .losses()
            .relation
        );
    }
}
