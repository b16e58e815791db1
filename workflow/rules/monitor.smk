# `slamperf monitor`: each grid point's model beside its primary SLAM backend on the point's
# held-out sequence, in real time, scored and logged into the point's MLflow run (found by
# its id = slamperf.config_hash). Only with monitor.enabled: the demo leaves it off, since
# each run replays a whole sequence at its timestamps (docs/design.md). MONITORED: common.smk.


rule monitor:
    input:
        unpack(monitor_inputs),
    output:
        f"{OUT.monitor}/{{id}}/monitor.json",
    log:
        f"{LOGS}/monitor/{{id}}.log",
    benchmark:
        f"{BENCH}/monitor/{{id}}.tsv"
    params:
        run=lambda wildcards: f"{OUT.train}/{wildcards.id}",
        out=lambda wildcards, output: os.path.dirname(output[0]),
        flags=monitor_flags,
        study=STUDY,
        uri=MLFLOW_URI,
    # SLAM on its cores and the predictor on one thread: two cores
    threads: 2
    resources:
        mem_mb=res("evaluate", "mem_mb"),
        runtime=res("evaluate", "runtime"),
        cpus_per_task=2,
    shell:
        "slamperf monitor --model {params.run} --table {input.table} --out {params.out}"
        " {params.flags} --tracking-uri {params.uri} --experiment {params.study}"
        " --config-hash {wildcards.id} > {log} 2>&1"
