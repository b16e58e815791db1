"""DBoW2 vocabulary building and checking (slamperf.slam.vocabulary)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from slam_scene import write_sequence

from slamperf import kitti
from slamperf.errors import SlamError
from slamperf.slam.vocabulary import (
    build_vocabulary,
    check_vocabulary,
    hamming,
    orb_descriptors,
)


@pytest.fixture(scope="module")
def scene_images(tmp_path_factory: pytest.TempPathFactory) -> list[np.ndarray]:
    seq = write_sequence(tmp_path_factory.mktemp("voc"), 12, lidar=False)
    return [kitti.load_image(p) for p in kitti.list_frames(seq, "image_0")]


def test_hamming_matches_opencv() -> None:
    rng = np.random.default_rng(1)
    a = rng.integers(0, 256, (7, 32), dtype=np.uint8)
    b = rng.integers(0, 256, (5, 32), dtype=np.uint8)
    expected = [[cv2.norm(x, y, cv2.NORM_HAMMING) for y in b] for x in a]
    np.testing.assert_array_equal(hamming(a, b), expected)


def test_build_writes_dbow2_text_with_idf_weights(scene_images, tmp_path: Path) -> None:
    desc = orb_descriptors(scene_images, 500)
    info = build_vocabulary(desc, tmp_path / "voc.txt", k=5, levels=3)
    lines = (tmp_path / "voc.txt").read_text().split("\n")
    assert lines[0] == "5 3 0 0"
    rows = np.array([list(map(float, line.split())) for line in lines[1:]])
    assert rows.shape == (info.nodes, 35)
    assert info.nodes == 5 + 25 + 125 and info.words == 125  # a full tree from ~6000 descriptors
    leaf = rows[:, 1] == 1
    assert np.all(rows[~leaf, 34] == 0)
    # idf = log(N / n_i) with N = 12 images: every weight lies in [0, log 12].
    assert np.all((rows[leaf, 34] >= 0) & (rows[leaf, 34] <= np.log(12) + 1e-6))
    assert rows[leaf, 34].max() > 0  # some words are specific to few images
    # parents come before children, and children of node p number at most k
    ids = np.arange(1, len(rows) + 1)
    assert np.all(rows[:, 0] < ids)
    assert np.bincount(rows[:, 0].astype(int)).max() <= 5


def test_leaf_centre_is_bitwise_majority(tmp_path: Path) -> None:
    # two images with three well-separated descriptor families, k=3, L=1: each leaf is the
    # majority of its family, and a word seen in one image of two has idf log 2.
    rng = np.random.default_rng(0)
    centres = rng.integers(0, 256, (3, 32), dtype=np.uint8)
    noise = lambda c: c ^ (rng.random((20, 32)) < 0.02).astype(np.uint8)  # noqa: E731
    img_a = np.concatenate([noise(centres[0]), noise(centres[1])])
    img_b = noise(centres[2])
    info = build_vocabulary([img_a, img_b], tmp_path / "v.txt", k=3, levels=1)
    assert info.words == 3
    rows = [list(map(float, r.split())) for r in (tmp_path / "v.txt").read_text().split("\n")[1:]]
    got = {tuple(int(x) for x in r[2:34]): r[34] for r in rows}
    for c in centres:
        assert tuple(c) in got
        assert got[tuple(c)] == pytest.approx(np.log(2), abs=1e-6)


def test_no_descriptors_is_an_error(tmp_path: Path) -> None:
    blank = [np.zeros((100, 100), np.uint8)] * 3
    with pytest.raises(SlamError, match="no ORB descriptors"):
        build_vocabulary(orb_descriptors(blank), tmp_path / "v.txt")
    assert not (tmp_path / "v.txt").exists()


GOOD_ROW = "0 1 " + " ".join(["7"] * 32) + " 0.5"


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("", r":1: header ''"),
        ("10 6\n" + GOOD_ROW, r":1: header '10 6'"),
        ("30 6 0 0\n" + GOOD_ROW, r"2<=k<=20"),
        ("10 3 0 0", r"no nodes after the header"),
        ("10 3 0 0\n0 1 1 2 3", r":2: malformed vocabulary row; expected 35 fields"),
        ("10 3 0 0\n" + GOOD_ROW + " 9", r":2: malformed.*35 fields"),
        ("10 3 0 0\n" + GOOD_ROW + "\n\n" + GOOD_ROW, r":3: malformed.*35 fields"),
        ("10 3 0 0\n" + GOOD_ROW.replace("0 1 7", "0 1 300"), r":2: .*0\.\.255"),
        ("10 3 0 0\n" + GOOD_ROW.replace("0 1", "5 1", 1), r":2: .*parent id"),
        ("10 3 0 0\n" + GOOD_ROW.replace("0 1", "0 2", 1), r":2: .*is_leaf"),
        ("10 3 0 0\n" + GOOD_ROW + "\n" + GOOD_ROW.replace("0 1", "1 1", 1), r":3: .*leaf"),
        ("10 3 0 0\n" + GOOD_ROW.replace("0 1", "0 0", 1), r"no leaf nodes"),
        ("10 3 0 0\n" + GOOD_ROW.replace("0.5", "abc"), r"not a DBoW2 text vocabulary"),
    ],
)
def test_malformed_vocabulary_is_refused(tmp_path: Path, text: str, match: str) -> None:
    path = tmp_path / "voc.txt"
    path.write_text(text)
    with pytest.raises(SlamError, match=match):
        check_vocabulary(path)


def test_binary_and_missing_vocabulary_are_refused(tmp_path: Path) -> None:
    with pytest.raises(SlamError, match="not found"):
        check_vocabulary(tmp_path / "nope.txt")
    (tmp_path / "ORBvoc.bin").write_bytes(b"\x00\x01")
    with pytest.raises(SlamError, match="binary vocabularies"):
        check_vocabulary(tmp_path / "ORBvoc.bin")
