"""A small RLDS dataset written by tensorflow-datasets' own writer (``download_and_prepare`` of a
``GeneratorBasedBuilder`` with the RLDS features of Open X-Embodiment / DROID), and the values it was given.

``episodes()`` needs only numpy: the judge (tests/test_rlds_tfds_judge.py) and the main suite's committed fixture
(tests/fixtures/rlds/, written by ``python tests/rlds_tfds_writer.py``) compare what carf reads with it. ``write()``
needs tensorflow and tensorflow-datasets (.ci/rlds installs them in an environment of their own).
"""

from __future__ import annotations

import io
import shutil
import sys
from pathlib import Path

import numpy as np

NAME = "carf_rlds"
VERSION = "1.0.0"
H, W = 12, 16
STATE, ACTION = 8, 7  # DROID-like: 7 joints + the gripper position; 6 deltas + the gripper command
LENGTHS = (6, 9, 7, 8, 5, 10)
TASKS = ("put the cup in the bin", "open the drawer")


def _image(i: int, t: int, channel: int) -> np.ndarray:
    px = np.zeros((H, W, 3), np.uint8)
    px[..., channel] = (40 + 20 * t) % 256
    px[: 2 + (i + t) % (H - 2), : 3 + t % (W - 3), (channel + 1) % 3] = 200
    return px


def episodes() -> list[dict]:
    """The episodes the builder writes: success ones under .../success/..., failed ones under .../failure/..."""
    out = []
    for i, n in enumerate(LENGTHS):
        ok = i % 2 == 0
        t = np.arange(n)
        closed = (t >= n // 3) & (t < n - 1 if ok else t < n // 2 + 1)  # a grasp; the failed ones drop it early
        state = np.zeros((n, STATE), np.float64)
        state[:, :7] = np.sin(0.3 * t[:, None] + 0.1 * np.arange(7)[None, :] + i) * 0.5
        state[:, 7] = np.where(closed, 0.85, 0.02)
        action = np.zeros((n, ACTION), np.float32)
        action[:, :6] = np.cos(0.2 * t[:, None] + np.arange(6)[None, :] + i) * 0.1
        action[:, 6] = np.where(closed, 1.0, 0.0)
        out.append({
            "key": f"episode_{i}",
            "file_path": f"/data/r2d2/{'success' if ok else 'failure'}/2023-07-0{i + 1}/Fri_Jul__{i + 1}_09:42:23_2023/"
                         "trajectory.h5",
            "success": ok,
            "task": TASKS[i % 2],
            "state": state, "action": action,
            "reward": np.r_[np.zeros(n - 1), 1.0 if ok else 0.0].astype(np.float32),
            "front": [_image(i, int(k), 0) for k in t],
            "wrist": [_image(i, int(k), 2) for k in t],
        })
    return out


def write(data_dir: Path, shards: int = 2) -> Path:
    """Write the episodes with tensorflow-datasets into ``data_dir``; returns the builder folder
    (``data_dir/carf_rlds/1.0.0``), ``shards`` shards of the train split."""
    import tensorflow_datasets as tfds

    class CarfRlds(tfds.core.GeneratorBasedBuilder, skip_registration=True):  # written once per call
        VERSION = tfds.core.Version(VERSION)

        def _info(self) -> tfds.core.DatasetInfo:
            F = tfds.features
            return tfds.core.DatasetInfo(builder=self, features=F.FeaturesDict({
                "steps": F.Dataset({
                    "observation": F.FeaturesDict({
                        "state": F.Tensor(shape=(STATE,), dtype=np.float64),
                        "image": F.Image(shape=(H, W, 3), dtype=np.uint8, encoding_format="jpeg"),
                        "wrist_image": F.Image(shape=(H, W, 3), dtype=np.uint8, encoding_format="png"),
                    }),
                    "action": F.Tensor(shape=(ACTION,), dtype=np.float32),
                    "reward": F.Scalar(dtype=np.float32),
                    "discount": F.Scalar(dtype=np.float32),
                    "is_first": F.Scalar(dtype=np.bool_),
                    "is_last": F.Scalar(dtype=np.bool_),
                    "is_terminal": F.Scalar(dtype=np.bool_),
                    "language_instruction": F.Text(),
                }),
                "episode_metadata": F.FeaturesDict({
                    "file_path": F.Text(),
                    "is_episode_successful": F.Scalar(dtype=np.bool_),
                }),
            }))

        def _split_generators(self, dl_manager):
            return {"train": self._generate_examples()}

        def _generate_examples(self):
            for ep in episodes():
                n = len(ep["state"])
                yield ep["key"], {
                    "steps": [{
                        "observation": {"state": ep["state"][k], "image": ep["front"][k], "wrist_image": ep["wrist"][k]},
                        "action": ep["action"][k], "reward": ep["reward"][k], "discount": 1.0,
                        "is_first": k == 0, "is_last": k == n - 1, "is_terminal": k == n - 1 and ep["success"],
                        "language_instruction": ep["task"],
                    } for k in range(n)],
                    "episode_metadata": {"file_path": ep["file_path"], "is_episode_successful": ep["success"]},
                }

    CarfRlds.name = NAME
    builder = CarfRlds(data_dir=str(data_dir))
    builder.download_and_prepare(download_config=tfds.download.DownloadConfig(num_shards=shards))
    return Path(builder.data_dir)


def jpeg_close(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and float(np.abs(a.astype(int) - b.astype(int)).mean()) < 12


def decode(data: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


if __name__ == "__main__":  # python tests/rlds_tfds_writer.py: rewrite the committed fixture (needs tfds)
    import tempfile

    dest = Path(__file__).resolve().parent / "fixtures" / "rlds" / NAME / VERSION
    with tempfile.TemporaryDirectory() as tmp:
        built = write(Path(tmp))
        if dest.exists():
            shutil.rmtree(dest)
        dest.mkdir(parents=True)
        for p in sorted(built.iterdir()):
            shutil.copy2(p, dest / p.name)
    print("wrote", dest, sorted(p.name for p in dest.iterdir()), file=sys.stderr)
