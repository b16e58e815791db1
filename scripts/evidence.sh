#!/usr/bin/env bash
# Reproduces the learning evidence in the README: the stereo CNN against the majority,
# class-prior and hand-engineered-feature baselines, on synthetic ORB-SLAM3 and KISS-ICP
# labels, with a sequence-held-out split (sequence 03) and the random 80/20 split side by
# side. CPU only; about 15 min of wall time per 12-epoch training on 2 cores.
# Usage: scripts/evidence.sh [OUT_DIR]   (default results/evidence)
set -euo pipefail
cd "$(dirname "$0")/.."
export PATH="$PWD/.venv/bin:$PATH" MLFLOW_DISABLE_TELEMETRY=true
out="${1:-results/evidence}"
cfg=configs/evidence
mkdir -p "$out"

[[ -d $out/world ]] || slamperf synth --out "$out/world" --sequences 4 --frames 300 --seed 0
[[ -f $out/voc.txt ]] || slamperf slam vocabulary --out "$out/voc.txt" --k 8 --levels 3 \
  --max-images 120 --images "$out/world/sequences/00/image_0" "$out/world/sequences/01/image_0"
for s in 00 01 02 03; do
  [[ -d $out/runs/kiss-icp-$s ]] || slamperf slam run --backend kiss-icp \
    --sequence "$out/world/sequences/$s" --out "$out/runs/kiss-icp-$s"
  [[ -d $out/runs/orbslam3-$s ]] || slamperf slam run --backend orbslam3 \
    --sequence "$out/world/sequences/$s" --vocabulary "$out/voc.txt" --out "$out/runs/orbslam3-$s"
done
for backend in orbslam3 kiss-icp; do
  for split in sequence random; do
    table="$out/tables/$backend-$split.parquet"
    runs=()
    for s in 00 01 02 03; do runs+=(--run "$s=$out/runs/$backend-$s"); done
    [[ -f $table ]] || slamperf label build --root "$out/world" "${runs[@]}" \
      --config "$cfg/labels-$split.yaml" --out "$table"
    [[ -f $out/train/$backend-$split/result.json ]] || slamperf train --config "$cfg/train.yaml" \
      --table "$table" --out "$out/train/$backend-$split"
    python - "$out/train/$backend-$split/result.json" "$backend" "$split" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
row = {k: round(r[k], 3) for k in ("val.t.kappa", "baseline.majority.val.t.kappa",
       "baseline.prior.val.t.kappa", "baseline.features.val.t.kappa")}
print(sys.argv[2], sys.argv[3], row, "cpu_s", round(r["time"]["cpu_s"]))
PY
  done
done
