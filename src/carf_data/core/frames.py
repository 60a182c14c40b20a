"""Camera frames as arrays: decode the stored JPEG/PNG frames once into small arrays, and say which
frame each step sees (the one rule, for the scorer's ``--camera`` and the policy's ``carf train --camera``).

carf keeps frames encoded (``frames/<camera>``, usually at a lower rate than the control steps); an
image encoder wants a few thousand small RGB arrays. A frame is
decoded with PIL's JPEG draft mode (the decoder scales by 1/2, 1/4 or 1/8 on the way, far cheaper than
decoding at full size) and then resized to ``size`` x ``size``.

A step sees the latest frame at or before it; steps before an episode's first frame see that first
frame (a camera that starts a little late should not blind the first steps). An episode without any
frame is an error naming it.
"""

from __future__ import annotations

import io

import numpy as np
import polars as pl

from carf_data.core import schema as S
from carf_data.core.errors import CarfError


def decode(images: list[bytes], size: int) -> np.ndarray:
    """(N, 3, size, size) uint8 from encoded images (any format PIL reads)."""
    from PIL import Image

    out = np.empty((len(images), 3, size, size), np.uint8)
    for i, data in enumerate(images):  # one decode per frame: PIL has no batch decoder
        with Image.open(io.BytesIO(data)) as im:
            im.draft("RGB", (size, size))
            arr = np.asarray(im.convert("RGB").resize((size, size), Image.BILINEAR))
        out[i] = arr.transpose(2, 0, 1)
    return out


def step_frames(steps: pl.DataFrame, frames: pl.DataFrame, path: str | None = None) -> np.ndarray:
    """Per row of ``steps`` (episode_id, step), the row of ``frames`` (episode_id, step) it sees: the
    latest frame at or before the step, else the episode's first frame. Rows of both in any order."""
    fr = frames.select(S.EPISODE_ID, pl.col(S.STEP).cast(pl.Int64).alias("_fstep")).with_row_index("_frame")
    missing = steps.select(S.EPISODE_ID).unique().join(fr, on=S.EPISODE_ID, how="anti")
    if len(missing):
        raise CarfError("episode has no camera frame", path=path, episode=str(missing[S.EPISODE_ID].sort()[0]),
                        hint="record the camera for every episode, or leave --camera out")
    st = steps.select(S.EPISODE_ID, pl.col(S.STEP).cast(pl.Int64).alias("_s")).with_row_index("_row")
    back = st.sort("_s").join_asof(fr.sort("_fstep"), left_on="_s", right_on="_fstep", by=S.EPISODE_ID,
                                   strategy="backward", check_sortedness=False)
    first = fr.sort("_fstep").group_by(S.EPISODE_ID).agg(pl.col("_frame").first().alias("_first"))
    back = back.join(first, on=S.EPISODE_ID, how="left").sort("_row")
    return back["_frame"].fill_null(back["_first"]).to_numpy().astype(np.int64)
