# The training grid: expanded to a manifest, then run as SLURM array job(s)
# (grid.executor: array, via `slamperf grid submit` on the submit host, each array task
# running `slamperf train --manifest`) or as one `train` job per point (grid.executor: jobs,
# train.smk; local runs, or the slurm plugin), collected here.
TABLES = sorted(PLAN.tables)
TRAIN = wf.rule_resources(CFG, "train")


rule grid_expand:
    localrule: True
    input:
        base=STUDY_CONFIG,
        grid=[GRID["file"]] if "file" in GRID else [],
    output:
        manifest=MANIFEST,
        configs=expand(f"{OUT.grid}/configs/{{id}}.yaml", id=[p.id for p in PLAN.points]),
    log:
        f"{LOGS}/grid/expand.log",
    benchmark:
        f"{BENCH}/grid/expand.tsv"
    params:
        sets=PLAN.set_flags(),
        runs=OUT.train,
        tables=OUT.labels,
    shell:
        "slamperf grid expand --base {input.base} {params.sets}"
        " --out {output.manifest}"
        " --runs {params.runs} --tables {params.tables} > {log} 2>&1"


if EXECUTOR != "array":

    # the launch's parent run, made once before the points (each point's run is its child)
    rule grid_launch:
        localrule: True
        input:
            manifest=MANIFEST,
            experiment=OUT.experiment_id,
        output:
            OUT.parent_run_id,
        log:
            f"{LOGS}/grid/launch.log",
        benchmark:
            f"{BENCH}/grid/launch.tsv"
        params:
            uri=MLFLOW_URI,
        shell:
            "slamperf grid launch {input.manifest} --tracking-uri {params.uri}"
            " --experiment-id $(cat {input.experiment}) > {output} 2> {log}"


if EXECUTOR == "array":

    rule train_grid:
        localrule: True
        input:
            manifest=MANIFEST,
            tables=TABLES,
            caches=list(PLAN.caches),
            # with slam.repeats > 1: each primary backend's label noise, logged with its labels
            noise=sorted(
                {OUT.label_noise(p.config["slam"]["backends"][0]) for p in PLAN.points}
                if REPEATED
                else []
            ),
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
            template=f"--template {GRID['template']}" if "template" in GRID else "",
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
            "slamperf grid submit {input.manifest} {params.template}"
            " --log-dir {params.logs}/grid --max-parallel {params.max_parallel}"
            " --job-name {params.study}-grid --poll-seconds {params.poll} {params.sbatch}"
            " --tracking-uri {params.uri} --experiment {params.study} --summary {output}"
            " > {log} 2>&1"

else:

    rule train_grid:
        localrule: True
        input:
            manifest=MANIFEST,
            results=expand(f"{OUT.train}/{{id}}/result.json", id=[p.id for p in PLAN.points]),
        output:
            GRID_DONE,
        log:
            f"{LOGS}/grid/submit.log",
        benchmark:
            f"{BENCH}/grid/submit.tsv"
        params:
            study=STUDY,
            uri=MLFLOW_URI,
        shell:
            # every point trained: closes the launch's parent run (found by the manifest)
            "slamperf grid submit {input.manifest} --summary {output}"
            " --tracking-uri {params.uri} --experiment {params.study} > {log} 2>&1"
