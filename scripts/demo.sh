#!/usr/bin/env bash
# `make demo`: the whole study DAG (Snakefile, configs/demo.yaml) run locally on the
# embedded synthetic data: synthesise sequences → ORB-SLAM3 and KISS-ICP runs → labels →
# a two-point training grid → MLflow → figures. No data, no internet, no cluster needed.
# Snakemake caches every stage: a second run only redoes what changed.
set -euo pipefail
cd "$(dirname "$0")/.."
export PATH="$PWD/.venv/bin:$PATH"
export MLFLOW_DISABLE_TELEMETRY=true
cores="${SLAMPERF_DEMO_CORES:-2}"
start=$SECONDS
snakemake --cores "$cores" --configfile configs/demo.yaml "$@"
echo "demo: finished in $((SECONDS - start)) s"
