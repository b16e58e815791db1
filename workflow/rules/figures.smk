# The paper's figures and results table, rebuilt from MLflow alone (the evidence table also
# reads the label noise of the backends no point trains on).
rule figures:
    input:
        GRID_DONE,
        # the evaluations log into the same runs; the results table is built after them
        expand(f"{EVAL}/{{id}}/evaluation.json", id=[p.id for p in PLAN.points]),
        # figures.kind evidence: the label noise of the backends no point trains on
        list(wargs.evidence_noise(CFG, PLAN.points).values()),
    output:
        report(
            directory(FIGURES),
            patterns=["{name}.png", "{name}.html"],
            caption="../report/figures.rst",
            category="Figures",
        ),
    log:
        f"{LOGS}/figures.log",
    benchmark:
        f"{BENCH}/figures.tsv"
    params:
        study=STUDY,
        uri=MLFLOW_URI,
        flags=wargs.figures_args(CFG, PLAN.points),
    threads: res("figures", "cpus_per_task")
    resources:
        mem_mb=res("figures", "mem_mb"),
        runtime=res("figures", "runtime"),
        cpus_per_task=res("figures", "cpus_per_task"),
    shell:
        "slamperf figures --experiment {params.study} --tracking-uri {params.uri} --out {output}"
        " {params.flags} > {log} 2>&1"
