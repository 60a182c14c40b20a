"""The export's statistics over whole columns equal, bit for bit, LeRobot's per-episode computation.

``tests/lerobot_stats_reference.py`` is the per-episode port of LeRobot 0.4.4's ``compute_stats.py`` that carf used
before issue 30 (checked against LeRobot itself by ``test_export_lerobot_judge.py``); ``lerobot_stats`` computes
the same numbers for every episode at once. Compared: every statistic of every episode (value and dtype, as the
``meta/episodes`` rows and ``meta/stats.json`` write them) and the folded dataset statistics."""

from __future__ import annotations

import io
import json

import lerobot_stats_reference as ref
import numpy as np
import pytest
from PIL import Image

from carf_data.export import lerobot_stats as stats


def _bounds(lengths) -> np.ndarray:
    return np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)


def _columns(rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
    """Features as the export holds them: float32 matrices, (n, 1) columns, 1-D indices and timestamps."""
    frame = np.arange(n, dtype=np.int64)
    state = rng.normal(size=(n, 5)).astype(np.float32)
    state[:, 1] = 1000.0 + rng.normal(size=n).astype(np.float32) * 1e-4  # edges collapse onto few floats
    state[:, 2] = 0.25  # constant: min == max
    state[: n // 2, 3] = -0.0
    state[:, 4] = np.round(state[:, 4])  # ties on bin edges
    return {
        "state": state,
        "gripper": rng.uniform(size=(n, 1)).astype(np.float32),
        "tiny": (rng.normal(size=(n, 1)) * 1e-42).astype(np.float32),  # denormal steps
        "success": rng.uniform(size=(n, 1)) < 0.05,
        "class": rng.integers(0, 4, size=(n, 1)).astype(np.int64),
        "timestamp": frame / 30,
        "index": frame,
    }


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_episode_stats_and_their_fold_equal_the_per_episode_port(seed):
    rng = np.random.default_rng(seed)
    lengths = [1, 2, 3, 7, 150, 300, 300, 99, 1, 1000, 150, 16][: 8 + seed * 2]
    rng.shuffle(lengths)
    bounds = _bounds(lengths)
    cols = _columns(rng, int(bounds[-1]))
    got = {k: stats.episode_stats(v, bounds) for k, v in cols.items()}
    want_total = None
    for e in range(len(lengths)):
        a, b = int(bounds[e]), int(bounds[e + 1])
        want = {k: ref.vector_stats(v[a:b]) for k, v in cols.items()}
        mine = stats.episode(got, e)
        for k in cols:
            assert list(mine[k]) == list(want[k])  # the same statistics, in LeRobot's order
            for s, w in want[k].items():
                m = mine[k][s]
                assert m.tolist() == w.tolist(), (k, s, e)  # what the episodes row holds
                if not s.startswith("q"):
                    assert m.dtype == w.dtype and m.tobytes() == w.tobytes(), (k, s, e)
        want_total = ref.aggregate(want_total, want)
    assert json.dumps(stats.to_json(stats.aggregate(got))) == json.dumps(ref.to_json(want_total))


def _image(rng: np.random.Generator, size: tuple[int, int], png: bool) -> bytes:
    px = rng.integers(0, 256, size=(size[1], size[0], 3), dtype=np.uint8)
    px[: size[1] // 3] = px[: size[1] // 3] // 16  # a dark band: skewed quantiles
    buf = io.BytesIO()
    Image.fromarray(px).save(buf, format="PNG" if png else "JPEG")
    return buf.getvalue()


@pytest.mark.parametrize("size,png", [((16, 12), False), ((320, 40), True)])
def test_image_stats_from_value_counts_equal_the_decoded_pixels(size, png):
    rng = np.random.default_rng(3)
    pool = [_image(rng, size, png) for _ in range(7)]
    episodes = [[pool[i] for i in rng.integers(0, len(pool), size=n)] for n in (1, 5, 120, 300)]
    counts, frames, want = [], [], []
    for images in episodes:
        picked = stats.sample_indices(len(images))
        counts.append(sum(stats.image_counts(images[i]) for i in picked))
        frames.append(len(picked))
        want.append(ref.image_stats(images))
    got = stats.image_stats(np.stack(counts), np.array(frames))
    total = None
    for e, w in enumerate(want):
        for s, v in w.items():
            m = got[s][e]
            assert m.tolist() == v.tolist() and m.shape == v.shape, (s, e)
            if not s.startswith("q"):
                assert m.dtype == v.dtype, (s, e)
        total = ref.aggregate(total, {"cam": w})
    assert json.dumps(stats.to_json(stats.aggregate({"cam": got}))) == json.dumps(ref.to_json(total))


def test_an_export_writes_the_stats_the_per_episode_port_computes_from_its_frames(tmp_path):
    """End to end: the exported frames, read back, give the per-episode port's stats: meta/stats.json and every
    stats column of meta/episodes, bit for bit."""
    import pyarrow.parquet as pq
    from export_factory import make_scored

    from carf_data.export import lerobot as L

    ds = make_scored(tmp_path / "ds", n_success=3, n_failed=3, num_steps=60, changes=(30,))
    out = tmp_path / "lr"
    L.export_lerobot(ds, out, L.ExportConfig(min_length=1))
    info = json.loads((out / L.INFO_PATH).read_text())
    data = pq.read_table(sorted((out / "data").rglob("*.parquet"))).to_pydict()
    episodes = pq.read_table(out / L.EPISODES_PATH.format(chunk_index=0, file_index=0)).to_pylist()
    total = None
    for row in episodes:
        a, b = row["dataset_from_index"], row["dataset_to_index"]
        want = {}
        for k, ft in info["features"].items():
            values = data[k][a:b]
            if ft["dtype"] == "image":
                want[k] = ref.image_stats([v["bytes"] for v in values])
            elif k == L.TIMESTAMP:  # LeRobot computes it on frame_index / fps in float64, writes float32
                want[k] = ref.vector_stats(np.asarray(data[L.FRAME_INDEX][a:b], np.int64) / info["fps"])
            else:
                arr = np.asarray(values, {"float32": np.float32, "int64": np.int64, "bool": bool}[ft["dtype"]])
                want[k] = ref.vector_stats(arr if k in L.DEFAULT_FEATURES else arr.reshape(b - a, -1))
        for k, ft in want.items():
            for s, v in ft.items():
                assert row[f"stats/{k}/{s}"] == v.tolist(), (row["episode_index"], k, s)
        total = ref.aggregate(total, want)
    assert (out / L.STATS_PATH).read_text() == json.dumps(ref.to_json(total), indent=4, ensure_ascii=False)
