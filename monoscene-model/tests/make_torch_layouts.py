"""Writes the fixtures of `checkpoint.rs`'s `every_layout_torch_writes_is_read`, with torch's
own writer (run once with torch; written with torch 2.16.0):

    python3 make_torch_layouts.py OUT_DIR

- `torch_zip.pth`: a state dict as `torch.save` writes it (zip, pickle protocol 2);
- `torch_legacy_p5.pth`: the same in the layout before torch 1.6
  (`_use_new_zipfile_serialization=False`), pickle protocol 5;
- `torch_expected.safetensors`: each tensor's values, contiguous (bool as uint8);
- `torch_int8.pth`: an int8 tensor, which candle cannot hold (refused);
- `torch_model_key.pth`: a training script's checkpoint, the state dict under `model`;
- `torch_uint16.pth`, `torch_uint16_legacy.pth`: a uint16 tensor (`_rebuild_tensor_v3` on an
  untyped storage), refused;
- `torch_name_of_21chars.pth`: a zip whose first central record (its name is the file's
  stem + `/data.pkl`, 30 bytes) is as long as the zip64 end records torch writes, which
  misled the zip crate's search for the archive's start;
- `torch_omegaconf.ckpt`: a Lightning-style checkpoint whose hyper-parameters are an OmegaConf
  `DictConfig` (what `save_hyperparameters(cfg)` keeps for a Hydra config; omegaconf 2.4.0),
  holding lists, a nested config, a missing value (`???`) and an interpolation;
- `torch_listconfig.ckpt`: plain-dict hyper-parameters whose list fields are OmegaConf
  `ListConfig`s (a Hydra config's lists passed to the constructor).

The tensors cover every dtype candle holds, views into a shared storage (transposed, sliced
at an offset, expanded with stride 0, channels-last), 0-d and empty tensors.
"""
import collections
import sys

import torch
from omegaconf import OmegaConf
from safetensors.torch import save_file

out = sys.argv[1]
torch.manual_seed(0)
base = torch.randn(4, 6, 5)
sd = collections.OrderedDict()
sd["f32"] = torch.randn(3, 4)
sd["f16"] = torch.randn(5, 2).half()
sd["bf16"] = torch.randn(7).bfloat16()
sd["f64"] = torch.randn(2, 2, 2).double()
sd["i64"] = torch.tensor([1, -2, 3 << 40])
sd["i32"] = torch.tensor([1, -2, 1 << 30], dtype=torch.int32)
sd["i16"] = torch.tensor([1, -2, 30000], dtype=torch.int16)
sd["u8"] = torch.tensor([0, 200, 255], dtype=torch.uint8)
sd["bool"] = torch.tensor([True, False, True])
sd["scalar"] = torch.tensor(3.5)
sd["counter"] = torch.tensor(17)
sd["empty"] = torch.zeros(0, 3)
sd["base"] = base
sd["view_t"] = base.transpose(0, 2)
sd["view_slice"] = base[1:3, ::2, 1:]
sd["expand"] = torch.randn(3, 1).expand(3, 4)
sd["channels_last"] = torch.randn(2, 3, 4, 5).to(memory_format=torch.channels_last)

torch.save(sd, f"{out}/torch_zip.pth")
torch.save(sd, f"{out}/torch_legacy_p5.pth", _use_new_zipfile_serialization=False,
           pickle_protocol=5)
expected = {k: (v.to(torch.uint8) if v.dtype == torch.bool else v).contiguous().clone()
            for k, v in sd.items()}
save_file(expected, f"{out}/torch_expected.safetensors",
          metadata={"torch": torch.__version__})
torch.save({"i8": torch.tensor([1, -2], dtype=torch.int8)}, f"{out}/torch_int8.pth")
torch.save({"x": torch.arange(3.0)}, f"{out}/torch_name_of_21chars.pth")
torch.save({"model": {"w": torch.arange(4.0)}, "optimizer": {"state": {}}, "epoch": 3},
           f"{out}/torch_model_key.pth")
u16 = {"u16": torch.tensor([1, 2], dtype=torch.uint16)}
torch.save(u16, f"{out}/torch_uint16.pth")
torch.save(u16, f"{out}/torch_uint16_legacy.pth", _use_new_zipfile_serialization=False)

hp = OmegaConf.create({
    "dataset": "NYU", "n_classes": 12, "feature": 64, "project_scale": 1,
    "full_scene_size": [60, 36, 60], "project_res": ["1", "2", "4", "8"],
    "class_names": ["empty", "ceiling"], "class_weights": [0.05, 1.0], "context_prior": True,
    "lr": 1e-4, "weight_decay": "???", "n_relations": 4, "frustum_size": "${n_relations}",
    "optim": {"betas": [0.9, 0.999]},
})
torch.save({"state_dict": {"w": torch.arange(4.0)}, "hyper_parameters": hp,
            "hparams_type": type(hp)}, f"{out}/torch_omegaconf.ckpt")
lists = OmegaConf.create({"res": ["1", "4"], "size": [256, 256, 32], "names": ["a", "b"]})
torch.save({"state_dict": {"w": torch.arange(4.0)},
            "hyper_parameters": {"dataset": "kitti", "project_res": lists.res,
                                 "full_scene_size": lists.size, "class_names": lists.names}},
           f"{out}/torch_listconfig.ckpt")
