//! Winograd F(4, 3) along the last axis for the stride-1 convolutions whose kernel is 3 wide
//! there: the 3x3x3 convolutions of the 3-D UNet, the CRP and the completion head, and DDR's
//! 1x1x3. A 3x3 (x3) kernel runs along H instead where that needs fewer products (short rows
//! next to their dilation), with H and W swapped in the transforms' strides ([`Oriented`]).
//!
//! Along that axis, 4 outputs of a 3-tap correlation are `A^T [(G w) ⊙ (B^T x)]` of 6 inputs
//! (Lavin & Gray, "Fast Algorithms for Convolutional Neural Networks", 2016): 6 products in
//! place of 12. The rows are cut into tiles of 4 outputs on the dilated grid (one residue class
//! of the dilation at a time), whose 6 inputs are transformed into 6 components. Component ξ
//! of the convolution is then a stride-1 convolution with kernel (k0, k1, 1) of the ξ-th
//! transformed input (tiles as its last axis) with the ξ-th transformed weights, which the
//! direct kernel runs; each output is an `A^T` combination of the 6 component outputs.
//! That is half the multiply-adds of the direct kernel, and no padding columns are computed.
//! A component with 3 taps along H is itself a convolution Winograd applies to, along H: a
//! 3x3 kernel then needs a quarter of the direct kernel's products (F(4x4, 3x3) as two
//! one-dimensional transforms), where the activations outweigh the weights ([`nested`]).
//!
//! The forward runs in slabs of output planes, each with its six transformed inputs and six
//! component outputs, at most [`SLAB_FLOATS`] floats of scratch.

use super::geometry::Geometry;
use super::isa::isa;
use super::{direct, simd};
use rayon::prelude::*;

/// Outputs per tile.
const M: usize = 4;
/// Inputs (and components) per tile.
const ALPHA: usize = M + 2;

/// Input transform `B^T` (interpolation points 0, 1, -1, 2, -2 and infinity).
const BT: [[f32; ALPHA]; ALPHA] = [
    [4.0, 0.0, -5.0, 0.0, 1.0, 0.0],
    [0.0, -4.0, -4.0, 1.0, 1.0, 0.0],
    [0.0, 4.0, -4.0, -1.0, 1.0, 0.0],
    [0.0, -2.0, -1.0, 2.0, 1.0, 0.0],
    [0.0, 2.0, -1.0, -2.0, 1.0, 0.0],
    [0.0, 4.0, 0.0, -5.0, 0.0, 1.0],
];
/// Kernel transform `G`.
const G: [[f32; 3]; ALPHA] = [
    [1.0 / 4.0, 0.0, 0.0],
    [-1.0 / 6.0, -1.0 / 6.0, -1.0 / 6.0],
    [-1.0 / 6.0, 1.0 / 6.0, -1.0 / 6.0],
    [1.0 / 24.0, 1.0 / 12.0, 1.0 / 6.0],
    [1.0 / 24.0, -1.0 / 12.0, 1.0 / 6.0],
    [0.0, 0.0, 1.0],
];
/// Output transform `A^T`.
const AT: [[f32; ALPHA]; M] = [
    [1.0, 1.0, 1.0, 1.0, 1.0, 0.0],
    [0.0, 1.0, -1.0, 2.0, -2.0, 0.0],
    [0.0, 1.0, 1.0, 4.0, 4.0, 0.0],
    [0.0, 1.0, -1.0, 8.0, -8.0, 1.0],
];

/// The tiles of one output row: residue class `r` of the dilation holds the outputs
/// `r, r + d, r + 2 d, ...`, cut into tiles of [`M`].
struct Tiles {
    /// Per residue class: its first tile and its number of outputs.
    classes: Vec<(usize, usize)>,
    /// Tiles per row.
    total: usize,
}

impl Tiles {
    fn new(g: &Geometry) -> Self {
        let d = g.d[2];
        let mut classes = Vec::with_capacity(d);
        let mut total = 0;
        for r in 0..d.min(g.o[2]) {
            let n = (g.o[2] - r).div_ceil(d);
            classes.push((total, n));
            total += n.div_ceil(M);
        }
        Self { classes, total }
    }
}

/// The geometry of one component: the transformed input (already padded along D and H, tiles
/// along the last axis) convolved with a (k0, k1, 1) kernel, for `planes` output planes.
fn inner(g: &Geometry, tiles: usize, planes: usize) -> Geometry {
    let padded = |a: usize, o: usize| o + g.d[a] * (g.k[a] - 1);
    Geometry {
        n: 1,
        i: [padded(0, planes), padded(1, g.o[1]), tiles],
        o: [planes, g.o[1], tiles],
        k: [g.k[0], g.k[1], 1],
        d: [g.d[0], g.d[1], 1],
        p: [0; 3],
        ..*g
    }
}

/// Most floats of scratch (transformed inputs and component outputs) per slab of output planes.
const SLAB_FLOATS: usize = 1 << 25;

/// A convolution seen with its Winograd axis last: W as given, or H, with H and W swapped
/// (`swap`). The activations and gradients keep their own layout (the transforms read and write
/// them through [`Oriented::strides`]); only the small weights are permuted.
#[derive(Clone, Copy, Debug)]
pub struct Oriented {
    /// The geometry with the Winograd axis last.
    g: Geometry,
    /// Whether H and W are swapped.
    swap: bool,
}

impl Oriented {
    /// Strides (row, element), in the given layout, of a plane of `rows` rows of `len` elements
    /// of the oriented geometry.
    fn strides(&self, rows: usize, len: usize) -> (usize, usize) {
        if self.swap {
            (1, rows)
        } else {
            (len, 1)
        }
    }

    /// Weights (cout, cin, k...) in the oriented layout.
    fn weights<'a>(&self, w: &'a [f32]) -> std::borrow::Cow<'a, [f32]> {
        if self.swap {
            swap_last_axes(w, self.g.k[2], self.g.k[1]).into()
        } else {
            w.into()
        }
    }
}

/// `v` as (.., a, b) transposed to (.., b, a).
fn swap_last_axes(v: &[f32], a: usize, b: usize) -> Vec<f32> {
    let mut out = vec![0f32; v.len()];
    for (src, dst) in v.chunks_exact(a * b).zip(out.chunks_exact_mut(a * b)) {
        for i in 0..a {
            for j in 0..b {
                dst[j * a + i] = src[i * b + j];
            }
        }
    }
    out
}

/// The orientation Winograd runs `g` in, if any: a stride-1 convolution the direct kernels
/// apply to (with no negative padding after), 3 taps along the Winograd axis, fewer products
/// than the direct kernel's wide positions (which count the dilated kernel's padding columns
/// of every row) by at least a quarter, and planes of at least 48 tiles (one register tile of
/// the direct kernel). Along H only for kernels 3 wide along both H and W, where it needs fewer
/// products than along W: rows short next to their dilation waste tile slots (a 16-wide row at
/// dilation 3 is 6 tiles, 24 slots for 16 outputs; its 128-long columns are 33 tiles).
///
/// It is also faster where the weights outweigh the activations (measured on this project's
/// machines: the 2-D decoder's 2784 -> 1280, 407 -> 341 ms).
///
/// The CRP's 15x9x15 planes (36 tiles at dilation 1 and 2) would gain too (446 -> 354 ms at
/// 800 channels), but there the reference fixture `unet3d_nyu_f16`'s input gradient, in train
/// mode, moves from 1.5e-3 to 0.38 (tolerance 3e-2) although every convolution matches im2col
/// to 1e-5: only the forward's rounding matters (Winograd on the two backward maps leaves it
/// unchanged), the mark of a ReLU mask flipping at a pre-activation within rounding of zero.
pub fn orient(g: &Geometry) -> Option<Oriented> {
    if !direct::plain(g) || !direct::applicable(g) {
        return None;
    }
    // Products per output plane: the direct kernel's over wide rows, Winograd's components'.
    let direct_cost = g.ksize() * g.o[1] * (g.o[2] + g.d[2] * (g.k[2] - 1));
    let swaps: &[bool] = if g.k[1] == 3 {
        &[false, true]
    } else {
        &[false]
    };
    swaps
        .iter()
        .filter_map(|&swap| {
            let og = if swap { swapped(g) } else { *g };
            let tiles = Tiles::new(&og).total;
            let cost = og.k[0] * og.k[1] * ALPHA * og.o[1] * tiles;
            (og.k[2] == 3
                && direct::applicable(&inner(&og, tiles, og.o[0]))
                && 4 * cost <= 3 * direct_cost
                && og.o[1] * tiles >= 48)
                .then_some((cost, Oriented { g: og, swap }))
        })
        .min_by_key(|&(cost, _)| cost)
        .map(|(_, o)| o)
}

/// `g` with H and W swapped.
fn swapped(g: &Geometry) -> Geometry {
    let sw = |v: [usize; 3]| [v[0], v[2], v[1]];
    Geometry {
        i: sw(g.i),
        o: sw(g.o),
        k: sw(g.k),
        s: sw(g.s),
        d: sw(g.d),
        p: sw(g.p),
        ..*g
    }
}

/// Forward convolution `x` (n, cin, i...) * `w` (cout, cin, k...) -> (n, cout, o...) in the
/// orientation `o` (from [`orient`]), with the components' products in bf16 (f32 sums and
/// transforms) when `bf16` (which the caller has checked the CPU for).
pub fn forward(x: &[f32], w: &[f32], o: &Oriented, bf16: bool) -> Vec<f32> {
    forward_in_slabs(x, w, o, bf16, SLAB_FLOATS)
}

/// The orientation a component runs Winograd in (along H, for a 3x3 kernel): where [`orient`]
/// applies, with at least [`NESTED_MIN_CHANNELS`] channels in and out, and its activations
/// outweighing its weights. Measured on a Zen 3 (AVX2): the NYUv2 completion head's 200 -> 200
/// on 60x36x60 gains a sixth; 64 channels on 128x128x16 lose (the second transforms cost more
/// than the products they save: 1.6x slower at dilation 3); the 2-D decoder's 2784 -> 1280 on
/// 30x40 would stream 36 sets of transformed weights for 100 positions each (1.7x slower).
/// Never with bf16 products: the second transforms amplify their rounding, to 6 % of the
/// output's scale on the test's 128-channel case (one transform stays within 2 %).
fn nested(ig: &Geometry, bf16: bool) -> Option<Oriented> {
    let weights = ig.cout * ig.cin * ig.ksize();
    let activations = ig.cin * ig.isize() + ig.cout * ig.osize();
    orient(ig)
        .filter(|_| !bf16 && ig.cin.min(ig.cout) >= NESTED_MIN_CHANNELS && weights <= activations)
}

/// Fewest channels (in and out) of a component that runs Winograd in turn ([`nested`]).
const NESTED_MIN_CHANNELS: usize = 128;

/// The forward of component geometry `ig` with the component-`xi` weights `G w` of `w` (the
/// oriented weights, 3 taps last): Winograd again in `nest` (from [`nested`]) or the direct
/// kernel. The direct f32 kernel takes the transformed weights as it packs them; the others
/// get them as a buffer.
fn component_forward(
    u: &[f32],
    w: &[f32],
    xi: usize,
    ig: &Geometry,
    nest: Option<&Oriented>,
    bf16: bool,
) -> Vec<f32> {
    let v = |i: usize| G[xi][0] * w[3 * i] + G[xi][1] * w[3 * i + 1] + G[xi][2] * w[3 * i + 2];
    if nest.is_none() && !bf16 {
        return direct::forward_f32_with(u, v, ig);
    }
    let v: Vec<f32> = (0..w.len() / 3).into_par_iter().map(v).collect();
    match nest {
        Some(o) => forward(u, &v, o, bf16),
        None => direct::forward_bf16(u, &v, ig),
    }
}

/// The weight gradient of component geometry `ig`: Winograd again in `nest` (from [`nested`])
/// or direct, with bf16 products when `bf16`.
fn component_backward_weight(
    u: &[f32],
    gy: &[f32],
    ig: &Geometry,
    nest: Option<&Oriented>,
    bf16: bool,
) -> Vec<f32> {
    match nest {
        Some(o) => backward_weight(u, gy, o, bf16),
        None => direct::backward_weight(u, gy, ig, bf16),
    }
}

/// [`forward`] with at most `budget` floats of scratch per slab of output planes.
fn forward_in_slabs(x: &[f32], w: &[f32], o: &Oriented, bf16: bool, budget: usize) -> Vec<f32> {
    let g = &o.g;
    let w = o.weights(w);
    let tiles = Tiles::new(g);
    let (isz, osz) = (g.isize(), g.osize());
    // Slabs of output planes bound the scratch: per plane, six transformed inputs and six
    // component outputs. (The input planes of a slab's halo are transformed twice.)
    let ph = g.o[1] + g.d[1] * (g.k[1] - 1);
    let per_plane = ALPHA * (g.cin * ph + g.cout * g.o[1]) * tiles.total;
    let slab = (budget / per_plane).clamp(1, g.o[0]);
    let mut y = vec![0f32; g.n * g.cout * osz];
    for (xb, yb) in x
        .chunks_exact(g.cin * isz)
        .zip(y.chunks_exact_mut(g.cout * osz))
    {
        for od0 in (0..g.o[0]).step_by(slab) {
            let ig = inner(g, tiles.total, slab.min(g.o[0] - od0));
            let nest = nested(&ig, bf16);
            // All six components in one pass over the input (per slab).
            let mut m: Vec<Vec<f32>> = Vec::with_capacity(ALPHA);
            for (k, u) in transform_input::<ALPHA>(xb, o, &tiles, &ig, od0, 0)
                .into_iter()
                .enumerate()
            {
                m.push(component_forward(&u, &w, k, &ig, nest.as_ref(), bf16));
            }
            transform_output(&m, o, &tiles, od0, ig.o[0], yb);
        }
    }
    y
}

/// Weight gradient of the convolution in the orientation `o` (from [`orient`]): `x`
/// (n, cin, i...), `gy` (n, cout, o...) -> (cout, cin, k...), with the components' products in
/// bf16 (f32 sums and transforms) when `bf16` (which the caller has checked the CPU for).
///
/// As `y = A^T [(G w) ⊙ (B^T x)]` per tile, `dL/dw = G^T sum over tiles [(A gy) ⊙ (B^T x)]`:
/// component ξ is the weight gradient of a (k0, k1, 1) convolution of the transformed input
/// with the transformed output gradient.
pub fn backward_weight(x: &[f32], gy: &[f32], o: &Oriented, bf16: bool) -> Vec<f32> {
    let g = &o.g;
    let tiles = Tiles::new(g);
    let ig = inner(g, tiles.total, g.o[0]);
    let nest = nested(&ig, bf16);
    let (isz, osz) = (g.isize(), g.osize());
    let per_tap = g.cout * g.cin * g.k[0] * g.k[1];
    let mut gv = vec![vec![0f32; per_tap]; ALPHA];
    for (xb, gyb) in x
        .chunks_exact(g.cin * isz)
        .zip(gy.chunks_exact(g.cout * osz))
    {
        // Three components at a time (the six would hold 1.5 inputs and 1.5 outputs).
        for first in [0, 3] {
            let u = transform_input::<3>(xb, o, &tiles, &ig, 0, first);
            let gt = transform_grad::<3>(gyb, o, &tiles, first);
            for (k, (u, gk)) in u.iter().zip(&gt).enumerate() {
                let part = component_backward_weight(u, gk, &ig, nest.as_ref(), bf16);
                for (acc, p) in gv[first + k].iter_mut().zip(&part) {
                    *acc += p;
                }
            }
        }
    }
    // gw[.., c] = sum_ξ G[ξ][c] V_ξ[..]
    let mut gw = vec![0f32; per_tap * 3];
    gw.par_chunks_exact_mut(3).enumerate().for_each(|(j, out)| {
        for (c, v) in out.iter_mut().enumerate() {
            *v = (0..ALPHA).map(|xi| G[xi][c] * gv[xi][j]).sum();
        }
    });
    if o.swap {
        swap_last_axes(&gw, g.k[1], g.k[2])
    } else {
        gw
    }
}

/// Components `first..first + K` of the transformed output gradient of one image, `A gy` per
/// tile, each (cout, o0, o1, tiles); a tile that runs past its class reads zeros there.
fn transform_grad<const K: usize>(
    gy: &[f32],
    o: &Oriented,
    tiles: &Tiles,
    first: usize,
) -> [Vec<f32>; K] {
    let g = &o.g;
    let [o0, o1, o2] = g.o;
    let (sb, se) = o.strides(o1, o2);
    let (t, d) = (tiles.total, g.d[2]);
    let line_len = d * M * tiles.total + d;
    let coef: [[f32; M]; K] = std::array::from_fn(|k| std::array::from_fn(|e| AT[e][first + k]));
    let isa = isa();
    let mut out: [Vec<f32>; K] = std::array::from_fn(|_| vec![0f32; g.cout * o0 * o1 * t]);
    let rows = component_rows(&mut out, g.cout * o0, o1 * t);
    let n = o1 * t;
    rows.into_par_iter()
        .zip(gy.par_chunks(o1 * o2))
        .for_each_init(
            || (vec![0f32; line_len], vec![0f32; M * n]),
            |(line, tin), (mut dst, plane)| {
                for oh in 0..o1 {
                    gather(&mut line[..o2], &plane[oh * sb..], se);
                    tile_inputs::<M>(line, d, tiles, tin, n, oh * t);
                }
                let inp: [&[f32]; M] = std::array::from_fn(|e| &tin[e * n..(e + 1) * n]);
                simd::combine(isa, inp, &coef, &mut dst, n);
            },
        );
    out
}

/// The `rows` rows of `len` floats of every component, grouped by row (for one parallel loop
/// over the rows that writes all components).
fn component_rows<const K: usize>(
    comps: &mut [Vec<f32>; K],
    rows: usize,
    len: usize,
) -> Vec<Vec<&mut [f32]>> {
    let mut out: Vec<Vec<&mut [f32]>> = (0..rows).map(|_| Vec::with_capacity(K)).collect();
    for comp in comps.iter_mut() {
        for (row, chunk) in out.iter_mut().zip(comp.chunks_mut(len)) {
            row.push(chunk);
        }
    }
    out
}

/// Components `first..first + K` of the transformed input of one image for the output planes
/// `od0..od0 + ig.o[0]`, each (cin, padded D planes of the slab, padded H, tiles).
fn transform_input<const K: usize>(
    x: &[f32],
    o: &Oriented,
    tiles: &Tiles,
    ig: &Geometry,
    od0: usize,
    first: usize,
) -> [Vec<f32>; K] {
    let g = &o.g;
    let [pd, ph, t] = ig.i;
    let [i0, i1, i2] = g.i;
    let (sb, se) = o.strides(i1, i2);
    let d = g.d[2];
    // One padded input row, long enough for every tile's 6 inputs (zeros past the input).
    let line_len = d * (M * tiles.total + ALPHA) + d;
    let coef: [[f32; ALPHA]; K] = std::array::from_fn(|k| BT[first + k]);
    let isa = isa();
    let mut u: [Vec<f32>; K] = std::array::from_fn(|_| vec![0f32; g.cin * pd * ph * t]);
    let rows = component_rows(&mut u, g.cin * pd, ph * t);
    let n = ph * t;
    rows.into_par_iter().enumerate().for_each_init(
        || (vec![0f32; line_len], vec![0f32; ALPHA * n]),
        |(line, tin), (cd, mut dst)| {
            let (ci, a) = (cd / pd, od0 + cd % pd);
            let Some(a) = a.checked_sub(g.p[0]).filter(|&a| a < i0) else {
                return;
            };
            for b in 0..ph {
                let Some(bi) = b.checked_sub(g.p[1]).filter(|&b| b < i1) else {
                    // A padding row: its tiles' inputs are zeros.
                    for e in 0..ALPHA {
                        tin[e * n + b * t..][..t].fill(0.0);
                    }
                    continue;
                };
                let src = &x[(ci * i0 + a) * i1 * i2 + bi * sb..];
                gather(&mut line[g.p[2]..g.p[2] + i2], src, se);
                tile_inputs::<ALPHA>(line, d, tiles, tin, n, b * t);
            }
            let inp: [&[f32]; ALPHA] = std::array::from_fn(|e| &tin[e * n..(e + 1) * n]);
            simd::combine(isa, inp, &coef, &mut dst, n);
        },
    );
    u
}

/// `dst[e] = src[e * stride]`.
fn gather(dst: &mut [f32], src: &[f32], stride: usize) {
    if stride == 1 {
        dst.copy_from_slice(&src[..dst.len()]);
    } else {
        for (e, v) in dst.iter_mut().enumerate() {
            *v = src[e * stride];
        }
    }
}

/// The `E` inputs of every tile of one padded (dilated) line, laid out as `E` rows of `n`:
/// `tin[e * n + at + t0 + j] = line[r + d (M j + e)]` for tile `j` of residue class `r` (whose
/// first tile is `t0`). A plane's tiles, gathered row by row, then go through the input or
/// gradient transform in vectors, all at once ([`simd::combine`]): consecutive tiles' inputs
/// are `M d` apart in the line, and the rows hold few tiles.
fn tile_inputs<const E: usize>(
    line: &[f32],
    d: usize,
    tiles: &Tiles,
    tin: &mut [f32],
    n: usize,
    at: usize,
) {
    for (r, &(t0, count)) in tiles.classes.iter().enumerate() {
        for j in 0..count.div_ceil(M) {
            let first = r + d * M * j;
            for e in 0..E {
                tin[e * n + at + t0 + j] = line[first + d * e];
            }
        }
    }
}

/// The output planes `od0..od0 + planes` of `y` (cout, o...) of one image from the component
/// outputs `m[ξ]` (cout, planes, o1, tiles).
fn transform_output(
    m: &[Vec<f32>],
    o: &Oriented,
    tiles: &Tiles,
    od0: usize,
    planes: usize,
    y: &mut [f32],
) {
    let g = &o.g;
    let [o0, o1, o2] = g.o;
    let (sb, se) = o.strides(o1, o2);
    let (t, d) = (tiles.total, g.d[2]);
    let isa = isa();
    // Per output plane: the A^T combinations of all its tiles in vectors, then each tile's M
    // outputs scattered to their (dilated) places in its row.
    y.par_chunks_mut(o1 * o2)
        .enumerate()
        .filter(|(cd, _)| (od0..od0 + planes).contains(&(cd % o0)))
        .for_each_init(
            || vec![0f32; M * o1 * t],
            |buf, (cd, plane)| {
                let slab_plane = (cd / o0) * planes + cd % o0 - od0;
                let n = o1 * t;
                let base = slab_plane * n;
                let inp: [&[f32]; ALPHA] = std::array::from_fn(|xi| &m[xi][base..base + n]);
                let mut chunks = buf.chunks_exact_mut(n);
                let mut rows: [&mut [f32]; M] =
                    std::array::from_fn(|_| chunks.next().unwrap_or_default());
                simd::combine(isa, inp, &AT, &mut rows, n);
                let step = d * se;
                for oh in 0..o1 {
                    for (r, &(t0, count)) in tiles.classes.iter().enumerate() {
                        for j in 0..count.div_ceil(M) {
                            let (at, p) = (oh * t + t0 + j, oh * sb + (r + d * M * j) * se);
                            for (jj, row) in rows.iter().enumerate().take(count - M * j) {
                                plane[p + jj * step] = row[at];
                            }
                        }
                    }
                }
            },
        );
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::isa::Isa;
    use crate::ops::testutil::{bf16_close, close_within, for_each_isa, geometry, rand};
    use crate::ops::{im2col, plan};

    /// Winograd against the tiled im2col kernel: 3x3x3 and 1x1x3 kernels, dilation 1-3 along
    /// the last axis (residue classes with different lengths), row lengths that leave partial
    /// tiles, asymmetric padding, batches; along H where that saves products (cases 1, 5, 6).
    #[test]
    fn winograd_matches_im2col() {
        // Every vector path this CPU runs (the generic path has no direct kernels, so no
        // Winograd either).
        for_each_isa(|isa| {
            if isa == Isa::Generic {
                let g = geometry(
                    1,
                    16,
                    16,
                    [4, 12, 16],
                    [3; 3],
                    [1; 3],
                    [1; 3],
                    [1; 3],
                    [1; 3],
                );
                assert!(orient(&g).is_none());
            } else {
                winograd_cases();
            }
        });
    }

    fn winograd_cases() {
        let g = |n, cin, cout, i, k, d, lo, hi| geometry(n, cin, cout, i, k, [1; 3], d, lo, hi);
        let cases = [
            g(1, 16, 16, [4, 12, 16], [3; 3], [1; 3], [1; 3], [1; 3]),
            g(
                2,
                7,
                20,
                [3, 16, 15],
                [3; 3],
                [2, 1, 3],
                [2, 1, 3],
                [2, 1, 3],
            ),
            g(
                1,
                40,
                24,
                [3, 8, 29],
                [1, 1, 3],
                [1, 1, 2],
                [0, 0, 2],
                [0, 0, 2],
            ),
            g(
                1,
                12,
                17,
                [5, 12, 13],
                [3, 1, 3],
                [1; 3],
                [1, 0, 2],
                [1, 0, 0],
            ),
            g(
                1,
                9,
                32,
                [2, 4, 60],
                [3; 3],
                [1, 1, 3],
                [1, 1, 3],
                [1, 1, 3],
            ),
            g(
                1,
                8,
                16,
                [2, 40, 16],
                [3; 3],
                [1, 3, 3],
                [1, 3, 3],
                [1, 3, 3],
            ),
            g(
                2,
                9,
                16,
                [3, 30, 9],
                [3; 3],
                [1, 2, 3],
                [1, 2, 1],
                [1, 1, 3],
            ),
            g(
                1,
                128,
                128,
                [1, 40, 40],
                [1, 3, 3],
                [1; 3],
                [0, 1, 1],
                [0, 1, 1],
            ),
            g(
                1,
                128,
                128,
                [3, 20, 30],
                [3; 3],
                [1, 2, 1],
                [1, 2, 1],
                [1, 2, 1],
            ),
            g(
                1,
                256,
                256,
                [1, 16, 48],
                [1, 3, 3],
                [1; 3],
                [0, 1, 1],
                [0, 1, 1],
            ),
        ];
        // Weights larger than the activations (the CRP's small planes), and planes too short
        // for the register tile, stay on the direct kernel.
        assert!(orient(&g(1, 64, 64, [3, 5, 16], [3; 3], [1; 3], [1; 3], [1; 3])).is_none());
        assert!(orient(&g(1, 16, 16, [4, 5, 16], [3; 3], [1; 3], [1; 3], [1; 3])).is_none());
        let along_h = [
            false, true, false, false, false, true, true, false, false, false,
        ];
        // Whose components run Winograd along H in turn: 3 taps there, long enough planes,
        // more activations than weights.
        let nests = [
            false, false, false, false, false, false, false, true, true, false,
        ];
        // (The last: the weights outweigh the activations.)
        let last = cases[cases.len() - 1];
        let t = Tiles::new(&last).total;
        assert!(
            orient(&inner(&last, t, 1)).is_some() && nested(&inner(&last, t, 1), false).is_none()
        );
        for (case, g) in cases.iter().enumerate() {
            let g = *g;
            // Along H where W's rows are short next to their dilation.
            let swap = orient(&g).map(|o| o.swap);
            assert_eq!(swap, Some(along_h[case]), "case {case} {g:?}");
            let o = orient(&g).expect("applicable");
            let x = rand(g.n * g.cin * g.isize(), 1 + case as u64);
            let w = rand(g.cout * g.cin * g.ksize(), 100 + case as u64);
            let gy = rand(g.n * g.cout * g.osize(), 200 + case as u64);
            // Whether the components run Winograd along H in turn (else the direct kernel).
            let ig = inner(&o.g, Tiles::new(&o.g).total, o.g.o[0]);
            assert_eq!(
                nested(&ig, false).is_some(),
                nests[case],
                "case {case}: nested"
            );
            // Two transforms (F(4x4, 3x3)) round more than one: 1.4e-5 of the scale measured
            // on the adjoint of case 8, 1e-6 for the direct kernel.
            let tol = if nests[case] { 3e-5 } else { 1e-5 };
            let close = |a: &[f32], b: &[f32], what: &str| close_within(a, b, tol, what);
            if crate::ops::isa::bf16_available() {
                // bf16 products in the components: within bf16 rounding of f32.
                let what = format!("case {case}");
                bf16_close(
                    &forward(&x, &w, &o, true),
                    &forward(&x, &w, &o, false),
                    &what,
                );
                bf16_close(
                    &backward_weight(&x, &gy, &o, true),
                    &backward_weight(&x, &gy, &o, false),
                    &format!("weight {what}"),
                );
            }
            close(
                &forward(&x, &w, &o, false),
                &im2col::forward(&x, &w, &g),
                &format!("forward case {case} {g:?}"),
            );
            // Slabs of one output plane and of a few (halo planes transformed twice).
            for budget in [
                1,
                2 * (3 * g.cin * (g.o[1] + 2 * g.d[1]) + 6 * g.cout * g.o[1]) * 64,
            ] {
                close(
                    &forward_in_slabs(&x, &w, &o, false, budget),
                    &im2col::forward(&x, &w, &g),
                    &format!("forward in slabs ({budget}) case {case} {g:?}"),
                );
            }
            close(
                &backward_weight(&x, &gy, &o, false),
                &im2col::backward_weight(&x, &gy, &g),
                &format!("weight case {case} {g:?}"),
            );
            // The adjoint in the input: Winograd on the flipped kernel.
            let Some(t) = direct::adjoint(&g) else {
                continue; // the adjoint has fewer than 8 output channels (im2col)
            };
            if orient(&t).is_none() {
                continue; // its planes are too short
            }
            close(
                &plan::forward(&gy, &direct::flipped(&w, &g), &t, false),
                &im2col::backward_data(&gy, &w, &g),
                &format!("data case {case} {g:?}"),
            );
        }
    }

    /// The transforms compute a 3-tap correlation exactly (up to rounding) on one tile.
    #[test]
    fn transforms_are_a_correlation() {
        let x = [0.3f32, -1.2, 2.5, 0.7, -0.4, 1.9];
        let w = [0.5f32, -0.25, 1.5];
        let u: [f32; ALPHA] = std::array::from_fn(|a| (0..ALPHA).map(|e| BT[a][e] * x[e]).sum());
        let v: [f32; ALPHA] = std::array::from_fn(|a| (0..3).map(|c| G[a][c] * w[c]).sum());
        for (j, at) in AT.iter().enumerate() {
            let y: f32 = (0..ALPHA).map(|a| at[a] * u[a] * v[a]).sum();
            let want: f32 = (0..3).map(|c| w[c] * x[j + c]).sum();
            assert!((y - want).abs() < 1e-5, "output {j}: {y} vs {want}");
        }
    }
}
