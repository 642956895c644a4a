//! Parity of `monoscene_model::ops` with PyTorch: every case of the reference's
//! `ops.safetensors` (outputs and all gradients of `sum(y * ygrad)`), within
//! max|a - b| <= 1e-4 * max(1, max|b|).

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{ModuleT, VarBuilder};
use monoscene_model::ops::*;
use serde_json::Value;
use std::collections::HashMap;

const FIXTURE: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/tests/fixtures/ops.safetensors"
);

struct Fixture {
    t: HashMap<String, Tensor>,
    cases: serde_json::Map<String, Value>,
}

fn load() -> Fixture {
    let t = candle_core::safetensors::load(FIXTURE, &Device::Cpu).unwrap();
    let bytes = std::fs::read(FIXTURE).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let cases = header["__metadata__"]["cases"].as_str().unwrap();
    let cases: Value = serde_json::from_str(cases).unwrap();
    Fixture {
        t,
        cases: cases.as_object().unwrap().clone(),
    }
}

impl Fixture {
    fn get(&self, k: &str) -> &Tensor {
        self.t.get(k).unwrap_or_else(|| panic!("fixture lacks {k}"))
    }
    fn opt(&self, k: &str) -> Option<&Tensor> {
        self.t.get(k)
    }
}

fn close(name: &str, a: &Tensor, b: &Tensor) {
    assert_eq!(a.dims(), b.dims(), "{name}: shape");
    let a = a.to_dtype(DType::F32).unwrap().flatten_all().unwrap();
    let b = b.to_dtype(DType::F32).unwrap().flatten_all().unwrap();
    let diff = (&a - &b).unwrap().abs().unwrap().max(0).unwrap();
    let diff: f32 = diff.to_scalar().unwrap();
    let scale: f32 = b.abs().unwrap().max(0).unwrap().to_scalar().unwrap();
    let tol = 1e-4 * scale.max(1.0);
    assert!(diff <= tol, "{name}: max|a-b| = {diff:e} > {tol:e}");
    eprintln!("{name}: max|a-b| = {diff:.2e} (tol {tol:.1e})");
}

fn arr3(v: &Value) -> [usize; 3] {
    match v {
        Value::Array(a) => [0, 1, 2].map(|i| a[i].as_u64().unwrap() as usize),
        v => [v.as_u64().unwrap() as usize; 3],
    }
}

/// Runs `f(x, w, bias)` with gradients and checks y and every gradient present in the fixture.
fn check(
    fx: &Fixture,
    case: &str,
    f: impl Fn(&Tensor, Option<&Tensor>, Option<&Tensor>) -> Tensor,
) {
    let x = Var::from_tensor(fx.get(&format!("{case}.x"))).unwrap();
    let w = fx
        .opt(&format!("{case}.weight"))
        .map(|t| Var::from_tensor(t).unwrap());
    let b = fx
        .opt(&format!("{case}.bias"))
        .map(|t| Var::from_tensor(t).unwrap());
    let y = f(
        x.as_tensor(),
        w.as_ref().map(|v| v.as_tensor()),
        b.as_ref().map(|v| v.as_tensor()),
    );
    close(&format!("{case}.y"), &y, fx.get(&format!("{case}.y")));
    let ygrad = fx.get(&format!("{case}.ygrad"));
    let loss = (&y * ygrad).unwrap().sum_all().unwrap();
    let grads = loss.backward().unwrap();
    close(
        &format!("{case}.grad.x"),
        grads.get(&x).unwrap(),
        fx.get(&format!("{case}.grad.x")),
    );
    if let Some(w) = &w {
        close(
            &format!("{case}.grad.weight"),
            grads.get(w).unwrap(),
            fx.get(&format!("{case}.grad.weight")),
        );
    }
    if let Some(b) = &b {
        close(
            &format!("{case}.grad.bias"),
            grads.get(b).unwrap(),
            fx.get(&format!("{case}.grad.bias")),
        );
    }
}

#[test]
fn conv3d_cases() {
    let fx = load();
    let mut n = 0;
    for (case, p) in fx.cases.iter().filter(|(k, _)| k.starts_with("conv3d_")) {
        let cfg = Conv3dConfig {
            stride: arr3(&p["s"]),
            padding: arr3(&p["p"]),
            dilation: arr3(&p["dil"]),
            groups: 1,
        };
        check(&fx, case, |x, w, b| conv3d(x, w.unwrap(), b, cfg).unwrap());
        n += 1;
    }
    assert!(n >= 6, "expected the six conv3d cases, found {n}");
}

#[test]
fn conv_transpose3d_case() {
    let fx = load();
    let p = &fx.cases["conv_transpose3d_k3_s2_p1_op1"];
    let cfg = ConvTranspose3dConfig {
        stride: arr3(&p["s"]),
        padding: arr3(&p["p"]),
        output_padding: arr3(&p["op"]),
        ..Default::default()
    };
    check(&fx, "conv_transpose3d_k3_s2_p1_op1", |x, w, b| {
        conv_transpose3d(x, w.unwrap(), b, cfg).unwrap()
    });
}

#[test]
fn avg_pool3d_cases() {
    let fx = load();
    let mut n = 0;
    for (case, p) in fx.cases.iter().filter(|(k, _)| k.starts_with("avgpool3d_")) {
        let (k, s) = (arr3(&p["k"]), arr3(&p["s"]));
        check(&fx, case, |x, _, _| avg_pool3d(x, k, s).unwrap());
        n += 1;
    }
    assert_eq!(n, 3);
}

#[test]
fn conv2d_same_cases() {
    let fx = load();
    let mut n = 0;
    for (case, p) in fx
        .cases
        .iter()
        .filter(|(k, _)| k.starts_with("conv2d_same_"))
    {
        let s = p["s"].as_u64().unwrap() as usize;
        let g = p["groups"].as_u64().unwrap() as usize;
        check(&fx, case, |x, w, b| {
            conv2d_same(x, w.unwrap(), b, s, 1, g).unwrap()
        });
        n += 1;
    }
    assert_eq!(n, 4);
}

#[test]
fn bilinear_align_corners_cases() {
    let fx = load();
    let mut n = 0;
    for (case, p) in fx
        .cases
        .iter()
        .filter(|(k, _)| k.starts_with("bilinear_ac_"))
    {
        let size = p["size"].as_array().unwrap();
        let (h, w) = (
            size[0].as_u64().unwrap() as usize,
            size[1].as_u64().unwrap() as usize,
        );
        check(&fx, case, |x, _, _| resize_bilinear(x, h, w, true).unwrap());
        n += 1;
    }
    assert_eq!(n, 2);
}

#[test]
fn batch_norm_3d_eval_and_train() {
    let fx = load();
    let mut state = HashMap::new();
    for k in ["weight", "bias", "running_mean", "running_var"] {
        state.insert(k.to_string(), fx.get(&format!("bn3d.state.{k}")).clone());
    }
    let x = fx.get("bn3d.x");
    // Eval.
    let vb = VarBuilder::from_tensors(state.clone(), DType::F32, &Device::Cpu);
    let bn = BatchNorm::new(5, 1e-5, 0.1, vb).unwrap();
    close(
        "bn3d.eval.y",
        &bn.forward_t(x, false).unwrap(),
        fx.get("bn3d.eval.y"),
    );
    // Train: parameters as variables.
    let varmap = candle_nn::VarMap::new();
    {
        let mut data = varmap.data().lock().unwrap();
        for (k, v) in &state {
            data.insert(k.clone(), Var::from_tensor(v).unwrap());
        }
    }
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    let bn = BatchNorm::new(5, 1e-5, 0.1, vb).unwrap();
    let xv = Var::from_tensor(x).unwrap();
    let y = bn.forward_t(xv.as_tensor(), true).unwrap();
    close("bn3d.train.y", &y, fx.get("bn3d.train.y"));
    let loss = (&y * fx.get("bn3d.train.ygrad"))
        .unwrap()
        .sum_all()
        .unwrap();
    let grads = loss.backward().unwrap();
    let data = varmap.data().lock().unwrap();
    close(
        "bn3d.train.grad.x",
        grads.get(&xv).unwrap(),
        fx.get("bn3d.train.grad.x"),
    );
    for k in ["weight", "bias"] {
        close(
            &format!("bn3d.train.grad.{k}"),
            grads.get(&data[k]).unwrap(),
            fx.get(&format!("bn3d.train.grad.{k}")),
        );
    }
    // Running statistics after one step, both through the layer and in the VarMap.
    close(
        "running_mean_after",
        bn.running_mean(),
        fx.get("bn3d.train.running_mean_after"),
    );
    close(
        "running_var_after",
        bn.running_var(),
        fx.get("bn3d.train.running_var_after"),
    );
    close(
        "varmap running_var",
        data["running_var"].as_tensor(),
        fx.get("bn3d.train.running_var_after"),
    );
}
