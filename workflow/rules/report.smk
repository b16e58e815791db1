# The closing summary: where the MLflow store is, how to open its UI, the figure files.
rule summary:
    localrule: True
    input:
        FIGURES,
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
        "slamperf grid summary --study {params.study} --uri {params.uri} --figures {input}"
        " --out {output} 2> {log}"
