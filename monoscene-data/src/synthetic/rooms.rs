//! Procedural rooms: layout, furniture as unions of axis-aligned boxes, and voxelization of
//! the exact ground truth into NYUv2's 240x144x240 grid.

use crate::grid::Grid;
use crate::labels::{NYU_37_TO_12, UNKNOWN};
use crate::nyu::FULL_DIMS;
use crate::rng::Rng;

/// Surface pattern families.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MaterialKind {
    /// Matte paint with faint mottling (walls, ceiling).
    Plaster,
    /// Floor boards.
    Planks,
    /// Floor tiles with grout lines.
    Tiles,
    /// Wood grain (tables, bed frames).
    Wood,
    /// Woven cloth (beds, sofas).
    Fabric,
    /// Smooth plastic / painted surface (chairs, small objects).
    Plastic,
    /// Cabinet fronts with door / drawer seams.
    Cabinet,
    /// A dark screen with a thin bezel (TVs).
    Screen,
    /// Window glass with a frame and cross bars; emissive.
    Glass,
}

/// The appearance of a part.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Material {
    /// Pattern family.
    pub kind: MaterialKind,
    /// Base albedo (sRGB-ish, 0..1).
    pub color: [f32; 3],
    /// Seed of the pattern's noise.
    pub pattern_seed: u32,
}

/// Edge of a full-resolution NYUv2 voxel, metres (1:4 voxels are 0.08 m).
pub const FULL_VOXEL: f64 = 0.02;

/// NYU class ids (12 classes).
pub(crate) mod class {
    pub const CEILING: u8 = 1;
    pub const FLOOR: u8 = 2;
    pub const WALL: u8 = 3;
    pub const WINDOW: u8 = 4;
    pub const CHAIR: u8 = 5;
    pub const BED: u8 = 6;
    pub const SOFA: u8 = 7;
    pub const TABLE: u8 = 8;
    pub const TV: u8 = 9;
    pub const FURN: u8 = 10;
    pub const OBJS: u8 = 11;
}

/// One axis-aligned box of the scene (world frame, z up), half-open `[min, max)`.
#[derive(Debug, Clone, PartialEq)]
pub struct Part {
    /// Minimum corner.
    pub min: [f64; 3],
    /// Maximum corner.
    pub max: [f64; 3],
    /// NYU class (12 classes).
    pub class: u8,
    /// The 37-class id written to the `.bin` (one of those mapping to `class`).
    pub id37: u8,
    /// Appearance.
    pub material: Material,
}

impl Part {
    /// Whether the point lies inside (half-open).
    pub fn contains(&self, p: [f64; 3]) -> bool {
        (0..3).all(|a| p[a] >= self.min[a] && p[a] < self.max[a])
    }
}

/// The room's inner box: walls at `x0`, `x1`, `y0`, `y1`, floor surface at `floor`, ceiling at
/// `ceiling`; walls, floor and ceiling are `thickness` thick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RoomStructure {
    /// Left wall's inner face (x).
    pub x0: f64,
    /// Right wall's inner face (x).
    pub x1: f64,
    /// Wall behind the camera (y).
    pub y0: f64,
    /// Back wall's inner face (y).
    pub y1: f64,
    /// Floor surface height.
    pub floor: f64,
    /// Ceiling height.
    pub ceiling: f64,
    /// Wall, floor and ceiling thickness.
    pub thickness: f64,
}

impl RoomStructure {
    /// Whether the point is inside the room's free volume.
    pub fn interior(&self, p: [f64; 3]) -> bool {
        p[0] >= self.x0
            && p[0] < self.x1
            && p[1] >= self.y0
            && p[1] < self.y1
            && p[2] >= self.floor
            && p[2] < self.ceiling
    }
}

/// A generated scene: camera, geometry and ground truth.
#[derive(Debug, Clone)]
pub struct SyntheticScene {
    /// The seed it was generated from.
    pub seed: u64,
    /// World coordinates of the corner of voxel (0, 0, 0).
    pub voxel_origin: [f32; 3],
    /// Camera-to-world pose (as stored in the `.bin`).
    pub cam_pose: [[f32; 4]; 4],
    /// The room box.
    pub room: RoomStructure,
    /// All boxes: walls, floor, ceiling, windows, furniture (later parts win on overlap).
    pub parts: Vec<Part>,
    /// Position of the ceiling light.
    pub light: [f64; 3],
    /// The full-resolution labels in 37-class ids (240x144x240, `.bin` order).
    pub labels37: Vec<u8>,
    /// The same in the 12 MonoScene classes.
    pub labels12: Grid<u8>,
}

impl SyntheticScene {
    /// The camera position (world).
    pub fn camera_position(&self) -> [f64; 3] {
        [
            self.cam_pose[0][3] as f64,
            self.cam_pose[1][3] as f64,
            self.cam_pose[2][3] as f64,
        ]
    }

    /// The world point at the centre of full-resolution voxel `[i, j, k]` (`.bin` order:
    /// x, height, y).
    pub fn voxel_centre(&self, i: usize, j: usize, k: usize) -> [f64; 3] {
        let o = self.voxel_origin;
        [
            o[0] as f64 + (i as f64 + 0.5) * FULL_VOXEL,
            o[1] as f64 + (k as f64 + 0.5) * FULL_VOXEL,
            o[2] as f64 + (j as f64 + 0.5) * FULL_VOXEL,
        ]
    }

    /// The 12-class label at a world point (255 outside the grid).
    pub fn label_at(&self, p: [f64; 3]) -> u8 {
        let o = self.voxel_origin;
        let idx = |v: f64, o: f32| ((v - o as f64) / FULL_VOXEL).floor();
        let (i, k, j) = (idx(p[0], o[0]), idx(p[1], o[1]), idx(p[2], o[2]));
        let d = FULL_DIMS;
        if i < 0.0 || j < 0.0 || k < 0.0 {
            return UNKNOWN;
        }
        let (i, j, k) = (i as usize, j as usize, k as usize);
        if i >= d[0] || j >= d[1] || k >= d[2] {
            return UNKNOWN;
        }
        self.labels12.get(i, j, k)
    }
}

/// The 37-class ids of each of the 12 classes.
fn ids37_of(class: u8) -> Vec<u8> {
    (0..NYU_37_TO_12.len() as u8)
        .filter(|&i| NYU_37_TO_12[i as usize] == class)
        .collect()
}

/// A footprint on the floor (x0, x1, y0, y1).
type Rect = [f64; 4];

fn overlaps(a: &Rect, b: &Rect, margin: f64) -> bool {
    a[0] < b[1] + margin && b[0] < a[1] + margin && a[2] < b[3] + margin && b[2] < a[3] + margin
}

struct Builder {
    rng: Rng,
    room: RoomStructure,
    parts: Vec<Part>,
    footprints: Vec<Rect>,
    /// Surfaces small objects can stand on: (rect, height).
    tops: Vec<(Rect, f64)>,
    cam: [f64; 3],
    palette: Palette,
}

/// Per-scene colours: each class keeps its hue family, with a small per-scene variation.
struct Palette {
    wall: [f32; 3],
    floor: (MaterialKind, [f32; 3]),
    chair: [f32; 3],
    bed: [f32; 3],
    sheet: [f32; 3],
    sofa: [f32; 3],
    table: [f32; 3],
    furn: [f32; 3],
}

fn jitter(rng: &mut Rng, c: [f32; 3], amount: f64) -> [f32; 3] {
    let s = rng.uniform(1.0 - amount, 1.0 + amount) as f32;
    let mut out = [0f32; 3];
    for (o, v) in out.iter_mut().zip(c) {
        *o = (v * s + rng.uniform(-amount * 0.3, amount * 0.3) as f32).clamp(0.02, 0.98);
    }
    out
}

impl Palette {
    fn new(rng: &mut Rng) -> Self {
        let walls = [
            [0.86, 0.82, 0.72],
            [0.78, 0.84, 0.86],
            [0.82, 0.86, 0.76],
            [0.88, 0.86, 0.84],
        ];
        let wall = *rng.choose(&walls).unwrap_or(&walls[0]);
        let floor = if rng.chance(0.6) {
            (MaterialKind::Planks, jitter(rng, [0.55, 0.37, 0.21], 0.12))
        } else {
            (MaterialKind::Tiles, jitter(rng, [0.66, 0.63, 0.58], 0.08))
        };
        Palette {
            wall: jitter(rng, wall, 0.04),
            floor,
            chair: jitter(rng, [0.72, 0.20, 0.14], 0.12),
            bed: jitter(rng, [0.50, 0.30, 0.20], 0.10),
            sheet: jitter(rng, [0.90, 0.86, 0.74], 0.06),
            sofa: jitter(rng, [0.25, 0.36, 0.62], 0.12),
            table: jitter(rng, [0.66, 0.47, 0.27], 0.10),
            furn: jitter(rng, [0.40, 0.26, 0.15], 0.12),
        }
    }
}

impl Builder {
    fn add(
        &mut self,
        min: [f64; 3],
        max: [f64; 3],
        class: u8,
        kind: MaterialKind,
        color: [f32; 3],
    ) {
        let ids = ids37_of(class);
        let id37 = *self.rng.choose(&ids).unwrap_or(&class);
        let pattern_seed = self.rng.next_u64() as u32;
        self.parts.push(Part {
            min,
            max,
            class,
            id37,
            material: Material {
                kind,
                color,
                pattern_seed,
            },
        });
    }

    /// Interior floor area usable for furniture (a small gap from the walls).
    fn floor_area(&self) -> Rect {
        let r = &self.room;
        [
            r.x0 + 0.02,
            r.x1 - 0.02,
            r.y0.max(self.cam[1] + 0.5),
            r.y1 - 0.02,
        ]
    }

    fn free(&self, rect: &Rect, margin: f64) -> bool {
        let a = self.floor_area();
        rect[0] >= a[0]
            && rect[1] <= a[1]
            && rect[2] >= a[2]
            && rect[3] <= a[3]
            && !self.footprints.iter().any(|f| overlaps(f, rect, margin))
    }

    /// A free footprint of `w` (along x) by `d` (along y) anywhere on the floor.
    fn place_free(&mut self, w: f64, d: f64) -> Option<Rect> {
        let a = self.floor_area();
        for _ in 0..40 {
            let x = self.rng.uniform(a[0], a[1] - w);
            let y = self.rng.uniform(a[2], (a[3] - d).min(self.cam[1] + 4.6));
            let r = [x, x + w, y, y + d];
            if self.free(&r, 0.1) {
                self.footprints.push(r);
                return Some(r);
            }
        }
        None
    }

    /// A free footprint against a wall: `length` along the wall, `depth` away from it. Returns
    /// the rect and the wall (0 left, 1 right, 2 back) the object backs onto.
    fn place_wall(&mut self, length: f64, depth: f64) -> Option<(Rect, usize)> {
        let a = self.floor_area();
        for _ in 0..40 {
            let wall = self.rng.below(3);
            let r = match wall {
                0 | 1 => {
                    let y = self
                        .rng
                        .uniform(a[2], (a[3] - length).min(self.cam[1] + 4.6));
                    let x = if wall == 0 { a[0] } else { a[1] - depth };
                    [x, x + depth, y, y + length]
                }
                _ => {
                    let x = self.rng.uniform(a[0], a[1] - length);
                    [x, x + length, a[3] - depth, a[3]]
                }
            };
            if r[0] < r[1] && r[2] < r[3] && self.free(&r, 0.08) {
                self.footprints.push(r);
                return Some((r, wall));
            }
        }
        None
    }

    fn structure(&mut self) {
        let r = self.room;
        let t = r.thickness;
        let (lo, hi) = (r.floor - 0.4, r.ceiling + t);
        let wall = self.palette.wall;
        let ceiling = jitter(&mut self.rng, [0.93, 0.93, 0.91], 0.03);
        self.add(
            [r.x0 - t, r.y0 - t, lo],
            [r.x0, r.y1 + t, hi],
            class::WALL,
            MaterialKind::Plaster,
            wall,
        );
        self.add(
            [r.x1, r.y0 - t, lo],
            [r.x1 + t, r.y1 + t, hi],
            class::WALL,
            MaterialKind::Plaster,
            wall,
        );
        self.add(
            [r.x0 - t, r.y1, lo],
            [r.x1 + t, r.y1 + t, hi],
            class::WALL,
            MaterialKind::Plaster,
            wall,
        );
        self.add(
            [r.x0 - t, r.y0 - t, lo],
            [r.x1 + t, r.y0, hi],
            class::WALL,
            MaterialKind::Plaster,
            wall,
        );
        let (fk, fc) = self.palette.floor;
        self.add(
            [r.x0, r.y0, r.floor - t],
            [r.x1, r.y1, r.floor],
            class::FLOOR,
            fk,
            fc,
        );
        self.add(
            [r.x0, r.y0, r.ceiling],
            [r.x1, r.y1, r.ceiling + t],
            class::CEILING,
            MaterialKind::Plaster,
            ceiling,
        );
    }

    fn windows(&mut self) {
        let r = self.room;
        let t = r.thickness;
        let n = self.rng.below(3);
        for _ in 0..n {
            let wall = self.rng.below(3);
            let width = self.rng.uniform(0.6, 1.6);
            let sill = r.floor + self.rng.uniform(0.6, 1.0);
            let top = (sill + self.rng.uniform(0.9, 1.4)).min(r.ceiling - 0.15);
            if top - sill < 0.4 {
                continue;
            }
            let glass = jitter(&mut self.rng, [0.72, 0.84, 0.96], 0.04);
            let (min, max) = match wall {
                0 | 1 => {
                    let span = (r.y1 - 0.2) - (r.y0.max(self.cam[1] + 0.3) + width);
                    if span <= 0.0 {
                        continue;
                    }
                    let y = r.y0.max(self.cam[1] + 0.3) + self.rng.uniform(0.0, span);
                    if wall == 0 {
                        ([r.x0 - t, y, sill], [r.x0 + 0.01, y + width, top])
                    } else {
                        ([r.x1 - 0.01, y, sill], [r.x1 + t, y + width, top])
                    }
                }
                _ => {
                    let span = (r.x1 - 0.2) - (r.x0 + 0.2 + width);
                    if span <= 0.0 {
                        continue;
                    }
                    let x = r.x0 + 0.2 + self.rng.uniform(0.0, span);
                    ([x, r.y1 - 0.01, sill], [x + width, r.y1 + t, top])
                }
            };
            if self.parts.iter().any(|p| {
                p.class == class::WINDOW && (0..3).all(|a| min[a] < p.max[a] && p.min[a] < max[a])
            }) {
                continue;
            }
            self.add(min, max, class::WINDOW, MaterialKind::Glass, glass);
        }
    }

    fn bed(&mut self) {
        let len = self.rng.uniform(1.85, 2.1);
        let width = self.rng.uniform(0.9, 1.7);
        // Headboard against the wall: the bed's width runs along it, its length into the room.
        let Some((f, wall)) = self.place_wall(width, len) else {
            return;
        };
        let z0 = self.room.floor;
        let frame_h = self.rng.uniform(0.22, 0.32);
        let top = frame_h + self.rng.uniform(0.18, 0.28);
        let (frame, sheet) = (self.palette.bed, self.palette.sheet);
        self.add(
            [f[0], f[2], z0],
            [f[1], f[3], z0 + frame_h],
            class::BED,
            MaterialKind::Wood,
            frame,
        );
        let inset = 0.03;
        self.add(
            [f[0] + inset, f[2] + inset, z0 + frame_h],
            [f[1] - inset, f[3] - inset, z0 + top],
            class::BED,
            MaterialKind::Fabric,
            sheet,
        );
        // Headboard and a pillow at the wall end.
        let hb_h = z0 + self.rng.uniform(0.8, 1.1);
        let pillow = jitter(&mut self.rng, [0.95, 0.95, 0.93], 0.03);
        let (hb_min, hb_max, p_min, p_max) = match wall {
            0 => (
                [f[0], f[2], z0],
                [f[0] + 0.06, f[3], hb_h],
                [f[0] + 0.08, f[2] + 0.12, z0 + top],
                [f[0] + 0.45, f[3] - 0.12, z0 + top + 0.12],
            ),
            1 => (
                [f[1] - 0.06, f[2], z0],
                [f[1], f[3], hb_h],
                [f[1] - 0.45, f[2] + 0.12, z0 + top],
                [f[1] - 0.08, f[3] - 0.12, z0 + top + 0.12],
            ),
            _ => (
                [f[0], f[3] - 0.06, z0],
                [f[1], f[3], hb_h],
                [f[0] + 0.12, f[3] - 0.45, z0 + top],
                [f[1] - 0.12, f[3] - 0.08, z0 + top + 0.12],
            ),
        };
        self.add(hb_min, hb_max, class::BED, MaterialKind::Wood, frame);
        self.add(p_min, p_max, class::BED, MaterialKind::Fabric, pillow);
    }

    fn sofa(&mut self) {
        let len = self.rng.uniform(1.4, 2.4);
        let depth = self.rng.uniform(0.8, 0.95);
        let Some((f, wall)) = self.place_wall(len, depth) else {
            return;
        };
        let z0 = self.room.floor;
        let seat = z0 + self.rng.uniform(0.38, 0.46);
        let back_h = z0 + self.rng.uniform(0.75, 0.95);
        let arm_h = z0 + self.rng.uniform(0.55, 0.65);
        let c = self.palette.sofa;
        let (bt, at) = (0.2, 0.16);
        // Base, back (wall side) and the two arms.
        let (back, arm_a, arm_b) = match wall {
            0 => (
                ([f[0], f[2], seat], [f[0] + bt, f[3], back_h]),
                ([f[0] + bt, f[2], seat], [f[1], f[2] + at, arm_h]),
                ([f[0] + bt, f[3] - at, seat], [f[1], f[3], arm_h]),
            ),
            1 => (
                ([f[1] - bt, f[2], seat], [f[1], f[3], back_h]),
                ([f[0], f[2], seat], [f[1] - bt, f[2] + at, arm_h]),
                ([f[0], f[3] - at, seat], [f[1] - bt, f[3], arm_h]),
            ),
            _ => (
                ([f[0], f[3] - bt, seat], [f[1], f[3], back_h]),
                ([f[0], f[2], seat], [f[0] + at, f[3] - bt, arm_h]),
                ([f[1] - at, f[2], seat], [f[1], f[3] - bt, arm_h]),
            ),
        };
        self.add(
            [f[0], f[2], z0],
            [f[1], f[3], seat],
            class::SOFA,
            MaterialKind::Fabric,
            c,
        );
        for (min, max) in [back, arm_a, arm_b] {
            self.add(min, max, class::SOFA, MaterialKind::Fabric, c);
        }
    }

    /// Four `t x t` legs at the corners of `f`, from `z[0]` to `z[1]`, looking `look`.
    fn legs(&mut self, f: &Rect, z: [f64; 2], t: f64, look: (u8, MaterialKind, [f32; 3])) {
        let (class, kind, c) = look;
        let (z0, z1) = (z[0], z[1]);
        for (x, y) in [
            (f[0], f[2]),
            (f[1] - t, f[2]),
            (f[0], f[3] - t),
            (f[1] - t, f[3] - t),
        ] {
            self.add([x, y, z0], [x + t, y + t, z1], class, kind, c);
        }
    }

    fn table(&mut self) -> Option<Rect> {
        let w = self.rng.uniform(0.7, 1.6);
        let d = self.rng.uniform(0.6, 1.0);
        let f = self.place_free(w, d)?;
        let z0 = self.room.floor;
        let top = z0 + self.rng.uniform(0.68, 0.78);
        let c = self.palette.table;
        self.add(
            [f[0], f[2], top - 0.04],
            [f[1], f[3], top],
            class::TABLE,
            MaterialKind::Wood,
            c,
        );
        self.legs(
            &f,
            [z0, top - 0.04],
            0.05,
            (class::TABLE, MaterialKind::Wood, c),
        );
        self.tops.push((f, top));
        Some(f)
    }

    fn chair_at(&mut self, f: Rect, back_side: usize) {
        let z0 = self.room.floor;
        let seat = z0 + self.rng.uniform(0.42, 0.48);
        let back_top = z0 + self.rng.uniform(0.82, 0.95);
        let c = self.palette.chair;
        self.add(
            [f[0], f[2], seat - 0.05],
            [f[1], f[3], seat],
            class::CHAIR,
            MaterialKind::Plastic,
            c,
        );
        self.legs(
            &f,
            [z0, seat - 0.05],
            0.04,
            (class::CHAIR, MaterialKind::Plastic, c),
        );
        let bt = 0.04;
        let (min, max) = match back_side {
            0 => ([f[0], f[2], seat], [f[0] + bt, f[3], back_top]),
            1 => ([f[1] - bt, f[2], seat], [f[1], f[3], back_top]),
            2 => ([f[0], f[3] - bt, seat], [f[1], f[3], back_top]),
            _ => ([f[0], f[2], seat], [f[1], f[2] + bt, back_top]),
        };
        self.add(min, max, class::CHAIR, MaterialKind::Plastic, c);
    }

    fn chairs(&mut self, tables: &[Rect]) {
        let n = self.rng.below(5);
        for _ in 0..n {
            let s = self.rng.uniform(0.40, 0.48);
            // Next to a table when there is one, else anywhere.
            let placed = match self.rng.choose(tables).copied() {
                Some(t) if self.rng.chance(0.8) => {
                    let side = self.rng.below(4);
                    let (r, back) = match side {
                        0 => {
                            let y = self.rng.uniform(t[2], (t[3] - s).max(t[2]));
                            ([t[0] - s - 0.05, t[0] - 0.05, y, y + s], 0)
                        }
                        1 => {
                            let y = self.rng.uniform(t[2], (t[3] - s).max(t[2]));
                            ([t[1] + 0.05, t[1] + s + 0.05, y, y + s], 1)
                        }
                        2 => {
                            let x = self.rng.uniform(t[0], (t[1] - s).max(t[0]));
                            ([x, x + s, t[3] + 0.05, t[3] + s + 0.05], 2)
                        }
                        _ => {
                            let x = self.rng.uniform(t[0], (t[1] - s).max(t[0]));
                            ([x, x + s, t[2] - s - 0.05, t[2] - 0.05], 3)
                        }
                    };
                    if self.free(&r, 0.02) {
                        self.footprints.push(r);
                        Some((r, back))
                    } else {
                        None
                    }
                }
                _ => {
                    let back = self.rng.below(4);
                    self.place_free(s, s).map(|r| (r, back))
                }
            };
            if let Some((r, back)) = placed {
                self.chair_at(r, back);
            }
        }
    }

    fn cabinet(&mut self) -> Option<(Rect, usize, f64)> {
        let len = self.rng.uniform(0.5, 1.6);
        let depth = self.rng.uniform(0.35, 0.6);
        let h = if self.rng.chance(0.5) {
            self.rng.uniform(0.45, 0.9)
        } else {
            self.rng
                .uniform(1.2, 2.0)
                .min(self.room.ceiling - self.room.floor - 0.2)
        };
        let (f, wall) = self.place_wall(len, depth)?;
        let z0 = self.room.floor;
        let c = jitter(&mut self.rng, self.palette.furn, 0.05);
        self.add(
            [f[0], f[2], z0],
            [f[1], f[3], z0 + h],
            class::FURN,
            MaterialKind::Cabinet,
            c,
        );
        self.tops.push((f, z0 + h));
        Some((f, wall, z0 + h))
    }

    fn tv(&mut self, stand: Option<(Rect, usize, f64)>) {
        let w = self.rng.uniform(0.6, 1.2);
        let h = w * self.rng.uniform(0.55, 0.62);
        let d = 0.06;
        let screen = jitter(&mut self.rng, [0.06, 0.06, 0.08], 0.2);
        let (min, max) = match stand {
            // On a low cabinet, centred, against the wall.
            Some((f, wall, top))
                if top - self.room.floor < 1.0 && (f[1] - f[0]).max(f[3] - f[2]) >= w =>
            {
                let cx = (f[0] + f[1]) / 2.0;
                let cy = (f[2] + f[3]) / 2.0;
                match wall {
                    0 => (
                        [f[0] + 0.02, cy - w / 2.0, top],
                        [f[0] + 0.02 + d, cy + w / 2.0, top + h],
                    ),
                    1 => (
                        [f[1] - 0.02 - d, cy - w / 2.0, top],
                        [f[1] - 0.02, cy + w / 2.0, top + h],
                    ),
                    _ => (
                        [cx - w / 2.0, f[3] - 0.02 - d, top],
                        [cx + w / 2.0, f[3] - 0.02, top + h],
                    ),
                }
            }
            _ => {
                // Wall-mounted on the back wall.
                let r = self.room;
                let span = (r.x1 - 0.1 - w) - (r.x0 + 0.1);
                if span <= 0.0 {
                    return;
                }
                let x = r.x0 + 0.1 + self.rng.uniform(0.0, span);
                let z = r.floor + self.rng.uniform(1.0, 1.4);
                let min = [x, r.y1 - d, z];
                let max = [x + w, r.y1, (z + h).min(r.ceiling - 0.05)];
                if self.parts.iter().any(|p| {
                    p.class != class::WALL
                        && p.class != class::FLOOR
                        && p.class != class::CEILING
                        && (0..3).all(|a| min[a] < p.max[a] && p.min[a] < max[a])
                }) {
                    return;
                }
                (min, max)
            }
        };
        self.add(min, max, class::TV, MaterialKind::Screen, screen);
    }

    fn small_objects(&mut self) {
        let n = 2 + self.rng.below(7);
        let colours = [
            [0.90, 0.75, 0.15],
            [0.20, 0.62, 0.30],
            [0.58, 0.30, 0.65],
            [0.92, 0.45, 0.15],
            [0.15, 0.55, 0.70],
            [0.85, 0.85, 0.85],
        ];
        for _ in 0..n {
            let w = self.rng.uniform(0.08, 0.35);
            let d = self.rng.uniform(0.08, 0.35);
            let h = self.rng.uniform(0.06, 0.4);
            let c = *self.rng.choose(&colours).unwrap_or(&colours[0]);
            let c = jitter(&mut self.rng, c, 0.08);
            let on_top = !self.tops.is_empty() && self.rng.chance(0.7);
            if on_top {
                let i = self.rng.below(self.tops.len());
                let (t, z) = self.tops[i];
                if t[1] - t[0] <= w + 0.02 || t[3] - t[2] <= d + 0.02 {
                    continue;
                }
                let x = self.rng.uniform(t[0] + 0.01, t[1] - w - 0.01);
                let y = self.rng.uniform(t[2] + 0.01, t[3] - d - 0.01);
                let (min, max) = ([x, y, z], [x + w, y + d, z + h]);
                if self
                    .parts
                    .iter()
                    .any(|p| (0..3).all(|a| min[a] < p.max[a] && p.min[a] < max[a]))
                {
                    continue;
                }
                self.add(min, max, class::OBJS, MaterialKind::Plastic, c);
            } else if let Some(f) = self.place_free(w, d) {
                let z0 = self.room.floor;
                self.add(
                    [f[0], f[2], z0],
                    [f[1], f[3], z0 + h],
                    class::OBJS,
                    MaterialKind::Plastic,
                    c,
                );
            }
        }
    }
}

/// Generates the scene of `seed`.
pub fn generate(seed: u64) -> SyntheticScene {
    let mut rng = Rng::new(seed);
    // Camera: height, pitch (down), yaw; at the front of the room looking along +y.
    let cam_h = rng.uniform(1.0, 1.7);
    let pitch = rng.uniform(5.0, 25.0).to_radians();
    let yaw = rng.uniform(-12.0, 12.0).to_radians();
    let cam = [rng.uniform(-0.3, 0.3), 0.0, cam_h];
    let floor = rng.uniform(0.04, 0.10);
    let room = RoomStructure {
        x0: cam[0] - rng.uniform(1.3, 3.2),
        x1: cam[0] + rng.uniform(1.3, 3.2),
        y0: cam[1] - rng.uniform(0.3, 1.2),
        y1: cam[1] + rng.uniform(3.0, 6.5),
        floor,
        ceiling: floor + rng.uniform(2.35, 2.9),
        thickness: 0.1,
    };
    // Voxel grid: 4.8 m wide centred on the camera, starting a little in front of it, its
    // bottom at the floor slab.
    let voxel_origin = [
        (cam[0] - 2.4 + rng.uniform(-0.2, 0.2)) as f32,
        (cam[1] + rng.uniform(0.1, 0.4)) as f32,
        0.0f32,
    ];
    let (sy, cy) = yaw.sin_cos();
    let (sp, cp) = pitch.sin_cos();
    let fwd = [sy * cp, cy * cp, -sp];
    let right = [cy, -sy, 0.0];
    let down = [
        fwd[1] * right[2] - fwd[2] * right[1],
        fwd[2] * right[0] - fwd[0] * right[2],
        fwd[0] * right[1] - fwd[1] * right[0],
    ];
    let mut cam_pose = [[0f32; 4]; 4];
    for r in 0..3 {
        cam_pose[r] = [
            right[r] as f32,
            down[r] as f32,
            fwd[r] as f32,
            cam[r] as f32,
        ];
    }
    cam_pose[3] = [0.0, 0.0, 0.0, 1.0];
    // The renderer uses the pose as stored (f32), so image and labels agree exactly.
    let cam = [
        cam[0] as f32 as f64,
        cam[1] as f32 as f64,
        cam[2] as f32 as f64,
    ];

    let palette = Palette::new(&mut rng);
    let mut b = Builder {
        rng,
        room,
        parts: Vec::new(),
        footprints: Vec::new(),
        tops: Vec::new(),
        cam,
        palette,
    };
    b.structure();
    b.windows();
    if b.rng.chance(0.45) {
        b.bed();
    }
    if b.rng.chance(0.45) {
        b.sofa();
    }
    let mut cabinets = Vec::new();
    for _ in 0..b.rng.below(4) {
        if let Some(c) = b.cabinet() {
            cabinets.push(c);
        }
    }
    let mut tables = Vec::new();
    for _ in 0..b.rng.below(3) {
        if let Some(t) = b.table() {
            tables.push(t);
        }
    }
    b.chairs(&tables);
    if b.rng.chance(0.5) {
        let stand = b.rng.choose(&cabinets).copied();
        b.tv(stand);
    }
    b.small_objects();
    let light = [
        (room.x0 + room.x1) / 2.0,
        (room.y0.max(cam[1]) + room.y1) / 2.0,
        room.ceiling - 0.05,
    ];
    let (labels37, labels12) = voxelize(&room, &b.parts, voxel_origin);
    SyntheticScene {
        seed,
        voxel_origin,
        cam_pose,
        room,
        parts: b.parts,
        light,
        labels37,
        labels12,
    }
}

/// The voxel index range `[lo, hi)` along one axis whose centres lie in `[min, max)`.
fn index_range(min: f64, max: f64, origin: f64, n: usize) -> (usize, usize) {
    let lo = ((min - origin) / FULL_VOXEL - 0.5).ceil().max(0.0);
    let hi = ((max - origin) / FULL_VOXEL - 0.5).ceil().max(0.0);
    ((lo as usize).min(n), (hi as usize).min(n))
}

/// Labels every full-resolution voxel by its centre: unknown outside the room, empty inside,
/// then each part in order.
fn voxelize(room: &RoomStructure, parts: &[Part], origin: [f32; 3]) -> (Vec<u8>, Grid<u8>) {
    let d = FULL_DIMS;
    let o = [origin[0] as f64, origin[1] as f64, origin[2] as f64];
    let mut l37 = vec![UNKNOWN; d[0] * d[1] * d[2]];
    let idx = |i: usize, j: usize, k: usize| (i * d[1] + j) * d[2] + k;
    // Grid axes: i <-> x, j <-> z (height), k <-> y.
    let (i0, i1) = index_range(room.x0, room.x1, o[0], d[0]);
    let (j0, j1) = index_range(room.floor, room.ceiling, o[2], d[1]);
    let (k0, k1) = index_range(room.y0, room.y1, o[1], d[2]);
    for i in i0..i1 {
        for j in j0..j1 {
            l37[idx(i, j, k0)..idx(i, j, k1)].fill(0);
        }
    }
    for p in parts {
        let (i0, i1) = index_range(p.min[0], p.max[0], o[0], d[0]);
        let (j0, j1) = index_range(p.min[2], p.max[2], o[2], d[1]);
        let (k0, k1) = index_range(p.min[1], p.max[1], o[1], d[2]);
        if k0 >= k1 {
            continue;
        }
        for i in i0..i1 {
            for j in j0..j1 {
                l37[idx(i, j, k0)..idx(i, j, k1)].fill(p.id37);
            }
        }
    }
    let l12: Vec<u8> = l37
        .iter()
        .map(|&v| {
            if v == UNKNOWN {
                UNKNOWN
            } else {
                NYU_37_TO_12[v as usize]
            }
        })
        .collect();
    let grid = Grid::from_vec(d, l12).unwrap_or_else(|_| Grid::filled(d, UNKNOWN));
    (l37, grid)
}
