//! Weight loading: the Lightning checkpoint layout of the official `monoscene_nyu.ckpt` /
//! `monoscene_kitti.ckpt` (a torch zip-pickle whose `hyper_parameters` is an `AttributeDict`),
//! on the torch-written fixture `ckpt_layout_unet3d_nyu_f16.ckpt` and on a whole MonoScene
//! checkpoint written here in the same layout; conversion to safetensors; and the one-error
//! report of missing, unexpected and mis-shaped keys.

mod common;

use candle_core::{DType, Device, Tensor};
use common::*;
use monoscene_model::unet3d::UNet3dNyu;
use monoscene_model::weights::{
    expected_shapes, synthetic_tensor, synthetic_values, synthetic_var_builder, Checkpoint,
    HyperParameters, WeightFile,
};
use monoscene_model::{Backbone, Config, Dataset, Error, MonoScene};
use std::io::Write;
use std::path::{Path, PathBuf};

const CKPT: &str = "ckpt_layout_unet3d_nyu_f16.ckpt";

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("monoscene-model-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn unet(
    hp: &HyperParameters,
) -> impl Fn(candle_nn::VarBuilder<'static>) -> candle_core::Result<UNet3dNyu> + '_ {
    move |vb| {
        UNet3dNyu::new(
            hp.n_classes.unwrap(),
            hp.feature.unwrap(),
            hp.full_scene_size.unwrap(),
            hp.n_relations.unwrap(),
            hp.context_prior.unwrap(),
            vb,
        )
    }
}

#[test]
fn torch_written_checkpoint_reads_hyper_parameters_and_weights() {
    let ck = Checkpoint::open(local(CKPT)).unwrap();
    let hp = HyperParameters::from_value(ck.hyper_parameters().unwrap(), Some(&ck)).unwrap();
    assert_eq!(hp.dataset.as_deref(), Some("NYU"));
    assert_eq!(hp.n_classes, Some(12));
    assert_eq!(hp.feature, Some(16));
    assert_eq!(hp.full_scene_size, Some([16, 8, 16]));
    assert_eq!(hp.project_scale, Some(1));
    assert_eq!(hp.n_relations, Some(4));
    assert_eq!(hp.context_prior, Some(true));
    assert_eq!(hp.project_res, Some(vec![1, 2, 4, 8]));
    assert_eq!(hp.frustum_size, Some(8));
    assert_eq!(hp.relation_loss, Some(true));
    assert_eq!(hp.lr, Some(1e-4));
    assert_eq!(hp.class_names.as_ref().map(|c| c.len()), Some(12));
    let cw = hp.class_weights.as_ref().unwrap();
    assert_eq!(cw.len(), 12);
    assert!(cw.iter().all(|w| w.is_finite() && *w > 0.0), "{cw:?}");
    let cfg = Config::from_hyper_parameters(&hp, None).unwrap();
    assert_eq!(
        (cfg.dataset, cfg.feature, cfg.n_classes),
        (Dataset::Nyu, 16, 12)
    );

    // The state dict holds the synthetic weights of the 3D UNet, byte for byte.
    let mut n = 0;
    for key in ck.keys() {
        let t = ck.tensor(key, &Device::Cpu).unwrap();
        let s = synthetic_tensor(key, t.dims(), t.dtype(), &Device::Cpu).unwrap();
        let (d, _) = diff(
            &t.to_dtype(DType::F32).unwrap(),
            &s.to_dtype(DType::F32).unwrap(),
        );
        assert_eq!(d, 0.0, "{key}");
        n += 1;
    }
    assert_eq!(n, 545);

    // Loaded through the checked loader, the UNet reproduces the reference's eval output.
    let net = WeightFile::open(local(CKPT))
        .unwrap()
        .load_checked(DType::F32, &Device::Cpu, unet(&hp))
        .unwrap();
    let f = Fixture::open(local("unet3d_nyu_f16.safetensors"));
    let out = net.forward_t(&f.get("x3d"), false).unwrap();
    close(
        "ckpt eval ssc_logit",
        &out.ssc_logit,
        &f.get("eval.ssc_logit"),
        1e-4,
    );
    close(
        "ckpt eval P_logits",
        out.p_logits.as_ref().unwrap(),
        &f.get("eval.P_logits"),
        1e-4,
    );
}

#[test]
fn checkpoint_converts_to_safetensors_with_its_hyper_parameters() {
    let src = WeightFile::open(local(CKPT)).unwrap();
    let hp = src.hyper_parameters().unwrap().unwrap();
    let cfg = Config::from_hyper_parameters(&hp, None).unwrap();
    let out = scratch("converted_unet3d.safetensors");
    src.save_safetensors(&out, Some(&cfg)).unwrap();
    let dir = out.parent().unwrap();
    let leftovers: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().ends_with(".tmp"))
        .collect();
    assert!(leftovers.is_empty(), "temporary files left: {leftovers:?}");
    let conv = WeightFile::open(&out).unwrap();
    assert_eq!(conv.shapes(), src.shapes());
    assert_eq!(conv.hyper_parameters().unwrap(), Some(hp.clone()));
    assert_eq!(conv.stored_config().unwrap(), Some(cfg));
    let (WeightFile::Checkpoint(a), WeightFile::Safetensors(b)) = (&src, &conv) else {
        panic!("formats")
    };
    for key in a.keys() {
        let (x, dx, sx) = a.tensor_bytes(key).unwrap();
        let (y, dy, sy) = b.tensor_bytes(key).unwrap();
        assert_eq!((&x[..], dx, sx.as_slice()), (y, dy, sy), "{key}");
    }
    let net = conv
        .load_checked(DType::F32, &Device::Cpu, unet(&hp))
        .unwrap();
    let f = Fixture::open(local("unet3d_nyu_f16.safetensors"));
    let o = net.forward_t(&f.get("x3d"), false).unwrap();
    close(
        "converted eval ssc_logit",
        &o.ssc_logit,
        &f.get("eval.ssc_logit"),
        1e-4,
    );
    std::fs::remove_file(&out).unwrap();
}

#[test]
fn mismatched_keys_are_all_listed_in_one_error() {
    let ck = Checkpoint::open(local(CKPT)).unwrap();
    let mut hp = HyperParameters::from_value(ck.hyper_parameters().unwrap(), Some(&ck)).unwrap();
    // 11 classes: the class head is mis-shaped; 5 relations: one relation conv is missing and
    // the CRP's resize conv is mis-shaped.
    hp.n_classes = Some(11);
    hp.n_relations = Some(5);
    let err = WeightFile::open(local(CKPT))
        .unwrap()
        .load_checked(DType::F32, &Device::Cpu, unet(&hp))
        .unwrap_err();
    let msg = err.to_string();
    match err {
        Error::KeyMismatch {
            path,
            missing,
            unexpected,
            mismatched,
        } => {
            assert_eq!(path, local(CKPT));
            let missing: Vec<&str> = missing.iter().map(|(k, _)| k.as_str()).collect();
            assert_eq!(
                missing,
                [
                    "CP_mega_voxels.context_prior_logits.4.0.bias",
                    "CP_mega_voxels.context_prior_logits.4.0.weight"
                ]
            );
            assert!(unexpected.is_empty());
            let mis: Vec<&str> = mismatched.iter().map(|(k, _, _)| k.as_str()).collect();
            assert_eq!(
                mis,
                [
                    "CP_mega_voxels.resize.0.weight",
                    "ssc_head_1_4.conv_classes.bias",
                    "ssc_head_1_4.conv_classes.weight"
                ]
            );
            assert_eq!(mismatched[1].1, vec![11]);
            assert_eq!(mismatched[1].2, vec![12]);
        }
        other => panic!("expected a key mismatch, got {other}"),
    }
    assert!(
        msg.contains(CKPT) && msg.contains("2 missing") && msg.contains("3 mis-shaped"),
        "{msg}"
    );

    // With the CRP off every CRP key of the file is unexpected (its batch-norm counters too:
    // they belong to layers the network does not have).
    hp.n_classes = Some(12);
    hp.context_prior = Some(false);
    let err = WeightFile::open(local(CKPT))
        .unwrap()
        .load_checked(DType::F32, &Device::Cpu, unet(&hp))
        .unwrap_err();
    let Error::KeyMismatch {
        unexpected,
        missing,
        mismatched,
        ..
    } = err
    else {
        panic!("expected a key mismatch")
    };
    let crp = ck
        .keys()
        .filter(|k| k.starts_with("CP_mega_voxels."))
        .count();
    assert!(crp > 50);
    assert_eq!(unexpected.len(), crp);
    assert!(missing.is_empty() && mismatched.is_empty());

    // A whole-MonoScene load of this 3D-UNet-only file reports every key in one error.
    let err = MonoScene::load(local(CKPT), &Device::Cpu).unwrap_err();
    // Its message lists the first few keys of each kind, not thousands.
    let msg = err.to_string();
    assert!(msg.len() < 4000 && msg.contains(" more"), "{msg}");
    let Error::KeyMismatch {
        unexpected,
        missing,
        ..
    } = err
    else {
        panic!("expected a key mismatch")
    };
    assert_eq!(unexpected.len(), ck.keys().count());
    assert!(missing.len() > 1000, "{}", missing.len());
}

#[test]
fn bad_files_give_clear_errors() {
    let p = scratch("not_a_checkpoint.ckpt");
    std::fs::write(&p, b"definitely not a checkpoint").unwrap();
    let msg = WeightFile::open(&p).unwrap_err().to_string();
    assert!(
        msg.contains("not_a_checkpoint.ckpt") && msg.contains("safetensors"),
        "{msg}"
    );
    // A zip archive without a pickle.
    let z = scratch("empty.ckpt");
    let mut w = zip::ZipWriter::new(std::fs::File::create(&z).unwrap());
    let opts =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    w.start_file("archive/version", opts).unwrap();
    w.write_all(b"3\n").unwrap();
    w.finish().unwrap();
    let msg = Checkpoint::open(&z).unwrap_err().to_string();
    assert!(
        msg.contains("empty.ckpt") && msg.contains("data.pkl"),
        "{msg}"
    );
    let missing = scratch("does_not_exist.ckpt");
    let msg = WeightFile::open(&missing).unwrap_err().to_string();
    assert!(msg.contains("does_not_exist.ckpt"), "{msg}");
    std::fs::remove_file(&p).unwrap();
    std::fs::remove_file(&z).unwrap();
}

/// Files written by torch's own `torch.save` (2.16, `tests/make_torch_layouts.py`), zip and
/// the layout before 1.6: every dtype candle holds, views into a shared storage (transposed,
/// at an offset, stride 0, channels-last), 0-d and empty tensors read as torch reads them;
/// a file name that misled the zip crate's search for the archive's start; a state dict
/// under `model`. An int8 or uint16 tensor, which candle cannot hold, is refused naming what
/// the file asks for.
#[test]
fn every_layout_torch_writes_is_read() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    let expected = WeightFile::open(dir.join("torch_expected.safetensors")).unwrap();
    let values = |t: &Tensor| -> Vec<f64> {
        t.flatten_all()
            .unwrap()
            .to_dtype(DType::F64)
            .unwrap()
            .to_vec1()
            .unwrap()
    };
    for name in ["torch_zip.pth", "torch_legacy_p5.pth"] {
        let file = WeightFile::open(dir.join(name)).unwrap();
        assert_eq!(file.shapes(), expected.shapes(), "{name}");
        for key in expected.shapes().keys() {
            let want = expected.tensor(key, &Device::Cpu).unwrap();
            let got = file.tensor(key, &Device::Cpu).unwrap();
            assert_eq!(got.dtype(), want.dtype(), "{name} {key}");
            assert_eq!(got.dims(), want.dims(), "{name} {key}");
            assert_eq!(values(&got), values(&want), "{name} {key}");
        }
    }
    // Its first central record is as long as the zip64 end records after the directory.
    let odd = WeightFile::open(dir.join("torch_name_of_21chars.pth")).unwrap();
    assert_eq!(
        values(&odd.tensor("x", &Device::Cpu).unwrap()),
        [0.0, 1.0, 2.0]
    );
    let script = WeightFile::open(dir.join("torch_model_key.pth")).unwrap();
    assert_eq!(
        values(&script.tensor("w", &Device::Cpu).unwrap()),
        [0.0, 1.0, 2.0, 3.0]
    );
    for (name, says) in [
        ("torch_int8.pth", "CharStorage"),
        ("torch_uint16.pth", "_rebuild_tensor_v3"),
        ("torch_uint16_legacy.pth", "_rebuild_tensor_v3"),
    ] {
        let msg = WeightFile::open(dir.join(name)).unwrap_err().to_string();
        assert!(msg.contains(name) && msg.contains(says), "{msg}");
    }
}

/// Hyper-parameters in OmegaConf's containers (a Hydra config), as torch and omegaconf 2.4
/// pickle them, read as the values they hold.
#[test]
fn omegaconf_hyper_parameters_are_read() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    // A fixture's hyper-parameters, its pickle calling nothing beyond plain data.
    let read = |name: &str| {
        let file = WeightFile::open(dir.join(name)).unwrap();
        assert!(
            file.foreign_calls().is_empty(),
            "{:?}",
            file.foreign_calls()
        );
        file.hyper_parameters().unwrap().unwrap()
    };
    let hp = read("torch_omegaconf.ckpt");
    assert_eq!(hp.dataset.as_deref(), Some("NYU"));
    assert_eq!((hp.n_classes, hp.feature), (Some(12), Some(64)));
    assert_eq!(hp.full_scene_size, Some([60, 36, 60]));
    assert_eq!(hp.project_res, Some(vec![1, 2, 4, 8]));
    assert_eq!(hp.class_names, Some(vec!["empty".into(), "ceiling".into()]));
    assert_eq!(hp.class_weights, Some(vec![0.05, 1.0]));
    assert_eq!((hp.context_prior, hp.lr), (Some(true), Some(1e-4)));
    // `???` is OmegaConf's missing value; `${n_relations}` names another field.
    assert_eq!(hp.weight_decay, None);
    assert_eq!((hp.n_relations, hp.frustum_size), (Some(4), Some(4)));

    let hp = read("torch_listconfig.ckpt");
    assert_eq!(hp.project_res, Some(vec![1, 4]));
    assert_eq!(hp.full_scene_size, Some([256, 256, 32]));
    assert_eq!(hp.class_names, Some(vec!["a".into(), "b".into()]));
}

/// Writes a checkpoint of `cfg`'s MonoScene with synthetic weights under the official keys
/// and `hyper_parameters` as an `AttributeDict` built by REDUCE + SETITEMS.
fn write_official_layout(path: &Path, cfg: &Config) {
    let mut shapes = expected_shapes(|vb| MonoScene::new(cfg, vb)).unwrap();
    // The official state dicts also hold BatchNorm's num_batches_tracked.
    let bn: Vec<String> = shapes
        .keys()
        .filter_map(|k| {
            k.strip_suffix(".running_mean")
                .map(|s| format!("{s}.num_batches_tracked"))
        })
        .collect();
    for k in bn {
        shapes.insert(k, vec![]);
    }
    let mut p = Pickle(vec![0x80, 2, b'}', b'(']);
    p.str("epoch");
    p.int(29);
    p.str("pytorch-lightning_version");
    p.str("1.5.10");
    p.str("state_dict");
    p.global("collections", "OrderedDict");
    p.0.extend([b')', b'R', b'(']);
    let mut blobs: Vec<(String, Vec<u8>)> = Vec::new();
    for (i, (k, s)) in shapes.iter().enumerate() {
        p.str(k);
        let key = i.to_string();
        if k.ends_with("num_batches_tracked") {
            p.tensor(&key, "LongStorage", s);
            blobs.push((key, 7i64.to_le_bytes().to_vec()));
        } else {
            p.tensor(&key, "FloatStorage", s);
            let v = synthetic_values(k, s);
            blobs.push((key, v.iter().flat_map(|x| x.to_le_bytes()).collect()));
        }
    }
    p.0.push(b'u');
    p.str("hyper_parameters");
    p.global("pytorch_lightning.utilities.parsing", "AttributeDict");
    p.0.extend([b')', b'R', b'(']);
    p.str("n_classes");
    p.int(cfg.n_classes as i64);
    p.str("feature");
    p.int(cfg.feature as i64);
    p.str("project_scale");
    p.int(cfg.project_scale as i64);
    p.str("full_scene_size");
    p.tuple(&cfg.full_scene_size.map(|s| s as i64));
    p.str("dataset");
    p.str(cfg.dataset.name());
    p.str("n_relations");
    p.int(cfg.n_relations as i64);
    p.str("context_prior");
    p.0.push(0x88);
    p.str("project_res");
    p.0.extend([b']', b'(']);
    for s in &cfg.project_res {
        p.str(&s.to_string());
    }
    p.0.push(b'e');
    p.0.push(b'u');
    p.str("optimizer_states");
    p.0.push(b']');
    p.0.extend([b'u', b'.']);

    write_torch_zip(path, &p.0, &blobs);
}

#[test]
fn whole_monoscene_checkpoint_loads_with_its_preset_and_converts() {
    let cfg = Config {
        backbone: Backbone::B0,
        feature: 8,
        full_scene_size: [8, 8, 8],
        project_res: vec![1, 2, 4],
        n_relations: 2,
        ..Config::nyu()
    };
    let path = scratch("tiny_monoscene.ckpt");
    write_official_layout(&path, &cfg);
    let dev = Device::Cpu;
    let model = MonoScene::load(&path, &dev).unwrap();
    // Dataset, sizes and relations from the hyper-parameters, B0 from the key shapes.
    assert_eq!(model.config(), &cfg);

    let reference = MonoScene::new(&cfg, synthetic_var_builder(DType::F32, &dev)).unwrap();
    let img = Tensor::randn(0f32, 1.0, (1, 3, 32, 32), &dev).unwrap();
    let n = cfg.n_voxels();
    let pix = (Tensor::rand(0f32, 32.0, (1, n, 2), &dev).unwrap())
        .floor()
        .unwrap()
        .to_dtype(DType::I64)
        .unwrap();
    let fov = Tensor::rand(0f32, 1.0, (1, n), &dev)
        .unwrap()
        .ge(0.3f32)
        .unwrap();
    let a = model.forward_t(&img, &pix, &fov, false).unwrap();
    let b = reference.forward_t(&img, &pix, &fov, false).unwrap();
    assert_eq!(a.ssc_logit.dims(), &[1, 12, 8, 8, 8]);
    assert_eq!(diff(&a.ssc_logit, &b.ssc_logit).0, 0.0);
    assert_eq!(
        diff(a.p_logits.as_ref().unwrap(), b.p_logits.as_ref().unwrap()).0,
        0.0
    );

    // Converted to safetensors, the file carries its config and loads to the same network.
    let st = scratch("tiny_monoscene.safetensors");
    WeightFile::open(&path)
        .unwrap()
        .save_safetensors(&st, Some(model.config()))
        .unwrap();
    let m2 = MonoScene::load(&st, &dev).unwrap();
    assert_eq!(m2.config(), &cfg);
    let c = m2.forward_t(&img, &pix, &fov, false).unwrap();
    assert_eq!(diff(&c.ssc_logit, &b.ssc_logit).0, 0.0);
    // Without metadata the configuration is inferred from the shapes and the NYU preset.
    let inferred = Config::infer_from_shapes(&WeightFile::open(&st).unwrap().shapes()).unwrap();
    assert_eq!(
        (
            inferred.backbone,
            inferred.feature,
            inferred.n_relations,
            inferred.n_classes
        ),
        (Backbone::B0, 8, 2, 12)
    );
    std::fs::remove_file(&path).unwrap();
    std::fs::remove_file(&st).unwrap();
}

/// A weight holding a NaN or an infinity is refused, naming the file and the tensor.
#[test]
fn non_finite_weights_are_refused() {
    let ck = Checkpoint::open(local(CKPT)).unwrap();
    let hp = HyperParameters::from_value(ck.hyper_parameters().unwrap(), Some(&ck)).unwrap();
    let key = "ssc_head_1_4.conv_classes.weight";
    let dev = Device::Cpu;
    let mut tensors: std::collections::HashMap<String, Tensor> = ck
        .keys()
        .map(|k| (k.to_string(), ck.tensor(k, &dev).unwrap()))
        .collect();
    let good = tensors[key].clone();
    let p = scratch("non_finite.safetensors");
    for bad in [None, Some(f32::NAN), Some(f32::NEG_INFINITY)] {
        let mut v = good.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        if let Some(b) = bad {
            v[3] = b;
        }
        tensors.insert(
            key.to_string(),
            Tensor::from_vec(v, good.shape(), &dev).unwrap(),
        );
        candle_core::safetensors::save(&tensors, &p).unwrap();
        let loaded = WeightFile::open(&p)
            .unwrap()
            .load_checked(DType::F32, &dev, unet(&hp));
        match bad {
            None => assert!(loaded.is_ok()),
            Some(_) => {
                let msg = loaded.err().unwrap().to_string();
                assert!(
                    msg.contains("non_finite.safetensors")
                        && msg.contains(key)
                        && msg.contains("non-finite"),
                    "{msg}"
                );
            }
        }
    }
    std::fs::remove_file(&p).unwrap();
}

/// With several bad tensors, the one reported is the first in key order on every load,
/// whichever thread of the parallel read met it first.
#[test]
fn the_first_bad_tensor_in_key_order_is_reported() {
    let ck = Checkpoint::open(local(CKPT)).unwrap();
    let hp = HyperParameters::from_value(ck.hyper_parameters().unwrap(), Some(&ck)).unwrap();
    let dev = Device::Cpu;
    let expected = expected_shapes(unet(&hp)).unwrap();
    let mut tensors: std::collections::HashMap<String, Tensor> = ck
        .keys()
        .map(|k| (k.to_string(), ck.tensor(k, &dev).unwrap()))
        .collect();
    let weights: Vec<&String> = expected.keys().filter(|k| k.ends_with(".weight")).collect();
    assert!(weights.len() > 2);
    let (first, last) = (weights[0], weights[weights.len() - 1]);
    for key in [first, last] {
        let t = &tensors[key.as_str()];
        let v = vec![f32::NAN; t.elem_count()];
        let bad = Tensor::from_vec(v, t.shape(), &dev).unwrap();
        tensors.insert(key.clone(), bad);
    }
    let p = scratch("two_bad.safetensors");
    candle_core::safetensors::save(&tensors, &p).unwrap();
    for _ in 0..4 {
        let msg = WeightFile::open(&p)
            .unwrap()
            .load_checked(DType::F32, &dev, unet(&hp))
            .err()
            .unwrap()
            .to_string();
        assert!(
            msg.contains(first.as_str()) && !msg.contains(last.as_str()),
            "{msg}"
        );
    }
    std::fs::remove_file(&p).unwrap();
}
