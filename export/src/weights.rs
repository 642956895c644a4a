//! Where the exporter reads the network's parameters from: anything that maps a state-dict
//! key (the reference's names, e.g. `net_rgb.encoder.original_model.conv_stem.weight`) and the
//! shape the network expects to row-major f32 values.

use crate::error::{ExportError, Result};
use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use monoscene_model::weights::WeightFile;
use std::collections::{BTreeMap, HashMap};

/// A source of the network's parameters by state-dict key.
///
/// Implemented for candle's [`VarBuilder`] (any backend: safetensors, a `VarMap`, the
/// reference's synthetic weights), for a [`WeightFile`] (safetensors or Lightning `.ckpt`)
/// and for maps of key -> [`Tensor`].
pub trait Weights {
    /// The values of `key`, row-major, as f32; `shape` is what the network expects and the
    /// source must hold exactly that shape.
    fn get(&self, key: &str, shape: &[usize]) -> Result<Vec<f32>>;

    /// A short description of the source for error messages (e.g. its file path).
    fn source_name(&self) -> String;
}

fn weight_err(source: &dyn Weights, key: &str, msg: impl Into<String>) -> ExportError {
    ExportError::Weight {
        source_name: source.source_name(),
        key: key.to_string(),
        msg: msg.into(),
    }
}

/// The values of `t` as f32, after checking its shape is `shape`.
fn tensor_values(source: &dyn Weights, key: &str, t: &Tensor, shape: &[usize]) -> Result<Vec<f32>> {
    if t.dims() != shape {
        return Err(weight_err(
            source,
            key,
            format!("has shape {:?}, the network expects {shape:?}", t.dims()),
        ));
    }
    t.to_dtype(DType::F32)
        .and_then(|t| t.flatten_all())
        .and_then(|t| t.to_vec1::<f32>())
        .map_err(|e| weight_err(source, key, e.to_string()))
}

impl Weights for VarBuilder<'_> {
    fn get(&self, key: &str, shape: &[usize]) -> Result<Vec<f32>> {
        let t =
            VarBuilder::get(self, shape, key).map_err(|e| weight_err(self, key, e.to_string()))?;
        tensor_values(self, key, &t, shape)
    }

    fn source_name(&self) -> String {
        "weights (VarBuilder)".to_string()
    }
}

impl Weights for WeightFile {
    fn get(&self, key: &str, shape: &[usize]) -> Result<Vec<f32>> {
        let t = match self {
            WeightFile::Safetensors(s) => s.tensor(key, &Device::Cpu),
            WeightFile::Checkpoint(c) => c.tensor(key, &Device::Cpu),
        }
        .map_err(|e| weight_err(self, key, e.to_string()))?;
        tensor_values(self, key, &t, shape)
    }

    fn source_name(&self) -> String {
        self.path().display().to_string()
    }
}

impl Weights for HashMap<String, Tensor> {
    fn get(&self, key: &str, shape: &[usize]) -> Result<Vec<f32>> {
        let t = HashMap::get(self, key).ok_or_else(|| weight_err(self, key, "is missing"))?;
        tensor_values(self, key, t, shape)
    }

    fn source_name(&self) -> String {
        "weights (tensor map)".to_string()
    }
}

impl Weights for BTreeMap<String, Tensor> {
    fn get(&self, key: &str, shape: &[usize]) -> Result<Vec<f32>> {
        let t = BTreeMap::get(self, key).ok_or_else(|| weight_err(self, key, "is missing"))?;
        tensor_values(self, key, t, shape)
    }

    fn source_name(&self) -> String {
        "weights (tensor map)".to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn maps_check_presence_and_shape() {
        let mut m = HashMap::new();
        let t = Tensor::new(&[[1f32, 2.], [3., 4.]], &Device::Cpu).unwrap();
        m.insert("a.weight".to_string(), t);
        assert_eq!(
            Weights::get(&m, "a.weight", &[2, 2]).unwrap(),
            vec![1., 2., 3., 4.]
        );
        let e = Weights::get(&m, "a.weight", &[4]).unwrap_err().to_string();
        assert!(
            e.contains("a.weight") && e.contains("[2, 2]") && e.contains("[4]"),
            "{e}"
        );
        let e = Weights::get(&m, "b.bias", &[2]).unwrap_err().to_string();
        assert!(e.contains("b.bias") && e.contains("missing"), "{e}");
    }

    #[test]
    fn var_builder_reads_any_dtype_as_f32() {
        let vb = monoscene_model::weights::synthetic_var_builder(DType::F64, &Device::Cpu);
        let v = Weights::get(&vb, "conv_stem.weight", &[64, 3, 3, 3]).unwrap();
        let want = monoscene_model::weights::synthetic_values("conv_stem.weight", &[64, 3, 3, 3]);
        assert_eq!(v, want);
    }
}
