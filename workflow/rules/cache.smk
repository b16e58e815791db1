# Each label table the grid trains on, decoded and resized once per model input size.
rule cache:
    input:
        lambda wildcards: PLAN.caches[f"{OUT.cache}/{wildcards.backend}/{wildcards.size}"][0],
    output:
        directory(f"{OUT.cache}/{{backend}}/{{size}}"),
    log:
        f"{LOGS}/cache/{{backend}}/{{size}}.log",
    benchmark:
        f"{BENCH}/cache/{{backend}}/{{size}}.tsv"
    threads: res("cache", "cpus_per_task")
    resources:
        mem_mb=res("cache", "mem_mb"),
        runtime=res("cache", "runtime"),
        cpus_per_task=res("cache", "cpus_per_task"),
    shell:
        "slamperf cache build --table {input} --out {output} --size {wildcards.size}"
        " --workers {threads} > {log} 2>&1"


# The same for the lidar points' range images (train.lidar_cache), one per table x size.
rule cache_lidar:
    input:
        lambda wildcards: PLAN.caches[f"{OUT.cache}/{wildcards.backend}/lidar-{wildcards.size}"][0],
    output:
        directory(f"{OUT.cache}/{{backend}}/lidar-{{size}}"),
    log:
        f"{LOGS}/cache/{{backend}}/lidar-{{size}}.log",
    benchmark:
        f"{BENCH}/cache/{{backend}}/lidar-{{size}}.tsv"
    threads: res("cache", "cpus_per_task")
    resources:
        mem_mb=res("cache", "mem_mb"),
        runtime=res("cache", "runtime"),
        cpus_per_task=res("cache", "cpus_per_task"),
    shell:
        "slamperf cache build --input lidar --table {input} --out {output} --size {wildcards.size}"
        " --workers {threads} > {log} 2>&1"
