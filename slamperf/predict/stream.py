"""``slamperf predict``: run the predictor over a sequence frame by frame, as a robot would.

Frames are read in order from the sequence folder's sensors the model reads
(``image_0``/``image_1`` for a stereo model, ``velodyne`` for a lidar model, all three for
``stereo+lidar``; :func:`frame_inputs`) and each frame goes through :meth:`Predictor.score`
alone (batch 1, no look-ahead). The output table has one row per frame: ``frame,
timestamp, p_t_0..p_t_{K-1}, p_r_0..p_r_{K-1}, expected_t, expected_r, class_t, class_r,
ood, ood_flag, latency_ms, decode_ms`` (``ood``: the out-of-distribution score,
``ood_flag``: above the model's threshold, :class:`~slamperf.predict.predictor.Prediction`)
where ``latency_ms`` is the wall time of ``score`` (uint8 images resized and/or a scan's
points projected, to probabilities) and ``decode_ms`` the PNG and ``.bin`` reading before
it, which a robot with frames in memory does not pay.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pandas as pd
from tqdm import tqdm

from slamperf import kitti
from slamperf.atomic import atomic_path
from slamperf.errors import InferenceError
from slamperf.predict.predictor import Predictor, expected_class
from slamperf.train.config import InputKind


def check_sensors(seq: kitti.KittiSequence, kind: InputKind) -> int:
    """The number of frames of ``seq`` a ``kind`` model can read; refuses a sequence without
    the sensors it reads (or with unequal left and right image counts)."""
    if kind.stereo and (not seq.image_0 or len(seq.image_0) != len(seq.image_1)):
        raise InferenceError(
            f"{seq.path}: {len(seq.image_0)} image_0 and {len(seq.image_1)} image_1 frames; "
            f"a {kind} model needs the same, non-zero number of left and right images"
        )
    if kind.lidar and not seq.velodyne:
        raise InferenceError(
            f"{seq.path}: no velodyne scans; a {kind} model reads the sequence's "
            "velodyne/NNNNNN.bin"
        )
    return len(seq.image_0) if kind.stereo else len(seq.velodyne)


def frame_inputs(seq: kitti.KittiSequence, i: int, kind: InputKind) -> dict[str, np.ndarray]:
    """Frame ``i``'s sensor data as :meth:`Predictor.score` takes it (``left``, ``right``
    (H, W) uint8; ``scan`` (N, 4) float32), read with the one reader of each format."""
    out = {}
    if kind.stereo:
        out["left"], out["right"] = (
            kitti.load_image(seq.image_0[i]),
            kitti.load_image(seq.image_1[i]),
        )
    if kind.lidar:
        out["scan"] = kitti.load_velodyne(seq.velodyne[i])
    return out


def predict_sequence(predictor: Predictor, sequence_dir: Path, out: Path) -> pd.DataFrame:
    """Predict every frame of ``sequence_dir``; write ``out`` (.csv or .parquet) atomically."""
    if out.suffix not in (".csv", ".parquet"):
        raise InferenceError(f"{out}: output must end in .csv or .parquet")
    seq = kitti.open_sequence(Path(sequence_dir))
    kind = predictor.info.kind
    n = check_sensors(seq, kind)
    K = predictor.info.K
    probs = np.empty((n, 2, K), np.float32)
    ood = np.empty(n, np.float32)
    flag = np.zeros(n, bool)
    latency = np.empty(n)
    decode = np.empty(n)
    for i in tqdm(range(n), desc="predict", unit="frame", disable=None):
        t0 = time.perf_counter()
        inputs = frame_inputs(seq, i, kind)
        t1 = time.perf_counter()
        scored = predictor.score(**inputs)
        latency[i] = (time.perf_counter() - t1) * 1e3
        decode[i] = (t1 - t0) * 1e3
        probs[i], ood[i], flag[i] = scored.probabilities, scored.ood, scored.out_of_distribution
    table = pd.DataFrame({"frame": np.arange(n), "timestamp": seq.times})
    for h, head in enumerate(("t", "r")):
        for k in range(K):
            table[f"p_{head}_{k}"] = probs[:, h, k]
    expected = expected_class(probs)
    table["expected_t"], table["expected_r"] = expected[:, 0], expected[:, 1]
    table["class_t"], table["class_r"] = probs[:, 0].argmax(1), probs[:, 1].argmax(1)
    table["ood"], table["ood_flag"] = ood, flag
    table["latency_ms"], table["decode_ms"] = latency, decode
    with atomic_path(out) as tmp:
        if out.suffix == ".csv":
            table.to_csv(tmp, index=False, float_format="%.6g")
        else:
            table.to_parquet(tmp, index=False)
    return table
