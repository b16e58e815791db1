# One grid point trained per snakemake job (grid.executor: jobs), tracked in the study's
# MLflow experiment; with grid.executor: array the array tasks of grid.smk run the same
# command instead.
if EXECUTOR != "array":

    rule train:
        input:
            unpack(point_inputs),
            manifest=MANIFEST,
            experiment=OUT.experiment_id,
            parent=OUT.parent_run_id,
        output:
            f"{OUT.train}/{{id}}/result.json",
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
            "slamperf train --manifest {input.manifest} --index {params.index}"
            " --tracking-uri {params.uri} --experiment-id $(cat {input.experiment})"
            " --parent-run-id $(cat {input.parent}) > {log} 2>&1"
