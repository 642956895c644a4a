//! Stride-1 convolutions on small grids with many channels (the 3D CRP's ASPP: 800 channels on
//! NYUv2's 15x9x15 at dilations 1-3), computing only the kernel taps that land inside the input.
//!
//! On such grids the direct kernel's layout costs twice: every padded row carries `d (k - 1)`
//! positions that are not outputs, and a third of the taps of the border positions read
//! padding (at 15x9x15, dilation 2: 57 % of its products are useful). Along each axis the
//! outputs a tap reads inside the input form a range, so every tap is valid over a box of
//! outputs, and the products are those of the taps over their boxes: the sum over (tap, input
//! channel) of input rows times weight rows, with the input transposed to (position, channel)
//! so that any positions of a box, in any row, form a register tile. Register tiles: positions
//! (broadcasts) x output channels (vectors). Both passes run tap by tap, so that a tap's
//! weights (or its weight gradient's sums) serve its whole box; the weight gradient runs the
//! same tiles with the sum along the box's positions.

use super::geometry::Geometry;
use super::isa::{isa, Isa};
use super::simd::{outer_tile, F32x, Zmm};
use rayon::prelude::*;
#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::{__m256, __m512};
use std::ops::Range;

/// The forward's blocking on `isa`: (most input channels per pass over a slab's tiles,
/// positions per slab). On AVX2 a pass takes up to a thousand channels (split evenly): its
/// weight block (up to 1024 x 16 floats) streams from L2, and the sums of a slab's 48
/// positions are loaded and stored a quarter as often as with 256 (the 800-channel
/// convolution: 386-486 -> 312-455 ms, alternating, Zen 3). The AVX-512 figures are those it
/// was measured with.
fn blocking(isa: Isa) -> (usize, usize) {
    match isa {
        Isa::Avx2 => (1024, 48),
        Isa::Avx512 | Isa::Avx512Emulated | Isa::Generic => (256, 192),
    }
}

/// Fewest input and output channels: below, the direct kernel's layout costs little.
const MIN_CHANNELS: usize = 64;

/// The AVX-512 register tile: (positions, vectors of output channels).
const ZMM_TILE: (usize, usize) = (8, 3);

/// The register tile of a path: (positions, vectors of output channels, lanes).
fn tile_shape(isa: Isa) -> (usize, usize, usize) {
    match isa {
        // 24 of 32 zmm registers hold sums.
        Isa::Avx512 | Isa::Avx512Emulated => (ZMM_TILE.0, ZMM_TILE.1, 16),
        // 12 of 16 ymm registers hold sums, 2 the weights, 1 the broadcast input.
        Isa::Avx2 => (6, 2, 8),
        Isa::Generic => (1, 1, 1),
    }
}

/// Products per (input, output channel) pair of this kernel on `g`: each tap over its box,
/// partial tiles of `mt` positions rounded up.
fn cost(g: &Geometry, mt: usize) -> usize {
    tap_boxes(g)
        .iter()
        .map(|(_, r, _)| r.iter().map(|r| r.len()).product::<usize>().div_ceil(mt) * mt)
        .sum()
}

/// Whether this kernel runs `g` faster than the direct one whose products per channel pair
/// are `direct_cost`: stride 1, one group, many channels, a vector path, and at most four
/// fifths of the direct kernel's products (its tiles are shorter).
pub fn worth(g: &Geometry, direct_cost: usize) -> bool {
    let isa = isa();
    if isa == Isa::Generic
        || g.groups != 1
        || g.s != [1; 3]
        || g.cin < MIN_CHANNELS
        || g.cout < MIN_CHANNELS
    {
        return false;
    }
    // Small grids only: the sums hold a row per output position and channel block.
    if g.osize() > 1 << 16 {
        return false;
    }
    let (mt, _, _) = tile_shape(isa);
    5 * cost(g, mt) <= 4 * direct_cost
}

/// Forward convolution `x` (n, cin, i...) * `w` (cout, cin, k...) -> (n, cout, o...) over the
/// valid taps only. Requires [`worth`].
pub fn forward(x: &[f32], w: &[f32], g: &Geometry) -> Vec<f32> {
    let isa = isa();
    let (mt, nv, lanes) = tile_shape(isa);
    let nrb = nv * lanes;
    let taps = tap_boxes(g);
    let (isz, osz, ks, cin) = (g.isize(), g.osize(), g.ksize(), g.cin);
    let (kc_most, mc) = blocking(isa);
    let kc_max = cin.div_ceil(cin.div_ceil(kc_most));
    let cblocks = g.cout.div_ceil(nrb);
    // Weights as [channel block][tap][input channel][nrb output channels], zeros past cout;
    // written a whole row of nrb at a time (a block is larger than L2: written one float at a
    // time, each row would be fetched nrb times).
    let mut wp = vec![0f32; cblocks * ks * cin * nrb];
    wp.par_chunks_mut(ks * cin * nrb)
        .enumerate()
        .for_each(|(cb, dst)| {
            let n = nrb.min(g.cout - cb * nrb);
            let src = &w[cb * nrb * cin * ks..][..n * cin * ks];
            for ci in 0..cin {
                for kk in 0..ks {
                    let row = &mut dst[(kk * cin + ci) * nrb..][..n];
                    for (j, v) in row.iter_mut().enumerate() {
                        *v = src[(j * cin + ci) * ks + kk];
                    }
                }
            }
        });
    let mut y = vec![0f32; g.n * g.cout * osz];
    for (xb, yb) in x
        .chunks_exact(cin * isz)
        .zip(y.chunks_exact_mut(g.cout * osz))
    {
        // The input as (position, channel).
        let mut xt = vec![0f32; isz * cin];
        xt.par_chunks_mut(cin * 64)
            .enumerate()
            .for_each(|(blk, dst)| {
                for (r, row) in dst.chunks_exact_mut(cin).enumerate() {
                    let q = blk * 64 + r;
                    for (ci, v) in row.iter_mut().enumerate() {
                        *v = xb[ci * isz + q];
                    }
                }
            });
        // Tasks own ranges of channel blocks, and sum into rows indexed by output position
        // (plus one scratch row for the positions past a slab's end). Each tap's box goes in
        // slabs of `mc` positions; per slab and pass of `kc` channels, the slab's input rows
        // stay in L2 across the task's channel blocks, and each block's weights across the
        // slab's tiles.
        let tasks = rayon::current_num_threads().clamp(1, cblocks);
        let per_task = cblocks.div_ceil(tasks);
        let slab = (osz + 1) * nrb;
        let blocks: Vec<Vec<f32>> = (0..cblocks.div_ceil(per_task))
            .into_par_iter()
            .map(|task| {
                let cbs = task * per_task..((task + 1) * per_task).min(cblocks);
                let mut acc = vec![0f32; cbs.len() * slab];
                let mut xpack = vec![0f32; mc.div_ceil(mt) * mt * kc_max];
                // A slab's (output row, input position) pairs.
                let mut pos: Vec<(usize, usize)> = Vec::with_capacity(mc);
                for (kk, r, shift) in &taps {
                    let dims = r.clone().map(|r| r.len());
                    let n = dims[0] * dims[1] * dims[2];
                    for m0 in (0..n).step_by(mc) {
                        let m1 = (m0 + mc).min(n);
                        pos.clear();
                        pos.extend(box_positions(g, r, shift, m0..m1));
                        let tiles = (m1 - m0).div_ceil(mt);
                        for ci0 in (0..cin).step_by(kc_max) {
                            let kc = kc_max.min(cin - ci0);
                            // The slab's input, tile by tile as [channel][position of the tile]
                            // (one stream of broadcasts); rows past the slab repeat its last
                            // position.
                            for (t, dst) in xpack.chunks_exact_mut(mt * kc).take(tiles).enumerate()
                            {
                                for m in 0..mt {
                                    let q = (t * mt + m).min(pos.len() - 1);
                                    let src = pos[q].1 * cin + ci0;
                                    for (c, v) in xt[src..src + kc].iter().enumerate() {
                                        dst[c * mt + m] = *v;
                                    }
                                }
                            }
                            for (bi, cb) in cbs.clone().enumerate() {
                                let wk = &wp[((cb * ks + kk) * cin + ci0) * nrb..];
                                let ab = &mut acc[bi * slab..(bi + 1) * slab];
                                for t in 0..tiles {
                                    let xs: [usize; 8] = std::array::from_fn(|m| t * mt * kc + m);
                                    // Rows past the slab sum into the scratch row.
                                    let rows: [usize; 8] = std::array::from_fn(|m| {
                                        pos.get(t * mt + m).map_or(osz, |p| p.0)
                                    });
                                    // SAFETY: xpack holds `tiles` tiles of kc x mt floats; wk
                                    // holds kc rows of nrb; ab has osz + 1 rows of nrb; the
                                    // path is the caller's, which the CPU runs.
                                    unsafe {
                                        box_tile(
                                            isa,
                                            kc,
                                            xpack.as_ptr(),
                                            &xs,
                                            mt,
                                            wk.as_ptr(),
                                            nrb,
                                            ab.as_mut_ptr(),
                                            &rows,
                                        )
                                    }
                                }
                            }
                        }
                    }
                }
                acc
            })
            .collect();
        yb.par_chunks_mut(osz).enumerate().for_each(|(co, plane)| {
            let (cb, j) = (co / nrb, co % nrb);
            let acc = &blocks[cb / per_task][(cb % per_task) * slab..];
            for (q, v) in plane.iter_mut().enumerate() {
                *v = acc[q * nrb + j];
            }
        });
    }
    y
}

/// The box of outputs over which tap `t` of axis `a` reads inside the input.
fn tap_range(g: &Geometry, a: usize, t: usize) -> Range<usize> {
    // Output x reads input x + t d - p, inside when p <= x + t d < p + i.
    let reach = t * g.d[a];
    let lo = g.p[a].saturating_sub(reach);
    let hi = (g.p[a] + g.i[a]).saturating_sub(reach).min(g.o[a]);
    lo.min(hi)..hi
}

/// The taps of `g` with the box of outputs each is valid over: (flat tap index, the box's
/// ranges along the three axes, the input offset of the tap from an output's base).
fn tap_boxes(g: &Geometry) -> Vec<(usize, [Range<usize>; 3], [usize; 3])> {
    let mut out = Vec::new();
    for a in 0..g.k[0] {
        for b in 0..g.k[1] {
            for c in 0..g.k[2] {
                let r = [tap_range(g, 0, a), tap_range(g, 1, b), tap_range(g, 2, c)];
                if r.iter().all(|r| !r.is_empty()) {
                    let t = [a, b, c];
                    // The input index of output x along axis e is x + t d - p (>= 0 in the box).
                    let shift = std::array::from_fn(|e| t[e] * g.d[e]);
                    out.push(((a * g.k[1] + b) * g.k[2] + c, r, shift));
                }
            }
        }
    }
    out
}

/// (flat output index, flat input index) of the positions `qs` of a tap's box `r` (in its
/// row-major order), the tap reading `shift` past each output along each axis.
fn box_positions<'a>(
    g: &'a Geometry,
    r: &'a [Range<usize>; 3],
    shift: &'a [usize; 3],
    qs: Range<usize>,
) -> impl Iterator<Item = (usize, usize)> + 'a {
    let [d1, d2] = [r[1].len(), r[2].len()];
    let [_, i1, i2] = g.i;
    qs.map(move |q| {
        let o = [
            r[0].start + q / (d1 * d2),
            r[1].start + (q / d2) % d1,
            r[2].start + q % d2,
        ];
        // Inside the input by the box's construction: o + shift >= p.
        let iv: [usize; 3] = std::array::from_fn(|e| o[e] + shift[e] - g.p[e]);
        (
            (o[0] * g.o[1] + o[1]) * g.o[2] + o[2],
            (iv[0] * i1 + iv[1]) * i2 + iv[2],
        )
    })
}

/// Weight gradient over the valid taps: `x` (n, cin, i...), `gy` (n, cout, o...) -> (cout,
/// cin, k...). Requires [`worth`].
///
/// Per tap it is the box tile with the roles turned: the sum runs along the tap's box of
/// outputs, the broadcasts are input channels (the tap's shifted input, gathered in the box's
/// order) and the vectors output channels of the output gradient (gathered in the same order).
pub fn backward_weight(x: &[f32], gy: &[f32], g: &Geometry) -> Vec<f32> {
    let isa = isa();
    let (mt, nv, lanes) = tile_shape(isa);
    let nrb = nv * lanes;
    let taps = tap_boxes(g);
    let (isz, osz, ks, cin, cout) = (g.isize(), g.osize(), g.ksize(), g.cin, g.cout);
    let cblocks = cout.div_ceil(nrb);
    // Per channel block, (tap, input channel + mt scratch rows, nrb output channels).
    let per_tap = cin + mt;
    let mut accs = vec![vec![0f32; ks * per_tap * nrb]; cblocks];
    for (xb, gyb) in x.chunks_exact(cin * isz).zip(gy.chunks_exact(cout * osz)) {
        for (kk, r, shift) in &taps {
            let n = r.iter().map(|r| r.len()).product();
            let pos: Vec<(usize, usize)> = box_positions(g, r, shift, 0..n).collect();
            let len = pos.len();
            // The tap's input at its box, (channel, position).
            let mut xg = vec![0f32; cin * len];
            xg.par_chunks_mut(len).enumerate().for_each(|(ci, dst)| {
                let src = &xb[ci * isz..][..isz];
                for (d, &(_, ip)) in dst.iter_mut().zip(&pos) {
                    *d = src[ip];
                }
            });
            // The output gradient at the box, [channel block][position][nrb], zeros past cout.
            let mut gyt = vec![0f32; cblocks * len * nrb];
            gyt.par_chunks_mut(len * nrb)
                .enumerate()
                .for_each(|(cb, dst)| {
                    for j in 0..nrb.min(cout - cb * nrb) {
                        let src = &gyb[(cb * nrb + j) * osz..][..osz];
                        for (q, &(op, _)) in pos.iter().enumerate() {
                            dst[q * nrb + j] = src[op];
                        }
                    }
                });
            accs.par_iter_mut().enumerate().for_each(|(cb, acc)| {
                let w = &gyt[cb * len * nrb..];
                for ci0 in (0..cin).step_by(mt) {
                    let n = mt.min(cin - ci0);
                    let xs: [usize; 8] = std::array::from_fn(|m| (ci0 + m.min(n - 1)) * len);
                    let rows: [usize; 8] =
                        std::array::from_fn(|m| kk * per_tap + if m < n { ci0 + m } else { cin });
                    // SAFETY: xg holds len floats per channel; w len rows of nrb (the box's
                    // positions of this channel block); acc has ks * per_tap rows of nrb; the
                    // path is the caller's, which the CPU runs.
                    unsafe {
                        box_tile(
                            isa,
                            len,
                            xg.as_ptr(),
                            &xs,
                            1,
                            w.as_ptr(),
                            nrb,
                            acc.as_mut_ptr(),
                            &rows,
                        )
                    }
                }
            });
        }
    }
    let mut gw = vec![0f32; cout * cin * ks];
    gw.par_chunks_mut(cin * ks)
        .enumerate()
        .for_each(|(co, dst)| {
            let (acc, j) = (&accs[co / nrb], co % nrb);
            for ci in 0..cin {
                for kk in 0..ks {
                    dst[ci * ks + kk] = acc[(kk * per_tap + ci) * nrb + j];
                }
            }
        });
    gw
}

/// `acc[rows[m]][..nrb] += sum_c x[xs[m] + c xstep] * w[c * nrb..][..nrb]` for `kc` channels
/// and the positions of the path's tile.
///
/// # Safety
/// `x + xs[m] + c xstep` is readable for every c < kc and m of the tile, `w` has `kc` rows of `nrb`,
/// `acc + rows[m] * nrb` has `nrb` writable floats; the CPU runs `isa`.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
unsafe fn box_tile(
    isa: Isa,
    kc: usize,
    x: *const f32,
    xs: &[usize; 8],
    xstep: usize,
    w: *const f32,
    nrb: usize,
    acc: *mut f32,
    rows: &[usize; 8],
) {
    // SAFETY: the caller's contract.
    unsafe {
        match isa {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => box_tile_avx512(kc, x, xs, xstep, w, nrb, acc, rows),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => box_tile_avx2(kc, x, xs, xstep, w, nrb, acc, rows),
            Isa::Avx512Emulated => {
                tile::<Zmm, { ZMM_TILE.0 }, { ZMM_TILE.1 }>(kc, x, xs, xstep, w, nrb, acc, rows)
            }
            _ => tile::<f32, 1, 1>(kc, x, xs, xstep, w, nrb, acc, rows),
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn box_tile_avx512(
    kc: usize,
    x: *const f32,
    xs: &[usize; 8],
    xstep: usize,
    w: *const f32,
    nrb: usize,
    acc: *mut f32,
    rows: &[usize; 8],
) {
    // SAFETY: the caller's contract.
    unsafe { tile::<__m512, { ZMM_TILE.0 }, { ZMM_TILE.1 }>(kc, x, xs, xstep, w, nrb, acc, rows) }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn box_tile_avx2(
    kc: usize,
    x: *const f32,
    xs: &[usize; 8],
    xstep: usize,
    w: *const f32,
    nrb: usize,
    acc: *mut f32,
    rows: &[usize; 8],
) {
    // SAFETY: the caller's contract.
    unsafe { tile::<__m256, 6, 2>(kc, x, xs, xstep, w, nrb, acc, rows) }
}

/// The register tile: M positions x N vectors of output channels ([`outer_tile`]).
///
/// # Safety
/// As [`box_tile`] for the first M positions, inside a function with `V`'s features.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn tile<V: F32x, const M: usize, const N: usize>(
    kc: usize,
    x: *const f32,
    xs: &[usize; 8],
    xstep: usize,
    w: *const f32,
    nrb: usize,
    acc: *mut f32,
    rows: &[usize; 8],
) {
    // SAFETY: the caller's contract.
    unsafe {
        let xm: [*const f32; M] = std::array::from_fn(|m| x.add(xs[m]));
        let am: [*mut f32; M] = std::array::from_fn(|m| acc.add(rows[m] * nrb));
        outer_tile::<V, M, N>(kc, &xm, xstep, w, nrb, &am)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::im2col;
    use crate::ops::testutil::{close, for_each_isa, geometry, rand};

    /// The box of each tap: the CRP's 15 (and 9) outputs at dilation 2 lose two outputs at
    /// one end for each outer tap; a padding larger than the kernel's reach leaves outputs out.
    #[test]
    fn tap_ranges() {
        let g = geometry(
            1,
            64,
            64,
            [15, 9, 15],
            [3; 3],
            [1; 3],
            [2; 3],
            [2; 3],
            [2; 3],
        );
        let along = |a| (0..3).map(|t| tap_range(&g, a, t)).collect::<Vec<_>>();
        assert_eq!(along(0), vec![2..15, 0..15, 0..13]);
        assert_eq!(along(1), vec![2..9, 0..9, 0..7]);
        let g = geometry(1, 64, 64, [2, 2, 2], [1; 3], [1; 3], [1; 3], [1; 3], [1; 3]);
        assert_eq!(tap_range(&g, 2, 0), 1..3);
        assert_eq!(tap_boxes(&g).len(), 1);
    }

    /// The CRP's ASPP convolutions take this kernel on the vector paths; a large grid (the
    /// 3D UNet's) and few channels stay on the direct one.
    #[test]
    fn chosen_for_the_crp_only() {
        let g = |c, i, d| geometry(1, c, c, i, [3; 3], [1; 3], [d; 3], [d; 3], [d; 3]);
        let cost = crate::ops::direct::cost;
        for_each_isa(|isa| {
            for d in 1..=3 {
                let crp = g(800, [15, 9, 15], d);
                assert_eq!(worth(&crp, cost(&crp)), isa != Isa::Generic, "{isa} d{d}");
            }
            for other in [g(200, [30, 18, 30], 1), g(32, [15, 9, 15], 2)] {
                assert!(!worth(&other, cost(&other)), "{isa} {other:?}");
            }
        });
    }

    /// Against im2col on every vector path: the CRP's shapes at dilations 1-3 (scaled down in
    /// channels), anisotropic kernels, asymmetric and oversized padding, partial tiles, batches,
    /// several passes over the input channels.
    #[test]
    fn matches_im2col() {
        let g = |n, cin, cout, i, k, d, lo, hi| geometry(n, cin, cout, i, k, [1; 3], d, lo, hi);
        let cases = [
            g(1, 64, 70, [7, 5, 7], [3; 3], [2; 3], [2; 3], [2; 3]),
            g(2, 65, 64, [5, 4, 6], [3; 3], [1; 3], [1; 3], [1; 3]),
            g(1, 64, 64, [6, 5, 6], [3; 3], [3; 3], [3; 3], [3; 3]),
            g(
                1,
                64,
                96,
                [4, 5, 3],
                [1, 3, 3],
                [1, 2, 1],
                [0, 3, 1],
                [0, 1, 2],
            ),
            g(1, 300, 64, [3, 3, 3], [3; 3], [1; 3], [2; 3], [2; 3]),
            // More input channels than one pass takes on any path.
            g(1, 1030, 64, [3, 2, 3], [3; 3], [1; 3], [1; 3], [1; 3]),
        ];
        for_each_isa(|isa| {
            if isa == Isa::Generic {
                return;
            }
            for (case, g) in cases.iter().enumerate() {
                let x = rand(g.n * g.cin * g.isize(), 1 + case as u64);
                let w = rand(g.cout * g.cin * g.ksize(), 50 + case as u64);
                let gy = rand(g.n * g.cout * g.osize(), 90 + case as u64);
                close(
                    &forward(&x, &w, g),
                    &im2col::forward(&x, &w, g),
                    &format!("forward {isa}: case {case} {g:?}"),
                );
                close(
                    &backward_weight(&x, &gy, g),
                    &im2col::backward_weight(&x, &gy, g),
                    &format!("weight {isa}: case {case} {g:?}"),
                );
            }
        });
    }
}
