//! Unit tests: the fused CPU kernels against the composed operations, gradients against
//! finite differences, and the kernels' building blocks.

use candle_core::{DType, Device, Tensor, Var};

use crate::voxel::tests::FORCE_COMPOSED;
use crate::{
    ce_ssc, frustum_proportion, geo_scal, relation_bce, sem_scal, LossInputs, LossTerms, Losses,
};

/// SplitMix64.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn uniform(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
    fn below(&mut self, n: u64) -> u64 {
        self.next() % n
    }
}

/// A random problem: logits `(B, C, spatial)`, targets with unknown voxels, frustum masks
/// (overlapping or not), their counts, relation logits and matrices.
struct Problem {
    logits: Tensor,
    target: Tensor,
    weights: Tensor,
    masks: Tensor,
    counts: Tensor,
    p_logits: Tensor,
    cp: Tensor,
}

fn problem(seed: u64, b: usize, c: usize, spatial: &[usize], overlap: bool, scale: f64) -> Problem {
    let dev = Device::Cpu;
    let mut rng = Rng(seed);
    let v: usize = spatial.iter().product();
    let logits: Vec<f32> = (0..b * c * v)
        .map(|_| ((rng.uniform() * 2.0 - 1.0) * scale) as f32)
        .collect();
    let target: Vec<u8> = (0..b * v)
        .map(|_| {
            let u = rng.uniform();
            if u < 0.15 {
                255
            } else if u < 0.5 {
                0
            } else {
                // Class c - 1 never appears: an absent class.
                1 + rng.below(c as u64 - 2) as u8
            }
        })
        .collect();
    let n_f = 4;
    let mut masks = vec![0u8; b * n_f * v];
    let mut counts = vec![0f32; b * n_f * c];
    for bi in 0..b {
        for vi in 0..v {
            let y = target[bi * v + vi];
            if y == 255 {
                continue;
            }
            // Frustum 3 stays empty.
            let members: Vec<usize> = if overlap {
                (0..3).filter(|_| rng.uniform() < 0.5).collect()
            } else {
                match rng.below(4) {
                    3 => vec![],
                    f => vec![f as usize],
                }
            };
            for f in members {
                masks[(bi * n_f + f) * v + vi] = 1;
                counts[(bi * n_f + f) * c + y as usize] += 1.0;
            }
        }
    }
    let (r, s, n) = (3, 4, 6);
    let p_logits: Vec<f32> = (0..b * r * s * n)
        .map(|_| ((rng.uniform() * 2.0 - 1.0) * 3.0) as f32)
        .collect();
    // Relation 2 has no positive; labels 2 appear in relation 0.
    let cp: Vec<u8> = (0..b * r * n * s)
        .map(|i| {
            let rel = (i / (n * s)) % r;
            match rel {
                2 => 0,
                0 => rng.below(3) as u8,
                _ => u8::from(rng.uniform() < 0.3),
            }
        })
        .collect();
    let mut shape = vec![b, c];
    shape.extend_from_slice(spatial);
    let mut tshape = vec![b];
    tshape.extend_from_slice(spatial);
    let mut mshape = vec![b, n_f];
    mshape.extend_from_slice(spatial);
    Problem {
        logits: Tensor::from_vec(logits, shape, &dev).unwrap(),
        target: Tensor::from_vec(target, tshape, &dev).unwrap(),
        weights: Tensor::from_vec(
            (0..c).map(|i| 0.1 + 0.2 * i as f32).collect::<Vec<_>>(),
            c,
            &dev,
        )
        .unwrap(),
        masks: Tensor::from_vec(masks, mshape, &dev).unwrap(),
        counts: Tensor::from_vec(counts, (b, n_f, c), &dev).unwrap(),
        p_logits: Tensor::from_vec(p_logits, (b, r, s, n), &dev).unwrap(),
        cp: Tensor::from_vec(cp, (b, r, n, s), &dev).unwrap(),
    }
}

fn scalar(t: &Tensor) -> f64 {
    t.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap()
}

fn values(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap()
}

/// All terms, their values and the gradients of the total w.r.t. logits and P.
fn evaluate(p: &Problem, logits_dtype: DType, composed: bool) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    FORCE_COMPOSED.with(|f| f.set(composed));
    let logits = Var::from_tensor(&p.logits.to_dtype(logits_dtype).unwrap()).unwrap();
    let pl = Var::from_tensor(&p.p_logits.to_dtype(logits_dtype).unwrap()).unwrap();
    let terms: LossTerms = Losses::ALL
        .total(&LossInputs {
            logits: logits.as_tensor(),
            target: &p.target,
            class_weights: Some(&p.weights),
            frustum_masks: Some(&p.masks),
            frustum_class_counts: Some(&p.counts),
            p_logits: Some(pl.as_tensor()),
            cp_matrices: Some(&p.cp),
        })
        .unwrap();
    let mut vals: Vec<f64> = terms.named().iter().map(|(_, t)| scalar(t)).collect();
    vals.push(scalar(&terms.total));
    let grads = terms.total.backward().unwrap();
    let gl = grads.get(&logits).unwrap();
    assert_eq!(gl.dtype(), logits_dtype);
    let gp = grads.get(&pl).unwrap();
    FORCE_COMPOSED.with(|f| f.set(false));
    (vals, values(gl), values(gp))
}

fn max_abs(v: &[f64]) -> f64 {
    v.iter().fold(0f64, |a, x| a.max(x.abs()))
}

fn assert_close(what: &str, a: &[f64], b: &[f64], rel: f64) {
    assert_eq!(a.len(), b.len(), "{what}: lengths");
    let scale = max_abs(b).max(1e-30);
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!(x.is_finite() && y.is_finite(), "{what}[{i}]: {x} vs {y}");
        assert!(
            (x - y).abs() <= rel * scale,
            "{what}[{i}]: {x} vs {y} (scale {scale:e}, rel {rel:e})"
        );
    }
}

fn assert_values_close(what: &str, a: &[f64], b: &[f64], rel: f64) {
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!(
            (x - y).abs() <= rel * y.abs().max(1e-12),
            "{what} term {i}: {x} vs {y}"
        );
    }
}

#[test]
fn fused_and_composed_backends_agree() {
    for (seed, b, overlap, spatial) in [
        (1u64, 1usize, false, vec![5usize, 4, 3]),
        (2, 2, true, vec![7, 3, 5]),
        (3, 2, false, vec![9, 8]),
        (4, 1, true, vec![2000]),
    ] {
        let p = problem(seed, b, 6, &spatial, overlap, 4.0);
        for dtype in [DType::F32, DType::F64] {
            let fused = evaluate(&p, dtype, false);
            let composed = evaluate(&p, dtype, true);
            let tol = if dtype == DType::F64 { 1e-12 } else { 1e-6 };
            let what = format!("seed {seed} {dtype:?}");
            assert_values_close(&what, &fused.0, &composed.0, tol);
            assert_close(&format!("{what} grad logits"), &fused.1, &composed.1, tol);
            assert_close(&format!("{what} grad P"), &fused.2, &composed.2, tol);
        }
    }
}

#[test]
fn half_precision_and_strided_logits_are_accepted() {
    let p = problem(5, 2, 5, &[4, 3, 2], true, 3.0);
    let base = evaluate(&p, DType::F32, false);
    let half = evaluate(&p, DType::F16, false);
    // f16 rounding of the inputs only.
    assert_values_close("f16", &half.0, &base.0, 2e-2);
    // A non-contiguous view of the same logits gives the same values and gradient.
    let logits_t = p.logits.transpose(2, 4).unwrap().contiguous().unwrap();
    let view = Var::from_tensor(&logits_t).unwrap();
    let strided = view.as_tensor().transpose(2, 4).unwrap();
    assert!(!strided.is_contiguous());
    let loss = sem_scal(&strided, &p.target).unwrap();
    let reference = sem_scal(&p.logits, &p.target).unwrap();
    assert!((scalar(&loss) - scalar(&reference)).abs() <= 1e-6 * scalar(&reference));
    let g = loss.backward().unwrap();
    let g = g.get(&view).unwrap().transpose(2, 4).unwrap();
    let v0 = Var::from_tensor(&p.logits).unwrap();
    let g0 = sem_scal(v0.as_tensor(), &p.target)
        .unwrap()
        .backward()
        .unwrap();
    assert_close(
        "strided grad",
        &values(&g),
        &values(g0.get(&v0).unwrap()),
        1e-6,
    );
}

#[test]
fn extreme_logits_stay_finite_and_backends_agree() {
    // Differences of 200 underflow exp() in f32: the kernels fall back to libm there.
    let p = problem(6, 1, 5, &[6, 5, 4], false, 100.0);
    let fused = evaluate(&p, DType::F32, false);
    let composed = evaluate(&p, DType::F32, true);
    // The CE of a confidently wrong voxel is large but finite; SCAL/frustum may hit the
    // BCE clamp. Values agree; gradients are finite.
    assert_values_close("extreme", &fused.0, &composed.0, 1e-5);
    assert!(fused.1.iter().chain(&composed.1).all(|g| g.is_finite()));
    assert_close("extreme grad logits", &fused.1, &composed.1, 1e-5);
}

/// Central differences in f64 of a scalar function of the logits.
fn check_finite_differences(name: &str, x: &Tensor, f: &dyn Fn(&Tensor) -> Tensor) {
    let var = Var::from_tensor(x).unwrap();
    let loss = f(var.as_tensor());
    let grads = loss.backward().unwrap();
    let g = values(grads.get(&var).unwrap());
    let base = values(x);
    let h = 1e-6;
    let mut numeric = vec![0f64; base.len()];
    for (i, out) in numeric.iter_mut().enumerate() {
        let mut plus = base.clone();
        plus[i] += h;
        let mut minus = base.clone();
        minus[i] -= h;
        let tp = Tensor::from_vec(plus, x.dims(), x.device()).unwrap();
        let tm = Tensor::from_vec(minus, x.dims(), x.device()).unwrap();
        *out = (scalar(&f(&tp)) - scalar(&f(&tm))) / (2.0 * h);
    }
    assert_close(&format!("{name} d/dx"), &g, &numeric, 1e-6);
}

#[test]
fn gradients_match_finite_differences() {
    let p = problem(7, 2, 4, &[3, 2, 2], true, 2.0);
    let x = p.logits.to_dtype(DType::F64).unwrap();
    let px = p.p_logits.to_dtype(DType::F64).unwrap();
    for composed in [false, true] {
        FORCE_COMPOSED.with(|f| f.set(composed));
        let tag = if composed { "composed" } else { "fused" };
        check_finite_differences(&format!("{tag} ce"), &x, &|l| {
            ce_ssc(l, &p.target, &p.weights).unwrap()
        });
        check_finite_differences(&format!("{tag} sem_scal"), &x, &|l| {
            sem_scal(l, &p.target).unwrap()
        });
        check_finite_differences(&format!("{tag} geo_scal"), &x, &|l| {
            geo_scal(l, &p.target).unwrap()
        });
        check_finite_differences(&format!("{tag} frustum"), &x, &|l| {
            frustum_proportion(l, &p.masks, &p.counts).unwrap()
        });
        check_finite_differences(&format!("{tag} relation"), &px, &|l| {
            relation_bce(l, &p.cp).unwrap()
        });
    }
    FORCE_COMPOSED.with(|f| f.set(false));
}

/// The FMA build of the slice exponential gives the portable build's values bit for bit.
#[test]
fn fast_exp_builds_agree_bit_for_bit() {
    let xs: Vec<f32> = (0..20_000).map(|i| -87.0 + i as f32 * 4.4e-3).collect();
    let (any, fma) = crate::fused::exp_builds_for_tests(&xs);
    let Some(fma) = fma else {
        eprintln!("no AVX2 + FMA on this CPU: the portable build alone is tested");
        return;
    };
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&any), bits(&fma));
}

#[test]
fn fast_exp_is_within_two_ulp() {
    let mut worst = 0u32;
    let mut x = -87.0f32;
    while x <= 0.0 {
        let got = crate::fused::exp_f32_for_tests(x);
        let want = (x as f64).exp() as f32;
        let ulp = (got.to_bits() as i64 - want.to_bits() as i64).unsigned_abs() as u32;
        worst = worst.max(ulp);
        x += 1.37e-3;
    }
    assert!(worst <= 2, "worst error {worst} ulp");
}
