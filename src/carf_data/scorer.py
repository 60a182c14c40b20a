"""The progress scorer (paper section III-B): a 3-layer MLP from (o_t, a_t .. a_{t+H-1}) to H progress
values, its training loop, and its checkpoint (safetensors weights + a JSON config; loading never
unpickles).

Inputs are normalised with per-dimension statistics of the training steps, stored with the weights as
buffers so a checkpoint is self-contained:

    x = [ (o_t - mu_o) / sigma_o ,  (a_{t+j} - mu_a) / sigma_a  for j = 0 .. H-1 ]

The data stay as step arrays plus an (N, H) chunk index (``chunks.chunk_index``); each batch gathers its
chunks, so memory grows with steps, not with steps x H.

Optionally (``carf score --camera CAM``, issue 16) the scorer also sees the camera frame of o_t through
a small convolutional encoder trained with it, sized for a CPU: three strided 3x3/5x5 convolutions
(8, 16, 32 channels) on a 32 x 32 frame, a global average and a linear layer to IMAGE_FEATURES values
appended to x (about 0.3 M multiply-adds per frame; ``camera.py`` decodes the frames).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from carf_data.errors import CarfError
from carf_data.scorer_config import ScorerConfig  # noqa: F401  (defined there, torch-free)

WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
IMAGE_FEATURES = 32  # features the image encoder adds to the scorer's input


class ImageEncoder(nn.Module):
    """(B, 3, S, S) uint8 -> (B, IMAGE_FEATURES): conv 5x5/2 -> conv 3x3/2 -> conv 3x3/2, ReLUs,
    global average, linear + ReLU."""

    def __init__(self, features: int = IMAGE_FEATURES):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(3, 8, 5, stride=2, padding=2), nn.ReLU(),
            nn.Conv2d(8, 16, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(16, 32, 3, stride=2, padding=1), nn.ReLU(),
            nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(32, features), nn.ReLU(),
        )

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.net(images.float() / 255.0 - 0.5)


class ProgressScorer(nn.Module):
    """Linear -> ReLU -> Linear -> ReLU -> Linear: (obs, H actions) -> H progress values."""

    def __init__(self, obs_dim: int, action_dim: int, horizon: int, hidden: int, image_size: int = 0):
        super().__init__()
        self.obs_dim, self.action_dim, self.horizon, self.hidden = obs_dim, action_dim, horizon, hidden
        self.image_size = image_size  # 0: no camera
        self.encoder = ImageEncoder() if image_size else None
        extra = IMAGE_FEATURES if image_size else 0
        self.register_buffer("obs_mean", torch.zeros(obs_dim))
        self.register_buffer("obs_std", torch.ones(obs_dim))
        self.register_buffer("action_mean", torch.zeros(action_dim))
        self.register_buffer("action_std", torch.ones(action_dim))
        self.net = nn.Sequential(
            nn.Linear(obs_dim + horizon * action_dim + extra, hidden), nn.ReLU(),
            nn.Linear(hidden, hidden), nn.ReLU(),
            nn.Linear(hidden, horizon),
        )

    def set_normalisation(self, obs: np.ndarray, actions: np.ndarray) -> None:
        """mu, sigma per dimension over the training steps; sigma of a constant dimension is 1."""
        for name, x in (("obs", obs), ("action", actions)):
            x = torch.as_tensor(x, dtype=torch.float64)
            std = x.std(0, unbiased=False)
            std = torch.where(std > 1e-6, std, torch.ones_like(std))
            getattr(self, f"{name}_mean").copy_(x.mean(0))
            getattr(self, f"{name}_std").copy_(std)

    def forward(self, obs: torch.Tensor, actions: torch.Tensor, images: torch.Tensor | None = None) -> torch.Tensor:
        """obs (B, D_o), actions (B, H, D_a) (, images (B, 3, S, S) uint8) -> progress (B, H)."""
        o = (obs - self.obs_mean) / self.obs_std
        a = ((actions - self.action_mean) / self.action_std).flatten(1)
        parts = [o, a] + ([self.encoder(images)] if self.encoder is not None else [])
        return self.net(torch.cat(parts, 1))

    def dims(self) -> dict[str, int]:
        return {"obs_dim": self.obs_dim, "action_dim": self.action_dim, "horizon": self.horizon,
                "hidden": self.hidden, "image_size": self.image_size}


@dataclass
class ChunkData:
    """Step arrays (rows of consecutive steps of many sequences) and the chunks over them."""

    obs: np.ndarray  # (N_steps, D_o) float32
    actions: np.ndarray  # (N_steps, D_a) float32
    index: np.ndarray  # (N_chunks, H) int32/int64 rows into the step arrays; chunk i starts at row index[i, 0]
    progress: np.ndarray | None = None  # (N_steps,) float32 targets
    images: np.ndarray | None = None  # (N_frames, 3, S, S) uint8 decoded frames (camera.decode)
    image_row: np.ndarray | None = None  # (N_steps,) int64: the frame each step sees

    def __len__(self) -> int:
        return len(self.index)


def _tensors(data: ChunkData):
    t = (torch.from_numpy(np.ascontiguousarray(data.obs, np.float32)),
         torch.from_numpy(np.ascontiguousarray(data.actions, np.float32)),
         torch.from_numpy(np.ascontiguousarray(data.index)))  # int32 or int64 (chunks.chunk_index): both index
    p = None if data.progress is None else torch.from_numpy(np.ascontiguousarray(data.progress, np.float32))
    return t + (p,)


def _frames(data: ChunkData):
    """A function from a batch's chunk index rows to its start frames (None without a camera)."""
    if data.images is None:
        return lambda idx: None
    images = torch.from_numpy(np.ascontiguousarray(data.images))
    row = torch.from_numpy(np.ascontiguousarray(data.image_row, np.int64))
    return lambda idx: images[row[idx[:, 0]]]


@contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """Run with ``n`` intra-op threads, then restore. Batches of 64 through a small MLP are ~10x slower
    with 2 threads than with 1 on a busy CPU (thread hand-off costs more than the maths)."""
    old = torch.get_num_threads()
    if n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def predict(model: ProgressScorer, data: ChunkData, batch_size: int = 65536, threads: int | None = 1) -> np.ndarray:
    """Predicted progress (N_chunks, H), batched, in inference mode (``threads``: as in train_scorer;
    one thread measured faster than two on a shared 2-core CPU, see benchmarks/score.py)."""
    with torch_threads(threads):
        return _predict(model, data, batch_size)


@torch.inference_mode()
def _predict(model: ProgressScorer, data: ChunkData, batch_size: int) -> np.ndarray:
    model.eval()
    obs, actions, index, _ = _tensors(data)
    frames = _frames(data)
    if data.images is not None:
        batch_size = min(batch_size, 4096)  # frames cost 3 KB each in a batch
    out = torch.empty((len(index), model.horizon), dtype=torch.float32)
    for s in range(0, len(index), batch_size):
        idx = index[s:s + batch_size]
        out[s:s + batch_size] = model(obs[idx[:, 0]], actions[idx], frames(idx))
    return out.numpy()


def mse(model: ProgressScorer, data: ChunkData, batch_size: int = 65536) -> float:
    """Mean over chunks and the H positions of (p_hat - p)^2."""
    pred = predict(model, data, batch_size)
    return float(np.mean((pred - data.progress[data.index]) ** 2))


def train_scorer(train: ChunkData, val: ChunkData | None, config: ScorerConfig,
                 on_batch: Callable[[int, int], None] | None = None, threads: int | None = 1
                 ) -> tuple[ProgressScorer, dict]:
    """Fit a scorer with AdamW on MSE to the progress labels; returns the model and metrics
    (``val_mse``, ``train_mse``, ``constant_mse`` = the MSE of predicting the mean training label,
    per-epoch losses, seconds). ``on_batch(done, total)`` is called after every batch; ``threads``:
    torch threads while training (None: leave as is)."""
    if len(train) == 0:
        raise CarfError("no training chunks for the scorer")
    with torch_threads(threads):
        return _train(train, val, config, on_batch)


def _train(train: ChunkData, val: ChunkData | None, config: ScorerConfig,
           on_batch: Callable[[int, int], None] | None) -> tuple[ProgressScorer, dict]:
    """The paper's loop (AdamW, batch ``config.batch_size``, ``config.epochs`` shuffled epochs) with no work
    per step beyond what a bare loop over in-memory tensors does: the inputs are normalised once (the
    statistics are fixed before the first step, so (x - mu) / sigma per batch gave the same numbers), each
    batch is two gathers and the MLP, and the running loss stays a tensor (no ``.item()`` sync per step)."""
    torch.manual_seed(config.seed)
    gen = torch.Generator().manual_seed(config.seed)
    image_size = 0 if train.images is None else int(train.images.shape[-1])
    model = ProgressScorer(train.obs.shape[1], train.actions.shape[1], config.horizon, config.hidden, image_size)
    model.set_normalisation(train.obs, train.actions)
    opt = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    obs, actions, index, progress = _tensors(train)
    frames = _frames(train)
    with torch.no_grad():
        obs = (obs - model.obs_mean) / model.obs_std
        actions = (actions - model.action_mean) / model.action_std
    net, encoder = model.net, model.encoder
    n = len(index)
    per_epoch = (n + config.batch_size - 1) // config.batch_size
    total = per_epoch * config.epochs
    history, done, t0 = [], 0, time.perf_counter()
    for _ in range(config.epochs):
        model.train()
        order = index[torch.randperm(n, generator=gen)]
        running = torch.zeros((), dtype=torch.float64)
        for s in range(0, n, config.batch_size):
            idx = order[s:s + config.batch_size]
            parts = [obs[idx[:, 0]], actions[idx].flatten(1)]
            if encoder is not None:  # as ProgressScorer.forward: the image features come last
                parts.append(encoder(frames(idx)))
            pred = net(torch.cat(parts, 1))
            loss = torch.mean((pred - progress[idx]) ** 2)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            running += loss.detach() * len(idx)
            done += 1
            if on_batch is not None:
                on_batch(done, total)
        history.append(float(running) / n)
    seconds = time.perf_counter() - t0
    mean_label = float(train.progress[train.index].mean())  # the best constant predictor's value
    metrics = {"train_mse": mse(model, train), "epoch_loss": history, "train_seconds": seconds,
               "train_chunks": n, "val_chunks": 0 if val is None else len(val), "val_mse": None,
               "constant_mse": None}
    if val is not None and len(val):
        metrics["val_mse"] = mse(model, val)
        metrics["constant_mse"] = float(np.mean((val.progress[val.index] - mean_label) ** 2))
    return model, metrics


def save(model: ProgressScorer, folder: Path, meta: dict) -> None:
    """Write ``model.safetensors`` (weights and normalisation buffers) and ``config.json`` (dims plus
    ``meta``: the scorer config, input fingerprint, metrics) to ``folder``, each atomically."""
    from safetensors.torch import save as st_save

    from carf_data.store import atomic_write_bytes

    folder = Path(folder)
    tensors = {k: v.detach().contiguous() for k, v in model.state_dict().items()}
    atomic_write_bytes(folder / WEIGHTS_FILE, st_save(tensors))
    # The config lands last: a folder whose config names a fingerprint has the matching weights.
    atomic_write_bytes(folder / CONFIG_FILE, json.dumps({**model.dims(), **meta}, indent=2, sort_keys=True).encode())


def read_config(folder: Path) -> dict | None:
    path = Path(folder) / CONFIG_FILE
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError:
        return None


def load(folder: Path) -> tuple[ProgressScorer, dict]:
    """Rebuild a scorer from ``folder`` (safetensors only: no pickle is ever loaded)."""
    from safetensors.torch import load_file

    folder = Path(folder)
    cfg = read_config(folder)
    if cfg is None or not (folder / WEIGHTS_FILE).is_file():
        raise CarfError("no trained scorer here", path=str(folder), hint="run `carf score DS --retrain`")
    model = ProgressScorer(int(cfg["obs_dim"]), int(cfg["action_dim"]), int(cfg["horizon"]), int(cfg["hidden"]),
                           int(cfg.get("image_size", 0)))
    model.load_state_dict(load_file(str(folder / WEIGHTS_FILE)))
    model.eval()
    return model, cfg
