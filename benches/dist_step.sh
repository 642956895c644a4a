#!/usr/bin/env bash
# The training step on one process and on two MPI ranks (`mpirun -np 2`), the same global batch
# of 2 on the demo's network (B0, feature 16, rooms at 1/4 scale), and the seconds the ranks
# spend in collective operations (waiting for each other included):
#   bash benches/dist_step.sh [STEPS]
# Needs Open MPI (openmpi-bin, libopenmpi-dev) and libclang-dev. Name the CPU next to figures.
set -euo pipefail
cd "$(dirname "$0")/.."
steps=${1:-8}
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
cargo build --release -q -p monoscene-cli --features mpi
cargo run --release -q -p monoscene-data --example write_rooms -- "$work/rooms" train 16 1 >/dev/null
cargo run --release -q -p monoscene-data --example write_rooms -- "$work/rooms" test 2 2 >/dev/null
args=(train --preset nyu --backbone b0 --feature 16 --downscale 4 --batch-size 2
      --max-steps "$steps" --epochs 1 --max-val-scenes 2 --data-root "$work/rooms")
root=()
[ "$(id -u)" -eq 0 ] && root=(--allow-run-as-root)
grep -m1 'model name' /proc/cpuinfo
echo "isa: $(grep -o 'avx512[a-z_]*\|avx2' /proc/cpuinfo | sort -u | tr '\n' ' ')"
for ranks in 1 2; do
  out="$work/run$ranks"
  if [ "$ranks" -eq 1 ]; then
    target/release/monoscene "${args[@]}" --out "$out" 2>&1 | tail -2
  else
    mpirun -np 2 --oversubscribe "${root[@]}" target/release/monoscene "${args[@]}" --out "$out" 2>&1 | tail -2
  fi
  python3 - "$out" "$ranks" <<'PY'
import json, sys
recs = [json.loads(l) for l in open(sys.argv[1] + "/metrics.jsonl") if '"loss"' in l]
print(f"ranks {sys.argv[2]}: {len(recs)} steps, final loss {recs[-1]['loss']:.4f}")
PY
done
