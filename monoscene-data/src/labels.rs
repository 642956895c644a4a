//! Label maps and label-grid operations: the NYUv2 37 -> 12 class map, the SemanticKITTI and
//! SSCBench-KITTI-360 learning maps, block downsampling of label grids, and numpy-style bit
//! packing.

use crate::grid::Grid;

/// The label of voxels with unknown state (outside the room, never observed, invalid).
pub const UNKNOWN: u8 = 255;

/// The label of free space.
pub const EMPTY: u8 = 0;

/// NYUv2's 12 MonoScene classes, in class-id order.
pub const NYU_CLASS_NAMES: [&str; 12] = [
    "empty", "ceiling", "floor", "wall", "window", "chair", "bed", "sofa", "table", "tvs", "furn",
    "objs",
];

/// SemanticKITTI's 20 completion classes, in class-id order.
pub const KITTI_CLASS_NAMES: [&str; 20] = [
    "empty",
    "car",
    "bicycle",
    "motorcycle",
    "truck",
    "other-vehicle",
    "person",
    "bicyclist",
    "motorcyclist",
    "road",
    "parking",
    "sidewalk",
    "other-ground",
    "building",
    "fence",
    "vegetation",
    "trunk",
    "terrain",
    "pole",
    "traffic-sign",
];

/// The map from the 37 NYUv2 (SUNCG-style) class ids of the SSCNet label files to the 12
/// MonoScene classes (`255` stays `255`).
pub const NYU_37_TO_12: [u8; 37] = [
    0, 1, 2, 3, 4, 11, 5, 6, 7, 8, 8, 10, 10, 10, 11, 11, 9, 8, 11, 11, 11, 11, 11, 11, 11, 11, 11,
    10, 10, 11, 8, 10, 11, 9, 11, 11, 11,
];

/// The SemanticKITTI `learning_map` of `semantic-kitti.yaml`: (raw id, training class).
pub const KITTI_LEARNING_MAP: [(u16, u8); 34] = [
    (0, 0),
    (1, 0),
    (10, 1),
    (11, 2),
    (13, 5),
    (15, 3),
    (16, 5),
    (18, 4),
    (20, 5),
    (30, 6),
    (31, 7),
    (32, 8),
    (40, 9),
    (44, 10),
    (48, 11),
    (49, 12),
    (50, 13),
    (51, 14),
    (52, 0),
    (60, 9),
    (70, 15),
    (71, 16),
    (72, 17),
    (80, 18),
    (81, 19),
    (99, 0),
    (252, 1),
    (253, 7),
    (254, 6),
    (255, 8),
    (256, 5),
    (257, 5),
    (258, 4),
    (259, 5),
];

/// The inverse learning map (training class -> raw SemanticKITTI id), for writing predictions
/// in the benchmark's label format.
pub const KITTI_LEARNING_MAP_INV: [u16; 20] = [
    0, 10, 11, 15, 18, 20, 30, 31, 32, 40, 44, 48, 49, 50, 51, 70, 71, 72, 80, 81,
];

/// SSCBench-KITTI-360's 19 completion classes, in class-id order (the port's `params.py`).
pub const KITTI360_CLASS_NAMES: [&str; 19] = [
    "empty",
    "car",
    "bicycle",
    "motorcycle",
    "truck",
    "other-vehicle",
    "person",
    "road",
    "parking",
    "sidewalk",
    "other-ground",
    "building",
    "fence",
    "vegetation",
    "terrain",
    "pole",
    "traffic-sign",
    "other-structure",
    "other-object",
];

/// The `learning_map` of SSCBench's `kitti360.yaml` (raw SemanticKITTI-style ids, as in
/// [`KITTI_LEARNING_MAP`], to KITTI-360's 19 classes).
pub const KITTI360_LEARNING_MAP: [(u16, u8); 34] = [
    (0, 0),
    (1, 0),
    (10, 1),
    (11, 2),
    (13, 5),
    (15, 3),
    (16, 5),
    (18, 4),
    (20, 5),
    (30, 6),
    (31, 0),
    (32, 0),
    (40, 7),
    (44, 8),
    (48, 9),
    (49, 10),
    (50, 11),
    (51, 12),
    (52, 17),
    (60, 7),
    (70, 13),
    (71, 0),
    (72, 14),
    (80, 15),
    (81, 16),
    (99, 18),
    (252, 1),
    (253, 0),
    (254, 6),
    (255, 0),
    (256, 5),
    (257, 5),
    (258, 4),
    (259, 5),
];

/// The inverse of [`KITTI360_LEARNING_MAP`] (`learning_map_inv`: class -> raw id).
pub const KITTI360_LEARNING_MAP_INV: [u16; 19] = [
    0, 10, 11, 15, 18, 20, 30, 40, 44, 48, 49, 50, 51, 70, 72, 80, 81, 52, 99,
];

/// SemanticKITTI's completion remap table: [`remap_lut`] of [`KITTI_LEARNING_MAP`].
pub fn kitti_remap_lut() -> Vec<u8> {
    remap_lut(&KITTI_LEARNING_MAP)
}

/// The completion remap table of the reference (`get_remap_lut`) for a learning map: raw id ->
/// class, where every raw id that maps to 0 except 0 itself (for SemanticKITTI: unlabeled,
/// outlier, other-structure, other-object, and ids not in the map) becomes [`UNKNOWN`], and
/// only 0 stays empty. Its length is the largest raw id + 100, as in the reference; raw ids
/// beyond it are not labels.
pub fn remap_lut(map: &[(u16, u8)]) -> Vec<u8> {
    let max_key = map.iter().map(|&(k, _)| k as usize).max().unwrap_or(0);
    let mut lut = vec![0u8; max_key + 100];
    for &(k, v) in map {
        lut[k as usize] = v;
    }
    for v in lut.iter_mut() {
        if *v == 0 {
            *v = UNKNOWN;
        }
    }
    lut[0] = EMPTY;
    lut
}

/// Downsamples a label grid by `ds` along every axis exactly as the reference's
/// `_downsample_label` (SSCNet's): a `ds^3` block becomes empty or unknown when more than
/// 95 % of it is empty or unknown (empty when it has strictly more empty than unknown voxels,
/// else unknown); otherwise it takes its most frequent class among `1..=254`, the smallest
/// class id on ties. The output shape is `dims / ds` (integer division).
pub fn downsample_labels(label: &Grid<u8>, ds: usize) -> Grid<u8> {
    if ds <= 1 {
        return label.clone();
    }
    let d = label.dims();
    let small = [d[0] / ds, d[1] / ds, d[2] / ds];
    let mut out = Grid::filled(small, 0u8);
    let empty_t = 0.95 * (ds * ds * ds) as f64;
    let src = label.as_slice();
    let mut counts = [0u32; 256];
    for x in 0..small[0] {
        for y in 0..small[1] {
            for z in 0..small[2] {
                counts.iter_mut().for_each(|c| *c = 0);
                for i in x * ds..(x + 1) * ds {
                    for j in y * ds..(y + 1) * ds {
                        let row = (i * d[1] + j) * d[2];
                        for &v in &src[row + z * ds..row + (z + 1) * ds] {
                            counts[v as usize] += 1;
                        }
                    }
                }
                let c0 = counts[0];
                let c255 = counts[255];
                let value = if (c0 + c255) as f64 > empty_t {
                    if c0 > c255 {
                        EMPTY
                    } else {
                        UNKNOWN
                    }
                } else {
                    let mut best = 1usize;
                    for c in 2..255 {
                        if counts[c] > counts[best] {
                            best = c;
                        }
                    }
                    best as u8
                };
                out.set(x, y, z, value);
            }
        }
    }
    out
}

/// Packs booleans into bytes, most significant bit first, the last byte zero-padded
/// (numpy `packbits` with the default big-endian bit order).
pub fn packbits(bits: &[bool]) -> Vec<u8> {
    bits.chunks(8)
        .map(|c| {
            c.iter()
                .enumerate()
                .fold(0u8, |acc, (i, &b)| acc | ((b as u8) << (7 - i)))
        })
        .collect()
}

/// Unpacks bytes into bits, most significant bit first (SemanticKITTI's `.invalid`,
/// `.occluded` and `.bin` occupancy encoding; numpy `unpackbits`).
pub fn unpackbits(bytes: &[u8]) -> Vec<bool> {
    let mut out = Vec::with_capacity(bytes.len() * 8);
    for &b in bytes {
        for i in (0..8).rev() {
            out.push((b >> i) & 1 == 1);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn block(values: &[(u8, usize)]) -> Grid<u8> {
        let mut v = Vec::new();
        for &(x, n) in values {
            v.extend(std::iter::repeat_n(x, n));
        }
        assert_eq!(v.len(), 64);
        Grid::from_vec([4, 4, 4], v).unwrap()
    }

    #[test]
    fn downsample_follows_the_95_percent_rule() {
        // 61 of 64 empty (> 60.8): empty.
        assert_eq!(
            downsample_labels(&block(&[(0, 61), (5, 3)]), 4).as_slice(),
            &[0]
        );
        // 60 of 64 empty: the class.
        assert_eq!(
            downsample_labels(&block(&[(0, 60), (5, 4)]), 4).as_slice(),
            &[5]
        );
        // Mostly unknown: unknown; empty only with strictly more empty than unknown.
        assert_eq!(
            downsample_labels(&block(&[(255, 62), (3, 2)]), 4).as_slice(),
            &[255]
        );
        assert_eq!(
            downsample_labels(&block(&[(0, 31), (255, 30), (3, 3)]), 4).as_slice(),
            &[0]
        );
        assert_eq!(
            downsample_labels(&block(&[(0, 31), (255, 31), (3, 2)]), 4).as_slice(),
            &[255]
        );
        // Ties between classes go to the smallest id; empty and unknown do not vote.
        assert_eq!(
            downsample_labels(&block(&[(0, 40), (7, 12), (4, 12)]), 4).as_slice(),
            &[4]
        );
        assert_eq!(
            downsample_labels(&block(&[(255, 50), (9, 8), (2, 6)]), 4).as_slice(),
            &[9]
        );
    }

    #[test]
    fn downsample_shapes_and_block_positions() {
        let mut g = Grid::filled([8, 4, 12], 0u8);
        // Fill the block (1, 0, 2) with class 6.
        for x in 4..8 {
            for y in 0..4 {
                for z in 8..12 {
                    g.set(x, y, z, 6);
                }
            }
        }
        let d = downsample_labels(&g, 4);
        assert_eq!(d.dims(), [2, 1, 3]);
        assert_eq!(d.as_slice(), &[0, 0, 0, 0, 0, 6]);
        assert_eq!(downsample_labels(&g, 1), g);
    }

    #[test]
    fn kitti_remap_table() {
        let lut = kitti_remap_lut();
        assert_eq!(lut.len(), 359);
        assert_eq!(lut[0], 0);
        for unlabelled in [1usize, 2, 52, 99, 300, 358] {
            assert_eq!(lut[unlabelled], 255, "raw id {unlabelled}");
        }
        assert_eq!(lut[10], 1);
        assert_eq!(lut[252], 1);
        assert_eq!(lut[40], 9);
        assert_eq!(lut[60], 9);
        assert_eq!(lut[81], 19);
        for (c, &raw) in KITTI_LEARNING_MAP_INV.iter().enumerate().skip(1) {
            assert_eq!(lut[raw as usize] as usize, c);
        }
    }

    #[test]
    fn bit_packing_is_msb_first() {
        let bits = [true, false, false, false, false, false, false, true, true];
        assert_eq!(packbits(&bits), vec![0b1000_0001, 0b1000_0000]);
        assert_eq!(unpackbits(&[0b1010_0000])[..4], [true, false, true, false]);
        let bytes = [0u8, 255, 17, 128];
        assert_eq!(packbits(&unpackbits(&bytes)), bytes);
    }

    #[test]
    fn nyu_map_covers_the_12_classes() {
        let mut seen = [false; 12];
        for &c in &NYU_37_TO_12 {
            seen[c as usize] = true;
        }
        assert!(seen.iter().all(|&s| s));
        assert_eq!(NYU_37_TO_12[5], 11);
        assert_eq!(NYU_37_TO_12[16], 9);
    }
}
