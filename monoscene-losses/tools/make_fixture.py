"""Writes monoscene-losses/tests/fixtures/losses_nyu_like.safetensors, the part of the shared
reference file losses.safetensors that the default test suite reads (the full file, with the
`kitti_like` case, is read from MONOSCENE_FIXTURES).

Kept: every `nyu_like.*` tensor, except
  - `nyu_like.grad_P_logits.total`, which equals `nyu_like.grad_P_logits.relation_loss`
    (only the relation term depends on P_logits; checked here), and
  - `nyu_like.grad_P_logits.relation_loss`, of which only batch item 0 is kept, as
    `nyu_like.grad_P_logits.relation_loss.batch0` (1, R, S, N),
so that the file stays under 3 MB. The values are the reference's, unchanged.

Usage (numpy + safetensors, e.g. in a venv outside the repository):
    python monoscene-losses/tools/make_fixture.py /path/to/shared/reference/losses.safetensors \
        monoscene-losses/tests/fixtures/losses_nyu_like.safetensors
"""
import os
import sys

import numpy as np
from safetensors.numpy import load_file, save_file


def main(src, dst):
    full = load_file(src)
    case = "nyu_like."
    out = {k: v for k, v in full.items() if k.startswith(case)}
    g_total = out.pop(case + "grad_P_logits.total")
    g_rel = out.pop(case + "grad_P_logits.relation_loss")
    if not np.array_equal(g_total, g_rel):
        sys.exit("grad_P_logits.total differs from grad_P_logits.relation_loss")
    out[case + "grad_P_logits.relation_loss.batch0"] = np.ascontiguousarray(g_rel[:1])
    tmp = dst + ".tmp"
    save_file(out, tmp)
    os.replace(tmp, dst)
    print(f"wrote {dst}: {os.path.getsize(dst)} bytes, {len(out)} tensors")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2])
