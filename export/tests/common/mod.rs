//! Shared helpers of the export tests: finding onnxruntime and a Python with `onnx`,
//! deterministic inputs, running an exported model in onnxruntime and the same network in
//! candle, and comparing the two.

#![allow(dead_code)]

use anyhow::{anyhow, Context, Result};
use candle_core::{DType, Device, Tensor};
use monoscene_model::{weights, Config, MonoScene};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

/// A scratch directory for one test (removed and recreated).
pub fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("monoscene-export-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// The reference fixtures: `$MONOSCENE_FIXTURES`, else `../shared/reference` beside the
/// workspace; `None` (with a loud SKIPPED line) when absent.
pub fn fixtures_dir(test: &str) -> Option<PathBuf> {
    let dir = match std::env::var("MONOSCENE_FIXTURES") {
        Ok(d) if !d.is_empty() => PathBuf::from(d),
        _ => Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/reference"),
    };
    if dir.is_dir() {
        Some(dir)
    } else {
        eprintln!(
            "SKIPPED: {test}: fixture dir {} not found, set MONOSCENE_FIXTURES",
            dir.display()
        );
        None
    }
}

/// Pythons to ask, in order: `$MONOSCENE_PYTHON`, then `python3`.
fn pythons() -> Vec<String> {
    let mut v = Vec::new();
    if let Ok(p) = std::env::var("MONOSCENE_PYTHON") {
        if !p.is_empty() {
            v.push(p);
        }
    }
    v.push("python3".to_string());
    v
}

/// The onnxruntime shared library: `$ORT_DYLIB_PATH`, else the one of the `onnxruntime`
/// package of a Python.
fn ort_library() -> Option<PathBuf> {
    if let Ok(p) = std::env::var("ORT_DYLIB_PATH") {
        let p = PathBuf::from(p);
        if p.is_file() {
            return Some(p);
        }
        eprintln!("ORT_DYLIB_PATH={} is not a file", p.display());
    }
    let script = "import onnxruntime, os, glob; \
        print(sorted(glob.glob(os.path.join(os.path.dirname(onnxruntime.__file__), 'capi', 'libonnxruntime.so*')))[-1])";
    for py in pythons() {
        if let Ok(out) = Command::new(&py).args(["-c", script]).output() {
            if out.status.success() {
                let p = PathBuf::from(String::from_utf8_lossy(&out.stdout).trim());
                if p.is_file() {
                    return Some(p);
                }
            }
        }
    }
    None
}

/// The onnxruntime environment, loaded once per test binary; `None` (with a loud SKIPPED
/// line) when no onnxruntime library is found.
pub fn ort_env(test: &str) -> Option<&'static ort::environment::Environment> {
    static ENV: OnceLock<Option<ort::environment::Environment>> = OnceLock::new();
    let env = ENV.get_or_init(|| {
        let lib = ort_library()?;
        let builder = match ort::init_from(&lib) {
            Ok(b) => b,
            Err(e) => {
                eprintln!("cannot load {}: {e}", lib.display());
                return None;
            }
        };
        match builder.with_name("monoscene-export-tests").build() {
            Ok(env) => Some(env),
            Err(e) => {
                eprintln!("cannot create the onnxruntime environment: {e}");
                None
            }
        }
    });
    if env.is_none() {
        eprintln!(
            "SKIPPED: {test}: onnxruntime not found, set ORT_DYLIB_PATH (or MONOSCENE_PYTHON to a python with onnxruntime)"
        );
    }
    env.as_ref()
}

/// A Python that imports `onnx`; `None` (with a loud SKIPPED line) when there is none.
pub fn python_with_onnx(test: &str) -> Option<String> {
    for py in pythons() {
        if let Ok(out) = Command::new(&py).args(["-c", "import onnx"]).output() {
            if out.status.success() {
                return Some(py);
            }
        }
    }
    eprintln!("SKIPPED: {test}: no python with the onnx package, set MONOSCENE_PYTHON");
    None
}

/// Deterministic pseudo-random numbers (SplitMix64).
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform integer in [lo, hi).
    pub fn range(&mut self, lo: i64, hi: i64) -> i64 {
        lo + (self.uniform() * (hi - lo) as f64) as i64
    }
}

/// The network's inputs for one image.
pub struct Inputs {
    pub h: usize,
    pub w: usize,
    /// (1, 3, H, W) row-major.
    pub img: Vec<f32>,
    /// (N, 2) row-major: (x, y) per voxel.
    pub pix: Vec<i64>,
    /// (N).
    pub fov: Vec<bool>,
}

/// Random inputs for `cfg` at image size `h` x `w`: a normalised-looking image, about 70 %
/// of the voxels in view (the first four at the image corners, the last pixel column and
/// row included), the others at pixels anywhere, negative and past the image included.
pub fn random_inputs(cfg: &Config, h: usize, w: usize, seed: u64) -> Inputs {
    let mut rng = Rng::new(seed);
    let img = (0..3 * h * w)
        .map(|_| (rng.uniform() * 4.0 - 2.0) as f32)
        .collect();
    let n = cfg.n_voxels();
    let (wi, hi) = (w as i64, h as i64);
    let corners = [(0, 0), (wi - 1, 0), (0, hi - 1), (wi - 1, hi - 1)];
    let mut pix = Vec::with_capacity(2 * n);
    let mut fov = Vec::with_capacity(n);
    for v in 0..n {
        let (x, y, inside) = if v < corners.len() {
            (corners[v].0, corners[v].1, true)
        } else if rng.uniform() < 0.7 {
            (rng.range(0, wi), rng.range(0, hi), true)
        } else {
            (
                rng.range(-2 * wi, 3 * wi),
                rng.range(-2 * hi, 3 * hi),
                false,
            )
        };
        pix.push(x);
        pix.push(y);
        fov.push(inside);
    }
    Inputs {
        h,
        w,
        img,
        pix,
        fov,
    }
}

/// A tensor output: shape and values.
#[derive(Clone, Debug)]
pub struct Out {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// An exported model loaded in onnxruntime (2 intra-op threads, all graph optimizations).
pub struct OrtModel {
    session: ort::session::Session,
}

impl OrtModel {
    pub fn load(env: &ort::environment::Environment, path: &Path) -> Result<Self> {
        let session = ort::session::Session::builder(env)
            .map_err(|e| anyhow!("{e}"))?
            .with_intra_threads(2)
            .map_err(|e| anyhow!("{e}"))?
            .commit_from_file(path)
            .map_err(|e| anyhow!("{}: {e}", path.display()))?;
        Ok(Self { session })
    }

    /// Runs the model on `inp`; every output as f32.
    pub fn run(&mut self, inp: &Inputs) -> Result<HashMap<String, Out>> {
        use ort::value::Tensor as OrtTensor;
        let n = inp.fov.len();
        let img = OrtTensor::from_array(([1usize, 3, inp.h, inp.w], inp.img.clone()))?;
        let pix = OrtTensor::from_array(([n, 2usize], inp.pix.clone()))?;
        let fov = OrtTensor::from_array(([n], inp.fov.clone()))?;
        let outputs = self.session.run(ort::inputs! {
            "img" => img,
            "projected_pix" => pix,
            "fov_mask" => fov,
        })?;
        let mut res = HashMap::new();
        for (name, value) in outputs.iter() {
            let (shape, data) = value.try_extract_tensor::<f32>()?;
            res.insert(
                name.to_string(),
                Out {
                    shape: shape.iter().map(|&d| d as usize).collect(),
                    data: data.to_vec(),
                },
            );
        }
        Ok(res)
    }
}

/// Loads the exported model at `path` in onnxruntime and runs it once on `inp`.
pub fn run_ort(
    env: &ort::environment::Environment,
    path: &Path,
    inp: &Inputs,
) -> Result<HashMap<String, Out>> {
    OrtModel::load(env, path)?.run(inp)
}

/// The candle network's eval-mode outputs (`ssc_logit`, `p_logits`) on `inp`.
pub fn run_candle(model: &MonoScene, inp: &Inputs) -> Result<HashMap<String, Out>> {
    let dev = Device::Cpu;
    let n = inp.fov.len();
    let img = Tensor::from_vec(inp.img.clone(), (1, 3, inp.h, inp.w), &dev)?;
    let pix = Tensor::from_vec(inp.pix.clone(), (n, 2), &dev)?;
    let fov: Vec<u8> = inp.fov.iter().map(|&b| b as u8).collect();
    let fov = Tensor::from_vec(fov, n, &dev)?;
    let out = model.forward_t(&img, &pix, &fov, false)?;
    let to_out = |t: &Tensor| -> Result<Out> {
        Ok(Out {
            shape: t.dims().to_vec(),
            data: t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?,
        })
    };
    let mut res = HashMap::new();
    res.insert("ssc_logit".to_string(), to_out(&out.ssc_logit)?);
    if let Some(p) = &out.p_logits {
        res.insert("p_logits".to_string(), to_out(p)?);
    }
    Ok(res)
}

/// The network `cfg` with the reference's synthetic weights.
pub fn synthetic_model(cfg: &Config) -> Result<MonoScene> {
    Ok(MonoScene::new(
        cfg,
        weights::synthetic_var_builder(DType::F32, &Device::Cpu),
    )?)
}

/// (max |a - b|, max |b|).
pub fn max_diff(a: &Out, b: &Out) -> (f32, f32) {
    assert_eq!(a.shape, b.shape, "shapes differ");
    let d = a
        .data
        .iter()
        .zip(&b.data)
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max);
    let m = b.data.iter().map(|y| y.abs()).fold(0f32, f32::max);
    (d, m)
}

/// Asserts max |a - b| <= rel * max(1, max |b|) and returns (max diff, bound).
pub fn assert_close(what: &str, a: &Out, b: &Out, rel: f32) -> (f32, f32) {
    let (d, m) = max_diff(a, b);
    assert!(
        a.data.iter().all(|v| v.is_finite()),
        "{what}: non-finite values"
    );
    let bound = rel * m.max(1.0);
    eprintln!("{what}: max |onnx - candle| = {d:.3e}, max |candle| = {m:.3e}, bound {bound:.3e}");
    assert!(
        d <= bound,
        "{what}: max |a-b| = {d} > {bound} (max |b| = {m})"
    );
    (d, bound)
}

/// Argmax over axis 1 of a (1, C, ...) tensor.
pub fn argmax_c(o: &Out) -> Vec<usize> {
    let c = o.shape[1];
    let n: usize = o.shape[2..].iter().product();
    (0..n)
        .map(|i| {
            let mut best = 0;
            for k in 1..c {
                if o.data[k * n + i] > o.data[best * n + i] {
                    best = k;
                }
            }
            best
        })
        .collect()
}

/// The fraction of equal entries.
pub fn agreement(a: &[usize], b: &[usize]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).filter(|(x, y)| x == y).count() as f64 / a.len() as f64
}

/// Runs the onnx checker (full check) and strict shape inference on `path` with `python`;
/// returns the inferred shapes of the graph outputs.
pub fn onnx_check(python: &str, path: &Path) -> Result<HashMap<String, Vec<i64>>> {
    let script = r#"
import json, sys, onnx
path = sys.argv[1]
onnx.checker.check_model(path, full_check=True)
m = onnx.load(path, load_external_data=False)
inferred = onnx.shape_inference.infer_shapes(m, check_type=True, strict_mode=True, data_prop=True)
known = {v.name: v for v in list(inferred.graph.value_info) + list(inferred.graph.output)}
out = {}
for o in m.graph.output:
    t = known[o.name].type.tensor_type
    out[o.name] = [d.dim_value if d.HasField("dim_value") else -1 for d in t.shape.dim]
# Every node output must have an inferred type and shape.
missing = [n.output[0] for n in m.graph.node if n.output[0] not in known]
if missing:
    sys.exit("no shape inferred for %d values, e.g. %s" % (len(missing), missing[:5]))
for v in inferred.graph.value_info:
    if not v.type.tensor_type.HasField("shape") or any(not d.HasField("dim_value") for d in v.type.tensor_type.shape.dim):
        sys.exit("value %s has no static shape after inference" % v.name)
print(json.dumps(out))
"#;
    let out = Command::new(python)
        .args(["-c", script])
        .arg(path)
        .output()
        .with_context(|| format!("running {python}"))?;
    if !out.status.success() {
        return Err(anyhow!(
            "onnx checker / shape inference failed on {}: {}",
            path.display(),
            String::from_utf8_lossy(&out.stderr)
        ));
    }
    Ok(serde_json::from_slice(&out.stdout)?)
}
