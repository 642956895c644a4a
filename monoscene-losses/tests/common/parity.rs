//! Parity checks against the reference fixtures, shared by `reference.rs` (the default
//! backend) and `composed_reference.rs` (the composed-operations backend).
#![allow(dead_code)]

use std::collections::HashMap;

use candle_core::{DType, Tensor, Var};
use monoscene_losses::{
    ce_ssc, frustum_proportion, geo_scal, relation_bce, sem_scal, LossInputs, Losses, Scope,
    SscMetrics,
};

use super::*;

const LOSS_REL: f64 = 1e-5;
const GRAD_TOL: f64 = 1e-4;
const GRAD_SCALED: f64 = 1e-5;

pub struct Case<'a> {
    pub name: &'static str,
    pub m: &'a HashMap<String, Tensor>,
}

impl Case<'_> {
    pub fn t(&self, field: &str) -> &Tensor {
        get(self.m, &format!("{}.{field}", self.name))
    }
    fn masks(&self) -> Tensor {
        let n_f = self.t("frustums_class_dists").dims()[1];
        frustum_masks(self.t("frustum_id"), self.t("target"), n_f)
    }
    fn want_loss(&self, term: &str) -> f64 {
        scalar(self.t(&format!("loss.{term}")))
    }
}

/// Runs `f` on a fresh logits variable and checks its value and gradient.
fn check_voxel_term(case: &Case, term: &str, f: impl Fn(&Tensor) -> Tensor) {
    let logits = Var::from_tensor(case.t("logits")).unwrap();
    let loss = f(logits.as_tensor());
    assert_eq!(loss.dims(), &[] as &[usize], "{term}: scalar loss");
    let err = assert_rel(
        &format!("{} {term}", case.name),
        scalar(&loss),
        case.want_loss(term),
        LOSS_REL,
    );
    let grads = loss.backward().unwrap();
    let g = grads.get(&logits).expect("gradient of the logits");
    let gerr = assert_grad(
        &format!("{} grad_logits.{term}", case.name),
        g,
        case.t(&format!("grad_logits.{term}")),
        GRAD_TOL,
        GRAD_SCALED,
    );
    eprintln!(
        "{} {term}: loss rel err {err:.2e}, grad err / max|g| {gerr:.2e}",
        case.name
    );
}

pub fn check_case(case: &Case, full_p_grad: bool) {
    let target = case.t("target");
    let weights = case.t("class_weights");
    check_voxel_term(case, "CE_ssc_loss", |l| ce_ssc(l, target, weights).unwrap());
    check_voxel_term(case, "sem_scal_loss", |l| sem_scal(l, target).unwrap());
    check_voxel_term(case, "geo_scal_loss", |l| geo_scal(l, target).unwrap());
    let masks = case.masks();
    let counts = case.t("frustums_class_dists");
    check_voxel_term(case, "fp_loss", |l| {
        frustum_proportion(l, &masks, counts).unwrap()
    });

    // Relation term alone.
    let p = Var::from_tensor(case.t("P_logits")).unwrap();
    let cp = case.t("CP_mega_matrices");
    let rel = relation_bce(p.as_tensor(), cp).unwrap();
    let err = assert_rel(
        &format!("{} relation_loss", case.name),
        scalar(&rel),
        case.want_loss("relation_loss"),
        LOSS_REL,
    );
    let grads = rel.backward().unwrap();
    let gp = grads.get(&p).expect("gradient of P_logits");
    let gerr = check_p_grad(case, gp, full_p_grad, "relation_loss");
    eprintln!(
        "{} relation_loss: loss rel err {err:.2e}, grad err / max|g| {gerr:.2e}",
        case.name
    );

    // Everything together, as the training step.
    let logits = Var::from_tensor(case.t("logits")).unwrap();
    let p = Var::from_tensor(case.t("P_logits")).unwrap();
    let terms = Losses::ALL
        .total(&LossInputs {
            logits: logits.as_tensor(),
            target,
            class_weights: Some(weights),
            frustum_masks: Some(&masks),
            frustum_class_counts: Some(counts),
            p_logits: Some(p.as_tensor()),
            cp_matrices: Some(cp),
        })
        .unwrap();
    let pairs = [
        ("CE_ssc_loss", terms.ce.as_ref()),
        ("sem_scal_loss", terms.sem_scal.as_ref()),
        ("geo_scal_loss", terms.geo_scal.as_ref()),
        ("fp_loss", terms.frustum.as_ref()),
        ("relation_loss", terms.relation.as_ref()),
        ("total", Some(&terms.total)),
    ];
    for (name, t) in pairs {
        let t = t.unwrap_or_else(|| panic!("term {name} missing from total()"));
        assert_rel(
            &format!("{} total() {name}", case.name),
            scalar(t),
            case.want_loss(name),
            LOSS_REL,
        );
    }
    let grads = terms.total.backward().unwrap();
    let gerr = assert_grad(
        &format!("{} grad_logits.total", case.name),
        grads.get(&logits).expect("gradient of the logits"),
        case.t("grad_logits.total"),
        GRAD_TOL,
        GRAD_SCALED,
    );
    let gperr = check_p_grad(
        case,
        grads.get(&p).expect("gradient of P"),
        full_p_grad,
        "total",
    );
    eprintln!(
        "{} total: grad_logits err / max|g| {gerr:.2e}, grad_P err / max|g| {gperr:.2e}",
        case.name
    );
}

/// The gradient of P_logits against the full reference tensor, or (crate fixture) against
/// its stored batch item 0 (`grad_P_logits.total` equals `grad_P_logits.relation_loss`).
pub fn check_p_grad(case: &Case, g: &Tensor, full: bool, term: &str) -> f64 {
    let what = format!("{} grad_P_logits.{term}", case.name);
    if full {
        assert_grad(
            &what,
            g,
            case.t(&format!("grad_P_logits.{term}")),
            GRAD_TOL,
            GRAD_SCALED,
        )
    } else {
        let want = case.t("grad_P_logits.relation_loss.batch0");
        assert_grad(
            &what,
            &g.narrow(0, 0, 1).unwrap(),
            want,
            GRAD_TOL,
            GRAD_SCALED,
        )
    }
}

pub fn check_metrics(case: &Case) {
    let mut metrics = SscMetrics::new(case.t("class_weights").dims()[0]);
    metrics
        .add_batch(case.t("logits"), case.t("target"), None)
        .unwrap();
    let s = metrics.stats(Scope::Whole).unwrap();
    let want_iou = values(case.t("metrics.iou_ssc"));
    assert_eq!(s.iou_per_class.len(), want_iou.len());
    for (c, (g, w)) in s.iou_per_class.iter().zip(&want_iou).enumerate() {
        assert!(
            (g - w).abs() <= 1e-6,
            "{} iou_ssc[{c}]: {g} vs {w}",
            case.name
        );
    }
    let sc = values(case.t("metrics.sc"));
    let got = [s.precision, s.recall, s.iou, s.miou];
    for (i, (g, w)) in got.iter().zip(&sc).enumerate() {
        assert!((g - w).abs() <= 1e-6, "{} sc[{i}]: {g} vs {w}", case.name);
    }
    // Class ids instead of scores give the same counts, in every integer dtype.
    let labels = case.t("logits").argmax(1).unwrap();
    for dt in [DType::U8, DType::U32, DType::I64] {
        let mut m2 = SscMetrics::new(want_iou.len());
        m2.add_batch(
            &labels.to_dtype(dt).unwrap(),
            &case.t("target").to_dtype(dt).unwrap(),
            None,
        )
        .unwrap();
        assert_eq!(m2.stats(Scope::Whole).unwrap(), s, "{dt:?} labels");
    }
}
