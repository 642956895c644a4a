//! The exported graph's structure: onnx's checker and strict shape inference (through
//! `$MONOSCENE_PYTHON` / `python3` with the `onnx` package; SKIPPED without one), a
//! structural walk of the model (read back by candle-onnx too), the key coverage of the state
//! dict, the sidecar, weight files and the errors of bad options and weights.

mod common;

use candle_core::{DType, Device, Tensor};
use common::*;
use monoscene_export::onnx::{tensor_proto::DataType, ModelProto};
use monoscene_export::{
    build_model, export_onnx, export_weight_file, ExportError, ExportOptions, ExternalData,
    ModelJson, METADATA_KEY,
};
use monoscene_model::weights::{self, expected_shapes};
use monoscene_model::{Backbone, Config, MonoScene};
use std::collections::{BTreeSet, HashMap, HashSet};

fn nyu_small() -> Config {
    Config {
        backbone: Backbone::B0,
        feature: 16,
        full_scene_size: [16, 8, 16],
        ..Config::nyu()
    }
}

fn kitti_small() -> Config {
    Config {
        backbone: Backbone::B0,
        feature: 8,
        full_scene_size: [32, 32, 16],
        ..Config::kitti()
    }
}

#[test]
fn passes_the_onnx_checker_and_strict_shape_inference() {
    let Some(py) = python_with_onnx("onnx checker") else {
        return;
    };
    let dir = scratch("checker");
    let cases: Vec<(&str, Config, ExportOptions)> = vec![
        (
            "nyu_f32_relations",
            nyu_small(),
            ExportOptions {
                image_size: [61, 83],
                with_relations: true,
                ..ExportOptions::for_dataset(monoscene_model::Dataset::Nyu)
            },
        ),
        (
            "kitti_fp16",
            kitti_small(),
            ExportOptions {
                image_size: [47, 150],
                fp16: true,
                with_relations: true,
                ..ExportOptions::for_dataset(monoscene_model::Dataset::Kitti)
            },
        ),
        (
            "nyu_external_opset21",
            nyu_small(),
            ExportOptions {
                image_size: [32, 40],
                opset: 21,
                external_data: ExternalData::Always,
                ..ExportOptions::for_dataset(monoscene_model::Dataset::Nyu)
            },
        ),
    ];
    for (name, cfg, opts) in cases {
        let path = dir.join(format!("{name}.onnx"));
        let report = export_onnx(&synthetic_model(&cfg).unwrap(), &opts, &path).unwrap();
        let inferred = onnx_check(&py, &path).unwrap();
        for o in &report.outputs {
            let want: Vec<i64> = o.shape.iter().map(|&d| d as i64).collect();
            assert_eq!(
                inferred.get(&o.name),
                Some(&want),
                "{name}: inferred shape of {}",
                o.name
            );
        }
        eprintln!("{name}: checker and shape inference ok, outputs {inferred:?}");
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// Reads an exported model with our message types, after checking that candle-onnx (an
/// independent reader, generated from `onnx.proto3`) decodes the same graph.
fn read_model(path: &std::path::Path) -> ModelProto {
    use prost::Message;
    let theirs = candle_onnx::read_file(path).unwrap();
    let ours = ModelProto::decode(std::fs::read(path).unwrap().as_slice()).unwrap();
    let (tg, og) = (theirs.graph.unwrap(), ours.graph.clone().unwrap());
    assert_eq!(theirs.ir_version, ours.ir_version);
    assert_eq!(theirs.metadata_props.len(), ours.metadata_props.len());
    assert_eq!(tg.node.len(), og.node.len());
    for (t, o) in tg.node.iter().zip(&og.node) {
        assert_eq!(
            (&t.op_type, &t.input, &t.output),
            (&o.op_type, &o.input, &o.output)
        );
        assert_eq!(t.attribute.len(), o.attribute.len(), "{}", o.name);
        for (ta, oa) in t.attribute.iter().zip(&o.attribute) {
            assert_eq!(
                (&ta.name, ta.r#type, &ta.ints, ta.i),
                (&oa.name, oa.r#type, &oa.ints, oa.i)
            );
        }
    }
    assert_eq!(tg.initializer.len(), og.initializer.len());
    for (t, o) in tg.initializer.iter().zip(&og.initializer) {
        assert_eq!(
            (&t.name, &t.dims, t.data_type),
            (&o.name, &o.dims, o.data_type)
        );
        assert_eq!(t.raw_data, o.raw_data, "{}", o.name);
    }
    ours
}

/// Walks a model as our types decode it: every node input is a graph input, an
/// initializer or an earlier node's output (topological order), names are unique, the
/// graph's inputs and outputs are as documented, initializers are the network's
/// state-dict keys with their shapes (plus int64 / zero constants), no BatchNorm is left.
fn check_structure(m: &ModelProto, cfg: &Config, opts: &ExportOptions) -> HashMap<String, usize> {
    assert_eq!(m.ir_version, monoscene_export::ir_version_for(opts.opset));
    assert_eq!(m.opset_import.len(), 1);
    assert_eq!(
        (m.opset_import[0].domain.as_str(), m.opset_import[0].version),
        ("", opts.opset)
    );
    let g = m.graph.as_ref().expect("graph");
    let shapes = expected_shapes(|vb| MonoScene::new(cfg, vb)).unwrap();
    let float = if opts.fp16 {
        DataType::Float16
    } else {
        DataType::Float
    } as i32;
    let mut defined: HashSet<String> = HashSet::new();
    for t in &g.initializer {
        assert!(
            defined.insert(t.name.clone()),
            "initializer {} twice",
            t.name
        );
        let dims: Vec<usize> = t.dims.iter().map(|&d| d as usize).collect();
        if let Some(s) = shapes.get(&t.name) {
            assert_eq!(&dims, s, "{}", t.name);
            assert_eq!(t.data_type, float, "{}", t.name);
        } else if t.name.ends_with(".bias") {
            // The bias a folded BatchNorm gives a bias-free convolution.
            let w = t.name.trim_end_matches(".bias").to_string() + ".weight";
            assert_eq!(
                shapes.get(&w).map(|s| s[0..1].to_vec()),
                Some(dims.clone()),
                "{}",
                t.name
            );
            let bn_doc = t.doc_string.contains("BatchNorm");
            assert!(bn_doc, "{}: a bias that is not a folded BatchNorm", t.name);
        } else {
            assert!(
                t.name.starts_with("const/") || t.name.contains("zero_column"),
                "unexpected initializer {}",
                t.name
            );
        }
        let n: usize = dims.iter().product();
        let es = match t.data_type {
            x if x == DataType::Float as i32 => 4,
            x if x == DataType::Float16 as i32 => 2,
            x if x == DataType::Int64 as i32 => 8,
            other => panic!("{}: data type {other}", t.name),
        };
        assert_eq!(t.raw_data.len(), n * es, "{}", t.name);
    }
    let n_vox = cfg.n_voxels();
    let [h, w] = opts.image_size;
    let io = |v: &monoscene_export::onnx::ValueInfoProto| {
        use monoscene_export::onnx::{
            tensor_shape_proto::dimension::Value as D, type_proto::Value as T,
        };
        match v.r#type.as_ref().and_then(|t| t.value.as_ref()) {
            Some(T::TensorType(t)) => {
                let dims: Vec<usize> = t
                    .shape
                    .as_ref()
                    .unwrap()
                    .dim
                    .iter()
                    .map(|d| match d.value {
                        Some(D::DimValue(v)) => v as usize,
                        _ => panic!("{}: symbolic dimension", v.name),
                    })
                    .collect();
                (v.name.clone(), t.elem_type, dims)
            }
            _ => panic!("{}: not a tensor", v.name),
        }
    };
    let inputs: Vec<_> = g.input.iter().map(io).collect();
    assert_eq!(
        inputs,
        vec![
            ("img".to_string(), DataType::Float as i32, vec![1, 3, h, w]),
            (
                "projected_pix".to_string(),
                DataType::Int64 as i32,
                vec![n_vox, 2]
            ),
            ("fov_mask".to_string(), DataType::Bool as i32, vec![n_vox]),
        ]
    );
    let outputs: Vec<_> = g.output.iter().map(io).collect();
    assert_eq!(outputs[0].0, "ssc_logit");
    assert_eq!(outputs[0].1, DataType::Float as i32);
    assert_eq!(outputs[0].2[..2], [1, cfg.n_classes]);
    assert_eq!(outputs.len(), 1 + opts.with_relations as usize);
    for i in &g.input {
        defined.insert(i.name.clone());
    }
    let mut ops: HashMap<String, usize> = HashMap::new();
    for n in &g.node {
        for i in &n.input {
            assert!(
                i.is_empty() || defined.contains(i),
                "node {} reads {i} before it is defined",
                n.name
            );
        }
        for o in &n.output {
            assert!(defined.insert(o.clone()), "{o} defined twice");
        }
        *ops.entry(n.op_type.clone()).or_default() += 1;
    }
    for o in &g.output {
        assert!(
            defined.contains(&o.name),
            "output {} is not produced",
            o.name
        );
    }
    assert!(!ops.contains_key("BatchNormalization"), "{ops:?}");
    ops
}

#[test]
fn loads_with_candle_onnx_and_is_well_formed() {
    let dir = scratch("structure");
    for (cfg, opts, upsamples) in [
        (
            nyu_small(),
            ExportOptions {
                image_size: [61, 83],
                with_relations: true,
                ..ExportOptions::for_dataset(monoscene_model::Dataset::Nyu)
            },
            2,
        ),
        (
            kitti_small(),
            ExportOptions {
                image_size: [47, 150],
                fp16: true,
                ..ExportOptions::for_dataset(monoscene_model::Dataset::Kitti)
            },
            3,
        ),
    ] {
        let path = dir.join("model.onnx");
        export_onnx(&synthetic_model(&cfg).unwrap(), &opts, &path).unwrap();
        let m = read_model(&path);
        let ops = check_structure(&m, &cfg, &opts);
        eprintln!("{:?}: {ops:?}", cfg.dataset);
        assert_eq!(ops.get("ConvTranspose"), Some(&upsamples));
        // One Gather of features per projected scale, two more for x and y.
        assert_eq!(ops.get("Gather"), Some(&(3 * cfg.project_res.len())));
        assert_eq!(ops.get("Where"), Some(&cfg.project_res.len()));
        // Bilinear resizes: one per decoder level whose skip differs in size.
        assert!(ops.get("Resize").copied().unwrap_or(0) >= 4);
        // 3D convolutions have 3D kernels and 5-D weights; 2D ones 4-D.
        let g = m.graph.as_ref().unwrap();
        let dims: HashMap<&str, usize> = g
            .initializer
            .iter()
            .map(|t| (t.name.as_str(), t.dims.len()))
            .collect();
        for n in g.node.iter().filter(|n| n.op_type == "Conv") {
            let rank = dims[n.input[1].as_str()];
            let k = n
                .attribute
                .iter()
                .find(|a| a.name == "kernel_shape")
                .unwrap();
            assert_eq!(k.ints.len() + 2, rank, "{}", n.name);
            assert_eq!(
                n.input[1].starts_with("net_3d_decoder."),
                rank == 5,
                "{}",
                n.name
            );
        }
        // The sidecar is in the metadata too.
        let meta = m
            .metadata_props
            .iter()
            .find(|p| p.key == METADATA_KEY)
            .unwrap();
        let json: ModelJson = serde_json::from_str(&meta.value).unwrap();
        assert_eq!(json.config, cfg);
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// The state-dict entries the network's own autograd finds unused: those that get no
/// gradient from the class logits of a training-mode forward (a BatchNorm's running
/// statistics count as used with its weight). The same set, found without the graph.
fn untouched_by_the_gradient(cfg: &Config, shapes: &BTreeSet<String>) -> BTreeSet<String> {
    let expected = expected_shapes(|vb| MonoScene::new(cfg, vb)).unwrap();
    let varmap = weights::synthetic_varmap(expected.iter(), DType::F32, &Device::Cpu).unwrap();
    let vb = candle_nn::VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    let model = MonoScene::new(cfg, vb).unwrap();
    let inp = random_inputs(cfg, 40, 56, 3);
    let n = cfg.n_voxels();
    let img = Tensor::from_vec(inp.img, (1, 3, 40, 56), &Device::Cpu).unwrap();
    let pix = Tensor::from_vec(inp.pix, (n, 2), &Device::Cpu).unwrap();
    let fov: Vec<u8> = inp.fov.iter().map(|&b| b as u8).collect();
    let fov = Tensor::from_vec(fov, n, &Device::Cpu).unwrap();
    let out = model.forward_t(&img, &pix, &fov, true).unwrap();
    let grads = out.ssc_logit.sum_all().unwrap().backward().unwrap();
    let data = varmap.data().lock().unwrap();
    let has_grad = |k: &str| data.get(k).is_some_and(|v| grads.get(v).is_some());
    shapes
        .iter()
        .filter(|k| {
            let stat = k
                .strip_suffix(".running_mean")
                .or(k.strip_suffix(".running_var"));
            match stat {
                Some(bn) => !has_grad(&format!("{bn}.weight")),
                None => !has_grad(k),
            }
        })
        .cloned()
        .collect()
}

#[test]
fn uses_every_state_dict_entry_the_architecture_needs() {
    for cfg in [
        nyu_small(),
        kitti_small(),
        Config {
            project_res: vec![4, 8],
            context_prior: false,
            ..nyu_small()
        },
    ] {
        let opts = ExportOptions {
            image_size: [40, 56],
            ..ExportOptions::for_dataset(cfg.dataset)
        };
        let built = build_model(&synthetic_model(&cfg).unwrap(), &opts).unwrap();
        let shapes: BTreeSet<String> = expected_shapes(|vb| MonoScene::new(&cfg, vb))
            .unwrap()
            .into_keys()
            .collect();
        let unused: BTreeSet<String> = built.unused_keys.iter().cloned().collect();
        assert_eq!(unused, untouched_by_the_gradient(&cfg, &shapes), "{cfg:?}");
        // What the architecture leaves out: bn2 of the encoder, downsample2..4 of the
        // stride-1 bottlenecks, the decoder's 1:16 output and levels below the finest scale.
        assert!(
            unused.iter().any(|k| k.contains("original_model.bn2.")),
            "{unused:?}"
        );
        assert!(unused.iter().any(|k| k.contains(".0.main.0.downsample2.")));
        assert!(unused.iter().any(|k| k.contains("resize_output_1_16.")));
        let coarse = cfg.project_res.iter().all(|&s| s >= 4);
        assert_eq!(unused.iter().any(|k| k.contains("decoder.up2.")), coarse);
        // Used = initializers named after keys, or BatchNorm entries folded into them.
        let names: HashSet<&str> = built
            .model
            .graph
            .as_ref()
            .unwrap()
            .initializer
            .iter()
            .map(|t| t.name.as_str())
            .collect();
        let convs = shapes
            .iter()
            .filter(|k| k.ends_with(".weight") && names.contains(k.as_str()))
            .count();
        assert!(convs > 50, "{convs}");
        eprintln!(
            "{:?}: {} keys, {} unused",
            cfg.dataset,
            shapes.len(),
            unused.len()
        );
    }
}

#[test]
fn sidecar_describes_inputs_classes_and_normalization() {
    let dir = scratch("sidecar");
    let cfg = nyu_small();
    let opts = ExportOptions {
        image_size: [61, 83],
        with_relations: true,
        ..ExportOptions::for_dataset(cfg.dataset)
    };
    let report = export_onnx(&synthetic_model(&cfg).unwrap(), &opts, dir.join("net.onnx")).unwrap();
    assert_eq!(
        report.sidecar_path.as_deref(),
        Some(dir.join("net.json").as_path())
    );
    let json: ModelJson =
        serde_json::from_slice(&std::fs::read(dir.join("net.json")).unwrap()).unwrap();
    assert_eq!(json.format, "monoscene-onnx");
    assert_eq!(json.model, "net.onnx");
    assert_eq!(json.external_data, None);
    assert_eq!(json.preset, "NYU");
    assert_eq!(json.classes.len(), 12);
    assert_eq!(json.classes[0], "empty");
    assert_eq!(json.classes[11], "objs");
    assert_eq!(json.precision, "float32");
    assert_eq!((json.opset, json.ir_version), (17, 8));
    let n = cfg.n_voxels();
    let shapes: Vec<(&str, &str, Vec<usize>)> = json
        .inputs
        .iter()
        .map(|s| (s.name.as_str(), s.dtype.as_str(), s.shape.clone()))
        .collect();
    assert_eq!(
        shapes,
        vec![
            ("img", "float32", vec![1, 3, 61, 83]),
            ("projected_pix", "int64", vec![n, 2]),
            ("fov_mask", "bool", vec![n]),
        ]
    );
    let outs: Vec<(&str, Vec<usize>)> = json
        .outputs
        .iter()
        .map(|s| (s.name.as_str(), s.shape.clone()))
        .collect();
    // 4x2x4 supervoxel grid at 1:16 -> 2x1x2 = 4 supervoxels after the stride-2 context conv.
    assert_eq!(
        outs,
        vec![
            ("ssc_logit", vec![1, 12, 16, 8, 16]),
            ("p_logits", vec![1, 4, 4, 32])
        ]
    );
    assert_eq!(json.voxels.input_order_shape, [16, 16, 8]);
    assert_eq!(
        json.voxels.input_order_axes,
        ["x", "z", "y"].map(String::from)
    );
    assert_eq!(json.voxels.output_grid, [16, 8, 16]);
    assert_eq!(json.image_normalization.mean, [0.485, 0.456, 0.406]);
    assert_eq!(json.image_normalization.std, [0.229, 0.224, 0.225]);
    assert_eq!(json.image_normalization.image_size, [61, 83]);
    // SemanticKITTI: its classes and (x, y, z) order; custom names are kept.
    let kcfg = kitti_small();
    let mut names: Vec<String> = (0..20).map(|i| format!("c{i}")).collect();
    let kopts = ExportOptions {
        image_size: [47, 150],
        class_names: Some(names.clone()),
        ..ExportOptions::for_dataset(kcfg.dataset)
    };
    export_onnx(&synthetic_model(&kcfg).unwrap(), &kopts, dir.join("k.onnx")).unwrap();
    let kjson: ModelJson =
        serde_json::from_slice(&std::fs::read(dir.join("k.json")).unwrap()).unwrap();
    assert_eq!(kjson.classes, names);
    assert_eq!(kjson.voxels.input_order_shape, [16, 16, 8]);
    assert_eq!(
        kjson.voxels.input_order_axes,
        ["x", "y", "z"].map(String::from)
    );
    assert_eq!(kjson.voxels.output_grid, [32, 32, 16]);
    names.pop();
    let bad = ExportOptions {
        class_names: Some(names),
        ..kopts
    };
    let e = export_onnx(&synthetic_model(&kcfg).unwrap(), &bad, dir.join("k2.onnx")).unwrap_err();
    assert!(
        e.to_string().contains("19 class names") && e.to_string().contains("20 classes"),
        "{e}"
    );
    assert!(!dir.join("k2.onnx").exists());
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bad_options_are_refused_with_a_reason() {
    let dir = scratch("bad_options");
    let cfg = Config {
        context_prior: false,
        ..nyu_small()
    };
    let base = ExportOptions {
        image_size: [32, 40],
        ..ExportOptions::for_dataset(cfg.dataset)
    };
    let cases: Vec<(ExportOptions, &str)> = vec![
        (
            ExportOptions {
                with_relations: true,
                ..base.clone()
            },
            "context prior",
        ),
        (
            ExportOptions {
                opset: 12,
                ..base.clone()
            },
            "opset 12",
        ),
        (
            ExportOptions {
                opset: 22,
                ..base.clone()
            },
            "opset 22",
        ),
        (
            ExportOptions {
                image_size: [0, 40],
                ..base.clone()
            },
            "zero side",
        ),
    ];
    for (opts, want) in cases {
        let e =
            export_onnx(&synthetic_model(&cfg).unwrap(), &opts, dir.join("m.onnx")).unwrap_err();
        assert!(matches!(e, ExportError::Options(_)), "{e:?}");
        assert!(e.to_string().contains(want), "{e} lacks {want}");
    }
    let e = export_onnx(&synthetic_model(&cfg).unwrap(), &base, dir.join("m.json")).unwrap_err();
    assert!(e.to_string().contains("extension json"), "{e}");
    // An invalid network configuration is the model crate's error, found before the file
    // is opened.
    let bad_cfg = Config {
        feature: 6,
        ..cfg.clone()
    };
    let e = export_weight_file(
        dir.join("none.ckpt"),
        Some(&bad_cfg),
        &base,
        dir.join("m.onnx"),
    )
    .unwrap_err();
    assert!(
        matches!(e, ExportError::Model(_)) && e.to_string().contains("feature 6"),
        "{e}"
    );
    assert!(
        std::fs::read_dir(&dir).unwrap().next().is_none(),
        "files were left behind"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// Writes the synthetic weights of `cfg` (full keys) to a safetensors file, optionally
/// dropping `drop` and reshaping `reshape`.
fn write_weights(cfg: &Config, path: &std::path::Path, drop: Option<&str>, reshape: Option<&str>) {
    let shapes = expected_shapes(|vb| MonoScene::new(cfg, vb)).unwrap();
    let mut map: HashMap<String, Tensor> = HashMap::new();
    for (k, s) in &shapes {
        if Some(k.as_str()) == drop {
            continue;
        }
        let mut t = weights::synthetic_tensor(k, s.as_slice(), DType::F32, &Device::Cpu).unwrap();
        if Some(k.as_str()) == reshape {
            t = t.flatten_all().unwrap();
        }
        map.insert(k.clone(), t);
    }
    candle_core::safetensors::save(&map, path).unwrap();
}

#[test]
fn exports_a_weight_file_and_reports_bad_ones() {
    let dir = scratch("weight_file");
    let cfg = Config {
        feature: 8,
        full_scene_size: [8, 8, 8],
        ..nyu_small()
    };
    let file = dir.join("w.safetensors");
    write_weights(&cfg, &file, None, None);
    let opts = ExportOptions {
        image_size: [32, 48],
        ..ExportOptions::for_dataset(cfg.dataset)
    };
    let out = dir.join("m.onnx");
    let report = export_weight_file(&file, Some(&cfg), &opts, &out).unwrap();
    assert!(out.exists() && report.sidecar_path.is_some());
    // Same model as from the synthetic VarBuilder: same initializers, bit for bit.
    let a = read_model(&out);
    let b = build_model(&synthetic_model(&cfg).unwrap(), &opts)
        .unwrap()
        .model;
    let (ga, gb) = (a.graph.unwrap(), b.graph.unwrap());
    assert_eq!(ga.initializer, gb.initializer);
    assert_eq!(ga.node, gb.node);
    if let Some(env) = ort_env("weight_file") {
        let inp = random_inputs(&cfg, 32, 48, 11);
        let onnx = run_ort(env, &out, &inp).unwrap();
        let file_model = MonoScene::load_with_config(
            weights::WeightFile::open(&file).unwrap(),
            &cfg,
            &Device::Cpu,
        )
        .unwrap();
        let want = run_candle(&file_model, &inp).unwrap();
        assert_close(
            "weight file ssc_logit",
            &onnx["ssc_logit"],
            &want["ssc_logit"],
            1e-4,
        );
    }
    // A missing and a mis-shaped key: one error naming the file and both keys.
    let bad = dir.join("bad.safetensors");
    let missing = "net_3d_decoder.ssc_head_1_4.conv0.bias";
    let reshaped = "net_rgb.decoder.up2._net.0.weight";
    write_weights(&cfg, &bad, Some(missing), Some(reshaped));
    let e = export_weight_file(&bad, Some(&cfg), &opts, dir.join("bad.onnx")).unwrap_err();
    let msg = e.to_string();
    assert!(
        msg.contains("bad.safetensors") && msg.contains(missing) && msg.contains(reshaped),
        "{msg}"
    );
    assert!(!dir.join("bad.onnx").exists());
    // Not a weight file at all.
    std::fs::write(dir.join("junk.safetensors"), b"not a weight file").unwrap();
    let e = export_weight_file(
        dir.join("junk.safetensors"),
        Some(&cfg),
        &opts,
        dir.join("j.onnx"),
    )
    .unwrap_err();
    assert!(e.to_string().contains("junk.safetensors"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

/// The network `cfg` with the synthetic weights, `key` scaled by `factor`.
fn tampered(cfg: &Config, key: &str, factor: f64) -> MonoScene {
    let shapes = expected_shapes(|vb| MonoScene::new(cfg, vb)).unwrap();
    let mut map: HashMap<String, Tensor> = HashMap::new();
    for (k, s) in &shapes {
        let mut t = weights::synthetic_tensor(k, s.as_slice(), DType::F32, &Device::Cpu).unwrap();
        if k == key {
            t = (t * factor).unwrap();
        }
        map.insert(k.clone(), t);
    }
    let vb = candle_nn::VarBuilder::from_tensors(map, DType::F32, &Device::Cpu);
    MonoScene::new(cfg, vb).unwrap()
}

#[test]
fn fp16_overflow_names_the_key() {
    let dir = scratch("tampered");
    let cfg = Config {
        feature: 8,
        full_scene_size: [8, 8, 8],
        ..nyu_small()
    };
    let key = "net_3d_decoder.ssc_head_1_4.conv_classes.weight";
    let opts = ExportOptions {
        image_size: [32, 40],
        ..ExportOptions::for_dataset(cfg.dataset)
    };
    let big = tampered(&cfg, key, 1e6);
    // float32 holds the values; float16 cannot.
    export_onnx(&big, &opts, dir.join("f32.onnx")).unwrap();
    let opts16 = ExportOptions {
        fp16: true,
        ..opts.clone()
    };
    let e = export_onnx(&big, &opts16, dir.join("f16.onnx")).unwrap_err();
    assert!(
        e.to_string().contains(key) && e.to_string().contains("float16"),
        "{e}"
    );
    assert!(!dir.join("f16.onnx").exists());
    // A folded BatchNorm is checked after folding: a huge scale overflows its conv.
    let bn = "net_3d_decoder.ssc_head_1_4.bn1.0.weight";
    let e = export_onnx(&tampered(&cfg, bn, 1e9), &opts16, dir.join("bn.onnx")).unwrap_err();
    let conv = "net_3d_decoder.ssc_head_1_4.conv1.0.weight";
    assert!(e.to_string().contains(conv), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

/// A model, its external data and its sidecar take their places together: an export whose
/// sidecar cannot be written changes none of the earlier export's files; an export over a
/// symbolic link writes a file of the default permissions; an inline export removes the
/// external data an earlier one left beside it.
#[test]
fn the_files_of_an_export_are_replaced_together() {
    let dir = scratch("together");
    let cfg = Config {
        feature: 8,
        full_scene_size: [8, 8, 8],
        ..nyu_small()
    };
    let model = synthetic_model(&cfg).unwrap();
    let opts = ExportOptions {
        image_size: [32, 48],
        external_data: ExternalData::Always,
        ..ExportOptions::for_dataset(cfg.dataset)
    };
    let out = dir.join("m.onnx");
    export_onnx(&model, &opts, &out).unwrap();
    let names = ["m.onnx", "m.onnx.data", "m.json"];
    let before: Vec<Vec<u8>> = names
        .iter()
        .map(|n| std::fs::read(dir.join(n)).unwrap())
        .collect();
    let listing = || {
        let mut v: Vec<String> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    };

    // Another export whose sidecar cannot replace what is at its path (here a folder).
    let other = dir.join("other.onnx");
    export_onnx(&model, &opts, &other).unwrap();
    std::fs::remove_file(dir.join("other.json")).unwrap();
    std::fs::create_dir(dir.join("other.json")).unwrap();
    let other_before = std::fs::read(&other).unwrap();
    let bigger = ExportOptions {
        image_size: [64, 96],
        ..opts.clone()
    };
    let e = export_onnx(&model, &bigger, &other).unwrap_err();
    assert!(e.to_string().contains("other.json"), "{e}");
    assert_eq!(std::fs::read(&other).unwrap(), other_before);
    std::fs::remove_dir(dir.join("other.json")).unwrap();
    assert_eq!(
        listing(),
        [
            "m.json",
            "m.onnx",
            "m.onnx.data",
            "other.onnx",
            "other.onnx.data"
        ],
        "no temporary or backup stays"
    );
    for (n, b) in names.iter().zip(&before) {
        assert_eq!(&std::fs::read(dir.join(n)).unwrap(), b, "{n}");
    }

    // Inline over the external-data export: its data file goes.
    let inline = ExportOptions {
        external_data: ExternalData::Never,
        ..opts.clone()
    };
    let r = export_onnx(&model, &inline, &out).unwrap();
    assert!(r.external_data.is_none());
    assert!(!dir.join("m.onnx.data").exists());

    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let link = dir.join("link.onnx");
        std::os::unix::fs::symlink(dir.join("nowhere.onnx"), &link).unwrap();
        export_onnx(&model, &inline, &link).unwrap();
        let meta = std::fs::symlink_metadata(&link).unwrap();
        assert!(meta.is_file());
        assert_ne!(meta.permissions().mode() & 0o777, 0o777);
    }
    std::fs::remove_dir_all(&dir).ok();
}
