"""Writes a state dict in the layout `torch.save` used before torch 1.6 (`_legacy_save`), made
without torch: the magic number, the protocol version and the system information as three
pickles, the object pickled with storages as persistent ids ('storage', type, key, location,
numel, None), the sorted storage keys, then each storage as its element count (int64,
little-endian) and its bytes. Stand-in `torch` classes give the pickle torch's global names.

    python3 make_legacy_fixture.py OUT.pth [PROTOCOL]           # the test fixture (pickle protocol 2)
    python3 make_legacy_fixture.py --from-safetensors IN OUT.pth  # IN's tensors (f32, i64)
"""
import collections
import json
import pickle
import struct
import sys
import types

torch = types.ModuleType("torch")
utils = types.ModuleType("torch._utils")
sys.modules["torch"], sys.modules["torch._utils"] = torch, utils
torch._utils = utils


class FloatStorage:
    fmt, size = "<f", 4


class LongStorage:
    fmt, size = "<q", 8


FloatStorage.__module__ = LongStorage.__module__ = "torch"
torch.FloatStorage, torch.LongStorage = FloatStorage, LongStorage


def _rebuild_tensor_v2(*args):
    raise RuntimeError("never called")


_rebuild_tensor_v2.__module__ = "torch._utils"
utils._rebuild_tensor_v2 = _rebuild_tensor_v2


class Storage:
    def __init__(self, kind, values=None, raw=None):
        self.kind = kind
        self.raw = raw if raw is not None else b"".join(struct.pack(kind.fmt, v) for v in values)
        self.numel = len(self.raw) // kind.size


class Tensor:
    def __init__(self, storage, offset, size, stride):
        self.storage, self.offset, self.size, self.stride = storage, offset, size, stride

    def __reduce__(self):
        return (_rebuild_tensor_v2,
                (self.storage, self.offset, self.size, self.stride, False, collections.OrderedDict()))


def save(obj, path, protocol=2):
    storages = {}

    def persistent_id(o):
        if isinstance(o, Storage):
            key = str(id(o))
            storages[key] = o
            return ("storage", o.kind, key, "cpu", o.numel, None)
        return None

    with open(path, "wb") as f:
        pickle.dump(0x1950A86A20F9469CFC6C, f, protocol=protocol)
        pickle.dump(1001, f, protocol=protocol)
        pickle.dump({"protocol_version": 1001, "little_endian": True,
                     "type_sizes": {"short": 2, "int": 4, "long": 4}}, f, protocol=protocol)
        p = pickle.Pickler(f, protocol=protocol)
        p.persistent_id = persistent_id
        p.dump(obj)
        keys = sorted(storages)
        pickle.dump(keys, f, protocol=protocol)
        for k in keys:
            s = storages[k]
            f.write(struct.pack("<q", s.numel))
            f.write(s.raw)


def from_safetensors(path):
    """The tensors of a safetensors file as a state dict of contiguous tensors."""
    data = open(path, "rb").read()
    n = struct.unpack("<Q", data[:8])[0]
    header = json.loads(data[8:8 + n])
    kinds = {"F32": FloatStorage, "I64": LongStorage}
    sd = collections.OrderedDict()
    for key in sorted(k for k in header if k != "__metadata__"):
        h = header[key]
        begin, end = h["data_offsets"]
        shape = tuple(h["shape"])
        stride, acc = [], 1
        for d in reversed(shape):
            stride.insert(0, acc)
            acc *= d
        raw = data[8 + n + begin:8 + n + end]
        sd[key] = Tensor(Storage(kinds[h["dtype"]], raw=raw), 0, shape, tuple(stride))
    return sd


if len(sys.argv) == 4 and sys.argv[1] == "--from-safetensors":
    save(from_safetensors(sys.argv[2]), sys.argv[3])
    sys.exit(0)
# conv_stem.weight (2, 3): its own storage; bn1.weight at offset 2 of a storage it shares, with
# strides (1, 2); a counter of the LongStorage type.
shared = Storage(FloatStorage, [10.0, 11.0, 12.0, 13.0, 14.0, 15.0])
sd = collections.OrderedDict()
sd["conv_stem.weight"] = Tensor(Storage(FloatStorage, [0.5, 1.5, 2.5, 3.5, 4.5, 5.5]), 0, (2, 3), (3, 1))
sd["bn1.weight"] = Tensor(shared, 2, (2, 2), (1, 2))
sd["bn1.num_batches_tracked"] = Tensor(Storage(LongStorage, [7]), 0, (), ())
sd._metadata = collections.OrderedDict([("", {"version": 1})])
save(sd, sys.argv[1] if len(sys.argv) > 1 else "legacy_state_dict.pth",
     int(sys.argv[2]) if len(sys.argv) > 2 else 2)
