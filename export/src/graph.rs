//! A small ONNX graph builder over the prost types of [`crate::onnx`]: values with their
//! static shapes, initializers named after state-dict keys, BatchNorm folding into the
//! preceding convolution, and one helper per operator the network needs.

use crate::error::{ExportError, Result};
use crate::onnx::{
    attribute_proto::AttributeType, tensor_proto::DataType, tensor_shape_proto, type_proto,
    AttributeProto, NodeProto, TensorProto, TensorShapeProto, TypeProto, ValueInfoProto,
};
use crate::weights::Weights;
use monoscene_model::weights::ShapeMap;
use std::collections::{BTreeSet, HashMap, HashSet};

/// The floating-point type of the graph's weights and activations.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Precision {
    F32,
    F16,
}

impl Precision {
    pub(crate) fn data_type(self) -> DataType {
        match self {
            Precision::F32 => DataType::Float,
            Precision::F16 => DataType::Float16,
        }
    }
}

/// A value of the graph: its name and (static) shape.
#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) struct Value {
    pub name: String,
    pub shape: Vec<usize>,
}

impl Value {
    fn new(name: impl Into<String>, shape: Vec<usize>) -> Self {
        Self {
            name: name.into(),
            shape,
        }
    }

    /// Channels (dimension 1).
    pub fn channels(&self) -> usize {
        self.shape.get(1).copied().unwrap_or(0)
    }

    /// The spatial dimensions (after N, C).
    pub fn spatial(&self) -> &[usize] {
        self.shape.get(2..).unwrap_or(&[])
    }
}

/// Per-axis geometry of a convolution over the spatial axes.
#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) struct ConvGeom {
    pub stride: Vec<usize>,
    pub dilation: Vec<usize>,
    /// Zero padding before each spatial axis.
    pub lo: Vec<usize>,
    /// Zero padding after each spatial axis.
    pub hi: Vec<usize>,
}

impl ConvGeom {
    /// Stride 1, no dilation, symmetric `padding` per axis.
    pub fn symmetric(padding: &[usize]) -> Self {
        let n = padding.len();
        Self {
            stride: vec![1; n],
            dilation: vec![1; n],
            lo: padding.to_vec(),
            hi: padding.to_vec(),
        }
    }

    /// No padding, stride 1, over `rank` spatial axes.
    pub fn pointwise(rank: usize) -> Self {
        Self::symmetric(&vec![0; rank])
    }
}

/// Where a convolution's BatchNorm comes from: the state-dict prefix of its
/// `weight` / `bias` / `running_mean` / `running_var` and its epsilon.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Bn<'a> {
    pub prefix: &'a str,
    pub eps: f64,
}

fn attr_ints(name: &str, v: &[i64]) -> AttributeProto {
    AttributeProto {
        name: name.to_string(),
        r#type: AttributeType::Ints as i32,
        ints: v.to_vec(),
        ..Default::default()
    }
}

fn attr_int(name: &str, v: i64) -> AttributeProto {
    AttributeProto {
        name: name.to_string(),
        r#type: AttributeType::Int as i32,
        i: v,
        ..Default::default()
    }
}

fn attr_float(name: &str, v: f32) -> AttributeProto {
    AttributeProto {
        name: name.to_string(),
        r#type: AttributeType::Float as i32,
        f: v,
        ..Default::default()
    }
}

fn attr_string(name: &str, v: &str) -> AttributeProto {
    AttributeProto {
        name: name.to_string(),
        r#type: AttributeType::String as i32,
        s: v.as_bytes().to_vec(),
        ..Default::default()
    }
}

fn to_i64(v: &[usize]) -> Vec<i64> {
    v.iter().map(|&x| x as i64).collect()
}

/// A tensor's `ValueInfoProto` with element type `dt` and a fixed shape.
pub(crate) fn value_info(name: &str, dt: DataType, shape: &[usize]) -> ValueInfoProto {
    let dim = shape
        .iter()
        .map(|&d| tensor_shape_proto::Dimension {
            value: Some(tensor_shape_proto::dimension::Value::DimValue(d as i64)),
            ..Default::default()
        })
        .collect();
    ValueInfoProto {
        name: name.to_string(),
        r#type: Some(TypeProto {
            value: Some(type_proto::Value::TensorType(type_proto::Tensor {
                elem_type: dt as i32,
                shape: Some(TensorShapeProto { dim }),
            })),
            ..Default::default()
        }),
        ..Default::default()
    }
}

/// Builds the nodes and initializers of one graph.
pub(crate) struct GraphBuilder<'w> {
    weights: &'w dyn Weights,
    shapes: &'w ShapeMap,
    pub precision: Precision,
    pub nodes: Vec<NodeProto>,
    pub initializers: Vec<TensorProto>,
    names: HashSet<String>,
    used: BTreeSet<String>,
    consts: HashMap<Vec<i64>, String>,
}

impl<'w> GraphBuilder<'w> {
    /// A builder reading parameters from `weights`, whose keys and shapes are `shapes` (those
    /// the network's constructor reads).
    pub fn new(weights: &'w dyn Weights, shapes: &'w ShapeMap, precision: Precision) -> Self {
        Self {
            weights,
            shapes,
            precision,
            nodes: Vec::new(),
            initializers: Vec::new(),
            names: HashSet::new(),
            used: BTreeSet::new(),
            consts: HashMap::new(),
        }
    }

    /// The state-dict keys whose values are in the graph (folded BatchNorms included).
    pub fn used_keys(&self) -> &BTreeSet<String> {
        &self.used
    }

    /// The shape the network gives `key`.
    pub fn shape_of(&self, key: &str) -> Result<Vec<usize>> {
        self.shapes.get(key).cloned().ok_or_else(|| {
            ExportError::graph(format!(
                "the network has no parameter {key} for this configuration"
            ))
        })
    }

    /// Reads parameter `key` for the graph: (values, shape).
    pub fn param(&mut self, key: &str) -> Result<(Vec<f32>, Vec<usize>)> {
        let r = self.read(key)?;
        self.used.insert(key.to_string());
        Ok(r)
    }

    fn read(&mut self, key: &str) -> Result<(Vec<f32>, Vec<usize>)> {
        let shape = self.shape_of(key)?;
        let v = self.weights.get(key, &shape)?;
        let n: usize = shape.iter().product();
        if v.len() != n {
            return Err(ExportError::Weight {
                source_name: self.weights.source_name(),
                key: key.to_string(),
                msg: format!("holds {} values, its shape {shape:?} needs {n}", v.len()),
            });
        }
        Ok((v, shape))
    }

    /// Marks `key` as read without using it (parameters the inference graph does not need,
    /// checked for presence and shape only).
    pub fn touch(&mut self, key: &str) -> Result<()> {
        self.read(key).map(|_| ())
    }

    /// The eval-mode BatchNorm of `bn` as per-channel `(scale, shift)`, computed in f64.
    pub fn batch_norm(&mut self, bn: Bn) -> Result<(Vec<f64>, Vec<f64>)> {
        let p = bn.prefix;
        let (w, _) = self.param(&format!("{p}.weight"))?;
        let (b, _) = self.param(&format!("{p}.bias"))?;
        let (m, _) = self.param(&format!("{p}.running_mean"))?;
        let (v, _) = self.param(&format!("{p}.running_var"))?;
        let c = w.len();
        if [b.len(), m.len(), v.len()].iter().any(|&l| l != c) {
            return Err(ExportError::graph(format!(
                "{p}: parameters of different lengths"
            )));
        }
        let mut scale = Vec::with_capacity(c);
        let mut shift = Vec::with_capacity(c);
        for i in 0..c {
            let s = w[i] as f64 / (v[i] as f64 + bn.eps).sqrt();
            scale.push(s);
            shift.push(b[i] as f64 - m[i] as f64 * s);
        }
        Ok((scale, shift))
    }

    fn unique(&mut self, hint: &str) -> String {
        let mut name = hint.to_string();
        let mut i = 1;
        while self.names.contains(&name) {
            name = format!("{hint}_{i}");
            i += 1;
        }
        self.names.insert(name.clone());
        name
    }

    /// Adds a float initializer in the graph's precision, named `name` (a state-dict key).
    pub fn init_float(
        &mut self,
        name: &str,
        shape: &[usize],
        data: &[f32],
        doc: &str,
    ) -> Result<String> {
        if !self.names.insert(name.to_string()) {
            return Err(ExportError::graph(format!(
                "initializer {name} defined twice"
            )));
        }
        let raw: Vec<u8> = match self.precision {
            Precision::F32 => data.iter().flat_map(|v| v.to_le_bytes()).collect(),
            Precision::F16 => {
                let h: Vec<half::f16> = data.iter().map(|v| half::f16::from_f32(*v)).collect();
                if let Some((v, _)) = data
                    .iter()
                    .zip(&h)
                    .find(|(v, h)| v.is_finite() && !h.is_finite())
                {
                    return Err(ExportError::graph(format!(
                        "{name}: the value {v} (after BatchNorm folding) overflows float16; export in float32"
                    )));
                }
                h.iter().flat_map(|v| v.to_le_bytes()).collect()
            }
        };
        self.initializers.push(TensorProto {
            name: name.to_string(),
            dims: to_i64(shape),
            data_type: self.precision.data_type() as i32,
            raw_data: raw,
            doc_string: doc.to_string(),
            ..Default::default()
        });
        Ok(name.to_string())
    }

    /// An int64 constant (shared between nodes with the same contents).
    pub fn const_i64(&mut self, shape: &[usize], data: &[i64]) -> String {
        let mut key = to_i64(shape);
        key.push(-1);
        key.extend_from_slice(data);
        if let Some(n) = self.consts.get(&key) {
            return n.clone();
        }
        let hint = if shape.is_empty() {
            format!("const/int64_{}", data.first().copied().unwrap_or(0))
        } else {
            format!(
                "const/int64_{}",
                data.iter()
                    .map(|v| v.to_string())
                    .collect::<Vec<_>>()
                    .join("_")
            )
        };
        let name = self.unique(&hint);
        self.initializers.push(TensorProto {
            name: name.clone(),
            dims: to_i64(shape),
            data_type: DataType::Int64 as i32,
            raw_data: data.iter().flat_map(|v| v.to_le_bytes()).collect(),
            ..Default::default()
        });
        self.consts.insert(key, name.clone());
        name
    }

    /// A float zeros constant of `shape` in the graph's precision.
    pub fn zeros(&mut self, hint: &str, shape: &[usize]) -> Result<String> {
        let name = self.unique(hint);
        self.names.remove(&name);
        let n: usize = shape.iter().product();
        self.init_float(&name, shape, &vec![0.0; n], "zeros")
    }

    /// Appends a node `op` with `inputs` and `attrs`; its single output gets a name derived
    /// from `hint` and the shape `shape`.
    pub fn node(
        &mut self,
        op: &str,
        hint: &str,
        inputs: &[&str],
        attrs: Vec<AttributeProto>,
        shape: Vec<usize>,
    ) -> Value {
        let name = self.unique(&format!("{hint}/{op}"));
        self.nodes.push(NodeProto {
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec![name.clone()],
            name: name.clone(),
            op_type: op.to_string(),
            attribute: attrs,
            ..Default::default()
        });
        Value::new(name, shape)
    }

    /// Renames the output of the node producing `v` to `name` (a graph output).
    pub fn rename(&mut self, v: &Value, name: &str) -> Result<Value> {
        if self.names.contains(name) {
            return Err(ExportError::graph(format!("value {name} defined twice")));
        }
        let node = self
            .nodes
            .iter_mut()
            .rev()
            .find(|n| n.output.first() == Some(&v.name))
            .ok_or_else(|| ExportError::graph(format!("no node produces {}", v.name)))?;
        node.output[0] = name.to_string();
        for n in &mut self.nodes {
            for i in &mut n.input {
                if *i == v.name {
                    *i = name.to_string();
                }
            }
        }
        self.names.insert(name.to_string());
        Ok(Value::new(name, v.shape.clone()))
    }

    /// A graph input value (the caller declares it in the graph's inputs).
    pub fn input(&mut self, name: &str, shape: &[usize]) -> Value {
        self.names.insert(name.to_string());
        Value::new(name, shape.to_vec())
    }

    /// Convolution (any spatial rank) with the weight `{key}.weight`, an optional bias
    /// `{key}.bias` and an optional BatchNorm folded in: `w' = w * scale[co]`,
    /// `b' = b * scale + shift`. The folded tensors keep the convolution's key names.
    pub fn conv(
        &mut self,
        x: &Value,
        key: &str,
        bias: bool,
        bn: Option<Bn>,
        geom: &ConvGeom,
    ) -> Result<Value> {
        let (mut w, ws) = self.param(&format!("{key}.weight"))?;
        let rank = ws.len().saturating_sub(2);
        if x.shape.len() != rank + 2 || geom.stride.len() != rank {
            return Err(ExportError::graph(format!(
                "{key}: a {rank}-D convolution (weight {ws:?}) on input {:?}",
                x.shape
            )));
        }
        let (cout, cin_g) = (ws[0], ws[1]);
        let cin = x.channels();
        if cin_g == 0 || !cin.is_multiple_of(cin_g) || !cout.is_multiple_of(cin / cin_g) {
            return Err(ExportError::graph(format!(
                "{key}: weight {ws:?} does not fit an input of {cin} channels"
            )));
        }
        let groups = cin / cin_g;
        let mut b: Option<Vec<f64>> = if bias {
            let (b, _) = self.param(&format!("{key}.bias"))?;
            Some(b.into_iter().map(f64::from).collect())
        } else {
            None
        };
        let mut doc = String::new();
        if let Some(bn) = bn {
            let (scale, shift) = self.batch_norm(bn)?;
            if scale.len() != cout {
                return Err(ExportError::graph(format!(
                    "{}: {} channels after {key} with {cout}",
                    bn.prefix,
                    scale.len()
                )));
            }
            let per = w.len() / cout;
            for (co, chunk) in w.chunks_mut(per).enumerate() {
                for v in chunk {
                    *v = (*v as f64 * scale[co]) as f32;
                }
            }
            b = Some(match b {
                Some(b) => b
                    .iter()
                    .zip(&scale)
                    .zip(&shift)
                    .map(|((b, s), t)| b * s + t)
                    .collect(),
                None => shift,
            });
            doc = format!("{key} with {} (eval-mode BatchNorm) folded in", bn.prefix);
        }
        let mut out = vec![x.shape[0], cout];
        for a in 0..rank {
            let (i, k) = (x.shape[2 + a], ws[2 + a]);
            let span = geom.dilation[a] * (k - 1) + 1;
            let padded = i + geom.lo[a] + geom.hi[a];
            if padded < span || geom.stride[a] == 0 {
                return Err(ExportError::graph(format!(
                    "{key}: input {:?} is too small for kernel {ws:?}",
                    x.shape
                )));
            }
            out.push((padded - span) / geom.stride[a] + 1);
        }
        let wname = self.init_float(&format!("{key}.weight"), &ws, &w, &doc)?;
        let mut inputs = vec![x.name.clone(), wname];
        if let Some(b) = b {
            let b: Vec<f32> = b.into_iter().map(|v| v as f32).collect();
            inputs.push(self.init_float(&format!("{key}.bias"), &[cout], &b, &doc)?);
        }
        let mut pads = to_i64(&geom.lo);
        pads.extend(to_i64(&geom.hi));
        let attrs = vec![
            attr_ints("kernel_shape", &to_i64(&ws[2..])),
            attr_ints("strides", &to_i64(&geom.stride)),
            attr_ints("dilations", &to_i64(&geom.dilation)),
            attr_ints("pads", &pads),
            attr_int("group", groups as i64),
        ];
        let refs: Vec<&str> = inputs.iter().map(String::as_str).collect();
        Ok(self.node("Conv", key, &refs, attrs, out))
    }

    /// 3-D transposed convolution `k3 s2 p1 output_padding 1` (weight `{key}.weight`
    /// (Cin, Cout, 3, 3, 3), bias `{key}.bias`) with a BatchNorm folded in over Cout.
    pub fn conv_transpose_up2(&mut self, x: &Value, key: &str, bn: Bn) -> Result<Value> {
        let (mut w, ws) = self.param(&format!("{key}.weight"))?;
        let (b, _) = self.param(&format!("{key}.bias"))?;
        if ws.len() != 5 || x.shape.len() != 5 || ws[0] != x.channels() || ws[2..] != [3, 3, 3] {
            return Err(ExportError::graph(format!(
                "{key}: weight {ws:?} does not fit the input {:?}",
                x.shape
            )));
        }
        let cout = ws[1];
        let (scale, shift) = self.batch_norm(bn)?;
        if scale.len() != cout || b.len() != cout {
            return Err(ExportError::graph(format!(
                "{key}: {cout} output channels, BatchNorm or bias of another size"
            )));
        }
        let per = 27;
        for (i, chunk) in w.chunks_mut(per).enumerate() {
            let co = i % cout;
            for v in chunk {
                *v = (*v as f64 * scale[co]) as f32;
            }
        }
        let b: Vec<f32> = (0..cout)
            .map(|c| (b[c] as f64 * scale[c] + shift[c]) as f32)
            .collect();
        let doc = format!("{key} with {} (eval-mode BatchNorm) folded in", bn.prefix);
        let wname = self.init_float(&format!("{key}.weight"), &ws, &w, &doc)?;
        let bname = self.init_float(&format!("{key}.bias"), &[cout], &b, &doc)?;
        let out = vec![
            x.shape[0],
            cout,
            2 * x.shape[2],
            2 * x.shape[3],
            2 * x.shape[4],
        ];
        let attrs = vec![
            attr_ints("kernel_shape", &[3, 3, 3]),
            attr_ints("strides", &[2, 2, 2]),
            attr_ints("pads", &[1, 1, 1, 1, 1, 1]),
            attr_ints("output_padding", &[1, 1, 1]),
            attr_ints("dilations", &[1, 1, 1]),
            attr_int("group", 1),
        ];
        Ok(self.node("ConvTranspose", key, &[&x.name, &wname, &bname], attrs, out))
    }

    /// An element-wise unary op.
    pub fn unary(&mut self, op: &str, x: &Value, hint: &str) -> Value {
        self.node(op, hint, &[&x.name], vec![], x.shape.clone())
    }

    /// `Relu`.
    pub fn relu(&mut self, x: &Value, hint: &str) -> Value {
        self.unary("Relu", x, hint)
    }

    /// `LeakyRelu(alpha)`.
    pub fn leaky_relu(&mut self, x: &Value, alpha: f32, hint: &str) -> Value {
        self.node(
            "LeakyRelu",
            hint,
            &[&x.name],
            vec![attr_float("alpha", alpha)],
            x.shape.clone(),
        )
    }

    /// SiLU as `x * Sigmoid(x)`.
    pub fn silu(&mut self, x: &Value, hint: &str) -> Value {
        let s = self.unary("Sigmoid", x, hint);
        self.node("Mul", hint, &[&x.name, &s.name], vec![], x.shape.clone())
    }

    /// Broadcasting binary op; the output has `a`'s shape (callers pass the larger first).
    pub fn binary(&mut self, op: &str, a: &Value, b: &Value, hint: &str) -> Value {
        self.node(op, hint, &[&a.name, &b.name], vec![], a.shape.clone())
    }

    /// `a + b` of equal shapes.
    pub fn add(&mut self, a: &Value, b: &Value, hint: &str) -> Result<Value> {
        if a.shape != b.shape {
            return Err(ExportError::graph(format!(
                "{hint}: adding {:?} and {:?}",
                a.shape, b.shape
            )));
        }
        Ok(self.binary("Add", a, b, hint))
    }

    /// `Concat` along `axis`.
    pub fn concat(&mut self, xs: &[&Value], axis: usize, hint: &str) -> Result<Value> {
        let first = xs
            .first()
            .ok_or_else(|| ExportError::graph(format!("{hint}: empty concat")))?;
        let mut shape = first.shape.clone();
        shape[axis] = 0;
        for x in xs {
            let mut s = x.shape.clone();
            if s.len() != shape.len() {
                return Err(ExportError::graph(format!(
                    "{hint}: concat of different ranks"
                )));
            }
            shape[axis] += s[axis];
            s[axis] = shape[axis];
            if s != shape {
                return Err(ExportError::graph(format!(
                    "{hint}: concat of {:?} along {axis}",
                    xs.iter().map(|x| x.shape.clone()).collect::<Vec<_>>()
                )));
            }
        }
        let names: Vec<&str> = xs.iter().map(|x| x.name.as_str()).collect();
        Ok(self.node(
            "Concat",
            hint,
            &names,
            vec![attr_int("axis", axis as i64)],
            shape,
        ))
    }

    /// `Reshape` to `shape` (same element count).
    pub fn reshape(&mut self, x: &Value, shape: &[usize], hint: &str) -> Result<Value> {
        let (a, b): (usize, usize) = (x.shape.iter().product(), shape.iter().product());
        if a != b {
            return Err(ExportError::graph(format!(
                "{hint}: cannot reshape {:?} to {shape:?}",
                x.shape
            )));
        }
        let s = self.const_i64(&[shape.len()], &to_i64(shape));
        Ok(self.node("Reshape", hint, &[&x.name, &s], vec![], shape.to_vec()))
    }

    /// `Transpose` with `perm`.
    pub fn transpose(&mut self, x: &Value, perm: &[usize], hint: &str) -> Value {
        let shape = perm.iter().map(|&p| x.shape[p]).collect();
        self.node(
            "Transpose",
            hint,
            &[&x.name],
            vec![attr_ints("perm", &to_i64(perm))],
            shape,
        )
    }

    /// `AveragePool` with kernel == stride, no padding, floor mode.
    pub fn avg_pool(&mut self, x: &Value, kernel: &[usize], hint: &str) -> Result<Value> {
        let mut shape = x.shape[..2].to_vec();
        for (a, &k) in kernel.iter().enumerate() {
            let i = x.shape[2 + a];
            if k == 0 || i < k {
                return Err(ExportError::graph(format!(
                    "{hint}: input {:?} smaller than the pooling kernel {kernel:?}",
                    x.shape
                )));
            }
            shape.push((i - k) / k + 1);
        }
        let attrs = vec![
            attr_ints("kernel_shape", &to_i64(kernel)),
            attr_ints("strides", &to_i64(kernel)),
        ];
        Ok(self.node("AveragePool", hint, &[&x.name], attrs, shape))
    }

    /// `GlobalAveragePool`: (N, C, ...) -> (N, C, 1, ...).
    pub fn global_avg_pool(&mut self, x: &Value, hint: &str) -> Value {
        let mut shape = x.shape.clone();
        for d in shape.iter_mut().skip(2) {
            *d = 1;
        }
        self.node("GlobalAveragePool", hint, &[&x.name], vec![], shape)
    }

    /// Bilinear `Resize` of (N, C, H, W) to (`h`, `w`) with `align_corners` coordinates.
    pub fn resize_bilinear_ac(&mut self, x: &Value, h: usize, w: usize, hint: &str) -> Value {
        let shape = vec![x.shape[0], x.shape[1], h, w];
        let sizes = self.const_i64(&[4], &to_i64(&shape));
        let attrs = vec![
            attr_string("mode", "linear"),
            attr_string("coordinate_transformation_mode", "align_corners"),
        ];
        self.node("Resize", hint, &[&x.name, "", "", &sizes], attrs, shape)
    }

    /// `MatMul` of (B, M, K) and (B, K, N).
    pub fn matmul(&mut self, a: &Value, b: &Value, hint: &str) -> Result<Value> {
        let (ra, rb) = (a.shape.len(), b.shape.len());
        if ra != 3 || rb != 3 || a.shape[2] != b.shape[1] || a.shape[0] != b.shape[0] {
            return Err(ExportError::graph(format!(
                "{hint}: matmul of {:?} and {:?}",
                a.shape, b.shape
            )));
        }
        let shape = vec![a.shape[0], a.shape[1], b.shape[2]];
        Ok(self.node("MatMul", hint, &[&a.name, &b.name], vec![], shape))
    }

    /// `Gather(data, indices, axis)` with 1-D (or scalar) `indices` of `n` elements.
    pub fn gather(
        &mut self,
        data: &Value,
        indices: &str,
        index_shape: &[usize],
        axis: usize,
        hint: &str,
    ) -> Value {
        let mut shape = data.shape[..axis].to_vec();
        shape.extend_from_slice(index_shape);
        shape.extend_from_slice(&data.shape[axis + 1..]);
        self.node(
            "Gather",
            hint,
            &[&data.name, indices],
            vec![attr_int("axis", axis as i64)],
            shape,
        )
    }

    /// `Where(cond, a, b)` with the shape of `cond`.
    pub fn where_(&mut self, cond: &Value, a: &str, b: &str, hint: &str) -> Value {
        self.node(
            "Where",
            hint,
            &[&cond.name, a, b],
            vec![],
            cond.shape.clone(),
        )
    }

    /// `Cast` to `to`.
    pub fn cast(&mut self, x: &Value, to: DataType, hint: &str) -> Value {
        self.node(
            "Cast",
            hint,
            &[&x.name],
            vec![attr_int("to", to as i64)],
            x.shape.clone(),
        )
    }

    /// Integer floor division of `x` by the positive constant `d`, exact for negative values
    /// (as PyTorch's `//`): `(x - Mod(x, d)) / d` with Python-style `Mod`.
    pub fn floor_div_i64(&mut self, x: &Value, d: i64, hint: &str) -> Value {
        let c = self.const_i64(&[], &[d]);
        let m = self.node(
            "Mod",
            hint,
            &[&x.name, &c],
            vec![attr_int("fmod", 0)],
            x.shape.clone(),
        );
        let s = self.node("Sub", hint, &[&x.name, &m.name], vec![], x.shape.clone());
        self.node("Div", hint, &[&s.name, &c], vec![], x.shape.clone())
    }
}
