"""The inference area's error (kept here until it joins :mod:`slamperf.errors`)."""

from slamperf.errors import SlamperfError


class InferenceError(SlamperfError):
    """A model, exported file or input pair cannot be used for prediction or export."""
