"""Builds monoscene-data/tests/fixtures/kitti360_port.safetensors with the SSCBench MonoScene
port's own code (ai4ce/SSCBench, method/MonoScene; read from a local checkout, never copied
here), on a synthetic sequence written by our generator:

    cargo run --release -p monoscene-data --example write_street -- ROOT \
        2013_05_28_drive_0006_sync 2 7
    python monoscene-data/tools/make_kitti360_fixture.py PORT ROOT OUT.safetensors

PORT is the port's folder (the one holding `monoscene/`). The environment needs numpy<2 (the
port's `np.array(..., copy=False)`), torch, pillow, pyyaml and safetensors. The port's
imports that only other code paths use (numba, scikit-image, hydra, omegaconf, tqdm) and
torchvision's two transforms it applies (ToTensor on a float HWC array, Normalize) are
provided as small stand-ins below, so no package beyond those is needed.

What is stored: the port's preprocessing of each frame (its `preprocess.py` loop: the labels
through `kitti_360.yaml`'s remap table, invalid voxels cleared where labelled, then 255, and
the 1:8 labels by `_downsample_label`), and its `Kitti360Dataset("val")` items (projections,
frustums, relations, image), subsampled where large, with
a wrapping checksum of the whole array beside the large ones.
"""
import os
import sys
import types

import numpy as np
import torch


def shim(name, **attrs):
    m = types.ModuleType(name)
    m.__dict__.update(attrs)
    sys.modules[name] = m
    return m


shim("numba", njit=lambda *a, **k: (a[0] if a and callable(a[0]) else (lambda f: f)), prange=range)
shim("skimage", measure=None)
shim("skimage.measure")
shim("tqdm", tqdm=lambda x, *a, **k: x)
shim("hydra", main=lambda *a, **k: (lambda f: f))
shim("hydra.utils", get_original_cwd=os.getcwd)
shim("omegaconf", DictConfig=dict)


class ToTensor:
    def __call__(self, a):
        return torch.from_numpy(np.ascontiguousarray(np.asarray(a).transpose(2, 0, 1)))


class Normalize:
    def __init__(self, mean, std):
        self.mean = torch.tensor(mean).view(-1, 1, 1)
        self.std = torch.tensor(std).view(-1, 1, 1)

    def __call__(self, t):
        return (t - self.mean) / self.std


class Compose:
    def __init__(self, ts):
        self.ts = ts

    def __call__(self, x):
        for t in self.ts:
            x = t(x)
        return x


shim("torchvision")
shim("torchvision.transforms", ToTensor=ToTensor, Normalize=Normalize, Compose=Compose, ColorJitter=None)
sys.modules["torchvision"].transforms = sys.modules["torchvision.transforms"]
shim("imageio")


def checksum(values):
    """sum((i + 1) * (v + 1)) over the flat array, wrapping at 2^64 (exact equality, compact)."""
    i = np.arange(1, values.size + 1, dtype=np.uint64)
    s = np.sum(i * (values.reshape(-1).astype(np.uint64) + 1), dtype=np.uint64)
    return np.array([s], dtype=np.uint64).view(np.int64)  # stored as the same 64 bits


def main(port, root, out):
    sys.path.insert(0, port)
    # The port's package has no __init__.py: bind it first, before any installed `monoscene`.
    shim("monoscene").__path__ = [os.path.join(port, "monoscene")]
    import monoscene.data.kitti_360.io_data as io
    from monoscene.data.NYU.preprocess import _downsample_label
    from monoscene.data.kitti_360.kitti_360_dataset import Kitti360Dataset
    from safetensors.numpy import save_file

    seq = "2013_05_28_drive_0006_sync"
    pre = os.path.join(root, "preprocess")
    lut = io.get_remap_lut(os.path.join(port, "monoscene/data/kitti_360/kitti_360.yaml"))
    vox = os.path.join(root, "data_2d_raw", seq, "voxels")
    frames = sorted(f[:-6] for f in os.listdir(vox) if f.endswith(".label"))
    fx = {}
    os.makedirs(os.path.join(pre, "labels", seq), exist_ok=True)
    for i, frame in enumerate(frames):
        # The loop body of the port's preprocess.py, with its (commented-out) np.save calls.
        LABEL = io._read_label_KITTI360(os.path.join(vox, frame + ".label"))
        INVALID = io._read_invalid_KITTI360(os.path.join(vox, frame + ".invalid"))
        INVALID[np.nonzero(LABEL)] = 0
        LABEL = lut[LABEL.astype(np.uint16)].astype(np.float32)
        LABEL[np.isclose(INVALID, 1)] = 255
        LABEL = LABEL.reshape([256, 256, 32])
        LABEL_8 = _downsample_label(LABEL, (256, 256, 32), 8)
        np.save(os.path.join(pre, "labels", seq, frame + "_1_1.npy"), LABEL)
        np.save(os.path.join(pre, "labels", seq, frame + "_1_8.npy"), LABEL_8)
        t = LABEL.astype(np.uint8).reshape(-1)
        fx[f"f{i}_target_1_1_every13"] = t[::13].copy()
        fx[f"f{i}_target_1_1_checksum"] = checksum(t)
        fx[f"f{i}_target_1_8"] = LABEL_8.astype(np.uint8)

    ds = Kitti360Dataset("val", root, pre, project_scale=2, frustum_size=8, fliplr=0.0)
    ds.scans.sort(key=lambda s: s["voxel_path"])  # the port keeps glob's order
    assert len(ds) == len(frames)
    for i in range(1):  # the dataset items of the first frame
        d = ds[i]
        assert d["frame_id"] == frames[i]
        if i == 0:
            fx["cam_k"] = np.asarray(d["cam_k"], dtype=np.float64)
            fx["T_velo_2_cam"] = np.asarray(d["T_velo_2_cam"], dtype=np.float64)
        p = f"f{i}_"
        fx[p + "projected_pix_2_every23"] = d["projected_pix_2"][::23].astype(np.int64)
        fx[p + "fov_mask_2_packbits"] = np.packbits(d["fov_mask_2"].astype(bool))
        fx[p + "pix_z_2_every23"] = d["pix_z_2"][::23].astype(np.float32)
        fx[p + "projected_pix_1_every199"] = d["projected_pix_1"][::199].astype(np.int64)
        fx[p + "fov_mask_1_packbits"] = np.packbits(d["fov_mask_1"].astype(bool))
        m = np.asarray(d["frustums_masks"]).reshape(64, -1)
        assert (m.sum(0) <= 1).all()
        ids = np.where(m.any(0), m.argmax(0), 255).astype(np.uint8)
        fx[p + "frustum_id_every13"] = ids[::13].copy()
        fx[p + "frustum_id_checksum"] = checksum(ids)
        fx[p + "frustum_voxels"] = m.sum(1).astype(np.int64)
        fx[p + "frustums_class_dists"] = np.asarray(d["frustums_class_dists"], dtype=np.float32)
        cp = np.asarray(d["CP_mega_matrix"], dtype=np.uint8)
        fx[p + "cp_shape"] = np.array(cp.shape, dtype=np.int64)
        fx[p + "cp_per_relation"] = cp.reshape(cp.shape[0], -1).sum(1).astype(np.int64)
        fx[p + "cp_row_sums_every5"] = cp.sum(2)[:, ::5].astype(np.int64)
        fx[p + "cp_checksum"] = checksum(cp)
        img = d["img"].numpy()
        fx[p + "img_shape"] = np.array(img.shape, dtype=np.int64)
        fx[p + "img_every61"] = img.reshape(-1)[::61].copy()
    save_file({k: np.ascontiguousarray(v) for k, v in fx.items()}, out)
    print("wrote", out, sum(v.nbytes for v in fx.values()), "bytes")


if __name__ == "__main__":
    main(*sys.argv[1:4])
