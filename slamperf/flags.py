"""Command-line flags shared by several stages: one spelling each.

The MLflow store is ``--tracking-uri`` and the experiment ``--experiment`` everywhere. The
spellings used before (``--uri``, ``--backend-store-uri``) are refused for one release with a
one-line hint naming the new one (exit 2), so a script written for them fails loudly
instead of having its value ignored; :func:`retire` is removed with them in 0.2.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from typing import Any

TRACKING_URI = "--tracking-uri"
#: The store of a grid's tasks, exported to each by ``grid submit``: ``train --manifest``
#: logs there when ``--tracking-uri`` is not given.
ENV_TRACKING_URI = "SLAMPERF_MLFLOW_TRACKING_URI"
EXPERIMENT = "--experiment"
#: old spelling -> the one to use; refused until 0.2
RETIRED = {"--uri": TRACKING_URI, "--backend-store-uri": TRACKING_URI}


class _Retired(argparse.Action):
    """Exit 2 with one line naming the new spelling when an old one is given."""

    def __init__(self, option_strings: Sequence[str], dest: str, **kwargs: Any) -> None:
        super().__init__(option_strings, dest, nargs="?", help=argparse.SUPPRESS, **kwargs)

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: Any,
        option_string: str | None = None,
    ) -> None:
        new = RETIRED[str(option_string)]
        parser.exit(2, f"{parser.prog}: error: {option_string} is now {new}; use {new}\n")


def add_training_run(parser: argparse.ArgumentParser, help_text: str) -> None:
    """The flags that find a model's training run in MLflow (``evaluate``, ``monitor``):
    ``--tracking-uri`` with ``--experiment``, and ``--config-hash`` or ``--run-id``."""
    add_tracking_uri(parser, help_text)
    parser.add_argument(EXPERIMENT, help="MLflow experiment name of the study")
    parser.add_argument("--config-hash", help="find the run by tag slamperf.config_hash (grid id)")
    parser.add_argument("--run-id", help="the MLflow run id (skips the search)")


def check_training_run(args: argparse.Namespace, command: str) -> bool:
    """Whether :func:`add_training_run`'s flags ask for a run; refuses half of them."""
    from slamperf.errors import ConfigError

    if (args.tracking_uri is None) != (args.experiment is None):
        raise ConfigError(f"{command}: {TRACKING_URI} and {EXPERIMENT} go together")
    return args.tracking_uri is not None


def add_tracking_uri(parser: argparse.ArgumentParser, help_text: str, **kwargs: Any) -> None:
    """``--tracking-uri`` (``dest="tracking_uri"``), with the retired spellings refused."""
    parser.add_argument(TRACKING_URI, help=help_text, **kwargs)
    for old in RETIRED:
        parser.add_argument(old, action=_Retired, dest=f"retired_{old.strip('-')}")
