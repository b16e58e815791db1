# One SLAM run per backend x sequence x repeat (in the backend's container when slam.runtime,
# one runtime or one per backend, says so); SLAM_RUN (common.smk) is the run directory's pattern.
if BUILD_VOCAB:

    rule vocabulary:
        input:
            data_files(*(f"sequences/{s}/times.txt" for s in SEQS)),
        output:
            f"{OUT.slam}/vocabulary.txt",
        log:
            f"{LOGS}/slam/vocabulary.log",
        benchmark:
            f"{BENCH}/slam/vocabulary.tsv"
        params:
            images=" ".join(f"{seq_dir(s)}/image_0" for s in SEQS),
            seed=CFG["study"]["seed"],
        threads: res("slam", "cpus_per_task")
        resources:
            mem_mb=res("slam", "mem_mb"),
            runtime=res("slam", "runtime"),
            cpus_per_task=res("slam", "cpus_per_task"),
        shell:
            "slamperf slam vocabulary --images {params.images} --out {output}"
            " --seed {params.seed} > {log} 2>&1"


# The container images every SLAM job waits on, checked once per runtime (slam.runtime may
# map backends to runtimes): images.json for the primary backend's runtime, as before a
# study could have two; images-<runtime>.json for each other (wf.Plan.image_checks).
IMAGE_CHECKS = PLAN.image_checks


rule slam_images:
    localrule: True
    output:
        OUT.slam_images(),
    log:
        f"{LOGS}/slam/images.log",
    benchmark:
        f"{BENCH}/slam/images.tsv"
    params:
        runtime=IMAGE_CHECKS[OUT.slam_images()][0],
        images=wargs.images_args(CFG, IMAGE_CHECKS[OUT.slam_images()][1]),
    shell:
        "slamperf slam images --runtime {params.runtime} {params.images} --out {output} > {log} 2>&1"


rule slam_images_runtime:
    localrule: True
    output:
        OUT.slam_images("{engine}"),
    log:
        f"{LOGS}/slam/images-{{engine}}.log",
    benchmark:
        f"{BENCH}/slam/images-{{engine}}.tsv"
    wildcard_constraints:
        engine="native|docker|podman|apptainer",
    params:
        images=lambda wildcards: wargs.images_args(
            CFG, IMAGE_CHECKS[OUT.slam_images(wildcards.engine)][1]
        ),
    shell:
        "slamperf slam images --runtime {wildcards.engine} {params.images} --out {output}"
        " > {log} 2>&1"


rule slam:
    input:
        unpack(slam_inputs),
    output:
        directory(SLAM_RUN),
    log:
        f"{LOGS}/slam/{{backend}}/{{seq}}{SLAM_REPEAT}.log",
    benchmark:
        f"{BENCH}/slam/{{backend}}/{{seq}}{SLAM_REPEAT}.tsv"
    params:
        sequence=lambda wildcards: seq_dir(wildcards.seq),
        flags=slam_flags,
    threads: res("slam", "cpus_per_task")
    resources:
        mem_mb=res("slam", "mem_mb"),
        runtime=res("slam", "runtime"),
        cpus_per_task=res("slam", "cpus_per_task"),
    shell:
        "slamperf slam run --backend {wildcards.backend} --sequence {params.sequence}"
        " --out {output} {params.flags} > {log} 2>&1"
