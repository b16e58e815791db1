"""Every shipped config file validates against the section schemas."""

from __future__ import annotations

from pathlib import Path

import pytest

from slamperf.config import load_study
from slamperf.errors import ConfigError

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


@pytest.mark.parametrize(
    "path", sorted((CONFIGS / "evidence").glob("*.yaml")), ids=lambda p: p.name
)
def test_evidence_configs_validate(path: Path) -> None:
    config = load_study(path)
    assert set(config) <= {"train", "labels"}


def test_a_typo_in_an_evidence_config_is_named(tmp_path: Path) -> None:
    bad = tmp_path / "train.yaml"
    bad.write_text((CONFIGS / "evidence" / "train.yaml").read_text().replace("epochs", "epoch"))
    with pytest.raises(ConfigError, match=r"train\.yaml: train.*epoch"):
        load_study(bad)
