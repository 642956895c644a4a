//! Edge cases, each against the f64 oracle of `common/oracle.rs` and for finiteness: a class
//! absent from the target, a frustum with no valid voxel, a batch where every voxel is
//! unknown (255: every voxel loss is a defined 0 with a zero gradient), a relation without
//! positives (its pos_weight is defined as 1), a scene without occupied voxels.

mod common;

use candle_core::{DType, Device, Tensor, Var};
use common::oracle;
use common::values;
use monoscene_losses::{
    ce_ssc, frustum_proportion, geo_scal, relation_bce, sem_scal, LossInputs, Losses,
};

const B: usize = 2;
const C: usize = 4;
const SPATIAL: [usize; 3] = [3, 2, 2];
const V: usize = 12;

fn logits(dtype: DType) -> Tensor {
    let data: Vec<f64> = (0..B * C * V)
        .map(|i| ((i as f64) * 0.7).sin() * 2.0 + ((i % 5) as f64) * 0.3)
        .collect();
    Tensor::from_vec(data, (B, C, 3, 2, 2), &Device::Cpu)
        .unwrap()
        .to_dtype(dtype)
        .unwrap()
}

fn target(labels: &[u8]) -> Tensor {
    Tensor::from_slice(labels, (B, 3, 2, 2), &Device::Cpu).unwrap()
}

/// Per-voxel probabilities over the batch, `[b * V + v][c]`.
fn probs() -> Vec<Vec<f64>> {
    let l = values(&logits(DType::F64));
    (0..B)
        .flat_map(|b| oracle::softmax(&l[b * C * V..(b + 1) * C * V], C, V))
        .collect()
}

fn scalar(t: &Tensor) -> f64 {
    assert_eq!(t.dims(), &[] as &[usize]);
    t.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap()
}

/// Value (f64 and f32 logits) against the oracle, and a finite gradient.
fn check(name: &str, want: f64, f: impl Fn(&Tensor) -> Tensor) {
    assert!(want.is_finite(), "{name}: oracle {want}");
    for (dtype, tol) in [(DType::F64, 1e-12), (DType::F32, 1e-5)] {
        let x = Var::from_tensor(&logits(dtype)).unwrap();
        let loss = f(x.as_tensor());
        let got = scalar(&loss);
        assert!(
            (got - want).abs() <= tol * want.abs().max(1e-12),
            "{name} {dtype:?}: {got} vs oracle {want}"
        );
        let g = loss.backward().unwrap();
        let g = values(g.get(&x).expect("gradient"));
        assert!(
            g.iter().all(|v| v.is_finite()),
            "{name}: non-finite gradient"
        );
        assert!(g.iter().any(|v| *v != 0.0), "{name}: zero gradient");
    }
}

/// Labels with class 3 absent and some unknown voxels.
fn labels_without_class_3() -> Vec<u8> {
    (0..B * V)
        .map(|i| match i % 7 {
            0 => 255,
            k => (k % 3) as u8,
        })
        .collect()
}

#[test]
fn class_absent_from_target() {
    let labels = labels_without_class_3();
    assert!(!labels.contains(&3));
    let t = target(&labels);
    let p = probs();
    let w = [0.5, 1.0, 2.0, 4.0];
    let wt = Tensor::new(&[0.5f32, 1.0, 2.0, 4.0], &Device::Cpu).unwrap();
    check("sem_scal", oracle::sem_scal(&p, &labels, C), |x| {
        sem_scal(x, &t).unwrap()
    });
    check("geo_scal", oracle::geo_scal(&p, &labels), |x| {
        geo_scal(x, &t).unwrap()
    });
    check("ce_ssc", oracle::ce(&p, &labels, &w), |x| {
        ce_ssc(x, &t, &wt).unwrap()
    });
    // The absent class is not averaged in: the result differs from averaging over C classes.
    let per_present = oracle::sem_scal(&p, &labels, C);
    let got = scalar(&sem_scal(&logits(DType::F64), &t).unwrap());
    assert!((got - per_present).abs() < 1e-12);
}

#[test]
fn frustum_with_no_valid_voxel() {
    let labels = labels_without_class_3();
    // Frustum 0: the known voxels with v < 6; frustum 1: only unknown voxels, so its mask
    // (which excludes unknown voxels) is empty; frustum 2: voxels but all-zero counts.
    let n_f = 3;
    let mut masks = vec![0u8; B * n_f * V];
    let mut counts = vec![0f32; B * n_f * C];
    let mut members = vec![Vec::new(); B * V];
    for b in 0..B {
        for v in 0..V {
            let y = labels[b * V + v];
            if y == 255 {
                continue;
            }
            if v < 6 {
                masks[(b * n_f) * V + v] = 1;
                counts[(b * n_f) * C + y as usize] += 1.0;
                members[b * V + v].push(0);
            } else {
                masks[(b * n_f + 2) * V + v] = 1;
                members[b * V + v].push(2);
            }
        }
    }
    let masks = Tensor::from_vec(masks, (B, n_f, 3, 2, 2), &Device::Cpu).unwrap();
    let counts_t = Tensor::from_vec(counts.clone(), (B, n_f, C), &Device::Cpu).unwrap();
    let batch: Vec<Vec<f64>> = (0..n_f)
        .map(|f| {
            (0..C)
                .map(|c| (0..B).map(|b| counts[(b * n_f + f) * C + c] as f64).sum())
                .collect()
        })
        .collect();
    let want = oracle::frustum(&probs(), &members, &batch);
    check("frustum", want, |x| {
        frustum_proportion(x, &masks, &counts_t).unwrap()
    });
    // Only frustum 0 qualifies: the same value with frustums 1 and 2 dropped.
    let only0 = frustum_proportion(
        &logits(DType::F64),
        &masks.narrow(1, 0, 1).unwrap(),
        &counts_t.narrow(1, 0, 1).unwrap(),
    )
    .unwrap();
    assert!((scalar(&only0) - want).abs() < 1e-12);
}

#[test]
fn every_voxel_unknown_gives_a_defined_zero() {
    let t = target(&[255u8; B * V]);
    let w = Tensor::new(&[1f32, 1., 1., 1.], &Device::Cpu).unwrap();
    let masks = Tensor::zeros((B, 2, 3, 2, 2), DType::U8, &Device::Cpu).unwrap();
    let counts = Tensor::zeros((B, 2, C), DType::F32, &Device::Cpu).unwrap();
    let x = Var::from_tensor(&logits(DType::F32)).unwrap();
    let terms = [
        ("ce", ce_ssc(x.as_tensor(), &t, &w).unwrap()),
        ("sem_scal", sem_scal(x.as_tensor(), &t).unwrap()),
        ("geo_scal", geo_scal(x.as_tensor(), &t).unwrap()),
        (
            "frustum",
            frustum_proportion(x.as_tensor(), &masks, &counts).unwrap(),
        ),
    ];
    for (name, loss) in terms {
        assert_eq!(scalar(&loss), 0.0, "{name}");
        let g = loss.backward().unwrap();
        let g = values(g.get(&x).unwrap_or_else(|| panic!("{name}: no gradient")));
        assert!(g.iter().all(|v| *v == 0.0), "{name}: gradient not zero");
    }
    let all = Losses {
        relation: false,
        ..Losses::ALL
    }
    .total(&LossInputs {
        logits: x.as_tensor(),
        target: &t,
        class_weights: Some(&w),
        frustum_masks: Some(&masks),
        frustum_class_counts: Some(&counts),
        p_logits: None,
        cp_matrices: None,
    })
    .unwrap();
    assert_eq!(scalar(&all.total), 0.0);
    let g = all.total.backward().unwrap();
    assert!(values(g.get(&x).unwrap()).iter().all(|v| *v == 0.0));
}

#[test]
fn relation_without_positives() {
    let (b, r, s, n) = (2, 3, 4, 5);
    let x: Vec<f64> = (0..b * r * s * n)
        .map(|i| ((i as f64) * 1.3).cos() * 3.0)
        .collect();
    // Relation 1 has no positive; the others some.
    let y: Vec<f64> = (0..b * r * n * s)
        .map(|i| {
            let rel = (i / (n * s)) % r;
            if rel == 1 {
                0.0
            } else {
                f64::from(i % 3 == 0)
            }
        })
        .collect();
    let want = oracle::relation(&x, &y, b, r, s, n);
    let cp = Tensor::from_vec(
        y.iter().map(|&v| v as u8).collect::<Vec<_>>(),
        (b, r, n, s),
        &Device::Cpu,
    )
    .unwrap();
    for (dtype, tol) in [(DType::F64, 1e-12), (DType::F32, 1e-5)] {
        let p = Var::from_tensor(
            &Tensor::from_vec(x.clone(), (b, r, s, n), &Device::Cpu)
                .unwrap()
                .to_dtype(dtype)
                .unwrap(),
        )
        .unwrap();
        let loss = relation_bce(p.as_tensor(), &cp).unwrap();
        let got = scalar(&loss);
        assert!(
            (got - want).abs() <= tol * want,
            "{dtype:?}: {got} vs {want}"
        );
        let g = values(loss.backward().unwrap().get(&p).unwrap());
        assert!(g.iter().all(|v| v.is_finite()));
        // With no positive, the gradient of relation 1 is sigmoid(x) / M > 0 everywhere.
        let m = (b * r * s * n) as f64;
        for bi in 0..b {
            for j in 0..s * n {
                let i = (bi * r + 1) * s * n + j;
                let sig = 1.0 / (1.0 + (-x[i]).exp());
                assert!((g[i] - sig / m).abs() <= 1e-6 / m, "entry {i}");
            }
        }
    }
}

#[test]
fn scene_without_occupied_voxels() {
    let labels: Vec<u8> = (0..B * V)
        .map(|i| if i % 5 == 0 { 255 } else { 0 })
        .collect();
    let t = target(&labels);
    let p = probs();
    // Only the specificity term remains (the other two would divide by zero).
    check("geo_scal", oracle::geo_scal(&p, &labels), |x| {
        geo_scal(x, &t).unwrap()
    });
    check("sem_scal", oracle::sem_scal(&p, &labels, C), |x| {
        sem_scal(x, &t).unwrap()
    });
}

#[test]
fn spatial_layout_is_free() {
    // The losses only need (B, C, spatial...): a 2D grid works as a 3D one.
    let labels = labels_without_class_3();
    let x3 = logits(DType::F64);
    let x2 = x3.reshape((B, C, 6, 2)).unwrap();
    let t3 = target(&labels);
    let t2 = t3.reshape((B, 6, 2)).unwrap();
    let a = scalar(&sem_scal(&x3, &t3).unwrap());
    let b = scalar(&sem_scal(&x2, &t2).unwrap());
    assert_eq!(a, b);
    let _ = SPATIAL;
}
