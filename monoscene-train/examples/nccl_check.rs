//! The NCCL group on one GPU (the GPU check runs it; more ranks need more GPUs): a
//! communicator of one rank, its tensor all-reduce in f32 and f64 (a sum over one rank is the
//! tensor itself, in a new buffer on the same device), the gradient of a sum over the ranks,
//! and the time of an all-reduce of the full-size network's gradients (about 150 M values).
//! Prints one JSON line; exits non-zero when a check fails.
//!
//!     cargo run --release -p monoscene-train --features nccl --example nccl_check -- cuda:0

use candle_core::{DType, Tensor, Var};
use monoscene_model::dist::{sum_gradients, Collective};
use monoscene_train::nccl::NcclGroup;
use std::sync::Arc;
use std::time::Instant;

fn main() -> anyhow::Result<()> {
    let spec = std::env::args().nth(1).unwrap_or_else(|| "cuda:0".into());
    let dev = monoscene_model::device::parse(&spec)?;
    let group: Arc<dyn Collective> = Arc::new(NcclGroup::single(&dev)?);
    let mut failures = Vec::new();
    for dtype in [DType::F32, DType::F64] {
        let t = Tensor::randn(0f32, 1.0, (3, 1000), &dev)?.to_dtype(dtype)?;
        let s = group.all_reduce_tensor(&t)?;
        let same = (s.dims() == t.dims()) && s.device().same_device(&dev) && s.dtype() == dtype;
        let err = (&s - &t)?
            .abs()?
            .max_all()?
            .to_dtype(DType::F64)?
            .to_scalar::<f64>()?;
        if !same || err != 0.0 {
            failures.push(format!("{dtype:?} all-reduce: max error {err}"));
        }
    }
    let x = Var::from_tensor(&Tensor::new(&[1f32, 2.0, 3.0], &dev)?)?;
    let y = sum_gradients(group.clone(), x.as_tensor())?;
    let g = (y * 2.0)?.sum_all()?.backward()?;
    let gx = g
        .get(x.as_tensor())
        .map(|t| t.to_vec1::<f32>())
        .transpose()?;
    if gx.as_deref() != Some(&[2.0, 2.0, 2.0][..]) {
        failures.push(format!("gradient of a sum over the ranks: {gx:?}"));
    }
    group.barrier()?;
    let mut bytes = b"settings".to_vec();
    group.broadcast(0, &mut bytes)?;
    if bytes != b"settings" {
        failures.push("broadcast".into());
    }
    let big = Tensor::zeros(150_000_000, DType::F32, &dev)?;
    group
        .all_reduce_tensor(&big)?
        .sum_all()?
        .to_scalar::<f32>()?;
    let t0 = Instant::now();
    let runs = 5;
    for _ in 0..runs {
        group.all_reduce_tensor(&big)?;
    }
    group
        .all_reduce_tensor(&big)?
        .sum_all()?
        .to_scalar::<f32>()?;
    let secs = t0.elapsed().as_secs_f64() / (runs + 1) as f64;
    println!(
        "{}",
        serde_json::json!({
            "check": "nccl_one_rank",
            "device": monoscene_model::device::name(&dev),
            "ranks": group.size(),
            "all_reduce_150M_f32_s": (secs * 1e4).round() / 1e4,
            "failures": failures,
        })
    );
    if failures.is_empty() {
        Ok(())
    } else {
        anyhow::bail!("{} NCCL check(s) failed", failures.len())
    }
}
