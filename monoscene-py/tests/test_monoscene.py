"""The Python package through its public interface: labels and logits equal to the CLI's,
checkpoints equal to torch.load's, metrics equal to the reference's, hostile files and bad
arrays refused with exceptions."""

import hashlib
import json
import pathlib
import re
import subprocess
import sys
import threading
import time
import warnings
import zipfile

import numpy as np
import pytest

import monoscene
from conftest import IMAGE, ROOT, SCAN, built, need_fixtures


def cli_predict(ckpt, out):
    subprocess.run(
        [str(built("monoscene")), "--quiet", "predict", "--save-logits", "--checkpoint", str(ckpt),
         "--image", str(IMAGE), "--scan", str(SCAN), "--out", str(out)],
        check=True, stdout=subprocess.DEVNULL)
    stem = IMAGE.stem
    return np.load(out / f"{stem}.labels.npy"), np.load(out / f"{stem}.logits.npy")


def test_labels_and_logits_equal_the_cli_bit_for_bit(full_ckpt, tmp_path):
    cli_labels, cli_logits = cli_predict(full_ckpt, tmp_path / "pred")
    p = monoscene.Predictor.load(full_ckpt)
    assert (p.dataset, p.grid_shape, len(p.class_names)) == ("NYU", (60, 36, 60), 12)
    labels, logits = p.predict(IMAGE, monoscene.Camera.nyu_scan(SCAN), logits=True)
    assert labels.dtype == np.uint8 and labels.shape == (60, 36, 60)
    assert logits.dtype == np.float32 and logits.shape == (12, 60, 36, 60)
    assert np.array_equal(labels, cli_labels.reshape(labels.shape))
    assert np.array_equal(logits, cli_logits.reshape(logits.shape))
    # Not a constant grid: the comparison can fail.
    assert len(np.unique(labels)) > 1


def test_an_array_image_predicts_as_its_file(small_ckpt, tmp_path):
    from PIL import Image as pil
    pixels = np.asarray(pil.open(IMAGE).convert("RGB"))
    png = tmp_path / "room.png"
    pil.fromarray(pixels).save(png)
    p = monoscene.Predictor.load(small_ckpt)
    cam = monoscene.Camera.nyu_scan(SCAN)
    from_file = p.predict(png, cam)
    assert np.array_equal(p.predict(pixels, cam), from_file)
    assert np.array_equal(p.predict(str(png), cam), from_file)


def test_two_threads_predicting_at_once_get_the_labels_of_one_at_a_time(small_ckpt):
    p = monoscene.Predictor.load(small_ckpt)
    cam = monoscene.Camera.nyu_scan(SCAN)
    alone = p.predict(IMAGE, cam)
    results = [None, None]

    def run(i):
        results[i] = p.predict(IMAGE, cam)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for r in results:
        assert np.array_equal(r, alone)


def test_a_pool_of_its_own_gives_the_same_labels(small_ckpt):
    cam = monoscene.Camera.nyu_scan(SCAN)
    shared = monoscene.Predictor.load(small_ckpt).predict(IMAGE, cam)
    one = monoscene.Predictor.load(small_ckpt, threads=1).predict(IMAGE, cam)
    assert np.array_equal(shared, one)
    with pytest.raises(ValueError, match="threads"):
        monoscene.Predictor.load(small_ckpt, threads=0)


def test_devices_are_chosen_or_refused(small_ckpt):
    cam = monoscene.Camera.nyu_scan(SCAN)
    cpu = monoscene.Predictor.load(small_ckpt, device="cpu").predict(IMAGE, cam)
    assert np.array_equal(cpu, monoscene.Predictor.load(small_ckpt).predict(IMAGE, cam))
    with pytest.raises(ValueError, match="unknown device"):
        monoscene.Predictor.load(small_ckpt, device="tpu")
    # This wheel is built without CUDA (or the machine has no GPU): a RuntimeError saying so.
    with pytest.raises(RuntimeError, match="CUDA"):
        monoscene.Predictor.load(small_ckpt, device="cuda:0")


def test_a_pinhole_camera_of_numpy_arrays(small_ckpt):
    p = monoscene.Predictor.load(small_ckpt)
    k = np.array([[518.86, 0, 320], [0, 518.86, 240], [0, 0, 1]])
    labels = p.predict(IMAGE, monoscene.Camera.pinhole(k))
    assert labels.shape == (60, 36, 60)
    with pytest.raises(ValueError, match=r"intrinsics: expected a matrix of shape \[3, 3\]"):
        monoscene.Camera.pinhole(np.eye(4))
    with pytest.raises(ValueError, match="pose"):
        monoscene.Camera.pinhole(k, np.zeros((4, 4)))
    # What the projection would leave out unseen: a skew, another last row.
    for i, j, v in [(0, 1, 5.0), (2, 2, 2.0), (2, 0, 1.0)]:
        bad = k.copy()
        bad[i, j] = v
        with pytest.raises(ValueError, match=rf"K\[{i}\]\[{j}\] is {v:g}"):
            monoscene.Camera.pinhole(bad)
    with pytest.raises(ValueError, match="a SemanticKITTI or KITTI-360 model"):
        p.predict(IMAGE, monoscene.Camera.kitti360())


@pytest.mark.parametrize("bad, expected", [
    (np.zeros((480, 640, 3), np.float32), "dtype float32"),
    (np.zeros((480, 640, 2), np.uint8), r"shape \[480, 640, 2\]"),
    (np.zeros((480, 1280, 3), np.uint8)[:, ::2], "not C-contiguous"),
    (np.zeros((4, 480, 640), np.uint8), r"shape \[4, 480, 640\]"),
    ([[1, 2, 3]], "a list"),
])
def test_a_bad_image_array_is_refused_naming_what_was_expected(small_ckpt, bad, expected):
    p = monoscene.Predictor.load(small_ckpt)
    with pytest.raises(ValueError, match=r"image: expected a path, or a C-contiguous numpy array "
                                         r"of dtype uint8 and shape \(H, W, 3\) \(RGB\), "
                                         r"\(H, W, 4\) \(RGBA\) or \(H, W\) \(grey\), got .*"
                                         + expected):
        p.predict(bad, monoscene.Camera.nyu_scan(SCAN))


def test_an_image_of_the_wrong_size_for_its_scan(small_ckpt):
    p = monoscene.Predictor.load(small_ckpt)
    with pytest.raises(ValueError, match="640x480"):
        p.predict(np.zeros((240, 320, 3), np.uint8), monoscene.Camera.nyu_scan(SCAN))


def as_fixture(v):
    """A value from load_checkpoint as make_torch_fixture.py records torch.load's."""
    if isinstance(v, np.ndarray):
        return {"tensor": record(v, values=True)}
    if isinstance(v, dict):
        return {str(k): as_fixture(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [as_fixture(x) for x in v]
    return v


def record(a, values=False):
    rec = {"dtype": str(a.dtype), "shape": list(a.shape),
           "sha256": hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()}
    if values:
        rec["values"] = a.tolist()
    return rec


def test_load_checkpoint_equals_torch_load():
    ckpt = need_fixtures() / "ckpt_layout_unet3d_nyu_f16.ckpt"
    expected = json.loads((pathlib.Path(__file__).parent / "fixtures" / "torch_load.json").read_text())
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the official layout asks for nothing but data
        weights, hparams = monoscene.load_checkpoint(ckpt)
    assert {k: record(v) for k, v in weights.items()} == expected["weights"]
    assert as_fixture(hparams) == expected["hyper_parameters"]


def test_load_checkpoint_reads_the_format_of_torch_before_1_6():
    # geffnet's ImageNet weights are in this format (written by the model crate's
    # tests/make_legacy_fixture.py as torch's _legacy_save writes it).
    weights, hparams = monoscene.load_checkpoint(
        ROOT / "monoscene-model" / "tests" / "fixtures" / "legacy_state_dict.pth")
    assert sorted(weights) == ["bn1.num_batches_tracked", "bn1.weight", "conv_stem.weight"]
    assert np.array_equal(weights["conv_stem.weight"],
                          np.array([[0.5, 1.5, 2.5], [3.5, 4.5, 5.5]], dtype=np.float32))
    assert np.array_equal(weights["bn1.weight"], np.array([[12, 14], [13, 15]], dtype=np.float32))
    assert int(weights["bn1.num_batches_tracked"]) == 7
    assert dict(hparams) == {}


def test_load_checkpoint_of_ours_holds_what_the_predictor_loads(small_ckpt):
    weights, config = monoscene.load_checkpoint(small_ckpt)
    assert config["backbone"] == "B0" and config["feature"] == 8
    assert all(isinstance(v, np.ndarray) for v in weights.values())
    assert any(k.startswith("net_rgb.") for k in weights)
    assert list(weights) == sorted(weights)


def test_ssc_metrics_equal_the_reference():
    import safetensors.numpy as st
    f = st.load_file(str(need_fixtures() / "losses.safetensors"))
    for case, dataset in [("nyu_like", "NYU"), ("kitti_like", "kitti")]:
        logits, target = f[f"{case}.logits"], f[f"{case}.target"]
        iou_ssc, sc = f[f"{case}.metrics.iou_ssc"], f[f"{case}.metrics.sc"]
        for pred in [logits, logits.argmax(1).astype(np.int64)]:
            m = monoscene.ssc_metrics(pred, target, dataset=dataset)
            np.testing.assert_allclose(m["iou_per_class"], iou_ssc, rtol=1e-6, atol=1e-7)
            np.testing.assert_allclose([m["precision"], m["recall"], m["iou"], m["miou"]], sc,
                                       rtol=1e-6, atol=1e-7)
    m = monoscene.ssc_metrics(np.zeros((1, 2, 2, 2), np.uint8), np.zeros((1, 2, 2, 2), np.uint8),
                              n_classes=3, fov_mask=np.ones((1, 2, 2, 2), np.uint8))
    assert set(m) >= {"in_fov", "out_fov", "class_names"}
    with pytest.raises(ValueError, match="prediction"):
        monoscene.ssc_metrics(np.zeros((1, 2, 2), np.uint8), np.zeros((1, 2, 2, 2), np.uint8),
                              n_classes=3)
    with pytest.raises(ValueError, match="target"):
        monoscene.ssc_metrics(np.zeros((1, 2, 2, 2), np.uint8), np.full((1, 2, 2, 2), 7, np.uint8),
                              n_classes=3)


def test_export_onnx_writes_a_model_onnxruntime_runs(small_ckpt, tmp_path):
    out = tmp_path / "small.onnx"
    report = monoscene.export_onnx(small_ckpt, out, image_size=(120, 160))
    assert out.exists() and (tmp_path / "small.json").exists()
    assert report["opset"] == 17 and report["parameter_count"] > 0
    import onnxruntime as ort
    sess = ort.InferenceSession(str(out))
    assert sess.get_inputs()
    with pytest.raises(ValueError, match="opset"):
        monoscene.export_onnx(small_ckpt, tmp_path / "x.onnx", opset=3)
    with pytest.raises(ValueError, match="at least 32"):
        monoscene.export_onnx(small_ckpt, tmp_path / "x.onnx", image_size=(16, 16))
    assert not (tmp_path / "x.onnx").exists()


def test_write_html_writes_a_self_contained_page(small_ckpt, tmp_path):
    p = monoscene.Predictor.load(small_ckpt)
    cam = monoscene.Camera.nyu_scan(SCAN)
    labels = p.predict(IMAGE, cam)
    page = tmp_path / "view.html"
    monoscene.write_html(page, labels, IMAGE, cam, truth=labels, title="a <b>room</b>")
    html = page.read_text()
    assert "a &lt;b&gt;room&lt;/b&gt;" in html and "<b>room" not in html
    assert '"prediction"' in html and '"truth"' in html
    assert not re.search(r"(src|href)=[\"']https?:", html)
    with pytest.raises(ValueError, match=r"labels: expected a C-contiguous uint8 numpy array of shape \[60, 36, 60\]"):
        monoscene.write_html(tmp_path / "no.html", labels[:10], IMAGE, cam)
    assert not (tmp_path / "no.html").exists()


def test_the_readme_example_runs(small_ckpt, tmp_path, monkeypatch):
    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    assert blocks, "README.md has no Python example"
    for name, src in [("monoscene_nyu.ckpt", small_ckpt), (IMAGE.name, IMAGE), (SCAN.name, SCAN)]:
        (tmp_path / name).symlink_to(src)
    monkeypatch.chdir(tmp_path)
    exec(compile(blocks[0], "README.md", "exec"), {})


# Hostile files: each is refused with an exception naming the file, never a crash.

def write(path, data):
    path.write_bytes(data)
    return path


def safetensors_bytes(header, body=b""):
    h = json.dumps(header).encode()
    return len(h).to_bytes(8, "little") + h + body


def torch_zip(path, pickle_bytes, extra=()):
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("archive/data.pkl", pickle_bytes)
        z.writestr("archive/version", "3\n")
        for name, data in extra:
            z.writestr(name, data)
    return path


class Evil:
    def __reduce__(self):
        import os
        return (os.system, ("touch PWNED",))


def hostile_files(d):
    import pickle
    big = {"w": {"dtype": "F32", "shape": [1 << 40, 1 << 40], "data_offsets": [0, 4]}}
    yield write(d / "empty.safetensors", b"")
    yield write(d / "garbage.ckpt", b"\x00" * 100)
    yield write(d / "short_header.safetensors", (1 << 60).to_bytes(8, "little") + b"{}")
    yield write(d / "huge_shape.safetensors", safetensors_bytes(big, b"\0" * 4))
    yield write(d / "offsets_past_end.safetensors",
                safetensors_bytes({"w": {"dtype": "F32", "shape": [4], "data_offsets": [0, 16]}}, b"\0" * 4))
    yield write(d / "not_json.safetensors", (8).to_bytes(8, "little") + b"{{{{{{{{")
    yield write(d / "deep.safetensors", safetensors_bytes({}, b"")[:8] + b"[" * 100000)
    yield torch_zip(d / "evil.ckpt", pickle.dumps({"state_dict": Evil()}, protocol=2))
    yield torch_zip(d / "no_state_dict.ckpt", pickle.dumps({"epoch": 1}, protocol=2))
    yield torch_zip(d / "bad_pickle.ckpt", b"\x80\x02}q\x00(X")
    yield torch_zip(d / "deep_pickle.ckpt", b"\x80\x02" + b"]" * 100000 + b".")
    yield write(d / "old_torch.pth", pickle.dumps({"a": 1}, protocol=2))
    yield write(d / "truncated.ckpt", (d / "evil.ckpt").read_bytes()[:60])
    # The Rust hostile tests' pickles: 200,000 levels deep, 2^40 list elements asked for in
    # 322 bytes, a length field of 2^64 - 1.
    yield torch_zip(d / "deep.ckpt", b"\x80\x02" + b"(" * 200_000 + b"l" * 200_000 + b".")
    yield torch_zip(d / "dup.ckpt", b"\x80\x02]" + b"2a" * 40 + b".")
    yield torch_zip(d / "long.ckpt", b"\x80\x04\x8d" + b"\xff" * 8 + b"abc.")
    (d / "a_folder.ckpt").mkdir()
    yield d / "a_folder.ckpt"
    yield d / "missing.ckpt"


def test_every_hostile_checkpoint_raises_naming_it(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for path in list(hostile_files(tmp_path)):
        for load in (monoscene.load_checkpoint, monoscene.Predictor.load):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                with pytest.raises((ValueError, OSError)) as e:
                    load(path)
            msg = str(e.value)
            assert path.name in msg, msg
            assert "\n" not in msg and len(msg) < 600, msg
    assert not (tmp_path / "PWNED").exists()
    with pytest.raises(FileNotFoundError):
        monoscene.load_checkpoint(tmp_path / "missing.ckpt")


def test_a_truncated_copy_of_a_real_checkpoint_raises(small_ckpt, tmp_path):
    data = pathlib.Path(small_ckpt).read_bytes()
    for n in (9, 100, len(data) // 2, len(data) - 1):
        p = write(tmp_path / f"cut{n}.safetensors", data[:n])
        with pytest.raises(ValueError, match=p.name):
            monoscene.Predictor.load(p)


def pk_str(s):
    b = s.encode()
    return b"X" + len(b).to_bytes(4, "little") + b


def pk_tensor(storage, n):
    """torch's pickle of a float32 tensor of `n` elements in storage `storage`, opcode by
    opcode (the tests run without torch)."""
    pid = b"(" + pk_str("storage") + b"ctorch\nFloatStorage\n" + pk_str(storage) + pk_str("cpu") \
        + b"K" + bytes([n]) + b"tQ"
    args = b"(" + pid + b"K\x00" + b"(K" + bytes([n]) + b"t" + b"(K\x01t" + b"\x89" \
        + b"ccollections\nOrderedDict\n)R" + b"t"
    return b"ctorch._utils\n_rebuild_tensor_v2\n" + args + b"R"


def test_a_pickle_asking_for_code_is_read_as_data_with_a_warning(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    call = b"cos\nsystem\n(" + pk_str("touch PWNED") + b"tR"
    data = (b"\x80\x02}(" + pk_str("state_dict") + b"}(" + pk_str("w") + pk_tensor("0", 4) + b"u"
            + pk_str("hyper_parameters") + b"}(" + pk_str("x") + call + b"u" + b"u.")
    values = np.arange(4, dtype="<f4")
    p = torch_zip(tmp_path / "calls.ckpt", data, [("archive/data/0", values.tobytes())])
    with pytest.warns(UserWarning, match="os.system.*nothing was run"):
        weights, hparams = monoscene.load_checkpoint(p)
    assert list(weights) == ["w"] and np.array_equal(weights["w"], values)
    assert "x" in hparams
    assert not (tmp_path / "PWNED").exists()


def test_tensors_repeating_one_storage_are_refused_before_they_are_copied(tmp_path):
    # 64 tensors of 2^26 floats, each a stride-0 view of one 4-byte storage: 16 GiB of arrays
    # from a file of a few kilobytes.
    def pk_int(n):
        return b"J" + n.to_bytes(4, "little", signed=True)

    pid = b"(" + pk_str("storage") + b"ctorch\nFloatStorage\n" + pk_str("0") + pk_str("cpu") \
        + pk_int(1) + b"tQ"
    tensor = b"ctorch._utils\n_rebuild_tensor_v2\n(" + pid + pk_int(0) + b"(" + pk_int(1 << 26) \
        + b"t(" + pk_int(0) + b"t\x89ccollections\nOrderedDict\n)Rt" + b"R"
    data = b"\x80\x02}(" + b"".join(pk_str(f"w{i}") + tensor for i in range(64)) + b"u."
    p = torch_zip(tmp_path / "shared64.ckpt", data, [("archive/data/0", b"\0" * 4)])
    started = time.monotonic()
    with pytest.raises(ValueError, match="shared64.ckpt.*MiB"):
        monoscene.load_checkpoint(p)
    assert time.monotonic() - started < 10


def test_a_converted_file_asking_for_a_network_beyond_reason_raises(small_ckpt, tmp_path):
    import safetensors.numpy as st
    from safetensors import safe_open
    with safe_open(str(small_ckpt), "np") as f:
        meta = f.metadata()
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    cfg = json.loads(meta["monoscene_config"])
    cfg["feature"] = 4_000_000_000
    wide = tmp_path / "wide.safetensors"
    st.save_file(tensors, str(wide), metadata={**meta, "monoscene_config": json.dumps(cfg)})
    with pytest.raises(ValueError, match=r"wide.safetensors.*feature 4000000000"):
        monoscene.Predictor.load(wide)


def png_declaring(w, h):
    """A 4x4 PNG whose header says `w` x `h` (its CRC made right)."""
    import struct
    import zlib
    ihdr = b"IHDR" + struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0)
    raw = zlib.compress(b"\0" * (4 * 5))
    chunk = lambda t, d: struct.pack(">I", len(d) - 4 if t is None else len(d)) + d  # noqa: E731
    return (b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + ihdr
            + struct.pack(">I", zlib.crc32(ihdr)) + struct.pack(">I", len(raw)) + b"IDAT" + raw
            + struct.pack(">I", zlib.crc32(b"IDAT" + raw)) + struct.pack(">I", 0) + b"IEND"
            + struct.pack(">I", zlib.crc32(b"IEND")))


def test_hostile_images_and_cameras_raise_naming_them(small_ckpt, tmp_path):
    p = monoscene.Predictor.load(small_ckpt)
    k = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    huge = write(tmp_path / "huge.png", png_declaring(22_000, 22_000))
    with pytest.raises(ValueError, match=r"huge.png.*22000x22000"):
        p.predict(huge, monoscene.Camera.pinhole(k))
    cut = write(tmp_path / "cut.jpg", IMAGE.read_bytes()[: IMAGE.stat().st_size // 2])
    with pytest.raises(ValueError, match="cut.jpg"):
        p.predict(cut, monoscene.Camera.nyu_scan(SCAN))
    with pytest.raises(FileNotFoundError, match="nope.jpg"):
        p.predict(tmp_path / "nope.jpg", monoscene.Camera.nyu_scan(SCAN))
    short = write(tmp_path / "short.bin", SCAN.read_bytes()[:100])
    with pytest.raises(ValueError, match="short.bin"):
        p.predict(IMAGE, monoscene.Camera.nyu_scan(short))
    calib = write(tmp_path / "calib.txt", b"P2: 1 2 3\n")
    with pytest.raises(ValueError, match="calib.txt"):
        monoscene.Camera.kitti(calib)
    for bad in (1e308, -500.0, float("nan")):
        with pytest.raises(ValueError, match="intrinsics"):
            monoscene.Camera.pinhole(np.array([[bad, 0, 320], [0, 500, 240], [0, 0, 1]]))


def test_a_fifo_given_as_a_checkpoint_is_refused_not_waited_on(tmp_path):
    import os
    import sys
    fifo = tmp_path / "pipe.ckpt"
    os.mkfifo(fifo)
    code = "import monoscene, sys\ntry:\n    monoscene.load_checkpoint(sys.argv[1])\n" \
           "except (ValueError, OSError) as e:\n    print(e)\n    sys.exit(3)\n"
    r = subprocess.run([sys.executable, "-c", code, str(fifo)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 3 and "pipe.ckpt" in r.stdout, (r.returncode, r.stdout, r.stderr)



def test_load_checkpoint_of_files_torch_saved():
    # Written by torch 2.16's torch.save (monoscene-model/tests/make_torch_layouts.py), zip and
    # the format before 1.6: each array in its dtype, views read as torch reads them.
    from safetensors import safe_open
    fixtures = ROOT / "monoscene-model" / "tests" / "fixtures"
    dtypes = {"f32": np.float32, "f16": np.float16, "bf16": np.float32, "f64": np.float64,
              "i64": np.int64, "i32": np.int32, "i16": np.int16, "u8": np.uint8,
              "bool": np.uint8, "view_t": np.float32, "expand": np.float32}
    with safe_open(fixtures / "torch_expected.safetensors", framework="np") as e:
        for name in ["torch_zip.pth", "torch_legacy_p5.pth"]:
            weights, hparams = monoscene.load_checkpoint(fixtures / name)
            assert sorted(weights) == sorted(e.keys()) and dict(hparams) == {}
            for k, dtype in dtypes.items():
                assert weights[k].dtype == dtype, (name, k, weights[k].dtype)
            for k in e.keys():
                if k != "bf16":  # numpy holds no bfloat16
                    assert np.array_equal(weights[k], e.get_tensor(k)), (name, k)
    with pytest.raises(ValueError, match="CharStorage"):
        monoscene.load_checkpoint(fixtures / "torch_int8.pth")


def test_hyper_parameters_of_numpy_values_read_as_their_numbers(tmp_path):
    import argparse
    import pickle
    hp = {"lr": np.float64(1e-4), "n_classes": np.int64(12), "on": np.bool_(True),
          "class_weights": np.array([1.0, 2.5], np.float32),
          "args": argparse.Namespace(feature=64)}
    fragment = pickle.dumps(hp, protocol=2)[2:-1]  # its memo is its own: no PROTO, no STOP
    data = (b"\x80\x02}(" + pk_str("state_dict") + b"}(" + pk_str("w") + pk_tensor("0", 4) + b"u"
            + pk_str("hyper_parameters") + fragment + b"u.")
    values = np.arange(4, dtype="<f4")
    p = torch_zip(tmp_path / "numpy_hp.ckpt", data, [("archive/data/0", values.tobytes())])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # numpy's and argparse's values are data
        weights, hparams = monoscene.load_checkpoint(p)
    assert np.array_equal(weights["w"], values)
    assert hparams["lr"] == 1e-4 and isinstance(hparams["lr"], float)
    assert hparams["n_classes"] == 12 and hparams["on"] is True
    assert hparams["class_weights"] == [1.0, 2.5]
    assert hparams["args"] == {"feature": 64}


def test_a_missing_scan_is_refused_when_the_camera_is_made(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.bin: no such NYUv2 scan"):
        monoscene.Camera.nyu_scan(tmp_path / "nope.bin")


def test_omegaconf_hyper_parameters_read_as_plain_data():
    fixtures = ROOT / "monoscene-model" / "tests" / "fixtures"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # OmegaConf's containers are data
        weights, hparams = monoscene.load_checkpoint(fixtures / "torch_omegaconf.ckpt")
    assert np.array_equal(weights["w"], np.arange(4, dtype=np.float32))
    assert hparams["project_res"] == ["1", "2", "4", "8"]
    assert hparams["full_scene_size"] == [60, 36, 60] and hparams["feature"] == 64
    assert hparams["optim"] == {"betas": [0.9, 0.999]}
    assert hparams["weight_decay"] is None and hparams["frustum_size"] == "${n_relations}"
    _, hparams = monoscene.load_checkpoint(fixtures / "torch_listconfig.ckpt")
    assert hparams["project_res"] == ["1", "4"] and hparams["class_names"] == ["a", "b"]


def test_stub_matches_the_module(tmp_path):
    pytest.importorskip("mypy", reason="mypy is not installed (.ci/run installs it)")
    here = pathlib.Path(__file__).parent
    for args in (["mypy.stubtest", "monoscene", "--allowlist", str(here / "stubtest_allowlist.txt")],
                 ["mypy", "--strict", "--cache-dir", str(tmp_path / "cache"),
                  str(here / "typed_usage.py")]):
        run = subprocess.run([sys.executable, "-m", *args], cwd=tmp_path, capture_output=True,
                             text=True)
        assert run.returncode == 0, run.stdout + run.stderr


def run_python(code, timeout=120):
    """Runs `code` in a fresh interpreter; its output."""
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=timeout)
    return run.returncode, run.stdout + run.stderr


def test_ctrl_c_in_the_first_predict_is_a_keyboard_interrupt(small_ckpt):
    # The first array a process makes used to import numpy's C API there, where the pending
    # signal made the import fail, and that panicked.
    code, out = run_python(f"""
import os, signal, threading, time, monoscene
p = monoscene.Predictor.load({str(small_ckpt)!r})
cam = monoscene.Camera.nyu_scan({str(SCAN)!r})
threading.Timer(0.2, lambda: os.kill(os.getpid(), signal.SIGINT)).start()
start = time.time()
try:
    p.predict({str(IMAGE)!r}, cam)
    time.sleep(5)
    print("not interrupted")
except KeyboardInterrupt:
    print("interrupted after", time.time() - start)
print(p.predict({str(IMAGE)!r}, cam).shape)
""")
    assert code == 0 and "PanicException" not in out, out
    assert "interrupted" in out and "(60, 36, 60)" in out, out


def test_a_process_forked_after_the_threads_started_is_told_not_hung(small_ckpt):
    code, out = run_python(f"""
import multiprocessing as mp, monoscene
p = monoscene.Predictor.load({str(small_ckpt)!r})
cam = monoscene.Camera.nyu_scan({str(SCAN)!r})
p.predict({str(IMAGE)!r}, cam)
def child(_):
    try:
        monoscene.Predictor.load({str(small_ckpt)!r})
        return "loaded"
    except RuntimeError as e:
        return str(e)
with mp.get_context("fork").Pool(1) as pool:
    print(pool.map(child, [0], chunksize=1)[0])
with mp.get_context("spawn").Pool(1) as pool:
    pass
""")
    assert code == 0, out
    assert "forked after monoscene started its threads" in out and "spawn" in out, out


def test_bounds_on_threads_and_classes():
    with pytest.raises(ValueError, match="more than 1024"):
        monoscene.Predictor.load("no-such.safetensors", threads=1 << 40)
    labels = np.zeros((1, 4, 4, 4), np.uint8)
    with pytest.raises(ValueError, match="more than 255"):
        monoscene.ssc_metrics(labels, labels, n_classes=1 << 40)
    assert len(monoscene.ssc_metrics(labels, labels, n_classes=255)["iou_per_class"]) == 255
    with pytest.raises(ValueError, match=r"not a class id in 0..12$"):
        monoscene.ssc_metrics(labels + 255, labels, dataset="NYU")
    with pytest.raises(ValueError, match="kitti_360"):
        monoscene.ssc_metrics(labels, labels, dataset="mars")


def test_a_pinhole_camera_from_lists_and_refused_kinds():
    k = [[518.9, 0, 320], [0, 519.5, 240], [0, 0, 1]]
    assert repr(monoscene.Camera.pinhole(k)) == "Camera.pinhole(...)"
    monoscene.Camera.pinhole(tuple(map(tuple, k)),
                             [[1, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 1.5], [0, 0, 0, 1]])
    with pytest.raises(ValueError, match="complex"):
        monoscene.Camera.pinhole(np.array(k, np.complex128))
    with pytest.raises(ValueError, match="numpy cannot read it"):
        monoscene.Camera.pinhole([[1, 2], [3]])
    with pytest.raises(ValueError, match=r"shape \[2, 2\]"):
        monoscene.Camera.pinhole([[1, 2], [3, 4]])


def test_write_html_says_what_is_wrong_with_the_labels(tmp_path):
    cam = monoscene.Camera.nyu_scan(SCAN)
    grid = np.zeros((60, 36, 60), np.uint8)
    out = tmp_path / "v.html"
    with pytest.raises(ValueError, match="not C-contiguous"):
        monoscene.write_html(out, np.asfortranarray(grid), IMAGE, cam)
    with pytest.raises(ValueError, match="dtype int64"):
        monoscene.write_html(out, grid.astype(np.int64), IMAGE, cam)
    bad = grid.copy()
    bad[1, 2, 3] = 200
    with pytest.raises(ValueError, match="value 200 at flat index 2283 is not a class id"):
        monoscene.write_html(out, bad, IMAGE, cam)
    truth = grid.copy()
    truth[0, 0, 0] = 255
    monoscene.write_html(out, grid, IMAGE, cam, truth=truth)
    assert out.stat().st_size > 0


def test_sets_and_bytes_in_hyper_parameters_are_data(tmp_path):
    import pickle
    fragment = pickle.dumps({"tags": {"a"}, "blob": b"\x00\xff"}, protocol=2)[2:-1]
    data = (b"\x80\x02}(" + pk_str("state_dict") + b"}(" + pk_str("w") + pk_tensor("0", 4) + b"u"
            + pk_str("hyper_parameters") + fragment + b"u.")
    p = torch_zip(tmp_path / "set.ckpt", data,
                  [("archive/data/0", np.arange(4, dtype="<f4").tobytes())])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _, hparams = monoscene.load_checkpoint(p)
    assert hparams["tags"] == ["a"] and hparams["blob"] == b"\x00\xff"


def test_weights_without_their_2d_scales_are_warned_about(small_ckpt, tmp_path):
    from safetensors.numpy import load_file, save_file
    bare = tmp_path / "bare.safetensors"
    save_file(load_file(str(small_ckpt)), str(bare))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        monoscene.Predictor.load(small_ckpt)
    with pytest.warns(UserWarning, match="project_res"):
        monoscene.Predictor.load(bare)
    with pytest.warns(UserWarning, match="convert --project-res"):
        monoscene.export_onnx(bare, tmp_path / "bare.onnx", image_size=(32, 40))


def test_grey_and_rgba_arrays_read_as_their_rgb(small_ckpt):
    from PIL import Image
    p = monoscene.Predictor.load(small_ckpt)
    cam = monoscene.Camera.nyu_scan(SCAN)
    rgb = np.asarray(Image.open(IMAGE).convert("RGB"))
    grey = np.ascontiguousarray(rgb[:, :, 1])
    assert np.array_equal(p.predict(grey, cam), p.predict(np.repeat(grey[:, :, None], 3, 2), cam))
    rgba = np.ascontiguousarray(np.dstack([rgb, np.full(rgb.shape[:2], 7, np.uint8)]))
    assert np.array_equal(p.predict(rgba, cam), p.predict(rgb, cam))
