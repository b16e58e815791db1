# Snakemake profile for SLURM clusters: `snakemake --profile slurm [--configfile ...]`
# (snakemake 9 + snakemake-executor-plugin-slurm 2.8; keys are the command-line options
# without their leading dashes, see `snakemake --help`).
#
# Digital Research Alliance of Canada (Fir, Nibi, Rorqual, Narval, Trillium) conventions:
# - account: every job needs one, `def-<pi>` (or `rrg-<pi>`): set slurm_account below or
#   pass `--default-resources slurm_account=def-yourpi`. Partitions are picked by the
#   scheduler from the resources; leave slurm_partition unset there.
# - GPUs: rules ask with the `gpus` resource (resources.train.gpus in the study config),
#   which the plugin turns into --gpus; for the training grid (`grid.executor: array`)
#   `slamperf grid submit` passes --gpus-per-node from the same value.
# - Compute nodes have no internet: fetch pretrained weights on a login node first
#   (`slamperf weights fetch`, into $TORCH_HOME on /project or /scratch), never pip there.
# - No Docker/podman on compute nodes: run rules in Apptainer with `--sdm apptainer`
#   (uncomment below) and an image built ahead of time, on a machine with podman/docker:
#     podman build -t localhost/slamperf:latest -f Dockerfile .
#     podman save --format oci-archive -o slamperf.tar localhost/slamperf:latest
#     apptainer build slamperf.sif oci-archive://slamperf.tar     # (module load apptainer)
#   then `export SLAMPERF_SIF=$PWD/slamperf.sif` (the Snakefile's `container:`), and set
#   `slam.runtime: apptainer` with .sif paths in `slam.image` for the SLAM backends.
# - The training grid runs as ONE array job submitted by a local rule on the login node
#   (`slamperf grid submit`, sbatch --array=...%max_parallel), not by this plugin.
# - verbose stays off: in verbose mode the plugin writes the whole environment into the
#   SLURM logs.
executor: slurm
jobs: 50
local-cores: 1
retries: 1
latency-wait: 60
rerun-incomplete: true
keep-going: true
printshellcmds: true
show-failed-logs: true
# Status checks: sacct (the Alliance clusters have accounting). The first check comes
# soon after submission so short test jobs are noticed quickly.
slurm-init-seconds-before-status-checks: 5
slurm-logdir: results/logs/slurm
# keep the per-job logs of successful jobs too (results/logs/slurm/rule_<name>/<jobid>.log)
slurm-keep-successful-logs: true
slurm-requeue: true
default-resources:
  # slurm_account: def-yourpi
  # slurm_partition: debug
  runtime: 60
  mem_mb: 2000
  cpus_per_task: 1
# software-deployment-method: apptainer
# apptainer-args: "--bind /project,/scratch --nv"
