"""Writes fixtures/torch_load.json: what PyTorch's torch.load gives for the reference's
checkpoint in the official layout (`$MONOSCENE_FIXTURES/ckpt_layout_unet3d_nyu_f16.ckpt`),
for test_load_checkpoint_equals_torch_load. Run it in a local reference environment (a venv
with torch; nothing of it is part of the project):

    python monoscene-py/tests/make_torch_fixture.py [CKPT]

Each tensor is recorded by dtype, shape and the SHA-256 of its row-major little-endian bytes;
the hyper-parameters as JSON (tensors as dtype, shape and values).
"""

import hashlib
import json
import os
import sys
import types

import torch

# The official files pickle Lightning's AttributeDict (a dict subclass); torch.load needs the
# class importable, and Lightning itself is not needed to read them.
for name in ["pytorch_lightning", "pytorch_lightning.utilities", "pytorch_lightning.utilities.parsing"]:
    sys.modules.setdefault(name, types.ModuleType(name))


class AttributeDict(dict):
    pass


sys.modules["pytorch_lightning.utilities.parsing"].AttributeDict = AttributeDict


def tensor_record(t, values=False):
    a = t.detach().contiguous().cpu().numpy()
    rec = {"dtype": str(a.dtype), "shape": list(a.shape),
           "sha256": hashlib.sha256(a.astype(a.dtype.newbyteorder("<")).tobytes()).hexdigest()}
    if values:
        rec["values"] = a.tolist()
    return rec


def plain(v):
    if isinstance(v, torch.Tensor):
        return {"tensor": tensor_record(v, values=True)}
    if isinstance(v, dict):
        return {str(k): plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [plain(x) for x in v]
    return v


def main():
    default = os.path.join(os.environ.get("MONOSCENE_FIXTURES", "../shared/reference"),
                           "ckpt_layout_unet3d_nyu_f16.ckpt")
    path = sys.argv[1] if len(sys.argv) > 1 else default
    ck = torch.load(path, map_location="cpu", weights_only=False)
    out = {
        "file": os.path.basename(path),
        "torch": torch.__version__,
        "weights": {k: tensor_record(t) for k, t in ck["state_dict"].items()},
        "hyper_parameters": plain(dict(ck["hyper_parameters"])),
    }
    dst = os.path.join(os.path.dirname(os.path.abspath(__file__)), "fixtures", "torch_load.json")
    with open(dst, "w") as f:
        json.dump(out, f, indent=1, sort_keys=True)
        f.write("\n")
    print(f"{dst}: {len(out['weights'])} tensors")


if __name__ == "__main__":
    main()
