//! Parity with the PyTorch reference (`losses.safetensors`): every loss term and the total
//! within 1e-5 relative, the gradients w.r.t. the logits and the relation logits within
//! 1e-4 * max(1, max|g|) (and, to be meaningful for these small gradients, within 1e-5 of
//! max|g|), the metrics of the argmax prediction to 1e-6.
//!
//! `nyu_like` runs from the crate's own fixture; `kitti_like` (and the full `nyu_like`
//! relation gradient) from `MONOSCENE_FIXTURES` (default `../shared/reference` next to the
//! workspace), skipped loudly when absent.

mod common;

use candle_core::{DType, Var};
use common::parity::{check_case, check_metrics, check_p_grad, Case};
use common::*;
use monoscene_losses::{ce_ssc, geo_scal, relation_bce, sem_scal};

#[test]
fn nyu_like_matches_reference() {
    let m = local_fixture();
    let case = Case {
        name: "nyu_like",
        m: &m,
    };
    check_case(&case, false);
    check_metrics(&case);
}

#[test]
fn kitti_like_matches_reference() {
    let Some(m) = full_fixture() else { return };
    let case = Case {
        name: "kitti_like",
        m: &m,
    };
    check_case(&case, true);
    check_metrics(&case);
}

#[test]
fn nyu_like_full_relation_gradient_matches_reference() {
    let Some(m) = full_fixture() else { return };
    let case = Case {
        name: "nyu_like",
        m: &m,
    };
    let p = Var::from_tensor(case.t("P_logits")).unwrap();
    let rel = relation_bce(p.as_tensor(), case.t("CP_mega_matrices")).unwrap();
    let grads = rel.backward().unwrap();
    check_p_grad(&case, grads.get(&p).unwrap(), true, "relation_loss");
    check_p_grad(&case, grads.get(&p).unwrap(), true, "total");
}

#[test]
fn targets_in_every_integer_dtype_give_the_same_losses() {
    let m = local_fixture();
    let case = Case {
        name: "nyu_like",
        m: &m,
    };
    let logits = case.t("logits");
    let w = case.t("class_weights");
    let base = [
        scalar(&ce_ssc(logits, case.t("target"), w).unwrap()),
        scalar(&sem_scal(logits, case.t("target")).unwrap()),
        scalar(&geo_scal(logits, case.t("target")).unwrap()),
    ];
    for dt in [DType::U32, DType::I64, DType::I32] {
        let t = case.t("target").to_dtype(dt).unwrap();
        let got = [
            scalar(&ce_ssc(logits, &t, w).unwrap()),
            scalar(&sem_scal(logits, &t).unwrap()),
            scalar(&geo_scal(logits, &t).unwrap()),
        ];
        assert_eq!(got, base, "{dt:?}");
    }
}
