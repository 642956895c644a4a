//! Direct (implicit-GEMM) AVX-512 convolution kernels, the bulk of MonoScene's work (every 3-D
//! convolution of the decoder and the completion head, the 2-D decoder, the pointwise
//! convolutions of the backbone, the strided convolutions of DDR's downsampling and of the
//! transposed convolutions' backward).
//!
//! For a stride-1 convolution every kernel tap reads the input shifted by a constant. Once the
//! input is padded into a buffer whose rows are `o + d (k - 1)` wide, that shift is one offset for
//! all output positions of a plane, provided positions are numbered along the padded rows
//! ("wide" positions; the last `d (k - 1)` of each row are not outputs and are dropped). The
//! convolution is then a GEMM whose right-hand rows are plain shifted slices of the padded input:
//! no im2col. A strided convolution becomes one too once its input is split into the residue
//! classes of the stride ([`Wide`]).
//! - forward: an 8 (output channels) x 48 (positions) register tile (6 x 16 on AVX2), over
//!   panels of 256 rows x 48 positions gathered from those slices into one contiguous block
//!   for all channel blocks (read in place, every row is a line of another plane and page);
//! - adjoint in the input (stride 1): the stride-1 convolution of the output gradient with the
//!   flipped, transposed kernel, through the same forward kernel;
//! - weight gradient: the output gradient transposed to (position, channel) as the vectors and
//!   the shifted input as the broadcasts, an 8 (taps) x 48 (output channels) register tile
//!   summed along the wide positions.
//!
//! Kernels 3 wide along the last axis go through `winograd.rs` (f32, stride 1), which runs
//! these kernels on its components.

use super::geometry::Geometry;
use super::isa::{isa, Isa};
use super::simd::{outer_tile, prefetch_l2, F32x, PairDot, Zmm};
use rayon::prelude::*;
#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::{__m256, __m512};

/// Output channels per register tile of the forward kernel on AVX-512 (and of its weight
/// packing; see [`pack_width`]).
const MR: usize = 8;
/// 16-float vectors per register tile row of the forward kernel.
const NV: usize = 3;
/// Positions per register tile of the forward kernel.
const NR: usize = NV * 16;
/// Taps per tile of the weight-gradient kernel on AVX-512 (its output channels are NR, as NV
/// vectors); on AVX2 [`WT_AVX2`].
const WT: usize = 8;
/// Taps per tile of the weight-gradient kernel on AVX2 (6 x 2 vectors: 12 ymm sums).
const WT_AVX2: usize = 6;
/// Wide positions per block of the weight gradient (its transposed output gradient, WQ x 48
/// floats, stays in L1 across the taps).
const WQ: usize = 128;
/// Floats after the padded input, so that full vectors may read past the last one.
const SLACK: usize = 64;
/// Fewest output channels and GEMM rows for the direct kernels: below, a convolution is bound
/// by memory traffic and the padded copy is not worth it.
const MIN_COUT: usize = 8;
const MIN_ROWS: usize = 32;
/// Target size (floats) of the output tile and of the weight panel of the forward kernel.
const PANEL: usize = 1 << 16;
/// Most register tiles (of NR positions) per work item of the forward kernel.
const NC_BLOCKS: usize = 21;
/// Most rows of the implicit GEMM per pass of the forward kernel (the rows of one packed panel).
const KC: usize = 256;

/// Whether the direct kernels run this geometry on this CPU: one group, at least [`MIN_COUT`]
/// output channels and [`MIN_ROWS`] GEMM rows, and AVX-512. Any stride: a strided convolution
/// reads its input split into residue classes (see [`Wide`]); but one whose weights outweigh
/// its activations (the CRP's context convolution: 800 -> 1600 channels onto 7x4x7) re-reads
/// its weights for every few output positions here, and runs faster through im2col + GEMM.
/// The choice is made per sample, never by the batch's size: each sample's sums are then those
/// of a batch of one (a data-parallel rank's).
pub fn applicable(g: &Geometry) -> bool {
    let weights = g.cout * g.cin * g.ksize();
    let activations = g.cin * g.isize() + g.cout * g.osize();
    g.groups == 1
        && g.cout >= MIN_COUT
        && g.cin * g.ksize() >= MIN_ROWS
        && g.s.iter().all(|&s| s > 0)
        && (g.s == [1; 3] || weights <= activations)
        && isa() != Isa::Generic
}

/// Whether `g` has stride 1 and no negative padding after: its padded input holds the whole
/// input at offset `p` (the layout of the bf16 and Winograd kernels).
pub(super) fn plain(g: &Geometry) -> bool {
    g.s == [1; 3] && (0..3).all(|a| g.o[a] + g.d[a] * (g.k[a] - 1) >= g.i[a] + g.p[a])
}

/// The geometry of the adjoint in the input of `g` as a stride-1 forward convolution (of the
/// output gradient with the flipped, transposed kernel), when `g` has stride 1 and the adjoint
/// is [`applicable`].
pub fn adjoint(g: &Geometry) -> Option<Geometry> {
    if g.s != [1; 3] {
        return None;
    }
    let mut p = [0; 3];
    for (a, pa) in p.iter_mut().enumerate() {
        *pa = (g.d[a] * (g.k[a] - 1)).checked_sub(g.p[a])?;
    }
    let t = Geometry {
        cin: g.cout,
        cout: g.cin,
        i: g.o,
        o: g.i,
        p,
        ..*g
    };
    applicable(&t).then_some(t)
}

/// The layout of the padded input and the wide positions.
///
/// Along each axis, the input index of output `o` and tap `k` is `s o + k d - p`, which is
/// `s (o + q) + r` with residue `r = (k d - p) mod s` and shift `q = floor((k d - p) / s)`. The
/// input is stored per channel as `s0 s1 s2` residue classes, each a zero-padded sub-grid of
/// extent `o + q_max - q_min` per axis whose index `u` holds input `s (u + q_min) + r`. A tap is
/// then one offset (its class and its shifts) for all output positions, at any stride. With
/// stride 1 there is one class: the input padded by `p` before and to `o + d (k - 1)`.
#[derive(Clone, Copy)]
struct Wide {
    /// Stride per axis.
    s: [usize; 3],
    /// Lowest shift of the taps per axis (that of tap 0, `floor(-p / s)`).
    qmin: [isize; 3],
    /// Sub-grid extents.
    ext: [usize; 3],
    row: usize,
    plane: usize,
    /// Floats per residue class of one channel.
    class: usize,
    chan: usize,
    /// Wide positions of one output plane: `(o1 - 1) * row + o2`.
    q: usize,
}

impl Wide {
    fn new(g: &Geometry) -> Self {
        let shift = |a: usize, k: usize| {
            (k as isize * g.d[a] as isize - g.p[a] as isize).div_euclid(g.s[a] as isize)
        };
        let qmin = std::array::from_fn(|a| shift(a, 0));
        let ext: [usize; 3] =
            std::array::from_fn(|a| g.o[a] + (shift(a, g.k[a] - 1) - qmin[a]) as usize);
        let row = ext[2];
        let plane = ext[1] * row;
        let class = ext[0] * plane;
        Self {
            s: g.s,
            qmin,
            ext,
            row,
            plane,
            class,
            chan: class * g.s.iter().product::<usize>(),
            q: (g.o[1] - 1) * row + g.o[2],
        }
    }

    /// Residue class and sub-grid index offset of tap `k` along axis `a`.
    fn tap(&self, g: &Geometry, a: usize, k: usize) -> (usize, usize) {
        let t = k as isize * g.d[a] as isize - g.p[a] as isize;
        let s = g.s[a] as isize;
        (
            t.rem_euclid(s) as usize,
            (t.div_euclid(s) - self.qmin[a]) as usize,
        )
    }

    /// The input index that sub-grid index `u` of residue class `r` holds along axis `a`
    /// (for `u` in [`Wide::filled`]).
    fn source(&self, a: usize, u: usize, r: usize) -> usize {
        (self.s[a] as isize * (u as isize + self.qmin[a]) + r as isize) as usize
    }

    /// The sub-grid indices of residue class `r` along axis `a` that hold input (the rest is
    /// padding).
    fn filled(&self, g: &Geometry, a: usize, r: usize) -> std::ops::Range<usize> {
        let ext = self.ext[a];
        // qmin <= 0: index u holds input s (u + qmin) + r, which is >= 0 from u = -qmin on and
        // below i while u + qmin < ceil((i - r) / s).
        let lo = ((-self.qmin[a]) as usize).min(ext);
        let hi = match g.i[a].checked_sub(r) {
            Some(n) => (n.div_ceil(g.s[a]) as isize - self.qmin[a]).clamp(0, ext as isize) as usize,
            None => 0,
        };
        lo..hi.max(lo)
    }
}

/// A raw pointer that tasks writing disjoint parts of one buffer share.
#[derive(Clone, Copy)]
struct Shared(*mut f32);
// SAFETY: every task writes a disjoint set of elements (documented at each use).
unsafe impl Send for Shared {}
unsafe impl Sync for Shared {}

impl Shared {
    /// The pointer (a method, so that closures capture the whole `Shared`).
    fn get(&self) -> *mut f32 {
        self.0
    }
}

/// The output (n, cout, o...) of a convolution of `x` (n, cin, i...), image by image:
/// `fill(image's input, image's output)` writes the image's output through the pointer, which
/// points at memory that is not initialised.
///
/// # Safety
/// `fill` must write every element of the image's output (cout * osize floats).
unsafe fn per_image(x: &[f32], g: &Geometry, mut fill: impl FnMut(&[f32], Shared)) -> Vec<f32> {
    assert_eq!(x.len(), g.n * g.cin * g.isize(), "the input of {g:?}");
    let per = g.cout * g.osize();
    let mut y = Vec::with_capacity(g.n * per);
    let base = Shared(y.as_mut_ptr());
    for (b, xb) in x.chunks_exact(g.cin * g.isize()).enumerate() {
        fill(xb, Shared(base.get().wrapping_add(b * per)));
    }
    // SAFETY: the caller's `fill` has written each image's output.
    unsafe { y.set_len(g.n * per) };
    y
}

/// One image `x` (cin, i...) as the padded residue classes of [`Wide`], plus [`SLACK`] zeros.
fn pad_input(x: &[f32], g: &Geometry, w: &Wide) -> Vec<f32> {
    let mut xp = vec![0f32; g.cin * w.chan + SLACK];
    let [_, i1, i2] = g.i;
    xp[..g.cin * w.chan]
        .par_chunks_mut(w.chan)
        .zip(x.par_chunks(g.isize()))
        .for_each(|(dst, src)| {
            for (cls, dc) in dst.chunks_exact_mut(w.class).enumerate() {
                let r = [
                    cls / (g.s[1] * g.s[2]),
                    (cls / g.s[2]) % g.s[1],
                    cls % g.s[2],
                ];
                let cols = w.filled(g, 2, r[2]);
                for u0 in w.filled(g, 0, r[0]) {
                    let a = w.source(0, u0, r[0]);
                    for u1 in w.filled(g, 1, r[1]) {
                        let b = w.source(1, u1, r[1]);
                        let srow = &src[(a * i1 + b) * i2..][..i2];
                        let drow = &mut dc[u0 * w.plane + u1 * w.row..][..w.row];
                        let c0 = w.source(2, cols.start, r[2]);
                        if g.s[2] == 1 {
                            drow[cols.clone()].copy_from_slice(&srow[c0..c0 + cols.len()]);
                        } else {
                            // Every s-th input (the source index is linear in the column).
                            let src = srow[c0..].iter().step_by(g.s[2]);
                            for (d, v) in drow[cols.clone()].iter_mut().zip(src) {
                                *d = *v;
                            }
                        }
                    }
                }
            }
        });
    xp
}

/// Offset in the padded input of every row of the implicit GEMM (input channel, tap).
fn offsets(g: &Geometry, w: &Wide) -> Vec<usize> {
    let ks = g.ksize();
    (0..g.cin * ks)
        .map(|r| {
            let (ci, kk) = (r / ks, r % ks);
            let (a, b, c) = (kk / (g.k[1] * g.k[2]), (kk / g.k[2]) % g.k[1], kk % g.k[2]);
            let (r0, q0) = w.tap(g, 0, a);
            let (r1, q1) = w.tap(g, 1, b);
            let (r2, q2) = w.tap(g, 2, c);
            let cls = (r0 * g.s[1] + r1) * g.s[2] + r2;
            ci * w.chan + cls * w.class + q0 * w.plane + q1 * w.row + q2
        })
        .collect()
}

/// Copies output row segments of one plane between a wide buffer (positions `q0..q0 + len`)
/// and a compact plane (o1, o2): `f(wide index, compact index, count)`.
fn for_each_segment(
    g: &Geometry,
    w: &Wide,
    q0: usize,
    len: usize,
    mut f: impl FnMut(usize, usize, usize),
) {
    let end = q0 + len;
    for oh in q0 / w.row..g.o[1] {
        let rs = oh * w.row;
        if rs >= end {
            break;
        }
        let lo = q0.saturating_sub(rs);
        let hi = g.o[2].min(end - rs);
        if lo < hi {
            f(rs + lo - q0, oh * g.o[2] + lo, hi - lo);
        }
    }
}

/// Products per (input, output channel) pair of [`forward_f32`]: every tap at every wide
/// position of its register tiles.
pub(super) fn cost(g: &Geometry) -> usize {
    g.o[0] * Wide::new(g).q.div_ceil(NR) * NR * g.ksize()
}

/// The shape of the forward kernel's work for one geometry.
struct Plan {
    wd: Wide,
    /// Output channels per packed weight block and register tile.
    mr: usize,
    /// Output channels rounded up to mr.
    cpad: usize,
    /// Wide positions per work item (a multiple of NR).
    nc: usize,
    /// Output channels per work item (a multiple of mr).
    gsize: usize,
    groups: usize,
    chunks: usize,
}

impl Plan {
    fn new(g: &Geometry, mr: usize) -> Self {
        let wd = Wide::new(g);
        let cpad = g.cout.div_ceil(mr) * mr;
        // Work items: (channel group, output plane, chunk of wide positions). The output tile
        // of an item (gsize x nc floats) stays near PANEL; chunks are long so that each weight
        // panel is reused across many positions.
        let nc = wd.q.div_ceil(NR).min(NC_BLOCKS) * NR;
        let per_group = ((PANEL / nc) / mr).max(1);
        // Enough work items to keep every thread busy to the end (a few output planes and
        // many channels, as in the 2-D decoder, would otherwise leave one idle for a while).
        let items = g.o[0] * wd.q.div_ceil(nc);
        let wanted = (4 * rayon::current_num_threads()).div_ceil(items);
        let groups = (cpad / mr).div_ceil(per_group).max(wanted).min(cpad / mr);
        let gsize = (cpad / mr).div_ceil(groups) * mr;
        Self {
            mr,
            wd,
            cpad,
            nc,
            gsize,
            groups: cpad.div_ceil(gsize),
            chunks: wd.q.div_ceil(nc),
        }
    }

    /// Runs every work item of one image: `pack(len, k0, kn, pos, panel)` may copy GEMM rows
    /// `k0..k0 + kn` of `len <= NR` wide positions from `pos` (relative to the image's padded
    /// input) into `panel` (`panel` floats per task), once for all channel blocks; then
    /// `tile(len, k0, kn, cb, pos, panel, c)` accumulates the register tile of channel block
    /// `cb` (global) over those rows and positions into the tile at `c` (row stride nc;
    /// overwrite when k0 == 0); then the tiles are copied into the image's output at `out`
    /// (cout, o...), every element of which is written (it need not be initialised).
    #[allow(clippy::too_many_arguments)]
    fn run(
        &self,
        g: &Geometry,
        rows: usize,
        kc: usize,
        out: Shared,
        panel: usize,
        pack: impl Fn(usize, usize, usize, usize, &mut [f32]) + Sync,
        tile: impl Fn(usize, usize, usize, usize, usize, &[f32], *mut f32) + Sync,
    ) {
        let (wd, nc, gsize) = (self.wd, self.nc, self.gsize);
        let psz = g.o[1] * g.o[2];
        let osz = g.o[0] * psz;
        let per_group = g.o[0] * self.chunks;
        (0..self.groups * per_group).into_par_iter().for_each_init(
            || (vec![0f32; gsize * nc], vec![0f32; panel]),
            |(ct, pk), item| {
                let (grp, od, c) = (
                    item / per_group,
                    (item / self.chunks) % g.o[0],
                    item % self.chunks,
                );
                let c0 = grp * gsize;
                let cn = gsize.min(self.cpad - c0);
                let q0 = c * nc;
                let qn = nc.min(wd.q - q0);
                for k0 in (0..rows).step_by(kc) {
                    let kn = kc.min(rows - k0);
                    for jb in 0..qn.div_ceil(NR) {
                        let len = (qn - jb * NR).min(NR);
                        let pos = od * wd.plane + q0 + jb * NR;
                        pack(len, k0, kn, pos, pk);
                        for cb in 0..cn / self.mr {
                            let c = ct[cb * self.mr * nc + jb * NR..].as_mut_ptr();
                            tile(len, k0, kn, c0 / self.mr + cb, pos, pk, c);
                        }
                    }
                }
                for co in c0..(c0 + cn).min(g.cout) {
                    let src = &ct[(co - c0) * nc..(co - c0) * nc + qn];
                    for_each_segment(g, &wd, q0, qn, |s, d, n| {
                        // SAFETY: items own distinct (channel, plane, position range) parts of
                        // the output, which has cout * osz floats.
                        unsafe {
                            let dst = out.get().add(co * osz + od * psz + d);
                            std::ptr::copy_nonoverlapping(src.as_ptr().add(s), dst, n);
                        }
                    });
                }
            },
        );
    }
}

/// [`forward`] in f32 with this kernel. Requires [`applicable`].
pub(super) fn forward_f32(x: &[f32], w: &[f32], g: &Geometry) -> Vec<f32> {
    forward_f32_with(x, |i| w[i], g)
}

/// [`forward_f32`] with weight `i` (of the layout (cout, cin, k...)) given by `w(i)`, which
/// is called once per weight as they are packed (a Winograd component's transformed weights
/// then need no buffer of their own).
pub(super) fn forward_f32_with(
    x: &[f32],
    w: impl Fn(usize) -> f32 + Sync,
    g: &Geometry,
) -> Vec<f32> {
    let isa = isa();
    let mr = pack_width(isa);
    let plan = Plan::new(g, mr);
    let kdim = g.cin * g.ksize();
    // Weights packed as [channel block][row][mr], zero rows past cout.
    // (In parallel: the 2-D decoder's Winograd components pack 10.7 M weights each.)
    let mut a = vec![0f32; plan.cpad * kdim];
    a.par_chunks_exact_mut(kdim * mr)
        .enumerate()
        .for_each(|(cb, block)| {
            for m in 0..mr.min(g.cout.saturating_sub(cb * mr)) {
                let co = cb * mr + m;
                for r in 0..kdim {
                    block[r * mr + m] = w(co * kdim + r);
                }
            }
        });
    let offs = offsets(g, &plan.wd);
    // An input that needs no padding (a pointwise convolution, a Winograd component) is read as
    // it is: the last wide position plus the last offset is its last float, and the kernel masks
    // its loads at the end of each block.
    let in_place = g.s == [1; 3] && g.p == [0; 3] && plan.wd.ext == g.i;
    let fill = |xb: &[f32], yb: Shared| {
        let padded;
        let xp: &[f32] = if in_place {
            xb
        } else {
            padded = pad_input(xb, g, &plan.wd);
            &padded
        };
        // The rows of each panel are gathered once into a contiguous block (NR floats a row,
        // zeros past `len`), which every channel block then streams: read in place, each row
        // is a line of a different plane (and page) of the input. The next panel's rows are
        // prefetched meanwhile: each is a stream of its own, too many for the hardware
        // prefetcher to follow.
        let pack = |len: usize, k0: usize, kn: usize, pos: usize, pk: &mut [f32]| {
            for (k, row) in pk.chunks_exact_mut(NR).take(kn).enumerate() {
                let src = &xp[offs[k0 + k] + pos..];
                row[..len].copy_from_slice(&src[..len]);
                row[len..].fill(0.0);
                let next = src.as_ptr().wrapping_add(NR);
                for j in (0..NR + 16).step_by(16) {
                    prefetch_l2(next.wrapping_add(j));
                }
            }
        };
        let kc = KC.min(kdim);
        plan.run(
            g,
            kdim,
            kc,
            yb,
            kc * NR,
            pack,
            |len, k0, kn, cb, _, pk, c| {
                // SAFETY: the packed weights hold kdim * mr floats per block; the panel holds kn
                // rows of NR floats; the tile has mr rows of nc >= len floats from `c`; `isa` is
                // this thread's path, which the CPU runs.
                unsafe {
                    gemm_tile(
                        isa,
                        len,
                        kn,
                        a.as_ptr().add((cb * kdim + k0) * mr),
                        pk.as_ptr(),
                        NR,
                        c,
                        plan.nc,
                        k0 == 0,
                    )
                }
            },
        );
    };
    // SAFETY: `Plan::run` writes every element of the image's output.
    unsafe { per_image(x, g, fill) }
}

/// bf16 bits of `v`, rounded to nearest even (NaN stays NaN).
fn to_bf16(v: f32) -> u16 {
    let b = v.to_bits();
    if v.is_nan() {
        return ((b >> 16) | 0x40) as u16;
    }
    ((b + 0x7fff + ((b >> 16) & 1)) >> 16) as u16
}

/// [`forward`] with bf16 products with this kernel. Requires [`applicable`], [`plain`] and
/// AVX512-BF16.
pub(super) fn forward_bf16(x: &[f32], w: &[f32], g: &Geometry) -> Vec<f32> {
    let isa = isa();
    let plan = Plan::new(g, MR);
    let wd = plan.wd;
    let ks = g.ksize();
    let pairs = g.cin.div_ceil(2);
    let rows = pairs * ks;
    let isz = g.isize();
    // GEMM rows are (channel pair, tap); weights packed as [channel block][row][MR] pairs.
    let mut a = vec![0u32; plan.cpad * rows];
    let wv = |co: usize, ci: usize, kk: usize| {
        if ci < g.cin {
            to_bf16(w[(co * g.cin + ci) * ks + kk]) as u32
        } else {
            0
        }
    };
    for co in 0..g.cout {
        let (cb, m) = (co / MR, co % MR);
        for cp in 0..pairs {
            for kk in 0..ks {
                let v = wv(co, 2 * cp, kk) | (wv(co, 2 * cp + 1, kk) << 16);
                a[(cb * rows + cp * ks + kk) * MR + m] = v;
            }
        }
    }
    // Offsets in u16 of each row into the pair-interleaved padded input.
    let taps = offsets(&Geometry { cin: 1, ..*g }, &wd);
    let offs: Vec<usize> = (0..rows)
        .map(|r| 2 * ((r / ks) * wd.chan + taps[r % ks]))
        .collect();
    let fill = |xb: &[f32], yb: Shared| {
        // The padded input as (pair, padded position, 2) bf16, plus slack.
        let mut x2 = vec![0u16; 2 * (pairs * wd.chan + SLACK)];
        let [i0, i1, i2] = g.i;
        x2[..2 * pairs * wd.chan]
            .par_chunks_mut(2 * wd.chan)
            .enumerate()
            .for_each(|(cp, dst)| {
                let c0 = &xb[2 * cp * isz..(2 * cp + 1) * isz];
                let c1 = (2 * cp + 1 < g.cin).then(|| &xb[(2 * cp + 1) * isz..][..isz]);
                for a in 0..i0 {
                    for b in 0..i1 {
                        let d = (a + g.p[0]) * wd.plane + (b + g.p[1]) * wd.row + g.p[2];
                        let s = (a * i1 + b) * i2;
                        interleave_bf16(
                            &c0[s..s + i2],
                            c1.map(|c| &c[s..s + i2]),
                            &mut dst[2 * d..2 * (d + i2)],
                        );
                    }
                }
            });
        plan.run(
            g,
            rows,
            (KC / 2).min(rows),
            yb,
            0,
            |_, _, _, _, _| {},
            |len, k0, kn, cb, pos, _, c| {
                let nv = len.div_ceil(16);
                // SAFETY: as in `forward_f32`, in pairs: the packed weights hold rows * MR pairs per
                // block; offsets plus 2 * (a wide position below q + NR) stay inside x2's slack.
                unsafe {
                    gemm_tile_bf16(
                        isa,
                        nv,
                        kn,
                        a.as_ptr().add((cb * rows + k0) * MR),
                        offs.as_ptr().add(k0),
                        x2.as_ptr().add(2 * pos),
                        c,
                        plan.nc,
                        k0 == 0,
                    )
                }
            },
        );
    };
    // SAFETY: `Plan::run` writes every element of the image's output.
    unsafe { per_image(x, g, fill) }
}

/// `dst[2 i] = bf16(r0[i])`, `dst[2 i + 1] = bf16(r1[i])` (0 without `r1`).
fn interleave_bf16(r0: &[f32], r1: Option<&[f32]>, dst: &mut [u16]) {
    let mut done = 0;
    #[cfg(target_arch = "x86_64")]
    if isa() == Isa::Avx512 && super::isa::bf16_available() {
        // SAFETY: AVX512-BF16 is present; the function reads and writes within the slices.
        done = unsafe { interleave_bf16_avx512(r0, r1, dst) };
    }
    for i in done..r0.len() {
        dst[2 * i] = to_bf16(r0[i]);
        dst[2 * i + 1] = r1.map_or(0, |r| to_bf16(r[i]));
    }
}

/// The vector part of [`interleave_bf16`]: whole groups of 16; returns how many it did.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
unsafe fn interleave_bf16_avx512(r0: &[f32], r1: Option<&[f32]>, dst: &mut [u16]) -> usize {
    use std::arch::x86_64::*;
    let n = r0.len() / 16 * 16;
    assert!(dst.len() >= 2 * n && r1.is_none_or(|r| r.len() >= n));
    // Lane 2i takes element i of the first half, lane 2i + 1 element i of the second half.
    let idx: [u16; 32] = std::array::from_fn(|l| ((l % 2) * 16 + l / 2) as u16);
    // SAFETY: the index array is 64 bytes; the loop stays within n (checked above).
    unsafe {
        let idx = _mm512_loadu_si512(idx.as_ptr().cast());
        for i in (0..n).step_by(16) {
            let a = _mm512_loadu_ps(r0.as_ptr().add(i));
            let b = match r1 {
                Some(r) => _mm512_loadu_ps(r.as_ptr().add(i)),
                None => _mm512_setzero_ps(),
            };
            // cvtne2ps: the second operand fills the low 16 lanes, the first the high 16.
            let both: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(b, a));
            let v = _mm512_permutexvar_epi16(idx, both);
            _mm512_storeu_si512(dst.as_mut_ptr().add(2 * i).cast(), v);
        }
    }
    n
}

/// `c[m][0..len] (+)= sum_k a[k][m] * b[k * ldb..][0..len]` for the `pack_width(isa)` x len
/// tile at `c` (row stride `ldc`, `len <= NR`) with the kernels of `isa`; overwrites when
/// `first`. The tile's columns up to the next multiple of 16 may get written (from the rows'
/// floats past `len`).
///
/// # Safety
/// `a` holds `kn * pack_width(isa)` floats, `b + k * ldb` has `len` rounded up to 16 readable
/// floats for every k, `c` has `pack_width(isa)` rows of `len` rounded up to 16 writable
/// floats at stride `ldc`, and the CPU runs `isa`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_tile(
    isa: Isa,
    len: usize,
    kn: usize,
    a: *const f32,
    b: *const f32,
    ldb: usize,
    c: *mut f32,
    ldc: usize,
    first: bool,
) {
    // SAFETY: the caller's contract.
    unsafe {
        match isa {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => gemm_tile_avx512(len, kn, a, b, ldb, c, ldc, first),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => gemm_tile_avx2(len, kn, a, b, ldb, c, ldc, first),
            Isa::Avx512Emulated => tiles::<Zmm, MR, NV>(len, kn, a, b, ldb, c, ldc, first),
            // One lane at a time: correct anywhere, only fast where the compiler vectorizes it
            // (`applicable` sends the generic path to im2col + GEMM instead).
            _ => {
                for m in 0..MR {
                    for j in 0..len {
                        let (a, b, c) = (a.add(m), b.add(j), c.add(m * ldc + j));
                        tile::<f32, 1, 1>(kn, a, MR, b, ldb, c, ldc, first);
                    }
                }
            }
        }
    }
}

/// The forward tile on AVX-512: 8 channels x 3 vectors of 16 positions (24 of the 32 zmm
/// registers hold sums).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_tile_avx512(
    len: usize,
    kn: usize,
    a: *const f32,
    b: *const f32,
    ldb: usize,
    c: *mut f32,
    ldc: usize,
    first: bool,
) {
    // SAFETY: the caller's contract.
    unsafe { tiles::<__m512, MR, NV>(len, kn, a, b, ldb, c, ldc, first) }
}

/// Output channels per AVX2 register tile (and weight packing).
const MR_AVX2: usize = 6;
/// 8-float vectors per AVX2 register tile row.
const NV_AVX2: usize = 2;

/// Output channels per packed weight block of the forward kernel on `isa`.
fn pack_width(isa: Isa) -> usize {
    if isa == Isa::Avx2 {
        MR_AVX2
    } else {
        MR
    }
}

/// The forward tile on AVX2: 6 channels x 2 vectors of 8 positions at a time: 12 of the 16
/// ymm registers hold sums, 2 the input, 1 the weight. (4 x 3 needs all 16 and the compiler
/// spills one; 4 x 2 leaves the FMAs waiting on their latency: both a third slower on Zen 3.)
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_tile_avx2(
    len: usize,
    kn: usize,
    a: *const f32,
    b: *const f32,
    ldb: usize,
    c: *mut f32,
    ldc: usize,
    first: bool,
) {
    // SAFETY: the caller's contract.
    unsafe { tiles::<__m256, MR_AVX2, NV_AVX2>(len, kn, a, b, ldb, c, ldc, first) }
}

/// The `len` positions of a forward tile as register tiles of M channels x N vectors (at most
/// 3), the last one with as few vectors as cover `len`.
///
/// # Safety
/// As [`gemm_tile`]'s, with `M` rows; inside a function with `V`'s target features.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn tiles<V: F32x, const M: usize, const N: usize>(
    len: usize,
    kn: usize,
    a: *const f32,
    b: *const f32,
    ldb: usize,
    c: *mut f32,
    ldc: usize,
    first: bool,
) {
    let width = N * V::LANES;
    for p0 in (0..len).step_by(width) {
        let nv = (len - p0).min(width).div_ceil(V::LANES);
        // SAFETY: the caller's contract, for positions p0..p0 + nv * LANES.
        unsafe {
            let (b, c) = (b.add(p0), c.add(p0));
            match nv {
                _ if nv == N => tile::<V, M, N>(kn, a, M, b, ldb, c, ldc, first),
                1 => tile::<V, M, 1>(kn, a, M, b, ldb, c, ldc, first),
                _ => tile::<V, M, 2>(kn, a, M, b, ldb, c, ldc, first),
            }
        }
    }
}

/// The register tile of the forward kernel, for any vector width: `c[m][..]` (+)= `sum_k
/// a[k * lda + m] * b[k * ldb..]` for M channels and N vectors of positions.
///
/// # Safety
/// Inside a function with `V`'s target features; pointers as [`gemm_tile`]'s for M rows and
/// `N * LANES` positions.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn tile<V: F32x, const M: usize, const N: usize>(
    kn: usize,
    a: *const f32,
    lda: usize,
    b: *const f32,
    ldb: usize,
    c: *mut f32,
    ldc: usize,
    first: bool,
) {
    // SAFETY: the caller's contract.
    unsafe {
        let mut acc = [[V::zero(); N]; M];
        for k in 0..kn {
            let p = b.add(k * ldb);
            let mut bv = [V::zero(); N];
            for (j, v) in bv.iter_mut().enumerate() {
                *v = V::load(p.add(V::LANES * j));
            }
            let ak = a.add(k * lda);
            for (m, row) in acc.iter_mut().enumerate() {
                let av = V::splat(*ak.add(m));
                for (r, v) in row.iter_mut().zip(&bv) {
                    *r = r.fmadd(av, *v);
                }
            }
        }
        for (m, row) in acc.iter().enumerate() {
            for (j, v) in row.iter().enumerate() {
                let cp = c.add(m * ldc + V::LANES * j);
                let v = if first { *v } else { V::load(cp).add(*v) };
                v.store(cp);
            }
        }
    }
}

/// [`gemm_tile`] on bf16 pairs: `a` holds `kn * MR` pairs, `b + offs[k]` (u16 units) holds
/// `16 * nv` positions of (channel, next channel) pairs.
///
/// # Safety
/// As [`gemm_tile`], in pairs; `isa` is AVX-512 with AVX512-BF16, or its emulation.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_tile_bf16(
    isa: Isa,
    nv: usize,
    kn: usize,
    a: *const u32,
    offs: *const usize,
    b: *const u16,
    c: *mut f32,
    ldc: usize,
    first: bool,
) {
    // SAFETY: the caller's contract; `forward` checked AVX512-BF16 support.
    unsafe {
        match isa {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => gemm_tile_bf16_avx512(nv, kn, a, offs, b, c, ldc, first),
            Isa::Avx512Emulated => gemm_tile_bf16_zmm::<Zmm>(nv, kn, a, offs, b, c, ldc, first),
            _ => unreachable!("bf16 kernels run on AVX512-BF16 or its emulation (`forward`)"),
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_tile_bf16_avx512(
    nv: usize,
    kn: usize,
    a: *const u32,
    offs: *const usize,
    b: *const u16,
    c: *mut f32,
    ldc: usize,
    first: bool,
) {
    // SAFETY: the caller's contract.
    unsafe { gemm_tile_bf16_zmm::<__m512>(nv, kn, a, offs, b, c, ldc, first) }
}

/// [`gemm_tile_bf16`] in vectors `V` of 16 lanes (native or emulated), by tile width.
///
/// # Safety
/// As [`gemm_tile_bf16`], inside a function with `V`'s target features.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_tile_bf16_zmm<V: PairDot>(
    nv: usize,
    kn: usize,
    a: *const u32,
    offs: *const usize,
    b: *const u16,
    c: *mut f32,
    ldc: usize,
    first: bool,
) {
    // SAFETY: the caller's contract.
    unsafe {
        match nv {
            1 => bf16_tile::<V, 1>(kn, a, offs, b, c, ldc, first),
            2 => bf16_tile::<V, 2>(kn, a, offs, b, c, ldc, first),
            _ => bf16_tile::<V, NV>(kn, a, offs, b, c, ldc, first),
        }
    }
}

/// The bf16 forward register tile: MR channels x N vectors of 16 positions.
///
/// # Safety
/// As [`gemm_tile_bf16`] with `nv = N`, inside a function with `V`'s target features.
#[inline(always)]
unsafe fn bf16_tile<V: PairDot, const N: usize>(
    kn: usize,
    a: *const u32,
    offs: *const usize,
    b: *const u16,
    c: *mut f32,
    ldc: usize,
    first: bool,
) {
    // SAFETY: the caller's contract.
    unsafe {
        let mut acc = [[V::zero(); N]; MR];
        for k in 0..kn {
            let p = b.add(*offs.add(k)).cast::<u32>();
            let bv: [V::Pairs; N] = std::array::from_fn(|j| V::load_pairs(p.add(16 * j)));
            let ak = a.add(k * MR);
            for (m, row) in acc.iter_mut().enumerate() {
                let av = V::splat_pair(*ak.add(m));
                for (r, v) in row.iter_mut().zip(&bv) {
                    *r = r.dot_pairs(av, *v);
                }
            }
        }
        for (m, row) in acc.iter().enumerate() {
            for (j, v) in row.iter().enumerate() {
                let cp = c.add(m * ldc + 16 * j);
                let v = if first { *v } else { V::load(cp).add(*v) };
                v.store(cp);
            }
        }
    }
}

/// The kernel of the adjoint of the stride-1 convolution `g` (cout, cin, k...) as a forward
/// convolution on the adjoint geometry ([`adjoint`]): (cin, cout, k...) with every axis
/// flipped.
pub fn flipped(w: &[f32], g: &Geometry) -> Vec<f32> {
    let ks = g.ksize();
    assert_eq!(w.len(), g.cout * g.cin * ks, "the weights of {g:?}");
    // wt[ci][co][ks - 1 - kk] = w[co][ci][kk]: flipping all three axes reverses the flat tap.
    // In parallel over ci: the 2-D decoder's adjoint flips 10.7 M weights.
    // SAFETY: chunk ci holds cout runs of ks floats, each written from a run of `w` as long.
    unsafe {
        super::par_uninit(g.cin * g.cout * ks, g.cout * ks, |ci, dst| {
            for (co, run) in dst.chunks_mut(ks).enumerate() {
                let src = &w[(co * g.cin + ci) * ks..][..ks];
                for (d, s) in run.iter_mut().zip(src.iter().rev()) {
                    d.write(*s);
                }
            }
        })
    }
}

/// The weight gradient of `g` with this kernel: `x` (n, cin, i...), `gy` (n, cout, o...) ->
/// (cout, cin, k...), with bf16 products and f32 sums when `bf16` and the CPU has AVX512-BF16.
/// Requires [`applicable`].
///
/// It runs as the forward kernel does with the roles turned: the output gradient, transposed to
/// (wide position, channel), gives the vectors (48 output channels), the shifted padded input the
/// broadcast scalars (8 taps), and the sum runs along the wide positions. Tasks own disjoint
/// tap ranges of one (tap, channel) accumulator. In bf16 a row of the transposed gradient holds
/// two wide positions (a bf16 pair per channel, as `vdpbf16ps` reads them) and the padded input
/// is bf16, so that each broadcast pair is the tap's input at those two positions.
pub(super) fn backward_weight(x: &[f32], gy: &[f32], g: &Geometry, bf16: bool) -> Vec<f32> {
    let isa = isa();
    let bf16 = bf16 && super::isa::bf16_available();
    let wd = Wide::new(g);
    let kdim = g.cin * g.ksize();
    let isz = g.isize();
    let psz = g.o[1] * g.o[2];
    let osz = g.o[0] * psz;
    // Channels padded to whole vectors, taps to whole tiles (the extra taps repeat the last one
    // and land in rows that are dropped).
    let cv = g.cout.div_ceil(16) * 16;
    let wt = if isa == Isa::Avx2 && !bf16 {
        WT_AVX2
    } else {
        WT
    };
    let ktiles = kdim.div_ceil(wt);
    let offs = offsets(g, &wd);
    let tap_off = |r: usize| offs[r.min(kdim - 1)];
    let cblocks = cv.div_ceil(NR);
    let tranges = (4 * rayon::current_num_threads()).clamp(1, ktiles);
    let per_range = ktiles.div_ceil(tranges);
    let tranges = ktiles.div_ceil(per_range);
    // Wide positions per row of the transposed gradient, and its rows per plane.
    let step = if bf16 { 2 } else { 1 };
    let rows = wd.q.div_ceil(step);
    let mut acc = vec![0f32; ktiles * wt * cv];
    let out = Shared(acc.as_mut_ptr());
    for b in 0..g.n {
        let xp = pad_input(&x[b * g.cin * isz..(b + 1) * g.cin * isz], g, &wd);
        let xh: Vec<u16> = if bf16 {
            let mut h = vec![0u16; xp.len()];
            h.par_chunks_mut(1 << 14)
                .zip(xp.par_chunks(1 << 14))
                .for_each(|(d, s)| d.iter_mut().zip(s).for_each(|(d, s)| *d = to_bf16(*s)));
            h
        } else {
            Vec::new()
        };
        let gyb = &gy[b * g.cout * osz..(b + 1) * g.cout * osz];
        // The output gradient on wide positions, transposed: (plane, row, channel) as f32 bits
        // or bf16 pairs, zero where no output is and past cout.
        let mut gt = vec![0u32; g.o[0] * rows * cv];
        gt.par_chunks_mut(rows * cv)
            .enumerate()
            .for_each(|(od, dst)| {
                for co in 0..g.cout {
                    let src = &gyb[co * osz + od * psz..co * osz + (od + 1) * psz];
                    for_each_segment(g, &wd, 0, wd.q, |s, d, n| {
                        for j in 0..n {
                            let (q, v) = (s + j, src[d + j]);
                            if bf16 {
                                dst[q / 2 * cv + co] |= (to_bf16(v) as u32) << (16 * (q % 2));
                            } else {
                                dst[q * cv + co] = v.to_bits();
                            }
                        }
                    });
                }
            });
        // Tasks own ranges of tap tiles (all channels); the taps' input (8 short rows) stays in
        // L1 across the channel blocks, the transposed gradient block in L2 across the tiles.
        (0..tranges).into_par_iter().for_each(|tr| {
            let tiles = tr * per_range..((tr + 1) * per_range).min(ktiles);
            for od in 0..g.o[0] {
                let base = od * wd.plane;
                for r0 in (0..rows).step_by(WQ) {
                    let nq = WQ.min(rows - r0);
                    for (t, cb) in tiles
                        .clone()
                        .flat_map(|t| (0..cblocks).map(move |c| (t, c)))
                    {
                        let c0 = cb * NR;
                        let nv = ((cv - c0) / 16).min(NV);
                        let xs: [usize; WT] =
                            std::array::from_fn(|j| base + step * r0 + tap_off(t * wt + j));
                        let gtp = gt[(od * rows + r0) * cv + c0..].as_ptr();
                        let accp = out.get().wrapping_add(t * wt * cv + c0);
                        // SAFETY: gt holds nq rows of cv elements from (od, r0), c0 + 16 nv <=
                        // cv; every offset plus a wide position below step * rows <= q + 1
                        // stays inside the padded input and its slack; tasks own disjoint
                        // (tile, channel block) parts of acc, which has wt rows of cv floats
                        // per tile; bf16 is checked above.
                        unsafe {
                            if bf16 {
                                wgrad_tile_bf16(isa, nv, nq, gtp, cv, xh.as_ptr(), &xs, accp)
                            } else {
                                let (gtp, xpp) = (gtp.cast::<f32>(), xp.as_ptr());
                                wgrad_tile(isa, nv, nq, gtp, cv, xpp, &xs, accp)
                            }
                        }
                    }
                }
            }
        });
    }
    // (tap, channel) -> (channel, tap).
    let mut gw = vec![0f32; g.cout * kdim];
    gw.par_chunks_exact_mut(kdim)
        .enumerate()
        .for_each(|(co, row)| {
            for (r, v) in row.iter_mut().enumerate() {
                *v = acc[r * cv + co];
            }
        });
    gw
}

/// [`wgrad_tile`] on bf16 pairs: `acc[t][c..c + 16 nv] += sum_j (xp[xs[t] + 2 j],
/// xp[xs[t] + 2 j + 1]) . gt[j * ld + c..]` for `nq` rows of position pairs and `WT` taps.
///
/// # Safety
/// `gt` has `nq` rows of `16 * nv` readable pairs at stride `ld`; `xp + xs[t]` has `2 nq`
/// readable values; `acc` as for [`wgrad_tile`]; the CPU has AVX512-BF16.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn wgrad_tile_bf16(
    isa: Isa,
    nv: usize,
    nq: usize,
    gt: *const u32,
    ld: usize,
    xp: *const u16,
    xs: &[usize; WT],
    acc: *mut f32,
) {
    // SAFETY: the caller's contract.
    unsafe {
        match isa {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => wgrad_tile_bf16_avx512(nv, nq, gt, ld, xp, xs, acc),
            Isa::Avx512Emulated => wgrad_tile_bf16_zmm::<Zmm>(nv, nq, gt, ld, xp, xs, acc),
            _ => unreachable!("bf16 kernels run on AVX512-BF16 or its emulation (the caller)"),
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn wgrad_tile_bf16_avx512(
    nv: usize,
    nq: usize,
    gt: *const u32,
    ld: usize,
    xp: *const u16,
    xs: &[usize; WT],
    acc: *mut f32,
) {
    // SAFETY: the caller's contract.
    unsafe { wgrad_tile_bf16_zmm::<__m512>(nv, nq, gt, ld, xp, xs, acc) }
}

/// [`wgrad_tile_bf16`] in vectors `V` of 16 lanes (native or emulated), by tile width.
///
/// # Safety
/// As [`wgrad_tile_bf16`], inside a function with `V`'s target features.
#[inline(always)]
unsafe fn wgrad_tile_bf16_zmm<V: PairDot>(
    nv: usize,
    nq: usize,
    gt: *const u32,
    ld: usize,
    xp: *const u16,
    xs: &[usize; WT],
    acc: *mut f32,
) {
    // SAFETY: the caller's contract.
    unsafe {
        match nv {
            1 => wgrad_bf16_tile::<V, 1>(nq, gt, ld, xp, xs, acc),
            2 => wgrad_bf16_tile::<V, 2>(nq, gt, ld, xp, xs, acc),
            _ => wgrad_bf16_tile::<V, NV>(nq, gt, ld, xp, xs, acc),
        }
    }
}

/// The bf16 weight-gradient register tile: 8 taps x N vectors of 16 channels (24 sums).
///
/// # Safety
/// As [`wgrad_tile_bf16`] with `nv = N`, inside a function with `V`'s target features.
#[inline(always)]
unsafe fn wgrad_bf16_tile<V: PairDot, const N: usize>(
    nq: usize,
    gt: *const u32,
    ld: usize,
    xp: *const u16,
    xs: &[usize; WT],
    acc: *mut f32,
) {
    // SAFETY: the caller's contract.
    unsafe {
        let mut sum = [[V::zero(); N]; WT];
        for j in 0..nq {
            let row = gt.add(j * ld);
            let gv: [V::Pairs; N] = std::array::from_fn(|v| V::load_pairs(row.add(16 * v)));
            for (t, s) in sum.iter_mut().enumerate() {
                let pair = xp.add(xs[t] + 2 * j).cast::<u32>().read_unaligned();
                let xv = V::splat_pair(pair);
                for (s, g) in s.iter_mut().zip(&gv) {
                    *s = s.dot_pairs(*g, xv);
                }
            }
        }
        for (t, s) in sum.iter().enumerate() {
            for (v, s) in s.iter().enumerate() {
                let p = acc.add(t * ld + 16 * v);
                V::load(p).add(*s).store(p);
            }
        }
    }
}

/// `acc[t][c..c + 16 nv] += sum_q xp[xs[t] + q] * gt[q * ld..][c..c + 16 nv]` for `nq`
/// positions, `WT` taps (`WT_AVX2` on AVX2: the first of `xs`), with the kernels of `isa`.
///
/// # Safety
/// `gt` has `nq` rows of `16 * nv` readable floats at stride `ld`; `xp + xs[t]` has `nq`
/// readable floats; `acc` has as many rows as taps of `16 * nv` floats at stride `ld`; the CPU
/// runs `isa`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn wgrad_tile(
    isa: Isa,
    nv: usize,
    nq: usize,
    gt: *const f32,
    ld: usize,
    xp: *const f32,
    xs: &[usize; WT],
    acc: *mut f32,
) {
    // SAFETY: the caller's contract.
    unsafe {
        match isa {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => wgrad_tile_avx512(nv, nq, gt, ld, xp, xs, acc),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => wgrad_tile_avx2(nv, nq, gt, ld, xp, xs, acc),
            Isa::Avx512Emulated => wgrad_tile_zmm::<Zmm>(nv, nq, gt, ld, xp, xs, acc),
            _ => {
                for c0 in (0..16 * nv).step_by(16) {
                    wtile::<f32, WT, 16>(nq, gt.add(c0), ld, xp, xs, acc.add(c0));
                }
            }
        }
    }
}

/// The weight-gradient tile on AVX-512: 8 taps x 3 vectors of 16 channels.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn wgrad_tile_avx512(
    nv: usize,
    nq: usize,
    gt: *const f32,
    ld: usize,
    xp: *const f32,
    xs: &[usize; WT],
    acc: *mut f32,
) {
    // SAFETY: the caller's contract.
    unsafe { wgrad_tile_zmm::<__m512>(nv, nq, gt, ld, xp, xs, acc) }
}

/// [`wgrad_tile_avx512`]'s tile in vectors of 16 lanes `V` (native or emulated).
///
/// # Safety
/// As [`wgrad_tile`], inside a function with `V`'s target features.
#[inline(always)]
unsafe fn wgrad_tile_zmm<V: F32x>(
    nv: usize,
    nq: usize,
    gt: *const f32,
    ld: usize,
    xp: *const f32,
    xs: &[usize; WT],
    acc: *mut f32,
) {
    // SAFETY: the caller's contract.
    unsafe {
        match nv {
            1 => wtile::<V, WT, 1>(nq, gt, ld, xp, xs, acc),
            2 => wtile::<V, WT, 2>(nq, gt, ld, xp, xs, acc),
            _ => wtile::<V, WT, NV>(nq, gt, ld, xp, xs, acc),
        }
    }
}

/// The weight-gradient tile on AVX2: 6 taps x sub-tiles of 2 vectors of 8 channels (12 ymm
/// registers of sums; see [`gemm_tile_avx2`]).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn wgrad_tile_avx2(
    nv: usize,
    nq: usize,
    gt: *const f32,
    ld: usize,
    xp: *const f32,
    xs: &[usize; WT],
    acc: *mut f32,
) {
    let xt: [usize; WT_AVX2] = std::array::from_fn(|t| xs[t]);
    for c0 in (0..16 * nv).step_by(NV_AVX2 * 8) {
        // SAFETY: the caller's contract, for channels c0..; the width is a multiple of 16, so
        // every block is two whole vectors of 8.
        unsafe { wtile::<__m256, WT_AVX2, NV_AVX2>(nq, gt.add(c0), ld, xp, &xt, acc.add(c0)) }
    }
}

/// The register tile of the weight gradient, for any vector width: T taps x N vectors of
/// channels summed over `nq` positions ([`outer_tile`]).
///
/// # Safety
/// Inside a function with `V`'s target features; pointers as [`wgrad_tile`]'s for T taps and
/// `N * LANES` channels.
#[inline(always)]
unsafe fn wtile<V: F32x, const T: usize, const N: usize>(
    nq: usize,
    gt: *const f32,
    ld: usize,
    xp: *const f32,
    xs: &[usize; T],
    acc: *mut f32,
) {
    // SAFETY: the caller's contract.
    unsafe {
        let x: [*const f32; T] = std::array::from_fn(|t| xp.add(xs[t]));
        let rows: [*mut f32; T] = std::array::from_fn(|t| acc.add(t * ld));
        outer_tile::<V, T, N>(nq, &x, 1, gt, ld, &rows)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::testutil::{bf16_close, close, for_each_isa, geometry, rand};
    use crate::ops::{im2col, plan};

    /// The vector bf16 conversion equals the scalar one (round to nearest even), with and
    /// without a second channel, on lengths that leave a scalar tail.
    #[test]
    fn interleave_matches_scalar() {
        let mut r0 = rand(53, 7);
        let r1 = rand(53, 8);
        // Ties and specials: exactly halfway between two bf16 values, both parities.
        r0[0] = f32::from_bits(0x3f80_8000);
        r0[1] = f32::from_bits(0x3f81_8000);
        r0[2] = f32::INFINITY;
        r0[3] = -0.0;
        for second in [Some(&r1[..]), None] {
            let mut v = vec![0u16; 2 * r0.len()];
            interleave_bf16(&r0, second, &mut v);
            for i in 0..r0.len() {
                assert_eq!(v[2 * i], to_bf16(r0[i]), "element {i}");
                assert_eq!(
                    v[2 * i + 1],
                    second.map_or(0, |r| to_bf16(r[i])),
                    "element {i}"
                );
            }
        }
        assert_eq!(to_bf16(f32::from_bits(0x3f80_8000)), 0x3f80);
        assert_eq!(to_bf16(f32::from_bits(0x3f81_8000)), 0x3f82);
    }

    /// The direct kernels against the tiled im2col ones on stride-1 geometries with odd
    /// channel counts, asymmetric padding, dilation, anisotropic kernels and batches.
    #[test]
    fn direct_matches_im2col() {
        let g = |n, cin, cout, i, k, d, lo, hi| geometry(n, cin, cout, i, k, [1; 3], d, lo, hi);
        let gs = geometry;
        let cases = [
            g(1, 5, 17, [4, 6, 7], [3; 3], [1; 3], [1; 3], [1; 3]),
            g(2, 9, 16, [5, 7, 9], [3; 3], [2, 1, 3], [2, 1, 3], [2, 1, 3]),
            g(
                1,
                16,
                17,
                [3, 5, 20],
                [1, 1, 3],
                [1, 1, 2],
                [0, 0, 2],
                [0, 0, 2],
            ),
            g(
                1,
                11,
                24,
                [6, 4, 5],
                [3, 1, 1],
                [1; 3],
                [1, 0, 0],
                [1, 0, 0],
            ),
            g(1, 40, 20, [3, 9, 50], [1; 3], [1; 3], [0; 3], [0; 3]),
            g(
                1,
                4,
                19,
                [1, 9, 10],
                [1, 3, 3],
                [1; 3],
                [0, 0, 1],
                [0, 2, 0],
            ),
            g(1, 5, 33, [4, 5, 6], [2; 3], [1; 3], [0; 3], [0; 3]),
            // More GEMM rows than one packed panel holds (324 > KC) and more wide positions
            // per plane than one work item takes (1,238 > NC_BLOCKS * NR).
            g(1, 12, 20, [2, 20, 60], [3; 3], [1; 3], [1; 3], [1; 3]),
            // Strides (residue classes): the decoder's k3 s2 p1, a strided pointwise, mixed
            // strides with dilation, stride 3 with a 2-tap kernel, odd input sizes.
            gs(1, 8, 16, [6, 8, 9], [3; 3], [2; 3], [1; 3], [1; 3], [1; 3]),
            gs(2, 40, 16, [5, 7, 9], [1; 3], [2; 3], [1; 3], [0; 3], [0; 3]),
            gs(
                1,
                6,
                18,
                [7, 9, 11],
                [3; 3],
                [2, 1, 3],
                [1, 2, 1],
                [1, 2, 0],
                [2, 0, 1],
            ),
            gs(
                1,
                9,
                16,
                [8, 6, 10],
                [2; 3],
                [3; 3],
                [1; 3],
                [0, 1, 1],
                [1, 0, 0],
            ),
            // Stride 1 with negative padding after: the last input column is never read.
            Geometry {
                o: [3, 5, 5],
                ..g(
                    1,
                    12,
                    16,
                    [3, 5, 7],
                    [1, 1, 3],
                    [1; 3],
                    [0, 0, 1],
                    [0, 0, 1],
                )
            },
        ];
        // Every path this CPU runs; the generic one through its one-lane tiles (which
        // `applicable` otherwise leaves to im2col).
        for_each_isa(|isa| {
            for (case, g) in cases.iter().enumerate() {
                let g = *g;
                assert_eq!(applicable(&g), isa != Isa::Generic, "case {case}");
                let (isz, osz, ks) = (g.isize(), g.osize(), g.ksize());
                let x = rand(g.n * g.cin * isz, 1 + case as u64);
                let w = rand(g.cout * g.cin * ks, 100 + case as u64);
                let gy = rand(g.n * g.cout * osz, 200 + case as u64);
                let what = format!("{isa}: case {case} {g:?}");
                close(
                    &forward_f32(&x, &w, &g),
                    &im2col::forward(&x, &w, &g),
                    &format!("forward {what}"),
                );
                close(
                    &backward_weight(&x, &gy, &g, false),
                    &im2col::backward_weight(&x, &gy, &g),
                    &format!("weight {what}"),
                );
                if super::super::isa::bf16_available() {
                    if plain(&g) {
                        bf16_close(
                            &plan::forward(&x, &w, &g, true),
                            &forward_f32(&x, &w, &g),
                            &what,
                        );
                    }
                    // Any stride: the weight gradient reads the residue classes in bf16.
                    bf16_close(
                        &backward_weight(&x, &gy, &g, true),
                        &im2col::backward_weight(&x, &gy, &g),
                        &format!("weight {what}"),
                    );
                }
                if let Some(t) = adjoint(&g) {
                    close(
                        &plan::forward(&gy, &flipped(&w, &g), &t, false),
                        &im2col::backward_data(&gy, &w, &g),
                        &format!("data {what}"),
                    );
                }
            }
        });
    }
}
