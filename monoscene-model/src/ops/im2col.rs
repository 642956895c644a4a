//! The generic convolution kernels: the three maps of a convolution (forward, adjoint in the
//! input, weight gradient) through a tiled im2col / col2im around one GEMM per tile and group,
//! for every geometry (groups, few channels, CPUs without a vector path). The im2col matrix is
//! never built whole: output positions are processed in tiles of whole output rows so that
//! scratch memory stays near [`TILE_FLOATS`].

use super::geometry::Geometry;
use gemm::{gemm, Parallelism};
use rayon::prelude::*;

/// Target number of f32 in one im2col tile (4 MiB: it stays in the last-level cache between
/// im2col writing it and the GEMM packing it).
pub const TILE_FLOATS: usize = 1 << 20;

/// Fewest output columns per tile, so that the GEMM stays efficient for very deep inputs.
const MIN_TILE_COLS: usize = 256;

/// Rows of the im2col matrix per group.
fn rows_per_group(g: &Geometry) -> usize {
    g.cin / g.groups * g.ksize()
}

/// Output rows (D, H pairs) per tile.
fn lines_per_tile(g: &Geometry) -> usize {
    let rows = g.cin * g.ksize();
    let per_line = (rows * g.o[2]).max(1);
    let min_lines = MIN_TILE_COLS.div_ceil(g.o[2].max(1));
    (TILE_FLOATS / per_line)
        .max(min_lines)
        .clamp(1, g.o[0] * g.o[1])
}

fn parallelism() -> Parallelism {
    match rayon::current_num_threads() {
        0 | 1 => Parallelism::None,
        t => Parallelism::Rayon(t),
    }
}

/// Offsets along one axis: for output index `o` and kernel tap `k`, the input index or `None`.
#[inline]
fn src_index(o: usize, k: usize, s: usize, d: usize, p: usize, i: usize) -> Option<usize> {
    let v = (o * s + k * d).checked_sub(p)?;
    (v < i).then_some(v)
}

/// Range of output indices `o` along the last axis whose input index for tap `k` is in bounds.
#[inline]
fn valid_range(k: usize, g: &Geometry) -> (usize, usize) {
    let (s, d, p, i, o) = (g.s[2], g.d[2], g.p[2], g.i[2], g.o[2]);
    let off = k * d;
    // smallest o with o*s + off >= p
    let lo = if off >= p { 0 } else { (p - off).div_ceil(s) };
    // largest o with o*s + off - p < i  =>  o*s < i + p - off
    let hi = if i + p > off {
        (i + p - off).div_ceil(s)
    } else {
        0
    };
    (lo.min(o), hi.min(o).max(lo.min(o)))
}

/// The (d, h) output coordinates of the output lines `l0..l0 + lines`.
fn line_coords(g: &Geometry, l0: usize, lines: usize) -> Vec<(usize, usize)> {
    (l0..l0 + lines).map(|l| (l / g.o[1], l % g.o[1])).collect()
}

/// Fills `col` (rows = cin * K, columns = lines * o[2]) for the output lines `l0..l0 + lines`
/// of one image `x` (cin, i...).
fn im2col(x: &[f32], g: &Geometry, l0: usize, lines: usize, col: &mut [f32]) {
    let ks = g.ksize();
    let cols = lines * g.o[2];
    let (ih, iw) = (g.i[1], g.i[2]);
    let isz = g.isize();
    let coords = line_coords(g, l0, lines);
    col.par_chunks_mut(cols).enumerate().for_each(|(r, row)| {
        let (ci, kk) = (r / ks, r % ks);
        let (ka, kb, kc) = (kk / (g.k[1] * g.k[2]), (kk / g.k[2]) % g.k[1], kk % g.k[2]);
        let xc = &x[ci * isz..(ci + 1) * isz];
        let (lo, hi) = valid_range(kc, g);
        let start = (lo * g.s[2] + kc * g.d[2]).wrapping_sub(g.p[2]);
        for (out, &(od, oh)) in row.chunks_exact_mut(g.o[2]).zip(&coords) {
            let id = src_index(od, ka, g.s[0], g.d[0], g.p[0], g.i[0]);
            let jh = src_index(oh, kb, g.s[1], g.d[1], g.p[1], g.i[1]);
            match (id, jh) {
                (Some(id), Some(jh)) if lo < hi => {
                    let src = &xc[(id * ih + jh) * iw + start..];
                    out[..lo].fill(0.0);
                    out[hi..].fill(0.0);
                    if g.s[2] == 1 {
                        out[lo..hi].copy_from_slice(&src[..hi - lo]);
                    } else {
                        for (v, s) in out[lo..hi].iter_mut().zip(src.iter().step_by(g.s[2])) {
                            *v = *s;
                        }
                    }
                }
                _ => out.fill(0.0),
            }
        }
    });
}

/// Adds `col` (as built by [`im2col`]) back into the image gradient `gx` (cin, i...).
fn col2im(col: &[f32], g: &Geometry, l0: usize, lines: usize, gx: &mut [f32]) {
    let ks = g.ksize();
    let cols = lines * g.o[2];
    let (ih, iw) = (g.i[1], g.i[2]);
    let isz = g.isize();
    let coords = line_coords(g, l0, lines);
    gx.par_chunks_mut(isz).enumerate().for_each(|(ci, gxc)| {
        for kk in 0..ks {
            let row = &col[(ci * ks + kk) * cols..(ci * ks + kk + 1) * cols];
            let (ka, kb, kc) = (kk / (g.k[1] * g.k[2]), (kk / g.k[2]) % g.k[1], kk % g.k[2]);
            let (lo, hi) = valid_range(kc, g);
            if lo >= hi {
                continue;
            }
            for (src, &(od, oh)) in row.chunks_exact(g.o[2]).zip(&coords) {
                let id = src_index(od, ka, g.s[0], g.d[0], g.p[0], g.i[0]);
                let jh = src_index(oh, kb, g.s[1], g.d[1], g.p[1], g.i[1]);
                if let (Some(id), Some(jh)) = (id, jh) {
                    let base = (id * ih + jh) * iw + lo * g.s[2] + kc * g.d[2] - g.p[2];
                    if g.s[2] == 1 {
                        for (d, s) in gxc[base..base + hi - lo].iter_mut().zip(&src[lo..hi]) {
                            *d += *s;
                        }
                    } else {
                        for (j, s) in src[lo..hi].iter().enumerate() {
                            gxc[base + j * g.s[2]] += *s;
                        }
                    }
                }
            }
        }
    });
}

/// `dst (m x n) = [dst +] a (m x k) * b (k x n)` with explicit row/column strides.
#[allow(clippy::too_many_arguments)]
fn matmul(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    dst_rs: usize,
    dst_cs: usize,
    accumulate: bool,
    a: &[f32],
    a_rs: usize,
    a_cs: usize,
    b: &[f32],
    b_rs: usize,
    b_cs: usize,
) {
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            for r in 0..m {
                for c in 0..n {
                    dst[r * dst_rs + c * dst_cs] = 0.0;
                }
            }
        }
        return;
    }
    debug_assert!(dst.len() > (m - 1) * dst_rs + (n - 1) * dst_cs);
    debug_assert!(a.len() > (m - 1) * a_rs + (k - 1) * a_cs);
    debug_assert!(b.len() > (k - 1) * b_rs + (n - 1) * b_cs);
    // SAFETY: the slices cover every element addressed through the given strides (checked
    // above in debug builds, guaranteed by the callers' geometry), and dst does not alias a or b.
    unsafe {
        gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            dst_cs as isize,
            dst_rs as isize,
            accumulate,
            a.as_ptr(),
            a_cs as isize,
            a_rs as isize,
            b.as_ptr(),
            b_cs as isize,
            b_rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            parallelism(),
        )
    }
}

/// Tiles of output lines: (first line, number of lines).
fn tiles(g: &Geometry) -> impl Iterator<Item = (usize, usize)> {
    let total = g.o[0] * g.o[1];
    let step = lines_per_tile(g);
    (0..total)
        .step_by(step)
        .map(move |l0| (l0, step.min(total - l0)))
}

/// The forward convolution `x` (n, cin, i...) * `w` (cout, cin/groups, k...) -> (n, cout, o...).
pub(crate) fn forward(x: &[f32], w: &[f32], g: &Geometry) -> Vec<f32> {
    let (osz, isz) = (g.osize(), g.isize());
    let mut y = vec![0f32; g.n * g.cout * osz];
    let rpg = rows_per_group(g);
    let cpg = g.cout / g.groups;
    let mut col = Vec::new();
    for b in 0..g.n {
        let xb = &x[b * g.cin * isz..(b + 1) * g.cin * isz];
        let yb = &mut y[b * g.cout * osz..(b + 1) * g.cout * osz];
        for (l0, lines) in tiles(g) {
            let cols = lines * g.o[2];
            col.resize(g.cin * g.ksize() * cols, 0.0);
            im2col(xb, g, l0, lines, &mut col);
            let p0 = l0 * g.o[2];
            for gi in 0..g.groups {
                matmul(
                    cpg,
                    cols,
                    rpg,
                    &mut yb[gi * cpg * osz + p0..],
                    osz,
                    1,
                    false,
                    &w[gi * cpg * rpg..],
                    rpg,
                    1,
                    &col[gi * rpg * cols..],
                    cols,
                    1,
                );
            }
        }
    }
    y
}

/// The adjoint in the input, `gy` (n, cout, o...) -> `gx` (n, cin, i...), through the tiled im2col / col2im.
pub(crate) fn backward_data(gy: &[f32], w: &[f32], g: &Geometry) -> Vec<f32> {
    let (osz, isz) = (g.osize(), g.isize());
    let mut gx = vec![0f32; g.n * g.cin * isz];
    let rpg = rows_per_group(g);
    let cpg = g.cout / g.groups;
    let mut col = Vec::new();
    // The transposed tile has only rows * cols entries, same bound as im2col's.
    let mut tile = Vec::new();
    for b in 0..g.n {
        let gyb = &gy[b * g.cout * osz..(b + 1) * g.cout * osz];
        let gxb = &mut gx[b * g.cin * isz..(b + 1) * g.cin * isz];
        for (l0, lines) in tiles(g) {
            let cols = lines * g.o[2];
            let p0 = l0 * g.o[2];
            col.resize(g.cin * g.ksize() * cols, 0.0);
            // Copy the gradient tile so the GEMM reads contiguous rows.
            tile.resize(g.cout * cols, 0.0);
            tile.par_chunks_mut(cols).enumerate().for_each(|(c, t)| {
                t.copy_from_slice(&gyb[c * osz + p0..c * osz + p0 + cols]);
            });
            for gi in 0..g.groups {
                // col_g (rpg x cols) = w_g^T (rpg x cpg) * gy_g (cpg x cols)
                matmul(
                    rpg,
                    cols,
                    cpg,
                    &mut col[gi * rpg * cols..],
                    cols,
                    1,
                    false,
                    &w[gi * cpg * rpg..],
                    1,
                    rpg,
                    &tile[gi * cpg * cols..],
                    cols,
                    1,
                );
            }
            col2im(&col, g, l0, lines, gxb);
        }
    }
    gx
}

/// The weight gradient, `x` (n, cin, i...) and `gy` (n, cout, o...) -> `gw` (cout, cin/groups, k...).
pub(crate) fn backward_weight(x: &[f32], gy: &[f32], g: &Geometry) -> Vec<f32> {
    let (osz, isz) = (g.osize(), g.isize());
    let rpg = rows_per_group(g);
    let cpg = g.cout / g.groups;
    let mut gw = vec![0f32; g.cout * rpg];
    let mut col = Vec::new();
    let mut first = true;
    for b in 0..g.n {
        let xb = &x[b * g.cin * isz..(b + 1) * g.cin * isz];
        let gyb = &gy[b * g.cout * osz..(b + 1) * g.cout * osz];
        for (l0, lines) in tiles(g) {
            let cols = lines * g.o[2];
            let p0 = l0 * g.o[2];
            col.resize(g.cin * g.ksize() * cols, 0.0);
            im2col(xb, g, l0, lines, &mut col);
            for gi in 0..g.groups {
                // gw_g (cpg x rpg) += gy_g (cpg x cols) * col_g^T (cols x rpg)
                matmul(
                    cpg,
                    rpg,
                    cols,
                    &mut gw[gi * cpg * rpg..],
                    rpg,
                    1,
                    !first,
                    &gyb[gi * cpg * osz + p0..],
                    osz,
                    1,
                    &col[gi * rpg * cols..],
                    1,
                    cols,
                );
            }
            first = false;
        }
    }
    gw
}
