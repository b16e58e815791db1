"""One root error for everything slamperf refuses, and one subclass per area.

The CLI prints any :class:`SlamperfError` as one line and exits non-zero; anything
else is a bug and keeps its traceback. Messages name the file/line/field, the value
and what was expected.
"""


class SlamperfError(Exception):
    """Root of every error slamperf raises on purpose (bad input, failed stage)."""


class KittiFormatError(SlamperfError):
    """A file in the KITTI odometry layout is missing or malformed."""


class ConfigError(SlamperfError):
    """A configuration file or value fails validation."""


class SynthError(SlamperfError):
    """The synthetic world generator was given arguments it cannot honour."""


class SlamError(SlamperfError):
    """A SLAM backend or runtime failed, or its output breaks the contract."""


class LabelError(SlamperfError):
    """Labels, quantile classes or splits cannot be built from the given inputs."""


class DatasetError(SlamperfError):
    """A dataset table, its images or a preprocessing cache is unusable."""


class TrainingError(SlamperfError):
    """Training cannot start or resume (bad model, checkpoint, schedule)."""


class TrackingError(SlamperfError):
    """The MLflow store, a run or a figure's input runs are missing or inconsistent."""


class WorkflowError(SlamperfError):
    """A grid, manifest or SLURM submission is invalid or failed."""


class InferenceError(SlamperfError):
    """A model, exported file or input pair cannot be used for prediction or export."""


class OutputError(SlamperfError):
    """An output path would overwrite an input, or replace what slamperf did not make."""


class MonitorError(SlamperfError):
    """A monitor run cannot start (model and sequence do not fit) or its stream is unusable."""
