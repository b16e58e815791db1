# Per-frame RPE labels per backend, then one re-split table per split the grid trains on.
rule label:
    input:
        runs=lambda wildcards: [run for _, run in PLAN.label_runs(wildcards.backend)],
        data=data_files(*(f"poses/{s}.txt" for s in SEQS)),
    output:
        table=f"{OUT.labels}/{{backend}}/table.parquet",
        plots=report(
            directory(f"{OUT.labels}/{{backend}}/plots"),
            patterns=["{name}.png"],
            caption="../report/labels.rst",
            category="Labels",
            subcategory="{backend}",
        ),
    log:
        f"{LOGS}/label/{{backend}}.log",
    benchmark:
        f"{BENCH}/label/{{backend}}.tsv"
    params:
        root=lambda wildcards, input: data_root(input.data),
        config=STUDY_CONFIG,
        runs=lambda wildcards: " ".join(
            f"--run {seq}={run}" for seq, run in PLAN.label_runs(wildcards.backend)
        ),
    threads: res("label", "cpus_per_task")
    resources:
        mem_mb=res("label", "mem_mb"),
        runtime=res("label", "runtime"),
        cpus_per_task=res("label", "cpus_per_task"),
    shell:
        "slamperf label build --root {params.root} {params.runs} --config {params.config}"
        " --out {output.table} --plots {output.plots} > {log} 2>&1"


rule split:
    input:
        table=f"{OUT.labels}/{{backend}}/table.parquet",
        config=lambda wildcards: PLAN.table_config(
            f"{OUT.labels}/{wildcards.backend}/{wildcards.split}/table.parquet"
        ),
    output:
        f"{OUT.labels}/{{backend}}/{{split}}/table.parquet",
    log:
        f"{LOGS}/split/{{backend}}/{{split}}.log",
    benchmark:
        f"{BENCH}/split/{{backend}}/{{split}}.tsv"
    threads: res("split", "cpus_per_task")
    resources:
        mem_mb=res("split", "mem_mb"),
        runtime=res("split", "runtime"),
        cpus_per_task=res("split", "cpus_per_task"),
    shell:
        "slamperf split {input.table} --config {input.config} --out {output} > {log} 2>&1"


# slam.repeats > 1: how much the labels of one backend change between its repeats.
if REPEATED:

    rule label_noise:
        input:
            runs=lambda wildcards: [
                run for seq in SEQS for run in PLAN.slam_runs(wildcards.backend, seq)
            ],
            data=data_files(*(f"poses/{s}.txt" for s in SEQS)),
        output:
            noise=OUT.label_noise("{backend}"),
            table=OUT.label_noise_table("{backend}"),
            plots=directory(OUT.label_noise_plots("{backend}")),
        log:
            f"{LOGS}/label/{{backend}}.noise.log",
        benchmark:
            f"{BENCH}/label/{{backend}}.noise.tsv"
        params:
            root=lambda wildcards, input: data_root(input.data),
            config=STUDY_CONFIG,
            runs=lambda wildcards: " ".join(
                f"--run {seq}={run}" for seq in SEQS for run in PLAN.slam_runs(wildcards.backend, seq)
            ),
        threads: res("label", "cpus_per_task")
        resources:
            mem_mb=res("label", "mem_mb"),
            runtime=res("label", "runtime"),
            cpus_per_task=res("label", "cpus_per_task"),
        shell:
            "slamperf label noise --root {params.root} {params.runs} --config {params.config}"
            " --out {output.noise} --plots {output.plots} > {log} 2>&1"
