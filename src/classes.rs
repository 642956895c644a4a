//! Class names (the data crate's lists), colours (the paper's NYUv2 palette, the reference's
//! SemanticKITTI map) and training class weights of the two datasets, the latter two from the
//! reference's `classes.json` (embedded).

use monoscene_model::Dataset;
use serde_json::Value;

const CLASSES_JSON: &str = include_str!("classes.json");

/// The classes of one dataset.
#[derive(Clone, Debug, PartialEq)]
pub struct ClassInfo {
    /// Names, index = class id (0 = empty).
    pub names: Vec<String>,
    /// RGB colour per class id.
    pub colors: Vec<[u8; 3]>,
    /// Cross-entropy weights per class id.
    pub weights: Vec<f32>,
}

/// The classes of `dataset`.
pub fn classes(dataset: Dataset) -> ClassInfo {
    let key = match dataset {
        Dataset::Nyu => "nyu",
        Dataset::Kitti => "kitti",
    };
    // The embedded file is checked by the tests below; a malformed entry yields empty lists.
    let v: Value = serde_json::from_str(CLASSES_JSON).unwrap_or(Value::Null);
    let d = &v[key];
    let names = d["classes"]
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|s| s.as_str().map(String::from))
                .collect()
        })
        .unwrap_or_default();
    let colors = d["colors"]
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|c| {
                    let c = c.as_array()?;
                    let ch = |i: usize| c.get(i).and_then(|x| x.as_u64()).map(|x| x.min(255) as u8);
                    Some([ch(0)?, ch(1)?, ch(2)?])
                })
                .collect()
        })
        .unwrap_or_default();
    let weights = d["class_weights"]
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|x| x.as_f64().map(|x| x as f32))
                .collect()
        })
        .unwrap_or_default();
    ClassInfo {
        names,
        colors,
        weights,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn both_datasets_are_complete() {
        for (d, n) in [(Dataset::Nyu, 12), (Dataset::Kitti, 20)] {
            let c = classes(d);
            assert_eq!(c.names.len(), n);
            assert_eq!(c.colors.len(), n);
            assert_eq!(c.weights.len(), n);
            assert_eq!(c.names[0], "empty");
        }
        assert_eq!(classes(Dataset::Nyu).weights[0], 0.05);
    }
}
