# slamperf: the whole study as one DAG, from sequences to the paper's figures.
#   local:   snakemake --cores 2                       (configs/demo.yaml)
#   KITTI:   snakemake --configfile configs/kitti.yaml --config kitti_root=/path/to/dataset
#   SLURM:   snakemake --profile slurm [--configfile ...]
# Every rule calls the `slamperf` CLI (on PATH: the project's venv or container).
import os

from snakemake.utils import min_version

min_version("9.0")


# The demo is the default; a --configfile replaces it instead of being merged into it.
if not workflow.overwrite_configfiles:

    configfile: "configs/demo.yaml"


include: "workflow/rules/common.smk"


# Used only with --sdm apptainer (clusters): the project's image, built ahead of time
# (see slurm/config.yaml); locally every rule runs in the current environment.
container: os.environ.get("SLAMPERF_SIF", "slamperf.sif")


rule all:
    input:
        SUMMARY,
        # labels (and so SLAM runs) of every backend, not only those the grid trains on
        expand(f"{OUT.labels}/{{backend}}/table.parquet", backend=PLAN.backends),
        # with slam.repeats > 1, the label noise of every backend
        [OUT.label_noise(b) for b in PLAN.backends] if REPEATED else [],
        # monitor runs (monitor.enabled; off in the demo)
        expand(f"{OUT.monitor}/{{id}}/monitor.json", id=MONITORED),


include: "workflow/rules/synth.smk"
include: "workflow/rules/slam.smk"
include: "workflow/rules/label.smk"
include: "workflow/rules/cache.smk"
include: "workflow/rules/grid.smk"
include: "workflow/rules/train.smk"
include: "workflow/rules/evaluate.smk"
include: "workflow/rules/monitor.smk"
include: "workflow/rules/figures.smk"
include: "workflow/rules/mlflow.smk"
