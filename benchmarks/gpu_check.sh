#!/usr/bin/env bash
# GPU check (not part of CI): a short training of the default model (AlexNet, K=5, default input
# size, epoch-0 freezing stage) through the real training loop, fed from the preprocessing cache
# with the CUDA path on (pinned memory, non-blocking copies, channels_last, AMP, persistent
# workers), with the PNG-decoding Dataset as the baseline. Prints samples/s, step time, peak GPU
# memory and the data-wait share; writes results/bench/gpu_check.json (gpu_check_cpu.json for
# --device cpu). Under 5 minutes on a GPU (hard limit 280 s).
#   benchmarks/gpu_check.sh                 # needs a CUDA GPU; exits 1 with a message if none
#   benchmarks/gpu_check.sh --device cpu    # tiny CPU run: proves the script end to end
#   benchmarks/gpu_check.sh [--device cuda] [extra bench_train_step.py options]
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
DEVICE=cuda
if [[ "${1:-}" == "--device" ]]; then
  DEVICE=${2:?"--device needs cpu or cuda"}
  shift 2
fi
case "$DEVICE" in
  cuda)
    if ! command -v nvidia-smi >/dev/null || ! nvidia-smi >/dev/null 2>&1; then
      echo "gpu_check: no CUDA GPU here (nvidia-smi missing or failing); for a CPU smoke run: $0 --device cpu" >&2
      exit 1
    fi
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
    "$PY" -c 'import sys, torch; sys.exit(0 if torch.cuda.is_available() else
      "gpu_check: nvidia-smi works but torch sees no CUDA device (CPU-only torch build?)")'
    ARGS=(--device cuda --profile-steps 40 --frames 1280 --batch-size 64 --workers 4 --threads 4
          --name gpu_check)
    ;;
  cpu)
    echo "gpu_check: CPU fallback, a tiny run that proves the script (not a GPU figure)"
    ARGS=(--device cpu --profile-steps 2 --frames 60 --batch-size 8 --workers 1 --threads 2
          --name gpu_check_cpu)
    ;;
  *)
    echo "gpu_check: --device $DEVICE: expected cpu or cuda" >&2
    exit 2
    ;;
esac
timeout 280 "$PY" benchmarks/bench_train_step.py "${ARGS[@]}" "$@"
