# The MLflow store: the study's experiment (grid.executor: jobs; an array job's `grid submit`
# creates it itself), and the closing summary: where the store is, the links into its UI, the
# compact results table, the figures.
if EXECUTOR != "array":

    rule mlflow_init:
        localrule: True
        output:
            OUT.experiment_id,
        log:
            f"{LOGS}/mlflow/init.log",
        benchmark:
            f"{BENCH}/mlflow/init.tsv"
        params:
            study=STUDY,
            uri=MLFLOW_URI,
        shell:
            "slamperf mlflow init --tracking-uri {params.uri} --experiment {params.study}"
            " > {output} 2> {log}"


rule summary:
    localrule: True
    input:
        figures=FIGURES,
        done=GRID_DONE,
    output:
        SUMMARY,
    log:
        f"{LOGS}/summary.log",
    benchmark:
        f"{BENCH}/summary.tsv"
    params:
        study=STUDY,
        uri=MLFLOW_URI,
    shell:
        "slamperf mlflow summary --study {params.study} --tracking-uri {params.uri}"
        " --figures {input.figures} --grid-done {input.done} --out {output} 2> {log}"
