//! The reference fixtures' synthetic weights: every state-dict entry is a deterministic
//! function of its key and shape (FNV-1a 64 of the key seeds a SplitMix64 stream of uniforms
//! in [-1, 1), mapped by the key's ending), so whole networks are rebuilt without weight files.

use candle_core::{DType, Device, Shape, Tensor, Var};
use candle_nn::{var_builder::SimpleBackend, VarBuilder, VarMap};
use rayon::prelude::*;

/// FNV-1a 64 of `s`.
pub fn fnv1a64(s: &str) -> u64 {
    let mut h: u64 = 0xCBF2_9CE4_8422_2325;
    for b in s.as_bytes() {
        h ^= *b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01B3);
    }
    h
}

/// The `i`-th (1-based) uniform in [-1, 1) of the stream seeded by `seed`.
#[inline]
fn uniform(seed: u64, i: u64) -> f64 {
    let mut z = seed.wrapping_add(i.wrapping_mul(0x9E37_79B9_7F4A_7C15));
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    let u = (z >> 11) as f64 * (1.0 / (1u64 << 53) as f64);
    2.0 * u - 1.0
}

/// How a key's values are mapped from the uniforms `v`.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Rule {
    Zero,
    Affine { scale: f64, offset: f64 },
}

fn rule(key: &str, dims: &[usize]) -> Rule {
    let n: usize = dims.iter().product();
    if key.ends_with("num_batches_tracked") {
        Rule::Zero
    } else if key.ends_with("running_var") {
        Rule::Affine {
            scale: 0.25,
            offset: 1.0,
        }
    } else if key.ends_with("running_mean") {
        Rule::Affine {
            scale: 0.1,
            offset: 0.0,
        }
    } else if key.ends_with("bias") {
        Rule::Affine {
            scale: 0.05,
            offset: 0.0,
        }
    } else if dims.len() == 1 {
        Rule::Affine {
            scale: 0.1,
            offset: 1.0,
        }
    } else {
        let fan_in = n / dims.first().copied().unwrap_or(1).max(1);
        Rule::Affine {
            scale: (3.0 / fan_in.max(1) as f64).sqrt(),
            offset: 0.0,
        }
    }
}

/// The synthetic values of state-dict entry `key` with shape `dims`, row-major, as f32.
pub fn synthetic_values(key: &str, dims: &[usize]) -> Vec<f32> {
    let n: usize = dims.iter().product();
    let seed = fnv1a64(key);
    match rule(key, dims) {
        Rule::Zero => vec![0.0; n],
        Rule::Affine { scale, offset } => {
            let mut out = vec![0f32; n];
            out.par_chunks_mut(1 << 16)
                .enumerate()
                .for_each(|(c, chunk)| {
                    let base = (c << 16) as u64;
                    for (j, o) in chunk.iter_mut().enumerate() {
                        *o = (offset + scale * uniform(seed, base + j as u64 + 1)) as f32;
                    }
                });
            out
        }
    }
}

/// The synthetic tensor of `key` with shape `shape` (`num_batches_tracked` as i64 zeros,
/// everything else f32 converted to `dtype`).
pub fn synthetic_tensor(
    key: &str,
    shape: impl Into<Shape>,
    dtype: DType,
    device: &Device,
) -> candle_core::Result<Tensor> {
    let shape = shape.into();
    if key.ends_with("num_batches_tracked") {
        return Tensor::zeros(shape, DType::I64, device);
    }
    let v = synthetic_values(key, shape.dims());
    Tensor::from_vec(v, shape, device)?.to_dtype(dtype)
}

/// A [`SimpleBackend`] that makes the synthetic value of whatever key and shape a model asks
/// for, so `Model::new(cfg, synthetic_var_builder(..))` rebuilds the reference's synthetic
/// network (keys are relative to the builder's root, as in the fixtures).
#[derive(Clone, Copy, Debug, Default)]
pub struct SyntheticBackend;

impl SimpleBackend for SyntheticBackend {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        synthetic_tensor(name, s, dtype, dev)
    }

    fn get_unchecked(&self, name: &str, _: DType, _: &Device) -> candle_core::Result<Tensor> {
        candle_core::bail!("synthetic weights need a shape for {name}")
    }

    fn contains_tensor(&self, _name: &str) -> bool {
        true
    }
}

/// A [`VarBuilder`] over [`SyntheticBackend`] (constant tensors: no gradients tracked, the
/// cheapest way to run a synthetic network in eval mode).
pub fn synthetic_var_builder(dtype: DType, device: &Device) -> VarBuilder<'static> {
    VarBuilder::from_backend(Box::new(SyntheticBackend), dtype, device.clone())
}

/// A [`VarMap`] holding the synthetic value of every key of `shapes` as a variable (for
/// training and gradients); build the model with `VarBuilder::from_varmap`.
pub fn synthetic_varmap<'a>(
    shapes: impl IntoIterator<Item = (&'a String, &'a Vec<usize>)>,
    dtype: DType,
    device: &Device,
) -> candle_core::Result<VarMap> {
    let varmap = VarMap::new();
    {
        let mut data = varmap
            .data()
            .lock()
            .map_err(|_| candle_core::Error::Msg("varmap lock poisoned".into()))?;
        for (k, s) in shapes {
            if k.ends_with("num_batches_tracked") {
                continue;
            }
            let t = synthetic_tensor(k, s.as_slice(), dtype, device)?;
            data.insert(k.clone(), Var::from_tensor(&t)?);
        }
    }
    Ok(varmap)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn worked_example_of_the_reference_readme() {
        assert_eq!(fnv1a64("conv_stem.weight"), 0x4f27_14ee_7941_f359);
        let v = synthetic_values("conv_stem.weight", &[64, 3, 3, 3]);
        let want = [
            -0.02032707f32,
            -0.04586547,
            -0.16353802,
            -0.30233443,
            0.31294197,
        ];
        for (a, b) in v.iter().zip(want) {
            assert!((a - b).abs() < 1e-7, "{a} vs {b}");
        }
        // Chunked generation matches the sequential definition past a chunk boundary.
        let big = synthetic_values("x.weight", &[3, 70000]);
        let seed = fnv1a64("x.weight");
        let s = (3.0f64 / 70000.0).sqrt();
        for i in [0usize, 65535, 65536, 209999] {
            assert_eq!(big[i], (s * uniform(seed, i as u64 + 1)) as f32);
        }
    }

    #[test]
    fn rules_by_key_ending() {
        let rv = synthetic_values("bn.running_var", &[100]);
        assert!(rv.iter().all(|v| (0.75..=1.25).contains(v)));
        let rm = synthetic_values("bn.running_mean", &[100]);
        assert!(rm.iter().all(|v| v.abs() <= 0.1));
        let b = synthetic_values("conv.bias", &[100]);
        assert!(b.iter().all(|v| v.abs() <= 0.05));
        let w = synthetic_values("bn.weight", &[100]);
        assert!(w.iter().all(|v| (0.9..=1.1).contains(v)));
        assert!(synthetic_values("bn.num_batches_tracked", &[])
            .iter()
            .all(|v| *v == 0.0));
    }
}
