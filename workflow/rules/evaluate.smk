# Each grid point's final model on its held-out split (test, else val), with the baselines,
# logged into the training's MLflow run (found by the point's id = slamperf.config_hash).
rule evaluate:
    input:
        unpack(evaluate_inputs),
    output:
        json=f"{EVAL}/{{id}}/evaluation.json",
        png=report(
            f"{EVAL}/{{id}}/confusion.png",
            caption="../report/evaluation.rst",
            category="Evaluation",
            subcategory="{id}",
        ),
        pdf=f"{EVAL}/{{id}}/confusion.pdf",
    log:
        f"{LOGS}/evaluate/{{id}}.log",
    benchmark:
        f"{BENCH}/evaluate/{{id}}.tsv"
    params:
        run=lambda wildcards: f"{OUT.train}/{wildcards.id}",
        out=lambda wildcards, output: os.path.dirname(output.json),
        study=STUDY,
        uri=MLFLOW_URI,
    threads: res("evaluate", "cpus_per_task")
    resources:
        mem_mb=res("evaluate", "mem_mb"),
        runtime=res("evaluate", "runtime"),
        cpus_per_task=res("evaluate", "cpus_per_task"),
    shell:
        "slamperf evaluate {params.run} --table {input.table} --out {params.out}"
        " --tracking-uri {params.uri} --experiment {params.study} --config-hash {wildcards.id}"
        " > {log} 2>&1"
