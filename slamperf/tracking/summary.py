"""The study's closing summary: where the MLflow store is, how to open its UI, the figures.

Written by the workflow's last rule (``slamperf mlflow summary``, workflow/rules/mlflow.smk)
so that a finished ``make demo`` or cluster run ends by saying where to look.
"""

from __future__ import annotations

from pathlib import Path

from slamperf.atomic import write_text

#: Files of the figures folder the summary lists.
FIGURE_SUFFIXES = frozenset({".png", ".pdf", ".md"})


def write_summary(study: str, uri: str, figures: Path, out: Path) -> str:
    """Write the summary text to ``out`` (atomically) and return it."""
    files = sorted(p for p in figures.rglob("*") if p.suffix in FIGURE_SUFFIXES)
    lines = [
        f"study {study}: done",
        f"MLflow store: {uri}",
        f"open the UI:  mlflow ui --backend-store-uri {uri} --host 127.0.0.1 --port 5000",
        "              then browse http://127.0.0.1:5000 (from a cluster: ssh -L 5000:127.0.0.1:5000)",
        f"figures ({len(files)} files in {figures}):",
        *(f"  {p}" for p in files),
    ]
    text = "\n".join(lines) + "\n"
    write_text(out, text)
    return text
