#!/bin/bash
# One task of a training grid, submitted by `slamperf grid submit` (which finds this file
# inside the package; pass --template for your own copy) as
#   sbatch --array=<unfinished indices>%<max parallel> [resources] array.sbatch
# with SLAMPERF_MANIFEST / SLAMPERF_PYTHON / SLAMPERF_MLFLOW_* / SLAMPERF_INDEX_OFFSET in the
# exported environment. Row of the manifest = $SLURM_ARRAY_TASK_ID + $SLAMPERF_INDEX_OFFSET
# (a grid larger than MaxArraySize is several arrays); `slamperf train --manifest` without
# --index computes it (slamperf.grid.submit.array_task_row).
#
# --requeue: a preempted or node-failed task goes back to the queue and resumes from its
#   checkpoint into the same MLflow run (found by config hash).
# --signal=B:USR1@120: 120 s before the time limit the task gets SIGUSR1, checkpoints,
#   calls `scontrol requeue` on itself and exits 75 (slamperf.train.train.REQUEUE_EXIT_CODE).
# --open-mode=append: every attempt of a task appends to the same log file.
#
# Resources (--time, --mem, --cpus-per-task, --gpus-per-node, --partition, --account) come
# from the study config's `resources.train` via `grid submit`; on the Alliance clusters pass
# --account=def-<pi> and --gpus-per-node=1 (compute nodes have no internet: fetch weights
# first with `slamperf weights fetch` on a login node).
#SBATCH --requeue
#SBATCH --signal=B:USR1@120
#SBATCH --open-mode=append
set -euo pipefail
: "${SLAMPERF_MANIFEST:?set by slamperf grid submit}"
echo "slamperf train: job ${SLURM_JOB_ID} array ${SLURM_ARRAY_JOB_ID}_${SLURM_ARRAY_TASK_ID}" \
  "offset ${SLAMPERF_INDEX_OFFSET:-0} restart ${SLURM_RESTART_COUNT:-0} on $(hostname) at $(date -u +%FT%TZ)"
# exec: the batch shell becomes the task, so SIGUSR1/SIGTERM reach the training loop.
exec "${SLAMPERF_PYTHON:-python3}" -m slamperf train --manifest "$SLAMPERF_MANIFEST"
