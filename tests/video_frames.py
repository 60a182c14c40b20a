"""The frames the LeRobot video judges feed LeRobot's writers and check carf's ingest against
(tests/test_lerobot21_judge.py: v2.1 by LeRobot 0.3.3; tests/test_lerobot_video_judge.py: v3.0 by LeRobot 0.4.4)."""

from __future__ import annotations

import io

import numpy as np
from PIL import Image

from carf_data.core import schema as S

BOUND = 2.5  # mean absolute error a frame may have after AV1 and carf's JPEG (neighbouring frames are 6 apart)


def frame(e: int, i: int, h: int, w: int) -> np.ndarray:
    """A smooth frame whose level says its episode and index (AV1 keeps it within a few levels; neighbours are 6
    levels apart and episodes 40, so a frame taken from the wrong row or episode shows)."""
    ramp = np.linspace(-20, 20, w)[None, :, None]
    return np.clip(60 + 40 * e + 6 * i + ramp + np.zeros((h, w, 3)), 0, 255).astype(np.uint8)


def worst_error(frames, episode_ids: list[str], lengths: list[int], h: int, w: int) -> float:
    """Every ingested frame of every episode against the frame fed for its row: the largest mean absolute error
    (asserted below BOUND frame by frame)."""
    worst = 0.0
    for e, (eid, n) in enumerate(zip(episode_ids, lengths, strict=True)):
        f = frames.filter(frames[S.EPISODE_ID] == eid).sort(S.STEP)
        assert f.height == n, (eid, f.height, n)
        for i, blob in enumerate(f[S.IMAGE].to_list()):
            got = np.asarray(Image.open(io.BytesIO(blob)).convert("RGB"), np.float64)
            err = float(np.abs(got - frame(e, i, h, w)).mean())
            assert got.shape == (h, w, 3) and err < BOUND, (eid, i, err)
            worst = max(worst, err)
    return worst
