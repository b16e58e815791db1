# The training grid: expanded to a manifest, then run as ONE SLURM array job
# (grid.executor: array, via `slamperf grid submit` on the submit host) or as one
# snakemake job per point (grid.executor: jobs; local runs, or the slurm plugin).
TABLES = sorted(PLAN.tables)
TRAIN = wf.rule_resources(CFG, "train")


rule grid_expand:
    localrule: True
    input:
        base=CONFIGFILE,
        grid=[GRID["file"]] if "file" in GRID else [],
    output:
        manifest=MANIFEST,
        configs=expand(f"results/grid/{STUDY}/configs/{{id}}.yaml", id=[p.id for p in PLAN.points]),
    log:
        f"{LOGS}/grid/expand.log",
    benchmark:
        f"{BENCH}/grid/expand.tsv"
    params:
        set_root=SET_ROOT,
        sets=PLAN.set_flags(),
        study=STUDY,
    shell:
        "slamperf grid expand --base {input.base} {params.set_root} {params.sets}"
        " --out {output.manifest}"
        " --runs results/train/{params.study} --tables results/labels/{params.study} > {log} 2>&1"


if EXECUTOR == "array":

    rule train_grid:
        localrule: True
        input:
            manifest=MANIFEST,
            tables=TABLES,
            caches=list(PLAN.caches),
        output:
            GRID_DONE,
        log:
            f"{LOGS}/grid/submit.log",
        benchmark:
            f"{BENCH}/grid/submit.tsv"
        params:
            study=STUDY,
            uri=MLFLOW_URI,
            logs=LOGS,
            max_parallel=GRID.get("max_parallel", 4),
            template=GRID.get("template", "slurm/array.sbatch"),
            poll=GRID.get("poll_seconds", 10),
            sbatch=" ".join(
                [
                    f"--time={TRAIN['runtime']}",
                    f"--mem={TRAIN['mem_mb']}M",
                    f"--cpus-per-task={TRAIN['cpus_per_task']}",
                    f"--gpus-per-node={TRAIN['gpus']}" if TRAIN["gpus"] else "",
                ]
            ),
        shell:
            "slamperf grid submit {input.manifest} --template {params.template}"
            " --log-dir {params.logs}/grid --max-parallel {params.max_parallel}"
            " --job-name {params.study}-grid --poll-seconds {params.poll} {params.sbatch}"
            " --tracking-uri {params.uri} --experiment {params.study} --summary {output}"
            " > {log} 2>&1"

else:

    rule mlflow_init:
        localrule: True
        output:
            f"results/mlflow/{STUDY}.experiment_id",
        log:
            f"{LOGS}/mlflow/init.log",
        benchmark:
            f"{BENCH}/mlflow/init.tsv"
        params:
            study=STUDY,
            uri=MLFLOW_URI,
        shell:
            "slamperf mlflow init --uri {params.uri} --experiment {params.study}"
            " > {output} 2> {log}"

    rule train:
        input:
            unpack(point_inputs),
            manifest=MANIFEST,
            experiment=f"results/mlflow/{STUDY}.experiment_id",
        output:
            f"results/train/{STUDY}/{{id}}/result.json",
        log:
            f"{LOGS}/train/{{id}}.log",
        benchmark:
            f"{BENCH}/train/{{id}}.tsv"
        params:
            uri=MLFLOW_URI,
            index=lambda wildcards: PLAN.point(wildcards.id).index,
        threads: res("train", "cpus_per_task")
        resources:
            mem_mb=res("train", "mem_mb"),
            runtime=res("train", "runtime"),
            cpus_per_task=res("train", "cpus_per_task"),
            gpus=res("train", "gpus"),
        shell:
            "slamperf grid task {input.manifest} --index {params.index}"
            " --tracking-uri {params.uri} --experiment-id $(cat {input.experiment}) > {log} 2>&1"

    rule train_grid:
        localrule: True
        input:
            manifest=MANIFEST,
            results=expand(f"results/train/{STUDY}/{{id}}/result.json", id=[p.id for p in PLAN.points]),
        output:
            GRID_DONE,
        log:
            f"{LOGS}/grid/submit.log",
        benchmark:
            f"{BENCH}/grid/submit.tsv"
        shell:
            "slamperf grid submit {input.manifest} --summary {output} > {log} 2>&1"
