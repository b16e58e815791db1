# Sequences: the synthetic demo world, or a KITTI root checked at parse time (common.smk).
if "synth" in CFG["data"]:

    rule synth:
        input:
            CONFIGFILE,
        output:
            times=expand(f"{ROOT}/sequences/{{seq}}/times.txt", seq=SEQS),
            poses=expand(f"{ROOT}/poses/{{seq}}.txt", seq=SEQS),
        log:
            f"{LOGS}/synth.log",
        benchmark:
            f"{BENCH}/synth.tsv"
        params:
            flags=wf.synth_args(CFG),
            root=lambda wildcards, output: os.path.dirname(os.path.dirname(output.poses[0])),
        threads: res("data", "cpus_per_task")
        resources:
            mem_mb=res("data", "mem_mb"),
            runtime=res("data", "runtime"),
            cpus_per_task=res("data", "cpus_per_task"),
        shell:
            "slamperf synth --out {params.root} {params.flags} --no-progress > {log} 2>&1"
