//! Direct CPU kernels for depthwise convolutions (groups == in channels == out channels):
//! one call for all channels, parallel over (batch, channel) planes, no im2col.

use super::geometry::Geometry;
use rayon::prelude::*;

/// For output index range along the last axis: (first valid, end valid, first input index).
#[inline]
fn span(kc: usize, g: &Geometry) -> Option<(usize, usize, usize)> {
    let (s, d, p, i, o) = (g.s[2], g.d[2], g.p[2], g.i[2], g.o[2]);
    let off = kc * d;
    let lo = if off >= p { 0 } else { (p - off).div_ceil(s) };
    let hi = if i + p > off {
        (i + p - off).div_ceil(s)
    } else {
        0
    };
    let (lo, hi) = (lo.min(o), hi.min(o));
    (lo < hi).then(|| (lo, hi, lo * s + off - p))
}

#[inline]
fn src(o: usize, k: usize, s: usize, d: usize, p: usize, i: usize) -> Option<usize> {
    let v = (o * s + k * d).checked_sub(p)?;
    (v < i).then_some(v)
}

/// Visits every (output line, kernel tap) pair of one plane whose input line exists:
/// `f(out_line_offset, in_line_offset, tap_index, lo, hi, first_input)`.
fn for_each_tap(g: &Geometry, mut f: impl FnMut(usize, usize, usize, usize, usize, usize)) {
    let [kd, kh, kw] = g.k;
    let spans: Vec<_> = (0..kw).map(|c| span(c, g)).collect();
    for od in 0..g.o[0] {
        for oh in 0..g.o[1] {
            let out_off = (od * g.o[1] + oh) * g.o[2];
            for a in 0..kd {
                let Some(id) = src(od, a, g.s[0], g.d[0], g.p[0], g.i[0]) else {
                    continue;
                };
                for b in 0..kh {
                    let Some(ih) = src(oh, b, g.s[1], g.d[1], g.p[1], g.i[1]) else {
                        continue;
                    };
                    let in_off = (id * g.i[1] + ih) * g.i[2];
                    for (c, sp) in spans.iter().enumerate() {
                        if let Some((lo, hi, first)) = *sp {
                            f(out_off, in_off, (a * kh + b) * kw + c, lo, hi, first);
                        }
                    }
                }
            }
        }
    }
}

/// Dot product with independent partial sums, so that it vectorizes.
#[inline]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0f32; 16];
    let mut ca = a.chunks_exact(16);
    let mut cb = b.chunks_exact(16);
    for (x, y) in (&mut ca).zip(&mut cb) {
        for j in 0..16 {
            acc[j] += x[j] * y[j];
        }
    }
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    acc.iter().sum::<f32>() + tail
}

fn sizes(g: &Geometry) -> (usize, usize, usize) {
    (g.isize(), g.osize(), g.ksize())
}

/// Depthwise forward: `x` (n, c, i...), `w` (c, 1, k...) -> `y` (n, c, o...).
pub fn forward(x: &[f32], w: &[f32], g: &Geometry) -> Vec<f32> {
    let (isz, osz, ks) = sizes(g);
    let s = g.s[2];
    let mut y = vec![0f32; g.n * g.cout * osz];
    y.par_chunks_mut(osz).enumerate().for_each(|(plane, yp)| {
        let c = plane % g.cout;
        let xp = &x[plane * isz..(plane + 1) * isz];
        let wc = &w[c * ks..(c + 1) * ks];
        for_each_tap(g, |oo, io, t, lo, hi, first| {
            let wv = wc[t];
            let out = &mut yp[oo + lo..oo + hi];
            let inp = &xp[io + first..];
            if s == 1 {
                for (o, v) in out.iter_mut().zip(inp) {
                    *o += wv * *v;
                }
            } else {
                for (j, o) in out.iter_mut().enumerate() {
                    *o += wv * inp[j * s];
                }
            }
        });
    });
    y
}

/// Depthwise input gradient: `gy` (n, c, o...) -> `gx` (n, c, i...).
///
/// With a stride along the last axis the sums go into that axis's residue classes, each
/// contiguous (`Split`), so that the inner loops stay unit-stride; one interleave at the end.
pub fn backward_data(gy: &[f32], w: &[f32], g: &Geometry) -> Vec<f32> {
    let (isz, osz, ks) = sizes(g);
    let split = Split::new(g);
    let mut gx = vec![0f32; g.n * g.cin * isz];
    gx.par_chunks_mut(isz).enumerate().for_each(|(plane, gxp)| {
        let c = plane % g.cin;
        let gyp = &gy[plane * osz..(plane + 1) * osz];
        let wc = &w[c * ks..(c + 1) * ks];
        let mut tmp = vec![0f32; split.len()];
        let acc: &mut [f32] = if split.s == 1 { gxp } else { &mut tmp };
        for_each_tap(g, |oo, io, t, lo, hi, first| {
            let wv = wc[t];
            let src = &gyp[oo + lo..oo + hi];
            let dst = &mut acc[split.at(io, first)..];
            for (d, v) in dst.iter_mut().zip(src) {
                *d += wv * *v;
            }
        });
        if split.s > 1 {
            split.merge(&tmp, gxp);
        }
    });
    gx
}

/// The input of one plane with its last axis split into its `s` residue classes:
/// `[r][line][m]` holds input `(line, m s + r)`.
struct Split {
    s: usize,
    /// Input length of the last axis.
    w: usize,
    /// Entries per class line: ceil(w / s).
    mw: usize,
    lines: usize,
}

impl Split {
    fn new(g: &Geometry) -> Self {
        let s = g.s[2];
        Self {
            s,
            w: g.i[2],
            mw: g.i[2].div_ceil(s),
            lines: g.i[0] * g.i[1],
        }
    }

    fn len(&self) -> usize {
        if self.s == 1 {
            0
        } else {
            self.s * self.lines * self.mw
        }
    }

    /// Where input `first` of the line starting at `io` lies (successive outputs then read
    /// successive entries: input `first + j s`).
    fn at(&self, io: usize, first: usize) -> usize {
        if self.s == 1 {
            io + first
        } else {
            let line = io / self.w;
            ((first % self.s) * self.lines + line) * self.mw + first / self.s
        }
    }

    /// Plane -> split layout.
    fn split(&self, plane: &[f32], out: &mut [f32]) {
        for line in 0..self.lines {
            for (x, v) in plane[line * self.w..(line + 1) * self.w].iter().enumerate() {
                out[((x % self.s) * self.lines + line) * self.mw + x / self.s] = *v;
            }
        }
    }

    /// Split layout -> plane.
    fn merge(&self, split: &[f32], plane: &mut [f32]) {
        for line in 0..self.lines {
            for (x, v) in plane[line * self.w..(line + 1) * self.w]
                .iter_mut()
                .enumerate()
            {
                *v = split[((x % self.s) * self.lines + line) * self.mw + x / self.s];
            }
        }
    }
}

/// Depthwise weight gradient: `x` (n, c, i...), `gy` (n, c, o...) -> `gw` (c, 1, k...).
pub fn backward_weight(x: &[f32], gy: &[f32], g: &Geometry) -> Vec<f32> {
    let (isz, osz, ks) = sizes(g);
    let split = Split::new(g);
    let mut gw = vec![0f32; g.cout * ks];
    gw.par_chunks_mut(ks).enumerate().for_each(|(c, gwc)| {
        let mut acc = vec![0f64; ks];
        let mut tmp = vec![0f32; split.len()];
        for b in 0..g.n {
            let plane = b * g.cout + c;
            let xp = &x[plane * isz..(plane + 1) * isz];
            let gyp = &gy[plane * osz..(plane + 1) * osz];
            let inp: &[f32] = if split.s == 1 {
                xp
            } else {
                split.split(xp, &mut tmp);
                &tmp
            };
            for_each_tap(g, |oo, io, t, lo, hi, first| {
                let src = &gyp[oo + lo..oo + hi];
                acc[t] += dot(src, &inp[split.at(io, first)..]) as f64;
            });
        }
        for (d, a) in gwc.iter_mut().zip(acc) {
            *d = a as f32;
        }
    });
    gw
}
