//! The adjoint in the input of a strided convolution (the forward map of a strided transposed
//! convolution, e.g. the decoder's k3 s2 upsampling) as `s0 s1 s2` stride-1 convolutions, one
//! per residue class of the output ("sub-pixel" decomposition), each run by the direct kernels.
//!
//! Along one axis, output `i = s m + r` receives `w[k] gy[o]` exactly when `o s + k - p = i`,
//! i.e. from the taps `k` with `r + p - k` divisible by `s`, at `o = m + (r + p - k) / s`. For
//! dilation 1 those offsets are consecutive, so each class is a stride-1 correlation of `gy`
//! with a sub-kernel (the taps in reverse order) and padding `-min offset`.

use super::direct;
use super::geometry::Geometry;
use rayon::prelude::*;

/// One residue class: its taps per axis (in correlation order), output size and geometry.
#[derive(Clone, Debug)]
pub struct Class {
    r: [usize; 3],
    taps: [Vec<usize>; 3],
    size: [usize; 3],
    geo: Option<Geometry>,
}

/// The classes of the adjoint of `g` when every one runs through the direct kernels: groups 1,
/// dilation 1, some stride above 1.
pub fn plan(g: &Geometry) -> Option<Vec<Class>> {
    if g.groups != 1 || g.d != [1; 3] || g.s == [1; 3] {
        return None;
    }
    // Per axis and residue: (taps in correlation order, class size, padding before).
    let mut axes: [Vec<(Vec<usize>, usize, usize)>; 3] = Default::default();
    for (a, axis) in axes.iter_mut().enumerate() {
        let (s, p, k, i) = (g.s[a] as i64, g.p[a] as i64, g.k[a], g.i[a]);
        for r in 0..g.s[a] {
            let ri = r as i64;
            let mut taps: Vec<(i64, usize)> = (0..k)
                .filter(|&kk| (ri + p - kk as i64).rem_euclid(s) == 0)
                .map(|kk| ((ri + p - kk as i64).div_euclid(s), kk))
                .collect();
            taps.sort();
            let size = if r < i { (i - 1 - r) / g.s[a] + 1 } else { 0 };
            let lo = taps.first().map_or(0, |t| t.0);
            if lo > 0 {
                return None;
            }
            axis.push((taps.iter().map(|t| t.1).collect(), size, (-lo) as usize));
        }
    }
    let mut classes = Vec::new();
    for (r0, a0) in axes[0].iter().enumerate() {
        for (r1, a1) in axes[1].iter().enumerate() {
            for (r2, a2) in axes[2].iter().enumerate() {
                let taps = [a0.0.clone(), a1.0.clone(), a2.0.clone()];
                let size = [a0.1, a1.1, a2.1];
                let empty = taps.iter().any(Vec::is_empty) || size.contains(&0);
                let geo = (!empty).then(|| Geometry {
                    n: g.n,
                    cin: g.cout,
                    cout: g.cin,
                    groups: 1,
                    i: g.o,
                    o: size,
                    k: [taps[0].len(), taps[1].len(), taps[2].len()],
                    s: [1; 3],
                    d: [1; 3],
                    p: [a0.2, a1.2, a2.2],
                });
                if let Some(t) = &geo {
                    if !direct::applicable(t) {
                        return None;
                    }
                }
                classes.push(Class {
                    r: [r0, r1, r2],
                    taps,
                    size,
                    geo,
                });
            }
        }
    }
    Some(classes)
}

/// Adjoint in the input of the strided convolution `g`: `gy` (n, cout, o...) with `w` (cout,
/// cin, k...) -> (n, cin, i...), through the classes of [`plan`], each a stride-1 forward
/// convolution run by `forward` (`gy`, sub-kernel, class geometry).
pub fn backward_data(
    gy: &[f32],
    w: &[f32],
    g: &Geometry,
    classes: &[Class],
    forward: impl Fn(&[f32], &[f32], &Geometry) -> Vec<f32>,
) -> Vec<f32> {
    let isz = g.isize();
    let mut gx = vec![0f32; g.n * g.cin * isz];
    for c in classes {
        let Some(t) = &c.geo else { continue };
        // Sub-kernel (cin, cout, taps...): v[ci][co][j] = w[co][ci][taps[j]].
        let kt = t.ksize();
        let mut v = vec![0f32; g.cin * g.cout * kt];
        for co in 0..g.cout {
            for ci in 0..g.cin {
                let dst = &mut v[(ci * g.cout + co) * kt..(ci * g.cout + co + 1) * kt];
                let mut j = 0;
                for &k0 in &c.taps[0] {
                    for &k1 in &c.taps[1] {
                        for &k2 in &c.taps[2] {
                            let kk = (k0 * g.k[1] + k1) * g.k[2] + k2;
                            dst[j] = w[(co * g.cin + ci) * g.ksize() + kk];
                            j += 1;
                        }
                    }
                }
            }
        }
        let out = forward(gy, &v, t);
        let [n0, n1, n2] = c.size;
        let csz = n0 * n1 * n2;
        gx.par_chunks_mut(isz)
            .zip(out.par_chunks(csz))
            .for_each(|(dst, src)| {
                for m0 in 0..n0 {
                    for m1 in 0..n1 {
                        let row = ((g.s[0] * m0 + c.r[0]) * g.i[1] + g.s[1] * m1 + c.r[1]) * g.i[2];
                        let s = &src[(m0 * n1 + m1) * n2..(m0 * n1 + m1 + 1) * n2];
                        for (m2, v) in s.iter().enumerate() {
                            dst[row + g.s[2] * m2 + c.r[2]] = *v;
                        }
                    }
                }
            });
    }
    gx
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::isa::{isa, Isa};
    use crate::ops::testutil::{close, for_each_isa, geometry, rand};
    use crate::ops::{im2col, plan};

    /// Against the im2col / col2im adjoint: the decoder's k3 s2 p1 (even and odd outputs),
    /// anisotropic strides, a k2 s2 kernel and a stride larger than the kernel.
    #[test]
    fn matches_im2col_adjoint() {
        for_each_isa(check_adjoint);
    }

    fn check_adjoint(isa_run: Isa) {
        // cin (gx channels), cout (gy channels), i (gx size), k, s, p
        let cases = [
            (16, 40, [8, 10, 6], [3, 3, 3], [2, 2, 2], [1, 1, 1]),
            (17, 33, [7, 9, 5], [3, 3, 3], [2, 2, 2], [1, 1, 1]),
            (16, 32, [8, 6, 9], [3, 1, 3], [2, 1, 2], [1, 0, 1]),
            (20, 48, [6, 8, 4], [2, 2, 2], [2, 2, 2], [0, 0, 0]),
            (16, 40, [9, 6, 6], [1, 1, 1], [3, 2, 2], [0, 0, 0]),
        ];
        let mut ran = 0;
        for (case, &(cin, cout, i, k, s, p)) in cases.iter().enumerate() {
            let g = geometry(2, cin, cout, i, k, s, [1; 3], p, p);
            let Some(classes) = plan(&g) else {
                assert_eq!(isa(), Isa::Generic, "case {case}: no plan on a vector path");
                continue;
            };
            let (osz, ks) = (g.osize(), g.ksize());
            let gy = rand(2 * cout * osz, 1 + case as u64);
            let w = rand(cout * cin * ks, 100 + case as u64);
            close(
                &backward_data(&gy, &w, &g, &classes, |gy, v, t| {
                    plan::forward(gy, v, t, false)
                }),
                &im2col::backward_data(&gy, &w, &g),
                &format!("case {case} {g:?}"),
            );
            ran += 1;
        }
        assert_eq!(ran > 0, isa_run != Isa::Generic, "{isa_run}");
    }
}
