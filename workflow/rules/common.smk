# Parse-time facts of the study; the logic lives in slamperf.workflow (tested there).
import os

from slamperf.paths import MLFLOW_DB, StudyPaths
from slamperf.workflow import args as wargs
from slamperf.workflow import plan as wf


# The study config resolved once: every --configfile in order, then --config, merged as
# Snakemake merges them (`config`), read strictly and checked (errors name the file or
# --config that gave a bad value; kitti_root folded into data). Every stage reads the
# resolved file STUDY_CONFIG, never one of the layers.
CFG, STUDY_CONFIG = wf.resolve_config(
    workflow.overwrite_configfiles or workflow.configfiles, workflow.config_settings.config
)
PLAN = wf.plan_study(CFG, str(STUDY_CONFIG))
STUDY = PLAN.study
ROOT = PLAN.root
SEQS = PLAN.sequences
# Every output path below results/ comes from slamperf.paths (the planner uses the same).
OUT = StudyPaths(STUDY)
LOGS = OUT.logs
BENCH = OUT.benchmarks
MANIFEST = OUT.manifest
GRID_DONE = OUT.grid_done
FIGURES = OUT.figures
EVAL = OUT.eval
SUMMARY = OUT.summary
MLFLOW_URI = "sqlite:///" + os.path.abspath(MLFLOW_DB)
SCALE = CFG.get("resources", {}).get("attempt_scale", 1.5)


wildcard_constraints:
    seq=r"\d\d+",
    backend="|".join(PLAN.backends),
    split=r"split-[0-9a-f]+",
    size=r"\d+x\d+",
    id=r"[0-9a-f]+",
    rep=r"\d+",


def res(group, key):
    """Resources of a rule group; mem_mb and runtime grow with each retry attempt."""
    value = wf.rule_resources(CFG, group)[key]
    if key in wf.SCALED:
        return lambda wildcards, attempt: wf.scaled(value, SCALE, attempt)
    return value


def seq_dir(seq):
    return f"{ROOT}/sequences/{seq}"


SYNTH = "synth" in CFG["data"]


def data_files(*relative):
    """Inputs on the data: the synth root (one directory output) or the KITTI files."""
    return [ROOT] if SYNTH else [f"{ROOT}/{r}" for r in relative]


def data_root(files):
    """ROOT back from :func:`data_files` of ``poses/XX.txt`` (a path derived from inputs)."""
    return files[0] if SYNTH else os.path.dirname(os.path.dirname(files[0]))


# slam rules: orbslam2 and orbslam3 need a vocabulary; one is built from the sequences for
# those given none (slam.BACKEND.vocabulary; orbslam3 also takes $PYORBSLAM3_VOCAB).
VOCAB_BACKENDS = [
    b
    for b in ("orbslam2", "orbslam3")
    if b in PLAN.backends
    and not (CFG["slam"].get(b) or {}).get("vocabulary")
    and not (b == "orbslam3" and os.environ.get("PYORBSLAM3_VOCAB"))
]
BUILD_VOCAB = bool(VOCAB_BACKENDS)


def slam_inputs(wildcards):
    inputs = {
        "data": data_files(f"sequences/{wildcards.seq}/times.txt"),
        "images": PLAN.images_file(wildcards.backend),
    }
    if wildcards.backend in VOCAB_BACKENDS:
        inputs["vocabulary"] = f"{OUT.slam}/vocabulary.txt"
    return inputs


# slam.repeats > 1: one job per repeat, results/slam/<study>/<backend>/<seq>/r<k>/ (wildcard
# rep); 1: today's <backend>/<seq>/, so finished runs are found again.
REPEATED = PLAN.repeats > 1
SLAM_RUN = OUT.slam_run("{backend}", "{seq}", "{rep}" if REPEATED else None)
SLAM_REPEAT = ".r{rep}" if REPEATED else ""  # in the log and benchmark names


def slam_flags(wildcards, input):
    repeat = int(wildcards.rep) if REPEATED else None
    flags = wargs.slam_args(CFG, wildcards.backend, repeat)
    if "vocabulary" in input.keys():
        flags += f" --vocabulary {input.vocabulary}"
    return flags


# training grid: one array job (grid.executor: array) or one snakemake job per point (jobs)
GRID = CFG.get("grid", {})
EXECUTOR = GRID.get("executor", "array")




def point_inputs(wildcards):
    """A point's label table and, when the workflow set them, its preprocessing caches; with
    slam.repeats > 1 also its backend's label noise (logged to MLflow with the label set)."""
    config = PLAN.point(wildcards.id).config
    train = config["train"]
    inputs = {"table": train["table"]}
    inputs.update({key: train[key] for key in ("cache", "lidar_cache") if train.get(key)})
    if REPEATED:
        inputs["noise"] = OUT.label_noise(config["slam"]["backends"][0])
    return inputs


def evaluate_inputs(wildcards):
    """The finished run (its result.json, or the whole array job) plus table and cache."""
    done = (
        {"done": GRID_DONE}
        if EXECUTOR == "array"
        else {"result": f"{OUT.train}/{wildcards.id}/result.json"}
    )
    return {**done, **point_inputs(wildcards)}


# monitor rule: point id -> (backend, held-out sequence) of each run (monitor.enabled)
MONITORED = wargs.monitor_points(CFG, PLAN.points)


def monitor_inputs(wildcards):
    """The finished run, its table, the held-out sequence (with its ground truth), the
    vocabulary the workflow built for the backend."""
    backend, seq = MONITORED[wildcards.id]
    inputs = {
        **evaluate_inputs(wildcards),
        "data": data_files(f"sequences/{seq}/times.txt", f"poses/{seq}.txt"),
    }
    if backend in VOCAB_BACKENDS:
        inputs["vocabulary"] = f"{OUT.slam}/vocabulary.txt"
    return inputs


def monitor_flags(wildcards, input):
    backend, seq = MONITORED[wildcards.id]
    flags = f"--backend {backend} --sequence {seq_dir(seq)} {wargs.monitor_args(CFG, backend)}"
    if "vocabulary" in input.keys():
        flags += f" --vocabulary {input.vocabulary}"
    return flags
