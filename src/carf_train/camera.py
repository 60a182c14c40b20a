"""Camera frames for the policy (``carf train --camera CAM``): the stored frames of one camera, decoded
once into a compact uint8 tensor, and for each step row the frame it sees (issue 29).

The dataset keeps frames encoded in ``frames/<camera>``, usually at a lower rate than the control steps.
They are decoded once (``carf_data.core.frames.decode``: PIL's draft mode, then resized to ``size`` x
``size``) and held as (F, 3, S, S) uint8: 27 KiB per 96-pixel frame, 12 KiB at 64. A step sees the latest
frame at or before it (``carf_data.core.frames.step_frames``, the scorer's rule too). Frames further
apart than ``max_gap`` control steps (or an episode without any) are an error naming the episode: a
policy that replans every few steps would act on a stale picture.

``carf eval`` must show the policy what training showed it: the run folder keeps each camera's
**codec** (the recorded frame size, format and, for JPEG, the quantization tables and chroma
subsampling of its first frame) and **frame interval** (control steps between two frames, the median
over the data), and ``encode_like`` encodes a rendered frame with those settings, so that the frame
goes through the same JPEG loss and the same ``decode`` as the training frames.
"""

from __future__ import annotations

import io
import os
from dataclasses import dataclass
from typing import Any

import numpy as np
import polars as pl
import torch

from carf_data.core import frames as F
from carf_data.core import schema as S
from carf_data.core.errors import CarfError
from carf_data.core.store import Dataset

MAX_GAP = 5  # control steps between two frames a policy may act on (sim: 2, a 30 Hz arm with a 15 Hz camera: 2)


def frame_gaps(steps: pl.DataFrame, frames: pl.DataFrame) -> pl.DataFrame:
    """Per episode of ``steps``: the largest number of steps any step is past its frame (``gap``) and the
    step where that happens (``at``). A step before the episode's first frame counts its distance to it."""
    fr = frames.select(S.EPISODE_ID, pl.col(S.STEP).cast(pl.Int64).alias("_f")).sort(S.EPISODE_ID, "_f")
    st = steps.select(S.EPISODE_ID, pl.col(S.STEP).cast(pl.Int64).alias("_s")).sort(S.EPISODE_ID, "_s")
    back = st.join_asof(fr, left_on="_s", right_on="_f", by=S.EPISODE_ID, strategy="backward",
                        check_sortedness=False)  # both sorted by (episode, step) above
    first = fr.group_by(S.EPISODE_ID).agg(pl.col("_f").min().alias("_first"))
    back = back.join(first, on=S.EPISODE_ID, how="left").with_columns(
        pl.when(pl.col("_f").is_null()).then(pl.col("_first") - pl.col("_s")).otherwise(pl.col("_s") - pl.col("_f"))
        .alias("gap"))
    return (back.sort("gap", descending=True).group_by(S.EPISODE_ID, maintain_order=True)
            .agg(pl.col("gap").first(), pl.col("_s").first().alias("at")).sort(S.EPISODE_ID))


@dataclass
class CameraFrames:
    """One camera's stored frames for the rows of a steps frame, still encoded."""

    camera: str
    encoded: list[bytes]  # (F,) the frames the rows see, as stored
    frame_of_row: torch.Tensor  # (rows,) int64 index into ``encoded``
    codec: dict[str, Any]  # frame_codec of the first frame
    every: int  # control steps between two frames (median over the episodes)

    @property
    def recorded_size(self) -> int:
        """The recorded frame's smaller side (frames are decoded square)."""
        return int(min(self.codec["size"]))

    def decode(self, size: int) -> torch.Tensor:
        """(F, 3, size, size) uint8."""
        return torch.from_numpy(F.decode(self.encoded, size))


def frame_codec(data: bytes) -> dict[str, Any]:
    """How a stored frame was encoded: {"format", "size": [w, h]} and, for JPEG, "qtables" (the
    quantization tables, in table order) and "subsampling" (PIL's code; absent when PIL cannot tell)."""
    from PIL import Image, JpegImagePlugin

    with Image.open(io.BytesIO(data)) as im:
        out: dict[str, Any] = {"format": im.format, "size": [int(im.size[0]), int(im.size[1])]}
        if im.format == "JPEG":
            out["qtables"] = [list(map(int, im.quantization[k])) for k in sorted(im.quantization)]
            sampling = JpegImagePlugin.get_sampling(im)
            if sampling >= 0:
                out["subsampling"] = int(sampling)
    return out


def encode_like(image: np.ndarray, codec: dict[str, Any]) -> bytes:
    """An (H, W, 3) uint8 image encoded as the stored frames of ``codec`` were (``frame_codec``)."""
    from PIL import Image

    buf = io.BytesIO()
    fmt = codec.get("format") or "PNG"
    opts: dict[str, Any] = {}
    if fmt == "JPEG":
        opts["qtables"] = [list(t) for t in codec["qtables"]]
        if "subsampling" in codec:
            opts["subsampling"] = codec["subsampling"]
    Image.fromarray(np.ascontiguousarray(image)).save(buf, format=fmt, **opts)
    return buf.getvalue()


def read_camera(path: str | os.PathLike, camera: str, steps: pl.DataFrame, max_gap: int = MAX_GAP) -> CameraFrames:
    """The frames of ``camera`` the rows of ``steps`` (episode_id, step; any order) see, still encoded;
    a CarfError for a missing camera, an episode without frames, or frames too sparse for the control rate."""
    ds = Dataset.open(path)
    if camera not in ds.cameras():
        have = ", ".join(ds.cameras()) or "none"
        raise CarfError(f"no camera {camera!r} in this dataset (cameras: {have})", path=str(path),
                        hint="name one of its cameras with --camera, or map the camera topic under [cameras] "
                             "and re-run `carf ingest`")
    ids = steps[S.EPISODE_ID].unique()
    frames = (ds.read(S.frames_table(camera), [S.EPISODE_ID, S.STEP, S.IMAGE])
              .filter(pl.col(S.EPISODE_ID).is_in(ids.implode())))
    row = F.step_frames(steps, frames, path=str(path))  # an episode without a frame: one line naming it
    gaps = frame_gaps(steps, frames)
    worst = gaps.sort("gap", descending=True).row(0, named=True)
    if worst["gap"] > max_gap:
        raise CarfError(f"camera {camera!r}: step {worst['at']} is {worst['gap']} steps from the frame it would "
                        f"see (at most {max_gap})", path=str(path), episode=str(worst[S.EPISODE_ID]),
                        hint="the camera's frames are too sparse for the control rate: record it faster, "
                             "or train without --camera")
    encoded = frames[S.IMAGE].to_list()
    diffs = (frames.select(S.EPISODE_ID, pl.col(S.STEP).cast(pl.Int64)).sort(S.EPISODE_ID, S.STEP)
             .select(pl.col(S.STEP).diff().over(S.EPISODE_ID)).drop_nulls().to_series())
    every = max(1, int(round(float(diffs.median())))) if len(diffs) else 1
    return CameraFrames(camera, encoded, torch.from_numpy(np.asarray(row, np.int64)), frame_codec(encoded[0]), every)


def load_camera(path: str | os.PathLike, camera: str, steps: pl.DataFrame, size: int,
                max_gap: int = MAX_GAP) -> tuple[torch.Tensor, torch.Tensor]:
    """(frames (F, 3, size, size) uint8, frame_of_row (len(steps),) int64) for the rows of ``steps``
    (episode_id, step; any order, the order of the policy's flat step tensors)."""
    c = read_camera(path, camera, steps, max_gap)
    return c.decode(size), c.frame_of_row
