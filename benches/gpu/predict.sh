#!/usr/bin/env bash
# `monoscene predict --device DEVICE` against `--device cpu` on the NYUv2 and SemanticKITTI
# networks (B7, the reference's synthetic weights), as a user runs it: one JSON line per model
# with the fraction of equal labels and both wall times (loading included).
#
#   bash benches/gpu/predict.sh BIN WORK DEVICE KITTI_SEQUENCE
#
# BIN holds `monoscene` and `synthetic_checkpoint`; WORK takes the checkpoints and outputs;
# KITTI_SEQUENCE is a SemanticKITTI sequence folder (image_2/000000.png, calib.txt).
set -uo pipefail
export LC_ALL=C  # a decimal point in $EPOCHREALTIME
BIN="$1" WORK="$2" DEV="$3" SEQ="$4"
PY="${PYTHON:-python3}"
ROOT="$(cd "$(dirname "$0")/../.." && pwd)"
ROOM="$ROOT/monoscene-data/tests/fixtures/NYUtest/NYU0001_0000"
mkdir -p "$WORK"
status=0
# A model that fails gets a line saying where; the other still runs.
fail() { # model, what
  echo "{\"check\": \"predict\", \"model\": \"$1\", \"failed\": \"$2\"}"
  status=1
}
for model in nyu kitti; do
  ck="$WORK/$model.safetensors"
  if [ ! -e "$ck" ] && ! "$BIN/synthetic_checkpoint" "$model" "$ck" > /dev/null; then
    fail "$model" "synthetic_checkpoint"
    continue
  fi
  case "$model" in
    nyu) inputs=(--image "${ROOM}_color.jpg" --scan "$ROOM.bin"); stem=NYU0001_0000_color ;;
    kitti) inputs=(--image "$SEQ/image_2/000000.png" --calib "$SEQ/calib.txt"); stem=000000 ;;
  esac
  secs=()
  for d in cpu "$DEV"; do
    t0=$EPOCHREALTIME
    if ! "$BIN/monoscene" --quiet predict --checkpoint "$ck" "${inputs[@]}" --no-html \
      --device "$d" --out "$WORK/predict_${model}_$d" >&2; then
      fail "$model" "predict --device $d"
      continue 2
    fi
    secs+=("$t0" "$EPOCHREALTIME")
  done
  "$PY" - "$WORK/predict_${model}_cpu/$stem.labels.npy" "$WORK/predict_${model}_$DEV/$stem.labels.npy" \
    "$model" "$DEV" "${secs[@]}" <<'EOF'
import json, sys

def labels(path):
    # A .npy of u8 labels: the magic, a version, the header's length, the header, the data.
    raw = open(path, "rb").read()
    assert raw[:6] == b"\x93NUMPY", path
    n, start = (int.from_bytes(raw[8:10], "little"), 10) if raw[6] == 1 else (int.from_bytes(raw[8:12], "little"), 12)
    return raw[start + n:]

cpu, dev = labels(sys.argv[1]), labels(sys.argv[2])
assert len(cpu) == len(dev) > 0, (len(cpu), len(dev))
equal = sum(a == b for a, b in zip(cpu, dev)) / len(cpu)
print(json.dumps({"check": "predict", "model": sys.argv[3], "device": sys.argv[4],
                  "voxels": len(cpu), "labels_equal": round(equal, 6),
                  "classes_seen": len(set(cpu)),
                  "cpu_s": round(float(sys.argv[6]) - float(sys.argv[5]), 2),
                  "device_s": round(float(sys.argv[8]) - float(sys.argv[7]), 2)}))
EOF
  [ $? -eq 0 ] || fail "$model" "the comparison"
done
exit $status
