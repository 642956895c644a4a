#!/usr/bin/env bash
# The GPU check: one command on the GPU machine, with what build.sh put into carry/:
#
#   bash benches/gpu/check.sh OUT
#
# writes into OUT/ (JSON lines, one file per step; a step that fails leaves its .err and the
# others still run):
# - ops_cuda*.jsonl: every bench_ops case on CUDA against the CPU kernels (forward and both
#   gradients), f32 and bf16, with their times;
# - networks_cuda*.jsonl: the NYUv2 and SemanticKITTI networks (B7, synthetic weights) on CUDA:
#   the fraction of labels equal to the CPU kernels', their times, f32 (FMA, and TF32 as
#   PyTorch's default) and bf16; the convolutions through cuDNN;
# - train_nyu_full.jsonl: one full-size NYUv2 training step (B7, every loss, checkpointed
#   blocks) on CUDA and on the CPU kernels from the same weights, both losses of two steps;
# - torch_*.jsonl: the PyTorch reference on the same GPU (when carry/ holds its sources and
#   geffnet): the forwards in f32 and autocast bf16, and the same training step on the same
#   batch, with its peak GPU memory;
# - nccl.jsonl: the NCCL group on this one GPU (its all-reduces, the gradient of a sum over
#   the ranks, the time of reducing the full network's gradients);
# - nvidia-smi.txt, and the peak GPU memory of each step (memory_MB.txt, sampled every 100 ms).
# Needs the machine's Python with PyTorch and its nvidia-* CUDA wheels (cuBLAS, cuDNN, NVRTC).
set -uo pipefail
OUT="${1:?usage: check.sh OUT}"
HERE="$(cd "$(dirname "$0")" && pwd)"
ROOT="$(cd "$HERE/../.." && pwd)"
PY="${PYTHON:-python3}"
mkdir -p "$OUT/bin"
# The binaries travel xz-compressed (build.sh); Python's lzma unpacks them.
BIN="$OUT/bin"
for z in "$HERE"/carry/bin/*.xz; do
  b="$BIN/$(basename "$z" .xz)"
  "$PY" -c 'import lzma, shutil, sys; shutil.copyfileobj(lzma.open(sys.argv[1]), open(sys.argv[2], "wb"))' "$z" "$b"
  chmod +x "$b"
done
# Our binaries load the CUDA libraries of PyTorch's wheels.
SITE="$("$PY" -c 'import site; print(site.getsitepackages()[0])')"
LIBS="$(ls -d "$SITE"/nvidia/*/lib "$SITE"/nvidia/*/*/lib 2>/dev/null | tr '\n' ':')"
export LD_LIBRARY_PATH="${LIBS}${LD_LIBRARY_PATH:-}"
nvidia-smi > "$OUT/nvidia-smi.txt" 2>&1

# Runs a step with the GPU's used memory sampled beside it; its peak goes to memory_MB.txt.
step() { # name, command...
  local name="$1"; shift
  nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits -lms 100 > "$OUT/$name.mem" 2>/dev/null &
  local smi=$!
  local t0=$SECONDS
  "$@" > "$OUT/$name.jsonl" 2> "$OUT/$name.err"
  local rc=$?
  kill "$smi" 2>/dev/null; wait "$smi" 2>/dev/null
  echo "$name rc=$rc seconds=$((SECONDS - t0)) peak_used_mb=$(sort -n "$OUT/$name.mem" | tail -1)" \
    | tee -a "$OUT/memory_MB.txt"
}

step nccl "$BIN/nccl_check" cuda:0
step ops_cuda "$BIN/bench_ops" --device cuda --runs 3
step ops_cuda_bf16 "$BIN/bench_ops" --device cuda --runs 3 --bf16
step networks_cuda "$BIN/bench_model" --device cuda --runs 3
step networks_cuda_bf16 "$BIN/bench_model" --device cuda --runs 3 --bf16
step train_nyu_full "$BIN/bench_train_step" --size full --checkpointing blocks --device cuda \
  --vs-cpu --steps 2 --dump "$OUT/nyu_full_batch.safetensors"
if [ -d "$HERE/carry/MonoScene" ]; then
  # geffnet is pure Python: installed from the carried wheel into a folder of its own.
  WHEEL="$(ls "$HERE"/carry/geffnet-*.whl 2>/dev/null | head -1)"
  if [ -n "$WHEEL" ]; then
    "$PY" -m pip install -q --no-deps --no-index --target "$OUT/pylib" "$WHEEL" > "$OUT/pip.err" 2>&1
  fi
  export PYTHONPATH="$OUT/pylib${PYTHONPATH:+:$PYTHONPATH}"
  step torch_cuda "$PY" "$ROOT/benches/torch_model.py" --reference "$HERE/carry/MonoScene" --device cuda --runs 3
  step torch_cuda_bf16 "$PY" "$ROOT/benches/torch_model.py" --reference "$HERE/carry/MonoScene" --device cuda --runs 3 --bf16
  step torch_train_nyu_full "$PY" "$ROOT/benches/torch_train_step.py" --reference "$HERE/carry/MonoScene" \
    --batch "$OUT/nyu_full_batch.safetensors" --size full --device cuda --runs 2
fi
# f32 with TF32 tensor cores allowed, as PyTorch's default does for its convolutions (last:
# the first step lost if the machine's time runs out).
step networks_cuda_tf32 env MONOSCENE_TF32=1 "$BIN/bench_model" --device cuda --runs 3
echo "done: $OUT"
