"""Where every stage's outputs go: fixed paths under ``results/``, one folder per stage.

The one place these paths are spelled: ``workflow/rules/common.smk`` builds the rules'
inputs and outputs from :class:`StudyPaths`, and the Python side (the workflow planner,
the MLflow store's default) reads the same values, so a rule's output and the path a
stage computes for it cannot drift apart. Paths are relative to the working directory
(the repository root, where Snakemake runs); every value is a ``str`` as the rules use them.
"""

from __future__ import annotations

from dataclasses import dataclass

RESULTS = "results"
#: The shared MLflow store and its artifacts (one per checkout, every study in it).
MLFLOW_DB = f"{RESULTS}/mlflow/mlflow.db"
MLFLOW_ARTIFACTS = f"{RESULTS}/mlflow/artifacts"


@dataclass(frozen=True)
class StudyPaths:
    """The output folders and files of one study (``study.name``), stage by stage."""

    study: str

    def _under(self, stage: str) -> str:
        return f"{RESULTS}/{stage}/{self.study}"

    @property
    def data(self) -> str:
        """Synthetic sequences (``slamperf synth``): a KITTI root."""
        return self._under("data")

    @property
    def slam(self) -> str:
        """SLAM runs: ``<backend>/<seq>/``, plus ``images*.json`` and ``vocabulary.txt``."""
        return self._under("slam")

    def slam_run(self, backend: str, seq: str, repeat: int | str | None = None) -> str:
        """One SLAM run directory: ``<backend>/<seq>`` or, with ``slam.repeats`` > 1, ``.../r<k>``.

        ``repeat`` None is the single-run layout every study had before repeats existed (kept,
        so finished runs are found again); the rules pass ``"{rep}"`` as a wildcard.
        """
        run = f"{self.slam}/{backend}/{seq}"
        return run if repeat is None else f"{run}/r{repeat}"

    def slam_images(self, runtime: str | None = None) -> str:
        """The image check of the SLAM jobs (``slamperf slam images``): ``images.json`` for the
        primary backend's runtime (every backend's, in a study with one runtime), and
        ``images-<runtime>.json`` for each other runtime of a study that maps backends to
        runtimes (so adding a backend with its own runtime leaves the finished runs, which
        wait on ``images.json``, as they are)."""
        return f"{self.slam}/images{'' if runtime is None else f'-{runtime}'}.json"

    @property
    def labels(self) -> str:
        """Label tables: ``<backend>/table.parquet`` (+ ``plots/``), ``<backend>/<split>/``."""
        return self._under("labels")

    def label_table(self, backend: str) -> str:
        """The full label table of one backend (re-split tables live below its folder)."""
        return f"{self.labels}/{backend}/table.parquet"

    def label_noise(self, backend: str) -> str:
        """Label noise across repeats (``slamperf label noise``), beside the label table: this
        JSON, ``noise.parquet`` (per frame) and ``noise_plots/``."""
        return f"{self.labels}/{backend}/noise.json"

    def label_noise_table(self, backend: str) -> str:
        return f"{self.labels}/{backend}/noise.parquet"

    def label_noise_plots(self, backend: str) -> str:
        return f"{self.labels}/{backend}/noise_plots"

    @property
    def cache(self) -> str:
        """Preprocessing caches: ``<backend>/<H>x<W>/``."""
        return self._under("cache")

    @property
    def grid(self) -> str:
        """The grid's manifest, one resolved config per point, the done marker."""
        return self._under("grid")

    @property
    def config(self) -> str:
        """The study config as the workflow resolved it, the one every stage reads."""
        return f"{RESULTS}/config/{self.study}.yaml"

    @property
    def manifest(self) -> str:
        return f"{self.grid}/manifest.csv"

    @property
    def grid_done(self) -> str:
        return f"{self.grid}/done.json"

    @property
    def train(self) -> str:
        """Training runs: ``<id>/`` (checkpoint, history, result.json)."""
        return self._under("train")

    @property
    def eval(self) -> str:
        """Evaluations: ``<id>/evaluation.json`` and plots."""
        return self._under("eval")

    @property
    def monitor(self) -> str:
        """Monitor runs: ``<id>/`` (stream.csv, slam/, score.json, timeline, monitor.json)."""
        return self._under("monitor")

    @property
    def figures(self) -> str:
        return self._under("figures")

    @property
    def summary(self) -> str:
        return f"{RESULTS}/summary/{self.study}.txt"

    @property
    def experiment_id(self) -> str:
        """The study's MLflow experiment id, written by ``slamperf mlflow init``."""
        return f"{RESULTS}/mlflow/{self.study}.experiment_id"

    @property
    def parent_run_id(self) -> str:
        """The grid launch's parent run id (``grid.executor: jobs``), by ``slamperf grid launch``."""
        return f"{RESULTS}/mlflow/{self.study}.parent_run_id"

    @property
    def logs(self) -> str:
        return self._under("logs")

    @property
    def benchmarks(self) -> str:
        return self._under("benchmarks")
