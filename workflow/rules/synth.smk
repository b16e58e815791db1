# Sequences: the synthetic demo world, or a KITTI root checked at parse time (common.smk).
if "synth" in CFG["data"]:

    rule synth:
        input:
            # a trajectory to follow is an input: a changed file re-synthesises. The study
            # config's time is not: synth reads only its flags (params, which Snakemake's
            # params trigger compares), so changing train or labels keeps the world and every
            # SLAM run. ancient() keeps the input set of finished studies (no one-off rerun).
            ancient(STUDY_CONFIG),
            CFG["data"]["synth"].get("trajectory", []),
        output:
            # the whole root: synth writes it atomically and refuses folders it did not make
            directory(ROOT),
        log:
            f"{LOGS}/synth.log",
        benchmark:
            f"{BENCH}/synth.tsv"
        params:
            flags=wargs.synth_args(CFG),
        threads: res("data", "cpus_per_task")
        resources:
            mem_mb=res("data", "mem_mb"),
            runtime=res("data", "runtime"),
            cpus_per_task=res("data", "cpus_per_task"),
        shell:
            "slamperf synth --out {output} {params.flags} --no-progress > {log} 2>&1"
