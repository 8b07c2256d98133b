#!/usr/bin/env bash
# GPU check of the real-size Adaptive-WAM bundle (issue 11 item 6). Run from the repository root on a
# machine with an NVIDIA GPU, CUDA 12 and Python 3.11:
#
#   bench/gpu_check.sh [BUNDLE_DIR]        # default: export a random-init real preset first (needs ~60 GB
#                                          # disk, ~12 GB RAM, 30-60 min on CPU cores for the export)
#
# Steps: (1) a venv with this project and onnxruntime-gpu instead of onnxruntime; (2) the fp32 and fp16
# real-size bundles (random-init wan2.2-ti2v-5b in the official layouts: bf16 DiT shards + a peft LoRA
# adapter + Wan2.2_VAE.pth + the planner file + a precomputed caption table, exported streaming), unless BUNDLE_DIR (fp16) is given; (3) the
# fixture self-test (awam verify) with CUDAExecutionProvider for each bundle; (4) per-stage latency at
# 1280x704 in full, fixed-B15 and adaptive mode, printed next to the paper's A100 figures (320 / 190 /
# 170 ms) and the backbone's FLOP floor. Results go to gpu_check_out/ (logs + JSON).
# Trust: GPU_CHECK_TRUST="--trusted-key K.pub" for a signed bundle (default --allow-unsigned: the
# random-init bundle this script exports is unsigned).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${GPU_CHECK_OUT:-gpu_check_out}
mkdir -p "$OUT"
VENV=${GPU_CHECK_VENV:-.venv-gpu}
if [ ! -x "$VENV/bin/python" ]; then
  python3 -m venv "$VENV"
  "$VENV/bin/pip" install -q -e '.[export]'
  "$VENV/bin/pip" uninstall -q -y onnxruntime
  "$VENV/bin/pip" install -q 'onnxruntime-gpu>=1.20'
fi
PY="$VENV/bin/python"
"$PY" -c "import onnxruntime as o; o.preload_dlls() if hasattr(o, 'preload_dlls') else None; \
assert 'CUDAExecutionProvider' in o.get_available_providers(), o.get_available_providers(); print('onnxruntime', o.__version__, o.get_available_providers())"
GPU=$(nvidia-smi --query-gpu=name --format=csv,noheader | head -1 || echo unknown)
echo "GPU: $GPU" | tee "$OUT/gpu.txt"

if [ $# -ge 1 ]; then
  BUNDLES=("$1")
else
  CK="$OUT/checkpoint"
  if [ ! -f "$CK/planner.safetensors" ]; then
    "$PY" -c "from models.config import preset; from models.official_layout import write_random_composed; \
write_random_composed(preset('wan2.2-ti2v-5b'), 0, '$CK')"
  fi
  BUNDLES=()
  for DT in fp16 fp32; do
    if [ ! -f "$OUT/B_$DT/manifest.json" ]; then
      "$PY" -m awam export --preset wan2.2-ti2v-5b --dit "$CK/dit" --adapter "$CK/adapter" --vae "$CK/Wan2.2_VAE.pth" \
        --text-table "$CK/text_table.npz" --planner "$CK/planner.safetensors" --dtype "$DT" --fixtures 1 \
        --out "$OUT/B_$DT" 2>&1 | tee "$OUT/export_$DT.log"
    fi
    BUNDLES+=("$OUT/B_$DT")
  done
fi

for B in "${BUNDLES[@]}"; do
  name=$(basename "$B")
  echo "== verify $B on CUDAExecutionProvider"
  "$PY" -m bench.gpu_check verify "$B" ${GPU_CHECK_TRUST:---allow-unsigned} --json "$OUT/verify_$name.json" | tee "$OUT/verify_$name.txt" || echo "VERIFY FAILED: $B"
  echo "== bench $B at full resolution"
  "$PY" -m bench.gpu_check bench "$B" ${GPU_CHECK_TRUST:---allow-unsigned} --gpu-name "$GPU" --frames 20 --json "$OUT/bench_$name.json" | tee "$OUT/bench_$name.txt"
done
echo "results in $OUT/"
