//! Bad inputs give a clear error naming the argument and what is wrong (never a panic or a
//! NaN), and nothing is accumulated by a failed metrics batch.

use candle_core::{DType, Device, Tensor};
use monoscene_losses::{
    ce_ssc, frustum_proportion, geo_scal, relation_bce, sem_scal, Error, LossInputs, Losses, Scope,
    SscMetrics,
};

fn dev() -> Device {
    Device::Cpu
}

fn logits() -> Tensor {
    Tensor::zeros((1, 3, 2, 2, 2), DType::F32, &dev()).unwrap()
}

fn target() -> Tensor {
    Tensor::new(&[[[[0u8, 1], [2, 255]], [[1, 1], [0, 2]]]], &dev()).unwrap()
}

fn weights() -> Tensor {
    Tensor::new(&[1f32, 1., 1.], &dev()).unwrap()
}

fn msg(e: Error) -> String {
    e.to_string()
}

#[test]
fn target_shape_and_labels() {
    let bad_shape = Tensor::zeros((1, 2, 2), DType::U8, &dev()).unwrap();
    let e = sem_scal(&logits(), &bad_shape).unwrap_err();
    assert!(matches!(e, Error::Shape { arg: "target", .. }), "{e}");
    assert!(msg(e).contains("[1, 2, 2, 2]"));

    let mut labels = vec![0u8; 8];
    labels[5] = 7;
    let t = Tensor::from_vec(labels, (1, 2, 2, 2), &dev()).unwrap();
    let e = geo_scal(&logits(), &t).unwrap_err();
    match &e {
        Error::Label {
            arg,
            value,
            index,
            n_classes,
            ..
        } => assert_eq!((*arg, *value, *index, *n_classes), ("target", 7, 5, 3)),
        other => panic!("{other}"),
    }
    assert!(msg(e).contains("255"));

    let neg = Tensor::new(&[[[[0i64, -1], [0, 0]], [[0, 0], [0, 0]]]], &dev()).unwrap();
    assert!(matches!(
        ce_ssc(&logits(), &neg, &weights()).unwrap_err(),
        Error::Label { value: -1, .. }
    ));

    let float_target = target().to_dtype(DType::F32).unwrap();
    assert!(matches!(
        sem_scal(&logits(), &float_target).unwrap_err(),
        Error::DType { arg: "target", .. }
    ));
}

#[test]
fn logits_shape_and_dtype() {
    let rank2 = Tensor::zeros((3, 8), DType::F32, &dev()).unwrap();
    assert!(matches!(
        sem_scal(&rank2, &target()).unwrap_err(),
        Error::Shape { arg: "logits", .. }
    ));
    let ints = Tensor::zeros((1, 3, 2, 2, 2), DType::U8, &dev()).unwrap();
    assert!(matches!(
        sem_scal(&ints, &target()).unwrap_err(),
        Error::DType { arg: "logits", .. }
    ));
}

#[test]
fn class_weights() {
    let short = Tensor::new(&[1f32, 1.], &dev()).unwrap();
    assert!(matches!(
        ce_ssc(&logits(), &target(), &short).unwrap_err(),
        Error::Shape {
            arg: "class_weights",
            ..
        }
    ));
    let negative = Tensor::new(&[1f32, -1., 1.], &dev()).unwrap();
    let e = ce_ssc(&logits(), &target(), &negative).unwrap_err();
    assert!(matches!(
        e,
        Error::Value {
            arg: "class_weights",
            ..
        }
    ));
    assert!(msg(e).contains("class 1"));
    let nan = Tensor::new(&[1f32, f32::NAN, 1.], &dev()).unwrap();
    assert!(ce_ssc(&logits(), &target(), &nan).is_err());
}

#[test]
fn frustum_inputs() {
    let counts = Tensor::zeros((1, 2, 3), DType::F32, &dev()).unwrap();
    let bad_masks = Tensor::zeros((1, 2, 2, 2), DType::U8, &dev()).unwrap();
    assert!(matches!(
        frustum_proportion(&logits(), &bad_masks, &counts).unwrap_err(),
        Error::Shape {
            arg: "frustum_masks",
            ..
        }
    ));
    let masks = Tensor::ones((1, 2, 2, 2, 2), DType::U8, &dev()).unwrap();
    let bad_counts = Tensor::zeros((1, 3, 3), DType::F32, &dev()).unwrap();
    assert!(matches!(
        frustum_proportion(&logits(), &masks, &bad_counts).unwrap_err(),
        Error::Shape {
            arg: "frustum_class_counts",
            ..
        }
    ));
    let negative = Tensor::new(&[[[1f32, -2., 0.], [0., 0., 0.]]], &dev()).unwrap();
    assert!(matches!(
        frustum_proportion(&logits(), &masks, &negative).unwrap_err(),
        Error::Value {
            arg: "frustum_class_counts",
            ..
        }
    ));
    let float_masks = masks.to_dtype(DType::F32).unwrap();
    assert!(matches!(
        frustum_proportion(&logits(), &float_masks, &counts).unwrap_err(),
        Error::DType {
            arg: "frustum_masks",
            ..
        }
    ));
}

#[test]
fn relation_inputs() {
    let p = Tensor::zeros((1, 2, 3, 4), DType::F32, &dev()).unwrap();
    let not_transposed = Tensor::zeros((1, 2, 3, 4), DType::U8, &dev()).unwrap();
    let e = relation_bce(&p, &not_transposed).unwrap_err();
    assert!(matches!(
        e,
        Error::Shape {
            arg: "cp_matrices",
            ..
        }
    ));
    assert!(msg(e).contains("(1, 2, 4, 3)"));
    let negative = Tensor::full(-1i64, (1, 2, 4, 3), &dev()).unwrap();
    assert!(matches!(
        relation_bce(&p, &negative).unwrap_err(),
        Error::Value {
            arg: "cp_matrices",
            ..
        }
    ));
    let rank3 = Tensor::zeros((2, 3, 4), DType::F32, &dev()).unwrap();
    assert!(matches!(
        relation_bce(&rank3, &not_transposed).unwrap_err(),
        Error::Shape {
            arg: "p_logits",
            ..
        }
    ));
}

#[test]
fn total_needs_its_inputs() {
    let (l, t, w) = (logits(), target(), weights());
    let inputs = LossInputs {
        logits: &l,
        target: &t,
        class_weights: Some(&w),
        frustum_masks: None,
        frustum_class_counts: None,
        p_logits: None,
        cp_matrices: None,
    };
    let e = Losses::ALL.total(&inputs).unwrap_err();
    assert!(
        matches!(
            e,
            Error::MissingInput {
                term: "frustum",
                input: "frustum_masks"
            }
        ),
        "{e}"
    );
    let e = Losses {
        frustum: false,
        ..Losses::ALL
    }
    .total(&inputs)
    .unwrap_err();
    assert!(
        matches!(
            e,
            Error::MissingInput {
                term: "relation",
                ..
            }
        ),
        "{e}"
    );
    assert!(matches!(
        Losses::NONE.total(&inputs).unwrap_err(),
        Error::NoTermEnabled
    ));
    let no_weights = LossInputs {
        class_weights: None,
        ..inputs
    };
    assert!(matches!(
        Losses {
            ce: true,
            ..Losses::NONE
        }
        .total(&no_weights)
        .unwrap_err(),
        Error::MissingInput { term: "ce", .. }
    ));
    // Only the enabled terms are computed and summed.
    let only_geo = Losses {
        geo_scal: true,
        ..Losses::NONE
    }
    .total(&no_weights)
    .unwrap();
    assert!(only_geo.ce.is_none() && only_geo.sem_scal.is_none());
    let geo = geo_scal(&l, &t).unwrap();
    let (a, b) = (
        only_geo.total.to_scalar::<f32>().unwrap(),
        geo.to_scalar::<f32>().unwrap(),
    );
    assert_eq!(a, b);
    assert_eq!(only_geo.named().len(), 1);
}

#[test]
fn metrics_inputs() {
    let mut m = SscMetrics::new(3);
    let t = target();
    let wrong = Tensor::zeros((1, 2, 2), DType::U8, &dev()).unwrap();
    assert!(matches!(
        m.add_batch(&wrong, &t, None).unwrap_err(),
        Error::Shape {
            arg: "prediction",
            ..
        }
    ));
    let scores_wrong_c = Tensor::zeros((1, 4, 2, 2, 2), DType::F32, &dev()).unwrap();
    assert!(matches!(
        m.add_batch(&scores_wrong_c, &t, None).unwrap_err(),
        Error::Shape {
            arg: "prediction",
            ..
        }
    ));
    let out_of_range = Tensor::full(3u8, (1, 2, 2, 2), &dev()).unwrap();
    assert!(matches!(
        m.add_batch(&out_of_range, &t, None).unwrap_err(),
        Error::Label {
            arg: "prediction",
            ..
        }
    ));
    let fov = Tensor::zeros((1, 8), DType::U8, &dev()).unwrap();
    assert!(matches!(
        m.add_batch(&t.clone().minimum(2.0).unwrap(), &t, Some(&fov))
            .unwrap_err(),
        Error::Shape {
            arg: "fov_mask",
            ..
        }
    ));
    // Nothing was accumulated by the failed batches.
    assert_eq!(m.batches(), 0);
    assert_eq!(m.stats(Scope::Whole).unwrap().completion_tp, 0);
}
