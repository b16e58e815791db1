#!/usr/bin/env bash
# GPU check (not part of CI): a short training of the default model on a CUDA GPU, fed from the
# preprocessing cache with the GPU path on (pinned memory, non-blocking copies, channels_last,
# AMP, persistent workers). Prints samples/s, peak GPU memory and the data-wait share, for the
# cached and the naive Dataset, and writes results/bench/gpu_check.json. Runs in under 5 minutes.
#   benchmarks/gpu_check.sh [extra bench_train_step.py options]
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
if ! command -v nvidia-smi >/dev/null || ! nvidia-smi >/dev/null 2>&1; then
  echo "gpu_check: no CUDA GPU here (nvidia-smi missing or failing)" >&2
  exit 1
fi
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
"$PY" -c 'import torch, sys; sys.exit(0 if torch.cuda.is_available() else "torch sees no CUDA device")'
timeout 280 "$PY" benchmarks/bench_train_step.py --device cuda --profile-steps 40 \
  --frames 1024 --batch-size 64 --workers 4 --threads 4 --name gpu_check "$@"
