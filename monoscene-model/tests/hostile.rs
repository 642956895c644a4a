//! Weight files from strangers: crafted pickles, zips, tensor layouts and configurations are
//! refused with a short error naming the file, in bounded time and memory, and a pickle's
//! calls are never run. Each hostile file is built here, in the test.

mod common;

use common::{write_torch_zip, Pickle};
use monoscene_model::weights::{Checkpoint, WeightFile};
use monoscene_model::MonoScene;
use std::alloc::{GlobalAlloc, Layout, System};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

/// The system allocator, counting the bytes held and their peak (for the memory bounds).
struct Counting;

static HELD: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        let p = unsafe { System.alloc(l) };
        if !p.is_null() {
            let now = HELD.fetch_add(l.size(), Ordering::Relaxed) + l.size();
            PEAK.fetch_max(now, Ordering::Relaxed);
        }
        p
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) };
        HELD.fetch_sub(l.size(), Ordering::Relaxed);
    }
}

#[global_allocator]
static ALLOC: Counting = Counting;

/// Runs `f`, asserting it takes at most `secs` and raises the allocator's peak by at most
/// `mib` MiB (other tests of this binary run beside it, so the bounds are loose).
fn bounded<T>(what: &str, secs: u64, mib: usize, f: impl FnOnce() -> T) -> T {
    let base = HELD.load(Ordering::Relaxed);
    PEAK.store(base, Ordering::Relaxed);
    let t = Instant::now();
    let out = f();
    let took = t.elapsed();
    let grew = PEAK.load(Ordering::Relaxed).saturating_sub(base) >> 20;
    assert!(took < Duration::from_secs(secs), "{what}: took {took:?}");
    assert!(grew <= mib, "{what}: peak grew by {grew} MiB");
    out
}

fn scratch() -> tempfile::TempDir {
    tempfile::tempdir().unwrap()
}

/// A zip checkpoint holding `pickle` (and `blobs`) at `dir/name`.
fn ckpt(dir: &Path, name: &str, pickle: &[u8], blobs: &[(String, Vec<u8>)]) -> PathBuf {
    let p = dir.join(name);
    write_torch_zip(&p, pickle, blobs);
    p
}

/// The error of opening `path` and everything a command then reads from it; asserts it names
/// the file, says `needle` and is one short line.
fn refused(path: &Path, needle: &str) {
    let e = open_and_read(path).expect_err("a hostile file was accepted");
    let name = path.file_name().unwrap().to_string_lossy().into_owned();
    assert!(e.contains(&name), "names the file: {e}");
    assert!(e.contains(needle), "{needle:?} in {e}");
    assert!(e.len() < 400 && !e.contains('\n'), "one short line: {e}");
}

/// Opens a weight file and reads what `predict` and `convert` read: configuration,
/// hyper-parameters, every tensor.
fn open_and_read(path: &Path) -> Result<(), String> {
    let file = WeightFile::open(path).map_err(|e| e.to_string())?;
    file.hyper_parameters().map_err(|e| e.to_string())?;
    let _ = MonoScene::config_of(&file);
    for k in file.shapes().keys() {
        file.tensor(k, &candle_core::Device::Cpu)
            .map_err(|e| e.to_string())?;
    }
    Ok(())
}

/// A state dict `{"w": tensor}` whose tensor has the given layout over a 64-byte storage.
fn one_tensor(shape: &[i64], stride: &[i64], offset: i64) -> (Vec<u8>, Vec<(String, Vec<u8>)>) {
    let mut p = Pickle(vec![0x80, 2, b'}', b'(']);
    p.str("w");
    p.tensor_at("0", "FloatStorage", shape, stride, offset);
    p.0.extend([b'u', b'.']);
    (p.0, vec![("0".to_string(), vec![0u8; 64])])
}

/// A Lightning-like checkpoint pickle: `{"state_dict": {key: a float tensor of `size` in
/// storage "0"}, "hyper_parameters": {what `hyper` writes}}`.
fn with_hyper_parameters(key: &str, size: usize, hyper: impl FnOnce(&mut Pickle)) -> Vec<u8> {
    let mut p = Pickle(vec![0x80, 2, b'}', b'(']);
    p.str("state_dict");
    p.0.extend([b'}', b'(']);
    p.str(key);
    p.tensor("0", "FloatStorage", &[size]);
    p.0.push(b'u');
    p.str("hyper_parameters");
    p.0.extend([b'}', b'(']);
    hyper(&mut p);
    p.0.extend([b'u', b'u', b'.']);
    p.0
}

#[test]
fn deep_nesting_is_refused_without_overflowing_the_stack() {
    let dir = scratch();
    let mut p = vec![0x80, 2];
    p.extend(std::iter::repeat_n(b'(', 200_000));
    p.extend(std::iter::repeat_n(b'l', 200_000));
    p.push(b'.');
    let path = ckpt(dir.path(), "deep.ckpt", &p, &[]);
    bounded("deep nesting", 10, 512, || refused(&path, "deeper than"));
}

#[test]
fn copies_through_dup_and_the_memo_are_bounded() {
    let dir = scratch();
    // 322 bytes: DUP then APPEND, 40 times (2^40 elements if copies were free).
    let mut dup = b"\x80\x02]".to_vec();
    dup.extend(b"2a".repeat(40));
    dup.push(b'.');
    // Memo get / put doubling.
    let mut memo = b"\x80\x02]q\x00".to_vec();
    memo.extend(b"h\x00h\x00aq\x00".repeat(40));
    memo.push(b'.');
    // Re-memoising a growing list, 100,000 times (quadratic copying).
    let mut quad = b"\x80\x02]".to_vec();
    quad.extend(b"K\x00aq\x00".repeat(100_000));
    quad.push(b'.');
    for (name, p) in [("dup.ckpt", dup), ("memo.ckpt", memo), ("quad.ckpt", quad)] {
        let path = ckpt(dir.path(), name, &p, &[]);
        bounded(name, 10, 1536, || refused(&path, "MiB of values"));
    }
}

#[test]
fn the_stack_marks_and_memo_are_within_the_budget() {
    // 40 million MARKs, 40 million Nones, 20 million memo puts: each refused within the budget.
    let mut marks = vec![0x80, 2];
    marks.extend(std::iter::repeat_n(b'(', 40_000_000));
    marks.extend(b"N.");
    let mut leaves = vec![0x80, 2];
    leaves.extend(std::iter::repeat_n(b'N', 40_000_000));
    leaves.push(b'.');
    let mut memo = vec![0x80, 2, b'N'];
    for i in 0..20_000_000u32 {
        memo.push(b'r');
        memo.extend(i.to_le_bytes());
    }
    memo.push(b'.');
    for (what, p) in [("marks", marks), ("leaves", leaves), ("memo", memo)] {
        let e = bounded(what, 20, 1200, || {
            monoscene_model::weights::pickle::unpickle(&p)
                .unwrap_err()
                .0
        });
        assert!(e.contains("MiB of values"), "{what}: {e}");
    }
}

#[test]
fn batch_counters_are_checked_like_every_other_key() {
    use monoscene_model::weights::{check_shapes, ShapeMap};
    let src = Path::new("counters.ckpt");
    let shapes = |v: &[(&str, &[usize])]| -> ShapeMap {
        v.iter().map(|(k, s)| (k.to_string(), s.to_vec())).collect()
    };
    let expected = shapes(&[("bn.running_mean", &[4]), ("bn.weight", &[4])]);
    for ok in [&[][..], &[1]] {
        let found = shapes(&[
            ("bn.running_mean", &[4]),
            ("bn.weight", &[4]),
            ("bn.num_batches_tracked", ok),
        ]);
        check_shapes(src, &expected, &found).unwrap();
    }
    check_shapes(src, &expected, &expected).unwrap();
    for (key, shape) in [
        ("bn.num_batches_tracked", &[1 << 26][..]),
        ("bn.num_batches_tracked", &[1, 1]),
        ("zz.num_batches_tracked", &[]),
    ] {
        let mut found = expected.clone();
        found.insert(key.to_string(), shape.to_vec());
        let e = check_shapes(src, &expected, &found)
            .unwrap_err()
            .to_string();
        assert!(e.contains(key), "{key} {shape:?}: {e}");
    }
}

#[test]
fn saving_a_checkpoint_whose_tensors_share_a_storage_is_bounded() {
    // 64 tensors, each repeating one float 2^22 times (16 MiB apiece, each within the bound
    // on one expanded copy): a 1 GiB output from a file of a few kilobytes.
    let dir = scratch();
    let mut p = Pickle(vec![0x80, 2, b'}', b'(']);
    for i in 0..64 {
        p.str(&format!("zz{i}.num_batches_tracked"));
        p.tensor_at("0", "FloatStorage", &[1 << 22], &[0], 0);
    }
    p.0.extend([b'u', b'.']);
    let path = ckpt(
        dir.path(),
        "shared.ckpt",
        &p.0,
        &[("0".to_string(), vec![0u8; 4])],
    );
    let file = WeightFile::open(&path).unwrap();
    let out = dir.path().join("out.safetensors");
    let e = bounded("save", 10, 32, || file.save_safetensors(&out, None))
        .unwrap_err()
        .to_string();
    assert!(e.contains("shared.ckpt") && e.contains("to save"), "{e}");
    assert!(!out.exists());
}

#[test]
fn huge_length_fields_are_refused() {
    let dir = scratch();
    // BINUNICODE8, BINBYTES8, BYTEARRAY8 with a length of 2^64 - 1.
    for op in [0x8d, 0x8e, 0x96] {
        let mut p = vec![0x80, 4, op];
        p.extend([0xff; 8]);
        p.extend(b"abc.");
        let path = ckpt(dir.path(), &format!("len{op:x}.ckpt"), &p, &[]);
        refused(&path, "bytes wanted");
    }
}

#[test]
fn tensor_layouts_that_wrap_or_overflow_are_refused() {
    let dir = scratch();
    /// File, shape, stride, offset, what the error says.
    type Case<'a> = (&'a str, &'a [i64], &'a [i64], i64, &'a str);
    let cases: [Case; 5] = [
        (
            "stride.ckpt",
            &[2, 2],
            &[1 << 61, 1],
            0,
            "exceed its storage",
        ),
        (
            "offset.ckpt",
            &[4],
            &[1],
            (1 << 62) - 32,
            "exceed its storage",
        ),
        // An offset chosen so that (offset + span) * 4 wraps to a small number.
        (
            "wrap.ckpt",
            &[4],
            &[1],
            (1i64 << 62) - 1,
            "exceed its storage",
        ),
        ("size.ckpt", &[1 << 32, 1 << 32], &[0, 0], 0, "overflows"),
        (
            "expanded.ckpt",
            &[1 << 20, 1 << 20],
            &[0, 0],
            0,
            "repeats its storage",
        ),
    ];
    for (name, shape, stride, offset, needle) in cases {
        let (p, blobs) = one_tensor(shape, stride, offset);
        let path = ckpt(dir.path(), name, &p, &blobs);
        bounded(name, 5, 64, || refused(&path, needle));
    }
    // The hyper-parameters' class weights are read through the same checks.
    let p = with_hyper_parameters("w", 4, |p| {
        p.str("class_weights");
        p.tensor_at("0", "FloatStorage", &[4], &[1], (1i64 << 62) - 2);
    });
    let path = ckpt(
        dir.path(),
        "weights.ckpt",
        &p,
        &[("0".into(), vec![0u8; 16])],
    );
    refused(&path, "exceed its storage");
    // Class weights of 2^30 elements repeating one 4-byte float (stride 0).
    let p = with_hyper_parameters("w", 4, |p| {
        p.str("class_weights");
        p.tensor_at("1", "FloatStorage", &[1 << 30], &[0], 0);
    });
    let blobs = [("0".into(), vec![0u8; 16]), ("1".into(), vec![0u8; 4])];
    let path = ckpt(dir.path(), "repeated.ckpt", &p, &blobs);
    bounded("repeated class weights", 5, 64, || {
        refused(&path, "one weight per class")
    });
}

#[test]
fn a_zip_entry_larger_than_the_file_is_refused() {
    let dir = scratch();
    let (p, blobs) = one_tensor(&[4], &[1], 0);
    let path = ckpt(dir.path(), "long_entry.ckpt", &p, &blobs);
    // Declare 2^31 bytes for the storage entry, in its local and central headers.
    let mut bytes = std::fs::read(&path).unwrap();
    let name = b"archive/data/0";
    let big = 0x7fff_ffffu32.to_le_bytes();
    let mut patched = 0;
    for i in 0..bytes.len() - 4 {
        let (sig, off, name_at) = match &bytes[i..i + 4] {
            b"PK\x03\x04" => ("local", 18, 30),
            b"PK\x01\x02" => ("central", 20, 46),
            _ => continue,
        };
        if bytes.get(i + name_at..i + name_at + name.len()) == Some(name) {
            bytes[i + off..i + off + 4].copy_from_slice(&big);
            bytes[i + off + 4..i + off + 8].copy_from_slice(&big);
            patched += 1;
            let _ = sig;
        }
    }
    assert_eq!(patched, 2);
    std::fs::write(&path, &bytes).unwrap();
    bounded("long entry", 5, 64, || {
        let e = open_and_read(&path).expect_err("accepted");
        assert!(e.contains("long_entry.ckpt"), "{e}");
        assert!(!e.contains('\n') && e.len() < 400, "{e}");
    });
}

#[test]
fn configurations_beyond_the_architecture_are_refused() {
    use candle_core::{DType, Device, Tensor};
    let dir = scratch();
    // A converted file whose stored configuration asks for 4e9 features.
    let mut cfg = serde_json::to_value(monoscene_model::Config::nyu()).unwrap();
    cfg["feature"] = serde_json::json!(4_000_000_000u64);
    let st = dir.path().join("wide.safetensors");
    let t = Tensor::zeros(4, DType::F32, &Device::Cpu).unwrap();
    let meta = std::collections::HashMap::from([(
        monoscene_model::weights::CONFIG_METADATA_KEY.to_string(),
        cfg.to_string(),
    )]);
    candle_core::safetensors::save(&std::collections::HashMap::from([("w", t)]), &st).unwrap();
    // Rewrite with the metadata (candle's writer takes none).
    let bytes = std::fs::read(&st).unwrap();
    let st_file = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let views: Vec<(String, safetensors::tensor::TensorView)> =
        st_file.tensors().into_iter().collect();
    safetensors::serialize_to_file(views, Some(meta), &st).unwrap();
    let e = bounded("feature 4e9", 5, 64, || {
        MonoScene::load(&st, &Device::Cpu).unwrap_err().to_string()
    });
    assert!(
        e.contains("wide.safetensors") && e.contains("feature"),
        "{e}"
    );
    // A checkpoint whose hyper-parameters ask for a billion relations.
    let p = with_hyper_parameters("net_3d_decoder.ssc_head_1_4.conv_classes.weight", 1, |p| {
        p.str("dataset");
        p.str("NYU");
        p.str("n_relations");
        p.int(1_000_000_000);
    });
    let path = ckpt(
        dir.path(),
        "relations.ckpt",
        &p,
        &[("0".into(), vec![0u8; 4])],
    );
    let e = bounded("n_relations 1e9", 5, 64, || {
        MonoScene::load(&path, &Device::Cpu)
            .unwrap_err()
            .to_string()
    });
    assert!(
        e.contains("relations.ckpt") && e.contains("n_relations"),
        "{e}"
    );
}

#[test]
fn errors_quote_only_a_prefix_of_what_they_read() {
    let dir = scratch();
    // A megabyte string where a dict is needed (SETITEM on a non-dict).
    let mut p = b"\x80\x02X".to_vec();
    p.extend((1u32 << 20).to_le_bytes());
    p.extend(vec![b'x'; 1 << 20]);
    p.extend(b"K\x00K\x00s.");
    let path = ckpt(dir.path(), "long_error.ckpt", &p, &[]);
    refused(&path, "non-dict");
    // A megabyte tensor size tuple.
    let shape = vec![1i64; 100_000];
    let (p, blobs) = one_tensor(&shape, &[1], 0);
    let path = ckpt(dir.path(), "rank.ckpt", &p, &blobs);
    refused(&path, "rank");
}

#[test]
fn a_pickle_that_calls_os_system_runs_nothing_and_says_so() {
    let dir = scratch();
    let marker = dir.path().join("pwned");
    let mut p = Pickle(vec![0x80, 2, b'}', b'(']);
    p.str("state_dict");
    p.0.extend([b'}', b'(']);
    p.str("w");
    p.tensor("0", "FloatStorage", &[4]);
    p.0.push(b'u');
    p.str("payload");
    p.global("os", "system");
    p.0.push(b'(');
    p.str(&format!("touch {}", marker.display()));
    p.0.extend([b't', b'R']);
    p.str("eval");
    p.global("builtins", "eval");
    p.0.push(b'(');
    p.str("__import__('os').system('true')");
    p.0.extend([b't', b'R']);
    p.0.extend([b'u', b'.']);
    let path = ckpt(
        dir.path(),
        "system.ckpt",
        &p.0,
        &[("0".into(), vec![0u8; 16])],
    );
    let c = Checkpoint::open(&path).unwrap();
    assert!(!marker.exists(), "the pickle's call ran");
    assert_eq!(c.foreign_calls(), ["os.system", "builtins.eval"]);
    let w = WeightFile::open(&path).unwrap();
    assert_eq!(w.foreign_calls().len(), 2);
    assert_eq!(c.shapes().len(), 1);
}

/// A small deterministic generator for the mutations.
struct XorShift(u64);

impl XorShift {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

/// One mutation of `bytes`: flipped bytes, an overwritten length-like field, a cut, a
/// duplicated run, or random bytes.
fn mutate(bytes: &[u8], rng: &mut XorShift) -> Vec<u8> {
    let mut b = bytes.to_vec();
    for _ in 0..1 + rng.below(4) {
        let at = rng.below(b.len());
        match rng.below(6) {
            0 => b[at] ^= 1 << rng.below(8),
            1 => b[at] = rng.next() as u8,
            2 => {
                let v = [0u8, 0xff, 0x7f, 0x80][rng.below(4)];
                for x in b.iter_mut().skip(at).take(1 + rng.below(8)) {
                    *x = v;
                }
            }
            3 => b.truncate(at.max(1)),
            4 => {
                let n = rng.below(64).min(b.len() - at);
                let run = b[at..at + n].to_vec();
                let to = rng.below(b.len());
                b.splice(to..to, run);
            }
            _ => {
                let to = rng.below(b.len());
                let junk: Vec<u8> = (0..rng.below(16)).map(|_| rng.next() as u8).collect();
                b.splice(to..to, junk);
            }
        }
        if b.is_empty() {
            b.push(0);
        }
    }
    b
}

/// Mutations of valid files (a small checkpoint, its pickle alone, a safetensors file) and
/// random bytes: none panics, each finishes in bounded time and memory.
fn fuzz(cases: usize, seed: u64) {
    let dir = scratch();
    let mut p = Pickle(vec![0x80, 2, b'}', b'(']);
    p.str("state_dict");
    p.0.extend([b'}', b'(']);
    p.str("a");
    p.tensor("0", "FloatStorage", &[2, 3]);
    p.str("b");
    p.tensor_at("1", "FloatStorage", &[3, 2], &[1, 3], 0);
    p.0.push(b'u');
    p.str("hyper_parameters");
    p.0.extend([b'}', b'(']);
    p.str("feature");
    p.int(8);
    p.str("project_res");
    p.0.extend([b']', b'q', 0, b'(']);
    p.str("1");
    p.str("2");
    p.0.extend([b'e', b'u']);
    p.str("res_again");
    p.0.extend([b'h', 0, b'u', b'.']);
    let blobs = vec![
        ("0".to_string(), vec![1u8; 24]),
        ("1".to_string(), vec![2u8; 24]),
    ];
    let good = ckpt(dir.path(), "good.ckpt", &p.0, &blobs);
    open_and_read(&good).expect("the seed checkpoint is valid");
    let zip_bytes = std::fs::read(&good).unwrap();
    let st = dir.path().join("good.safetensors");
    let t = candle_core::Tensor::ones((2, 3), candle_core::DType::F32, &candle_core::Device::Cpu)
        .unwrap();
    candle_core::safetensors::save(&std::collections::HashMap::from([("a", t)]), &st).unwrap();
    let st_bytes = std::fs::read(&st).unwrap();
    let legacy = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/legacy_state_dict.pth");
    let legacy_bytes = std::fs::read(legacy).unwrap();
    let mut rng = XorShift(seed);
    let path = dir.path().join("case.bin");
    for i in 0..cases {
        let bytes = match i % 5 {
            0 => mutate(&zip_bytes, &mut rng),
            1 => mutate(&p.0, &mut rng),
            2 => mutate(&st_bytes, &mut rng),
            3 => mutate(&legacy_bytes, &mut rng),
            _ => (0..rng.below(512)).map(|_| rng.next() as u8).collect(),
        };
        let run = || {
            if i % 5 == 1 {
                let _ = monoscene_model::weights::pickle::unpickle(&bytes);
            } else {
                std::fs::write(&path, &bytes).unwrap();
                if let Err(e) = open_and_read(&path) {
                    assert!(e.len() < 600, "case {i}: long error {e}");
                }
            }
        };
        let ok = std::panic::catch_unwind(|| bounded(&format!("case {i}"), 5, 1536, run));
        if ok.is_err() {
            std::fs::write(dir.path().join("../monoscene-fuzz-failure.bin"), &bytes).ok();
            panic!("fuzz case {i} (seed {seed}) failed; its bytes were saved next to the scratch folder");
        }
    }
}

#[test]
fn mutated_and_random_weight_files_never_panic() {
    fuzz(20_000, 0x9e37_79b9_7f4a_7c15);
}

/// The long run: `cargo test --release -p monoscene-model --test hostile -- --ignored`.
#[test]
#[ignore]
fn mutated_and_random_weight_files_never_panic_long() {
    for seed in 1..=20u64 {
        fuzz(10_000, seed.wrapping_mul(0x2545_f491_4f6c_dd1d));
    }
}

/// The decoder's bilinear resize of a tall, narrow feature map takes memory in proportion to
/// its input and output, not to their product.
#[test]
fn resizing_a_tall_image_stays_small() {
    use candle_core::{DType, Device, Tensor};
    let x = Tensor::ones((1, 40, 4096, 16), DType::F32, &Device::Cpu).unwrap();
    let y = bounded("tall resize", 10, 256, || {
        monoscene_model::ops::resize_bilinear(&x, 8192, 32, true).unwrap()
    });
    assert_eq!(y.dims(), &[1, 40, 8192, 32]);
}

/// What is not a weight file is told apart from one before it is mapped: a FIFO (whose open
/// would block), an empty file, a bare pickle without torch's magic number and an empty zip.
#[cfg(unix)]
#[test]
fn files_that_are_no_weight_file_are_named_for_what_they_are() {
    let dir = scratch();
    let fifo = dir.path().join("fifo.safetensors");
    let made = std::process::Command::new("mkfifo").arg(&fifo).status();
    assert!(made.unwrap().success());
    let t = Instant::now();
    refused(&fifo, "not a regular file");
    assert!(t.elapsed() < Duration::from_secs(5));
    refused(dir.path(), "a folder");
    for (name, bytes, needle) in [
        ("empty.ckpt", &b""[..], "an empty file"),
        ("bare.pth", &b"\x80\x02}q\x00.\x80\x02"[..], "a bare pickle"),
        (
            "stub.ckpt",
            &b"PK\x05\x06\0\0\0\0\0\0\0\0\0\0\0\0\0\0\0\0\0\0"[..],
            "no data.pkl in the archive",
        ),
    ] {
        let p = dir.path().join(name);
        std::fs::write(&p, bytes).unwrap();
        refused(&p, needle);
    }
    // Safetensors headers of 640 and 0x04034b50 bytes start as a pickle and a zip do: they
    // are still read as safetensors.
    for len in [640usize, 0x0403_4b50] {
        let mut st = (len as u64).to_le_bytes().to_vec();
        let mut header = br#"{"__metadata__":{"format":"pt"}}"#.to_vec();
        header.resize(len, b' ');
        st.extend(header);
        let p = dir.path().join(format!("st{len}.safetensors"));
        std::fs::write(&p, st).unwrap();
        let file = WeightFile::open(&p).unwrap();
        assert!(file.shapes().is_empty());
        std::fs::remove_file(&p).unwrap();
    }
}

/// Keys the configuration is inferred from, of a rank the architecture does not give them (a
/// scalar class map, a one-axis convolution, a scalar stem): refused with the file's name,
/// never a panic.
#[test]
fn keys_of_the_wrong_rank_are_refused_not_indexed() {
    use candle_core::{DType, Device, Tensor};
    let dir = scratch();
    for (name, key, shape) in [
        (
            "scalar_classes.safetensors",
            "net_3d_decoder.ssc_head_1_4.conv_classes.weight",
            &[][..],
        ),
        (
            "short_feature.safetensors",
            "net_3d_decoder.process_1_4.0.main.0.conv1.weight",
            &[8][..],
        ),
        (
            "scalar_stem.safetensors",
            "net_rgb.encoder.original_model.conv_stem.weight",
            &[][..],
        ),
    ] {
        let p = dir.path().join(name);
        let t = Tensor::zeros(shape, DType::F32, &Device::Cpu).unwrap();
        candle_core::safetensors::save(&std::collections::HashMap::from([(key, t)]), &p).unwrap();
        let file = WeightFile::open(&p).unwrap();
        let _ = MonoScene::config_of(&file);
        let e = MonoScene::load(&p, &Device::Cpu).unwrap_err().to_string();
        assert!(e.contains(name), "{e}");
    }
}

/// A tensor of more axes than numpy allows is refused as the pickle is read: a gather over
/// 50,000 axes costed each element's offset 50,000 products.
#[test]
fn tensors_of_too_many_axes_are_refused() {
    let dir = scratch();
    let (p, blobs) = one_tensor(&[1; 65], &[0; 65], 0);
    let path = ckpt(dir.path(), "rank.ckpt", &p, &blobs);
    refused(&path, "65 axes");
    // 64 axes, strided (a gather, not a view): read, in the right order.
    let mut shape = vec![1i64; 62];
    shape.extend([2, 3]);
    let mut stride = vec![0i64; 62];
    stride.extend([1, 2]);
    let (p, _) = one_tensor(&shape, &stride, 0);
    let values: Vec<u8> = (0..16).flat_map(|i| (i as f32).to_le_bytes()).collect();
    let path = ckpt(dir.path(), "rank64.ckpt", &p, &[("0".into(), values)]);
    let file = WeightFile::open(&path).unwrap();
    let t = file.tensor("w", &candle_core::Device::Cpu).unwrap();
    assert_eq!(t.dims().len(), 64);
    let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
    assert_eq!(v, [0.0, 2.0, 4.0, 1.0, 3.0, 5.0]);
}

/// A state dict as `torch.save` wrote it before torch 1.6 (the pickles, then the storages;
/// `tests/make_legacy_fixture.py` writes it as torch's `_legacy_save` does): its
/// tensors read as torch reads them, a tensor at an offset in a shared storage and strided
/// included; cut short or of another protocol version, it is refused naming the file.
#[test]
fn checkpoints_of_torch_before_1_6_are_read() {
    use candle_core::Device;
    let fixture =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/legacy_state_dict.pth");
    let file = WeightFile::open(&fixture).unwrap();
    let shapes = file.shapes();
    assert_eq!(shapes["conv_stem.weight"], [2, 3]);
    assert_eq!(shapes["bn1.weight"], [2, 2]);
    assert_eq!(shapes["bn1.num_batches_tracked"], Vec::<usize>::new());
    let f32s = |k: &str| -> Vec<f32> {
        let t = file.tensor(k, &Device::Cpu).unwrap();
        t.flatten_all().unwrap().to_vec1().unwrap()
    };
    assert_eq!(f32s("conv_stem.weight"), [0.5, 1.5, 2.5, 3.5, 4.5, 5.5]);
    // Offset 2 in [10, 11, .., 15], strides (1, 2).
    assert_eq!(f32s("bn1.weight"), [12.0, 14.0, 13.0, 15.0]);
    let counter = file
        .tensor("bn1.num_batches_tracked", &Device::Cpu)
        .unwrap();
    assert_eq!(counter.to_scalar::<i64>().unwrap(), 7);

    // Pickle protocol 4 frames each pickle: the same tensors.
    let framed = WeightFile::open(fixture.with_file_name("legacy_state_dict_p4.pth")).unwrap();
    for k in shapes.keys() {
        let (a, b) = (
            file.tensor(k, &Device::Cpu).unwrap(),
            framed.tensor(k, &Device::Cpu).unwrap(),
        );
        let bytes = |t: &candle_core::Tensor| {
            t.flatten_all()
                .unwrap()
                .to_dtype(candle_core::DType::F64)
                .unwrap()
                .to_vec1::<f64>()
                .unwrap()
        };
        assert_eq!(bytes(&a), bytes(&b), "{k}");
    }

    let dir = scratch();
    let bytes = std::fs::read(&fixture).unwrap();
    let cut = dir.path().join("cut.pth");
    std::fs::write(&cut, &bytes[..bytes.len() - 3]).unwrap();
    refused(&cut, "beyond the file");
    let cut_pickle = dir.path().join("cut_pickle.pth");
    std::fs::write(&cut_pickle, &bytes[..200]).unwrap();
    refused(&cut_pickle, "its pickle");
    // The protocol version's pickle, 1001 (BININT2 0x03e9), made 1002.
    let mut other = bytes.clone();
    let at = other
        .windows(3)
        .position(|w| w == [0x4d, 0xe9, 0x03])
        .unwrap();
    other[at + 1] = 0xea;
    let version = dir.path().join("version.pth");
    std::fs::write(&version, other).unwrap();
    refused(&version, "protocol version 1002");
}
