//! Ray casting of a synthetic scene through NYUv2's pinhole camera: per-class albedo with a
//! procedural texture, Lambert shading from a ceiling light with hard shadows, ambient light
//! and glowing windows.

use super::rooms::{MaterialKind, Part, SyntheticScene};
use crate::image::RgbImage;
use crate::labels::UNKNOWN;
use crate::nyu::{CX, CY, FOCAL, IMG_H, IMG_W};
use rayon::prelude::*;

fn hash3(x: i64, y: i64, z: i64, seed: u32) -> f64 {
    let mut h = (x as u64).wrapping_mul(0x9E37_79B1_85EB_CA87)
        ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
        ^ (z as u64).wrapping_mul(0x1656_67B1_9E37_79F9)
        ^ (seed as u64).wrapping_mul(0x27D4_EB2F_1656_67C5);
    h ^= h >> 33;
    h = h.wrapping_mul(0xFF51_AFD7_ED55_8CCD);
    h ^= h >> 33;
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// Trilinear value noise in `[0, 1)`.
fn noise(p: [f64; 3], seed: u32) -> f64 {
    let f = [p[0].floor(), p[1].floor(), p[2].floor()];
    let t = [p[0] - f[0], p[1] - f[1], p[2] - f[2]];
    let s = |v: f64| v * v * (3.0 - 2.0 * v);
    let (u, v, w) = (s(t[0]), s(t[1]), s(t[2]));
    let (x, y, z) = (f[0] as i64, f[1] as i64, f[2] as i64);
    let mut acc = 0.0;
    for dx in 0..2 {
        for dy in 0..2 {
            for dz in 0..2 {
                let wx = if dx == 1 { u } else { 1.0 - u };
                let wy = if dy == 1 { v } else { 1.0 - v };
                let wz = if dz == 1 { w } else { 1.0 - w };
                acc += wx * wy * wz * hash3(x + dx, y + dy, z + dz, seed);
            }
        }
    }
    acc
}

fn scale(c: [f32; 3], s: f64) -> [f64; 3] {
    [c[0] as f64 * s, c[1] as f64 * s, c[2] as f64 * s]
}

/// Albedo of `part` at surface point `p` with normal axis `axis` (0 x, 1 y, 2 z); the second
/// value is the emission (windows).
fn albedo(part: &Part, p: [f64; 3], axis: usize) -> ([f64; 3], f64) {
    let m = &part.material;
    let seed = m.pattern_seed;
    // The two in-plane axes of the face.
    let (a, b) = match axis {
        0 => (1, 2),
        1 => (0, 2),
        _ => (0, 1),
    };
    match m.kind {
        MaterialKind::Plaster => (
            scale(
                m.color,
                0.94 + 0.06 * noise([p[0] * 6.0, p[1] * 6.0, p[2] * 6.0], seed),
            ),
            0.0,
        ),
        MaterialKind::Planks => {
            let w = 0.16;
            let plank = (p[0] / w).floor();
            let offset = hash3(plank as i64, 0, 0, seed) * 1.2;
            let along = ((p[1] + offset) / 1.2).floor();
            let tone = 0.82 + 0.2 * hash3(plank as i64, along as i64, 1, seed);
            let grain = 0.93 + 0.07 * (noise([p[0] * 40.0, p[1] * 2.0, 0.0], seed) * 2.0 - 1.0);
            let seam = if (p[0] / w).fract() < 0.04 { 0.7 } else { 1.0 };
            (scale(m.color, tone * grain * seam), 0.0)
        }
        MaterialKind::Tiles => {
            let t = 0.4;
            let (u, v) = ((p[a] / t).fract().abs(), (p[b] / t).fract().abs());
            let grout = u < 0.025 || v < 0.025;
            let tone = 0.92
                + 0.08
                    * hash3(
                        (p[a] / t).floor() as i64,
                        (p[b] / t).floor() as i64,
                        2,
                        seed,
                    );
            (scale(m.color, if grout { 0.62 } else { tone }), 0.0)
        }
        MaterialKind::Wood => {
            let g = noise([p[0] * 3.0, p[1] * 3.0, p[2] * 3.0], seed);
            let ring = ((p[a] * 55.0 + g * 6.0).sin() * 0.5 + 0.5) * 0.12;
            (scale(m.color, 0.9 + ring - 0.06 * g), 0.0)
        }
        MaterialKind::Fabric => {
            let weave = ((p[a] * 260.0).sin() * (p[b] * 260.0).sin()).abs() * 0.06;
            let n = noise([p[0] * 12.0, p[1] * 12.0, p[2] * 12.0], seed);
            (scale(m.color, 0.86 + weave + 0.1 * n), 0.0)
        }
        MaterialKind::Plastic => (
            scale(
                m.color,
                0.95 + 0.05 * noise([p[0] * 20.0, p[1] * 20.0, p[2] * 20.0], seed),
            ),
            0.0,
        ),
        MaterialKind::Cabinet => {
            // Vertical door seams and horizontal drawer lines on the faces.
            let doors = ((part.max[a] - part.min[a]) / 0.45).round().max(1.0);
            let du = ((p[a] - part.min[a]) / (part.max[a] - part.min[a]) * doors).fract();
            let drawers = ((part.max[b] - part.min[b]) / 0.35).round().max(1.0);
            let dv = ((p[b] - part.min[b]) / (part.max[b] - part.min[b]) * drawers).fract();
            let seam = axis != 2 && (!(0.02..=0.98).contains(&du) || !(0.02..=0.98).contains(&dv));
            let g = noise([p[0] * 4.0, p[1] * 4.0, p[2] * 4.0], seed);
            (scale(m.color, if seam { 0.55 } else { 0.9 + 0.1 * g }), 0.0)
        }
        MaterialKind::Screen => {
            let bezel = 0.03;
            let edge = (p[a] - part.min[a])
                .min(part.max[a] - p[a])
                .min(p[b] - part.min[b])
                .min(part.max[b] - p[b]);
            if axis == 2 || edge < bezel {
                ([0.12, 0.12, 0.13], 0.0)
            } else {
                let sheen = 0.05 * ((p[b] - part.min[b]) / (part.max[b] - part.min[b]));
                (scale(m.color, 1.0).map(|c| c + sheen), 0.15)
            }
        }
        MaterialKind::Glass => {
            let frame = 0.05;
            let (ua, ub) = (
                (p[a] - part.min[a]).min(part.max[a] - p[a]),
                (p[b] - part.min[b]).min(part.max[b] - p[b]),
            );
            let mid_a = (p[a] - (part.min[a] + part.max[a]) / 2.0).abs();
            let mid_b = (p[b] - (part.min[b] + part.max[b]) / 2.0).abs();
            let in_plane = axis != 2;
            if !in_plane || ua < frame || ub < frame || mid_a < 0.02 || mid_b < 0.02 {
                ([0.92, 0.92, 0.9], 0.0)
            } else {
                let h = ((p[2] - part.min[2]) / (part.max[2] - part.min[2])).clamp(0.0, 1.0);
                let sky = [
                    m.color[0] as f64 * (0.9 + 0.1 * h),
                    m.color[1] as f64 * (0.9 + 0.1 * h),
                    m.color[2] as f64,
                ];
                (sky, 0.9)
            }
        }
    }
}

/// Nearest intersection of the ray `o + t d` (t > `t_min`) with a box: (t, axis of the face
/// normal, sign of the normal).
#[inline]
fn hit_box(part: &Part, o: [f64; 3], inv: [f64; 3], t_min: f64) -> Option<(f64, usize, f64)> {
    let mut t0 = t_min;
    let mut t1 = f64::INFINITY;
    let mut axis = 0;
    let mut sign = 0.0;
    let mut inside = true;
    for a in 0..3 {
        let (n, f) = if inv[a] >= 0.0 {
            ((part.min[a] - o[a]) * inv[a], (part.max[a] - o[a]) * inv[a])
        } else {
            ((part.max[a] - o[a]) * inv[a], (part.min[a] - o[a]) * inv[a])
        };
        if n > t0 {
            t0 = n;
            axis = a;
            sign = if inv[a] >= 0.0 { -1.0 } else { 1.0 };
            inside = false;
        }
        t1 = t1.min(f);
        if t0 > t1 {
            return None;
        }
    }
    if inside {
        // The origin is inside the box: report the exit face (rays start in free space, so
        // this only happens for shadow rays grazing a surface).
        return None;
    }
    Some((t0, axis, sign))
}

/// First part hit by a ray: (part index, t, normal axis, normal sign).
fn trace(parts: &[Part], o: [f64; 3], d: [f64; 3], t_min: f64) -> Option<(usize, f64, usize, f64)> {
    let inv = [1.0 / d[0], 1.0 / d[1], 1.0 / d[2]];
    let mut best: Option<(usize, f64, usize, f64)> = None;
    for (i, p) in parts.iter().enumerate() {
        if let Some((t, axis, sign)) = hit_box(p, o, inv, t_min) {
            // Later parts win on coincident faces, as in the voxelization.
            if best.is_none_or(|b| t < b.1 - 1e-9 || (t <= b.1 + 1e-9 && i > b.0)) {
                best = Some((i, t, axis, sign));
            }
        }
    }
    best
}

fn occluded(parts: &[Part], o: [f64; 3], d: [f64; 3], dist: f64) -> bool {
    let inv = [1.0 / d[0], 1.0 / d[1], 1.0 / d[2]];
    parts
        .iter()
        .filter(|p| p.material.kind != MaterialKind::Glass)
        .any(|p| hit_box(p, o, inv, 1e-4).is_some_and(|(t, _, _)| t < dist - 1e-3))
}

/// The world-frame ray direction of pixel `(u, v)` (the pixel centre), from the stored pose.
fn ray_dir(scene: &SyntheticScene, u: usize, v: usize) -> [f64; 3] {
    let x = (u as f64 - CX) / FOCAL;
    let y = (v as f64 - CY) / FOCAL;
    let m = &scene.cam_pose;
    let mut d = [0.0; 3];
    for (r, dr) in d.iter_mut().enumerate() {
        *dr = m[r][0] as f64 * x + m[r][1] as f64 * y + m[r][2] as f64;
    }
    d
}

/// Renders the 640x480 colour image.
pub fn render(scene: &SyntheticScene) -> RgbImage {
    let o = scene.camera_position();
    let light = scene.light;
    let mut data = vec![0u8; IMG_W * IMG_H * 3];
    data.par_chunks_mut(IMG_W * 3)
        .enumerate()
        .for_each(|(v, row)| {
            for u in 0..IMG_W {
                let d = ray_dir(scene, u, v);
                let rgb = match trace(&scene.parts, o, d, 1e-6) {
                    None => [0.0; 3],
                    Some((i, t, axis, sign)) => {
                        let part = &scene.parts[i];
                        let p = [o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]];
                        let (alb, emission) = albedo(part, p, axis);
                        let mut n = [0.0; 3];
                        n[axis] = sign;
                        let to_l = [light[0] - p[0], light[1] - p[1], light[2] - p[2]];
                        let dist =
                            (to_l[0] * to_l[0] + to_l[1] * to_l[1] + to_l[2] * to_l[2]).sqrt();
                        let l = [to_l[0] / dist, to_l[1] / dist, to_l[2] / dist];
                        let ndotl = (n[0] * l[0] + n[1] * l[1] + n[2] * l[2]).max(0.0);
                        let lit = if ndotl > 0.0 {
                            let q = [p[0] + n[0] * 1e-4, p[1] + n[1] * 1e-4, p[2] + n[2] * 1e-4];
                            if occluded(&scene.parts, q, l, dist) {
                                0.0
                            } else {
                                ndotl
                            }
                        } else {
                            0.0
                        };
                        let direct = lit * 1.5 / (1.0 + 0.12 * dist * dist);
                        // Sky-ish ambient: surfaces facing up get a little more.
                        let ambient = 0.34 + 0.06 * n[2];
                        let shade = ambient + 0.7 * direct;
                        let mut c = [0.0; 3];
                        for k in 0..3 {
                            c[k] = alb[k] * (shade * (1.0 - emission) + emission * 1.05);
                        }
                        c
                    }
                };
                for k in 0..3 {
                    row[u * 3 + k] = (rgb[k].clamp(0.0, 1.0) * 255.0).round() as u8;
                }
            }
        });
    RgbImage {
        width: IMG_W,
        height: IMG_H,
        data,
    }
}

/// The class (12 classes) of the surface each pixel sees, row-major 640x480; 255 where a ray
/// hits nothing.
pub fn render_classes(scene: &SyntheticScene) -> Vec<u8> {
    let o = scene.camera_position();
    let mut out = vec![UNKNOWN; IMG_W * IMG_H];
    out.par_chunks_mut(IMG_W).enumerate().for_each(|(v, row)| {
        for (u, c) in row.iter_mut().enumerate() {
            if let Some((i, _, _, _)) = trace(&scene.parts, o, ray_dir(scene, u, v), 1e-6) {
                *c = scene.parts[i].class;
            }
        }
    });
    out
}

/// The first surface a pixel's ray meets.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SurfaceHit {
    /// World point.
    pub point: [f64; 3],
    /// Outward unit normal of the face.
    pub normal: [f64; 3],
    /// NYU class of the part.
    pub class: u8,
}

/// The first surface each pixel sees (`None` where the ray hits nothing), row-major 640x480.
pub fn render_hits(scene: &SyntheticScene) -> Vec<Option<SurfaceHit>> {
    let o = scene.camera_position();
    let mut out = vec![None; IMG_W * IMG_H];
    out.par_chunks_mut(IMG_W).enumerate().for_each(|(v, row)| {
        for (u, c) in row.iter_mut().enumerate() {
            let d = ray_dir(scene, u, v);
            if let Some((i, t, axis, sign)) = trace(&scene.parts, o, d, 1e-6) {
                let mut normal = [0.0; 3];
                normal[axis] = sign;
                *c = Some(SurfaceHit {
                    point: [o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]],
                    normal,
                    class: scene.parts[i].class,
                });
            }
        }
    });
    out
}
