//! Shared helpers of the parity tests: fixture files, tolerances, variable maps.
#![allow(dead_code)]

use candle_core::{backprop::GradStore, DType, Device, Tensor, Var};
use candle_nn::VarMap;
use monoscene_model::weights::SafetensorsFile;
use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;

/// A fixture shipped with the crate (`tests/fixtures/NAME`).
pub fn local(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

/// A large fixture from `$MONOSCENE_FIXTURES` (default `<workspace>/../shared/reference`);
/// `None`, after a loud message, when it is not there.
pub fn shared(name: &str) -> Option<PathBuf> {
    let dir = std::env::var_os("MONOSCENE_FIXTURES")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/reference")
        });
    let p = dir.join(name);
    if p.exists() {
        Some(p)
    } else {
        eprintln!(
            "SKIPPED: {} not found: fixture dir not found, set MONOSCENE_FIXTURES",
            p.display()
        );
        None
    }
}

/// A fixture file: tensors by name and the JSON metadata.
pub struct Fixture {
    pub file: SafetensorsFile,
}

impl Fixture {
    pub fn open(path: PathBuf) -> Self {
        Self {
            file: SafetensorsFile::open(&path).unwrap_or_else(|e| panic!("{e}")),
        }
    }

    pub fn get(&self, k: &str) -> Tensor {
        self.file
            .tensor(k, &Device::Cpu)
            .unwrap_or_else(|e| panic!("fixture lacks {k}: {e}"))
    }

    pub fn has(&self, k: &str) -> bool {
        self.file.shapes().contains_key(k)
    }

    /// All tensors whose name starts with `prefix`, keyed by the rest of the name.
    pub fn with_prefix(&self, prefix: &str) -> BTreeMap<String, Tensor> {
        self.file
            .shapes()
            .keys()
            .filter_map(|k| k.strip_prefix(prefix).map(|r| (r.to_string(), self.get(k))))
            .collect()
    }

    pub fn meta_json(&self, key: &str) -> serde_json::Value {
        let s = self
            .file
            .metadata()
            .get(key)
            .unwrap_or_else(|| panic!("fixture metadata lacks {key}"));
        serde_json::from_str(s).unwrap()
    }

    /// The `state_dict_shapes` of the metadata.
    pub fn state_dict_shapes(&self) -> BTreeMap<String, Vec<usize>> {
        let v = self.meta_json("state_dict_shapes");
        v.as_object()
            .unwrap()
            .iter()
            .map(|(k, s)| {
                let dims = s
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|d| d.as_u64().unwrap() as usize)
                    .collect();
                (k.clone(), dims)
            })
            .collect()
    }
}

/// max |a - b| and the tolerance `rel * max(1, max |b|)`.
pub fn diff(a: &Tensor, b: &Tensor) -> (f32, f32) {
    let a = a.to_dtype(DType::F32).unwrap().flatten_all().unwrap();
    let b = b.to_dtype(DType::F32).unwrap().flatten_all().unwrap();
    let d: f32 = (&a - &b)
        .unwrap()
        .abs()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar()
        .unwrap();
    let m: f32 = b.abs().unwrap().max(0).unwrap().to_scalar().unwrap();
    (d, m.max(1.0))
}

/// Asserts max|a - b| <= rel * max(1, max|b|); returns the ratio diff / tolerance.
pub fn close(name: &str, a: &Tensor, b: &Tensor, rel: f32) -> f32 {
    assert_eq!(a.dims(), b.dims(), "{name}: shape");
    let (d, scale) = diff(a, b);
    let tol = rel * scale;
    assert!(d <= tol, "{name}: max|a-b| = {d:e} > {tol:e}");
    eprintln!("{name}: max|a-b| = {d:.2e} (tol {tol:.1e})");
    d / tol
}

/// Fraction of equal argmax labels along dim 1.
pub fn argmax_agreement(a: &Tensor, b: &Tensor) -> f64 {
    let la: Vec<u32> = a
        .argmax(1)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let lb: Vec<u32> = b
        .argmax(1)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let eq = la.iter().zip(&lb).filter(|(x, y)| x == y).count();
    eq as f64 / la.len() as f64
}

/// A VarMap holding `tensors` (keys without `num_batches_tracked`) as variables.
pub fn varmap_of(tensors: &BTreeMap<String, Tensor>) -> VarMap {
    let vm = VarMap::new();
    {
        let mut data = vm.data().lock().unwrap();
        for (k, t) in tensors {
            if k.ends_with("num_batches_tracked") {
                continue;
            }
            data.insert(
                k.clone(),
                Var::from_tensor(&t.to_dtype(DType::F32).unwrap()).unwrap(),
            );
        }
    }
    vm
}

/// The current value of every variable of `vm`.
pub fn vars(vm: &VarMap) -> HashMap<String, Var> {
    vm.data().lock().unwrap().clone()
}

/// sum_i sum(outputs_i * outgrads_i).
pub fn weighted_sum(pairs: &[(&Tensor, &Tensor)]) -> Tensor {
    let mut total: Option<Tensor> = None;
    for (o, g) in pairs {
        let s = (*o * *g).unwrap().sum_all().unwrap();
        total = Some(match total {
            None => s,
            Some(t) => (t + s).unwrap(),
        });
    }
    total.unwrap()
}

/// Compares the gradient of every fixture entry `grads_ref` (param name -> gradient) with
/// the gradients of the VarMap's variables (a parameter the graph does not reach has zero
/// gradient); returns the worst diff/tolerance ratio.
pub fn check_param_grads(
    label: &str,
    vm: &VarMap,
    grads: &GradStore,
    grads_ref: &BTreeMap<String, Tensor>,
    rel: f32,
) -> f32 {
    let vs = vars(vm);
    let mut worst = 0f32;
    assert!(!grads_ref.is_empty(), "{label}: no reference gradients");
    for (k, g_ref) in grads_ref {
        let var = vs
            .get(k)
            .unwrap_or_else(|| panic!("{label}: model has no parameter {k}"));
        let g = match grads.get(var.as_tensor()) {
            Some(g) => g.clone(),
            None => var.zeros_like().unwrap(),
        };
        assert_eq!(g.dims(), g_ref.dims(), "{label}: grad {k} shape");
        let (d, mut scale) = diff(&g, g_ref);
        if let Some(w) = zero_grad_bias_weight(k) {
            // The bias of a convolution feeding a training-mode BatchNorm has an identically
            // zero gradient (the normalisation removes per-channel constants): the fixture
            // holds PyTorch's rounding noise there (|g| up to ~2e-4), so it is compared at
            // the scale of the layer's weight gradient.
            if let Some(gw) = grads_ref.get(&w) {
                scale = scale.max(diff(gw, &gw.zeros_like().unwrap()).0);
            }
        }
        let tol = rel * scale;
        assert!(d <= tol, "{label}: grad {k}: max|a-b| = {d:e} > {tol:e}");
        worst = worst.max(d / tol);
    }
    eprintln!(
        "{label}: {} parameter gradients, worst diff/tol = {worst:.3}",
        grads_ref.len()
    );
    worst
}

/// Compares the running statistics of the VarMap with the fixture's `state_after` entries.
pub fn check_running_stats(label: &str, vm: &VarMap, after: &BTreeMap<String, Tensor>, rel: f32) {
    let vs = vars(vm);
    assert!(!after.is_empty(), "{label}: no reference running stats");
    let mut worst = 0f32;
    for (k, t) in after {
        if k.ends_with("num_batches_tracked") {
            continue;
        }
        let v = vs
            .get(k)
            .unwrap_or_else(|| panic!("{label}: model has no buffer {k}"));
        let (d, scale) = diff(v.as_tensor(), t);
        let tol = rel * scale;
        assert!(
            d <= tol,
            "{label}: running stat {k}: max|a-b| = {d:e} > {tol:e}"
        );
        worst = worst.max(d / tol);
    }
    eprintln!(
        "{label}: {} running stats, worst diff/tol = {worst:.3}",
        after.len()
    );
}

/// For the bias of a layer followed by a training-mode BatchNorm (the `Upsample`
/// transposed convolutions `*.main.0`), the key of its weight.
fn zero_grad_bias_weight(key: &str) -> Option<String> {
    let stem = key.strip_suffix(".main.0.bias")?;
    let last = stem.rsplit('.').next()?;
    last.starts_with("up_")
        .then(|| format!("{stem}.main.0.weight"))
}

/// A minimal protocol-2 pickle writer for the official checkpoint layout.
pub struct Pickle(pub Vec<u8>);

impl Pickle {
    pub fn str(&mut self, s: &str) {
        self.0.push(b'X');
        self.0.extend((s.len() as u32).to_le_bytes());
        self.0.extend(s.as_bytes());
    }
    pub fn int(&mut self, i: i64) {
        self.0.push(b'J');
        self.0.extend((i as i32).to_le_bytes());
    }
    pub fn global(&mut self, module: &str, name: &str) {
        self.0.push(b'c');
        self.0.extend(format!("{module}\n{name}\n").as_bytes());
    }
    pub fn tuple(&mut self, items: &[i64]) {
        self.0.push(b'(');
        for &i in items {
            self.int(i);
        }
        self.0.push(b't');
    }
    /// An int of any size (LONG1, eight bytes).
    pub fn long(&mut self, i: i64) {
        self.0.extend([0x8a, 8]);
        self.0.extend(i.to_le_bytes());
    }
    fn longs(&mut self, items: &[i64]) {
        self.0.push(b'(');
        for &i in items {
            self.long(i);
        }
        self.0.push(b't');
    }
    /// A contiguous tensor at offset 0 of its storage.
    pub fn tensor(&mut self, storage: &str, class: &str, shape: &[usize]) {
        let mut stride = vec![1i64; shape.len()];
        for i in (0..shape.len().saturating_sub(1)).rev() {
            stride[i] = stride[i + 1] * shape[i + 1] as i64;
        }
        let shape: Vec<i64> = shape.iter().map(|&d| d as i64).collect();
        self.tensor_at(storage, class, &shape, &stride, 0);
    }
    /// `_rebuild_tensor_v2` with any layout (the numbers are written as they are given).
    pub fn tensor_at(
        &mut self,
        storage: &str,
        class: &str,
        shape: &[i64],
        stride: &[i64],
        offset: i64,
    ) {
        self.global("torch._utils", "_rebuild_tensor_v2");
        self.0.push(b'(');
        self.0.push(b'(');
        self.str("storage");
        self.global("torch", class);
        self.str(storage);
        self.str("cpu");
        self.long(shape.iter().product::<i64>());
        self.0.extend([b't', b'Q']);
        self.long(offset);
        self.longs(shape);
        self.longs(stride);
        self.0.push(0x89);
        self.global("collections", "OrderedDict");
        self.0.extend([b')', b'R', b't', b'R']);
    }
}

/// Writes a torch zip checkpoint: `archive/data.pkl` with `pickle`, one stored
/// `archive/data/KEY` entry per blob, and torch's `byteorder` and `version` entries.
pub fn write_torch_zip(path: &std::path::Path, pickle: &[u8], blobs: &[(String, Vec<u8>)]) {
    use std::io::Write;
    let mut w = zip::ZipWriter::new(std::fs::File::create(path).unwrap());
    let opts =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    w.start_file("archive/data.pkl", opts).unwrap();
    w.write_all(pickle).unwrap();
    w.start_file("archive/byteorder", opts).unwrap();
    w.write_all(b"little").unwrap();
    for (k, b) in blobs {
        w.start_file(format!("archive/data/{k}"), opts).unwrap();
        w.write_all(b).unwrap();
    }
    w.start_file("archive/version", opts).unwrap();
    w.write_all(b"3\n").unwrap();
    w.finish().unwrap();
}
