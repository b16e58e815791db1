"""``slamperf predict``: run the predictor over a sequence frame by frame, as a robot would.

Frames are read in order from ``image_0``/``image_1`` of a KITTI-layout sequence folder and
each pair goes through :meth:`Predictor.predict` alone (batch 1, no look-ahead). The output
table has one row per frame: ``frame, timestamp, p_t_0..p_t_{K-1}, p_r_0..p_r_{K-1},
expected_t, expected_r, class_t, class_r, ood, ood_flag, latency_ms`` (``ood``: the
out-of-distribution score, ``ood_flag``: above the model's threshold,
:class:`~slamperf.predict.predictor.Prediction`) where ``latency_ms`` is the wall
time of ``predict`` (two uint8 arrays to probabilities) and ``decode_ms`` the PNG reading
before it, which a robot with frames in memory does not pay.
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


def predict_sequence(predictor: Predictor, sequence_dir: Path, out: Path) -> pd.DataFrame:
    """Predict every frame of ``sequence_dir``; write ``out`` (.csv or .parquet) atomically."""
    if out.suffix not in (".csv", ".parquet"):
        raise InferenceError(f"{out}: output must end in .csv or .parquet")
    seq = kitti.open_sequence(Path(sequence_dir))
    lefts, rights = seq.image_0, seq.image_1
    if not lefts or len(lefts) != len(rights):
        raise InferenceError(
            f"{sequence_dir}: {len(lefts)} image_0 and {len(rights)} image_1 frames; "
            "need the same, non-zero number of left and right images"
        )
    K = predictor.info.K
    probs = np.empty((len(lefts), 2, K), np.float32)
    ood = np.empty(len(lefts), np.float32)
    flag = np.zeros(len(lefts), bool)
    latency = np.empty(len(lefts))
    decode = np.empty(len(lefts))
    for i, (lp, rp) in enumerate(
        tqdm(list(zip(lefts, rights, strict=True)), desc="predict", unit="frame", disable=None)
    ):
        t0 = time.perf_counter()
        left, right = kitti.load_image(lp), kitti.load_image(rp)
        t1 = time.perf_counter()
        scored = predictor.score(left, right)
        latency[i] = (time.perf_counter() - t1) * 1e3
        decode[i] = (t1 - t0) * 1e3
        probs[i], ood[i], flag[i] = scored.probabilities, scored.ood, scored.out_of_distribution
    table = pd.DataFrame({"frame": np.arange(len(lefts)), "timestamp": seq.times})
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
