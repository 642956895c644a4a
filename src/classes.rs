//! Class names, colours (the paper's NYUv2 palette, the reference's SemanticKITTI map, the
//! colour map of SSCBench's `kitti360.yaml`) and training class weights (KITTI-360: the port's
//! `1 / ln(frequency + 0.001)`) of the datasets, from the embedded `classes.json`.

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
        Dataset::Kitti360 => "kitti360",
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

/// One column of a results table as the papers print it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Column {
    /// Scene completion IoU (occupied or not).
    Iou,
    /// Mean of the per-class IoU.
    Miou,
    /// The IoU of one class id.
    Class(u8),
}

/// The columns of the results tables `dataset`'s results are compared in: the MonoScene
/// paper's Table 1 (NYUv2: IoU, the 11 classes, mIoU) and Table 2 (SemanticKITTI: IoU, the 19
/// classes in the benchmark's order from road to traffic-sign, mIoU), and SSCBench's
/// KITTI-360 table, where MonoScene's KITTI-360 figures come from (IoU, mIoU, then the 18
/// classes from car to other-object).
pub fn paper_columns(dataset: Dataset) -> Vec<Column> {
    let classes: &[u8] = match dataset {
        Dataset::Nyu => &[1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11],
        Dataset::Kitti => &[
            9, 11, 10, 12, 13, 1, 4, 2, 3, 5, 15, 16, 17, 6, 7, 8, 14, 18, 19,
        ],
        Dataset::Kitti360 => &[
            1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18,
        ],
    };
    let per_class = classes.iter().map(|&c| Column::Class(c));
    match dataset {
        Dataset::Kitti360 => [Column::Iou, Column::Miou]
            .into_iter()
            .chain(per_class)
            .collect(),
        Dataset::Nyu | Dataset::Kitti => std::iter::once(Column::Iou)
            .chain(per_class)
            .chain(std::iter::once(Column::Miou))
            .collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_dataset_is_complete() {
        for (d, n) in [
            (Dataset::Nyu, 12),
            (Dataset::Kitti, 20),
            (Dataset::Kitti360, 19),
        ] {
            let c = classes(d);
            assert_eq!(c.names.len(), n);
            assert_eq!(c.colors.len(), n);
            assert_eq!(c.weights.len(), n);
            assert_eq!(c.names[0], "empty");
        }
        assert_eq!(classes(Dataset::Nyu).weights[0], 0.05);
        // KITTI-360: the data crate's names, the port's weights from its frequencies.
        let c = classes(Dataset::Kitti360);
        assert_eq!(c.names, monoscene_data::labels::KITTI360_CLASS_NAMES);
        assert!((c.weights[0] - 1.0 / (2264087502f64 + 0.001).ln() as f32).abs() < 1e-7);
        assert!((c.weights[2] - 1.0 / (104972f64 + 0.001).ln() as f32).abs() < 1e-7);
        assert_eq!(
            c.colors[1],
            [100, 150, 245],
            "car, the BGR map's [245, 150, 100]"
        );
    }

    #[test]
    fn paper_columns_cover_every_class_once() {
        let name = |d: Dataset, c: &Column| match c {
            Column::Iou => "IoU".to_string(),
            Column::Miou => "mIoU".to_string(),
            Column::Class(k) => classes(d).names[*k as usize].clone(),
        };
        for d in [Dataset::Nyu, Dataset::Kitti, Dataset::Kitti360] {
            let cols = paper_columns(d);
            let mut ids: Vec<u8> = cols
                .iter()
                .filter_map(|c| match c {
                    Column::Class(k) => Some(*k),
                    _ => None,
                })
                .collect();
            ids.sort();
            let n = classes(d).names.len() as u8;
            assert_eq!(ids, (1..n).collect::<Vec<_>>(), "{d:?}");
            assert_eq!(cols[0], Column::Iou);
        }
        let kitti: Vec<String> = paper_columns(Dataset::Kitti)
            .iter()
            .map(|c| name(Dataset::Kitti, c))
            .collect();
        assert_eq!(
            kitti[..6],
            [
                "IoU",
                "road",
                "sidewalk",
                "parking",
                "other-ground",
                "building"
            ]
        );
        assert_eq!(kitti[17..], ["fence", "pole", "traffic-sign", "mIoU"]);
        let k360: Vec<String> = paper_columns(Dataset::Kitti360)
            .iter()
            .map(|c| name(Dataset::Kitti360, c))
            .collect();
        assert_eq!(k360[..4], ["IoU", "mIoU", "car", "bicycle"]);
        assert_eq!(k360[19], "other-object");
        assert_eq!(paper_columns(Dataset::Nyu).last(), Some(&Column::Miou));
    }
}
