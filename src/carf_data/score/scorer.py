"""The progress scorer (paper section III-B): a 3-layer MLP from (o_t, a_t .. a_{t+H-1}) to H progress
values, its training loop, and its checkpoint (safetensors weights + a JSON config; loading never
unpickles).

Inputs are normalised with per-dimension statistics of the training steps, stored with the weights as
buffers so a checkpoint is self-contained:

    x = [ (o_t - mu_o) / sigma_o ,  (a_{t+j} - mu_a) / sigma_a  for j = 0 .. H-1 ]

The data stay as step arrays plus, per chunk, the row it starts at; a chunk's H rows are
min(row + j, last[row]) with ``last`` the final row of its sequence (``chunks.chunk_index``'s padding),
gathered per batch. The step arrays may be memory-mapped files (``score.bank``): every RELEASE_EVERY
batches the loop hands the pages it touched back to the page cache, so `carf score`'s memory does not
grow with the dataset.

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

from carf_data.core.errors import CarfError
from carf_data.score.config import ScorerConfig  # noqa: F401  (defined there, torch-free)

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

    def set_normalisation(self, obs: np.ndarray, actions: np.ndarray, release: Callable[[], None] | None = None
                          ) -> None:
        """mu, sigma per dimension over the training steps; sigma of a constant dimension is 1."""
        for name, x in (("obs", obs), ("action", actions)):
            mean, std = (torch.from_numpy(v) for v in _statistics(x, release))
            std = torch.where(std > 1e-6, std, torch.ones_like(std))
            getattr(self, f"{name}_mean").copy_(mean)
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


RELEASE_EVERY = 8  # training batches between two hand-backs of mapped pages (ChunkData.release): ~1 MiB each
BLOCK = 65536  # chunks per block where a whole-data pass (statistics, MSE) would otherwise hold (N, H) arrays
PREDICT_BATCH = 8192  # chunks per inference batch: its activations (~3 KB a chunk) are the stage's largest buffers


@dataclass
class ChunkData:
    """Step arrays (rows of consecutive steps of many sequences) and the chunks over them."""

    obs: np.ndarray  # (N_steps, D_o) float32
    actions: np.ndarray  # (N_steps, D_a) float32
    rows: np.ndarray  # (N_chunks,) the row each chunk starts at
    last: np.ndarray  # (N_steps,) per row: the last row of its sequence (a chunk's rows are clamped to it)
    horizon: int
    progress: np.ndarray | None = None  # (N_steps,) float32 targets
    images: np.ndarray | None = None  # (N_frames, 3, S, S) uint8 decoded frames (core.frames.decode)
    image_row: np.ndarray | None = None  # (N_steps,) int64: the frame each step sees
    release: Callable[[], None] | None = None  # hand mapped pages back (score_bank.Scratch.release)

    def __len__(self) -> int:
        return len(self.rows)

    @classmethod
    def over(cls, obs: np.ndarray, actions: np.ndarray, lengths: np.ndarray, horizon: int,
             progress: np.ndarray | None = None, **kw) -> ChunkData:
        """Every chunk of sequences of ``lengths`` steps stored back to back in ``obs`` / ``actions``."""
        from carf_data.score.chunks import sequence_rows

        _, last = sequence_rows(lengths)
        return cls(obs, actions, np.arange(len(last)), last, horizon, progress, **kw)

    def index(self, sel: slice | np.ndarray = slice(None)) -> np.ndarray:
        """(n, H) rows of the chunks ``sel``: min(row + j, last[row])."""
        rows = np.asarray(self.rows[sel], np.int64)
        return np.minimum(rows[:, None] + np.arange(self.horizon), np.asarray(self.last[rows], np.int64)[:, None])

    def blocks(self, size: int = BLOCK) -> Iterator[tuple[slice, np.ndarray]]:
        """(chunk slice, its (n, H) index) per block of ``size`` chunks, handing pages back after each."""
        for s in range(0, len(self), size):
            sel = slice(s, min(len(self), s + size))
            yield sel, self.index(sel)
            if self.release is not None:
                self.release()


def _tensor(x: np.ndarray, dtype=None) -> torch.Tensor:
    """A tensor over ``x``'s memory where possible (a writable mapped array is not copied)."""
    x = np.asarray(x) if dtype is None else np.asarray(x, dtype)
    if not x.flags.c_contiguous or not x.flags.writeable:
        x = np.array(x)
    return torch.from_numpy(x)


def _tensors(data: ChunkData):
    obs, actions = _tensor(data.obs, np.float32), _tensor(data.actions, np.float32)
    rows, last = _tensor(data.rows, np.int64), _tensor(data.last, np.int64)
    p = None if data.progress is None else _tensor(data.progress, np.float32)
    return obs, actions, rows, last, p


def _frames(data: ChunkData):
    """A function from a batch's chunk start rows to its start frames (None without a camera)."""
    if data.images is None:
        return lambda rows: None
    images = torch.from_numpy(np.ascontiguousarray(data.images))
    row = torch.from_numpy(np.ascontiguousarray(data.image_row, np.int64))
    return lambda rows: images[row[rows]]


def _release(data: ChunkData) -> None:
    if data.release is not None:
        data.release()


def _statistics(x: np.ndarray, release: Callable[[], None] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per-column mean and (biased) standard deviation in float64, two passes over blocks of rows (no
    float64 copy of the whole array); ``release`` is called after each block."""
    n = len(x)
    total = np.zeros(x.shape[1], np.float64)
    for s in range(0, n, BLOCK):
        total += x[s:s + BLOCK].sum(0, dtype=np.float64)
        if release is not None:
            release()
    mean = total / max(n, 1)
    sq = np.zeros(x.shape[1], np.float64)
    for s in range(0, n, BLOCK):
        sq += ((x[s:s + BLOCK].astype(np.float64) - mean) ** 2).sum(0)
        if release is not None:
            release()
    return mean, np.sqrt(sq / max(n, 1))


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


def predict(model: ProgressScorer, data: ChunkData, batch_size: int = PREDICT_BATCH, threads: int | None = 1) -> np.ndarray:
    """Predicted progress (N_chunks, H), batched, in inference mode (``threads``: as in train_scorer;
    one thread measured faster than two on a shared 2-core CPU, see benchmarks/score.py)."""
    with torch_threads(threads):
        return _predict(model, data, batch_size)


def _batches(model: ProgressScorer, data: ChunkData, batch_size: int) -> Iterator[tuple[slice, torch.Tensor]]:
    """(chunk slice, predicted progress) per batch, in inference mode; mapped pages are handed back
    every batch."""
    model.eval()
    obs, actions, rows, last, _ = _tensors(data)
    frames = _frames(data)
    if data.images is not None:
        batch_size = min(batch_size, 4096)  # frames cost 3 KB each in a batch
    steps = torch.arange(data.horizon)
    for s in range(0, len(rows), batch_size):
        r = rows[s:s + batch_size]
        idx = torch.minimum(r[:, None] + steps, last[r][:, None])
        with torch.inference_mode():
            pred = model(obs[r], actions[idx], frames(r))
        yield slice(s, s + len(r)), pred
        _release(data)  # a batch of thousands of chunks: once per batch costs nothing


def _predict(model: ProgressScorer, data: ChunkData, batch_size: int) -> np.ndarray:
    out = torch.empty((len(data), model.horizon), dtype=torch.float32)
    for sel, pred in _batches(model, data, batch_size):
        out[sel] = pred
    return out.numpy()


def mse(model: ProgressScorer, data: ChunkData, batch_size: int = PREDICT_BATCH, threads: int | None = 1) -> float:
    """Mean over chunks and the H positions of (p_hat - p)^2, batch by batch (no (N, H) array)."""
    total = 0.0
    progress = _tensor(data.progress, np.float32)
    rows, last = _tensor(data.rows, np.int64), _tensor(data.last, np.int64)
    steps = torch.arange(data.horizon)
    with torch_threads(threads):
        for sel, pred in _batches(model, data, batch_size):
            r = rows[sel]
            target = progress[torch.minimum(r[:, None] + steps, last[r][:, None])]
            total += float(((pred - target) ** 2).sum(dtype=torch.float64))
    return total / max(1, len(data) * data.horizon)


def mean_label(data: ChunkData) -> float:
    """The mean progress label over the chunks' H positions (the best constant predictor's value)."""
    total = 0.0
    for _, idx in data.blocks():
        total += float(data.progress[idx].sum(dtype=np.float64))
    return total / max(1, len(data) * data.horizon)


def constant_mse(data: ChunkData, value: float) -> float:
    total = 0.0
    for _, idx in data.blocks():
        total += float(((data.progress[idx].astype(np.float64) - value) ** 2).sum())
    return total / max(1, len(data) * data.horizon)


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
    model.set_normalisation(train.obs, train.actions, train.release)
    opt = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    obs, actions, rows, last, progress = _tensors(train)
    frames = _frames(train)
    obs_mean, obs_std, action_mean, action_std = (b.detach() for b in (
        model.obs_mean, model.obs_std, model.action_mean, model.action_std))
    net, encoder = model.net, model.encoder
    steps = torch.arange(config.horizon)
    n = len(rows)
    per_epoch = (n + config.batch_size - 1) // config.batch_size
    total = per_epoch * config.epochs
    history, done, t0 = [], 0, time.perf_counter()
    for _ in range(config.epochs):
        model.train()
        order = rows[torch.randperm(n, generator=gen)]
        running = torch.zeros((), dtype=torch.float64)
        for s in range(0, n, config.batch_size):
            r = order[s:s + config.batch_size]
            idx = torch.minimum(r[:, None] + steps, last[r][:, None])
            parts = [(obs[r] - obs_mean) / obs_std, ((actions[idx] - action_mean) / action_std).flatten(1)]
            if encoder is not None:  # as ProgressScorer.forward: the image features come last
                parts.append(encoder(frames(r)))
            pred = net(torch.cat(parts, 1))
            loss = torch.mean((pred - progress[idx]) ** 2)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            running += loss.detach() * len(r)
            done += 1
            if done % RELEASE_EVERY == 0:
                _release(train)
            if on_batch is not None:
                on_batch(done, total)
        history.append(float(running) / n)
    _release(train)
    seconds = time.perf_counter() - t0
    label_mean = mean_label(train)  # the best constant predictor's value
    metrics = {"train_mse": mse(model, train, threads=None), "epoch_loss": history, "train_seconds": seconds,
               "train_chunks": n, "val_chunks": 0 if val is None else len(val), "val_mse": None,
               "constant_mse": None}
    if val is not None and len(val):
        metrics["val_mse"] = mse(model, val, threads=None)
        metrics["constant_mse"] = constant_mse(val, label_mean)
    return model, metrics


def save(model: ProgressScorer, folder: Path, meta: dict) -> None:
    """Write ``model.safetensors`` (weights and normalisation buffers) and ``config.json`` (dims plus
    ``meta``: the scorer config, input fingerprint, metrics) to ``folder``, each atomically."""
    from safetensors.torch import save as st_save

    from carf_data.core.store import atomic_write_bytes

    folder = Path(folder)
    tensors = {k: v.detach().contiguous() for k, v in model.state_dict().items()}
    atomic_write_bytes(folder / WEIGHTS_FILE, st_save(tensors))
    # The config lands last: a folder whose config names a fingerprint has the matching weights.
    atomic_write_bytes(folder / CONFIG_FILE, json.dumps({**model.dims(), **meta}, indent=2, sort_keys=True).encode())


def to_bytes(model: ProgressScorer) -> dict:
    """The model as plain data for another process (a Ray task): its dims and safetensors bytes (no pickle
    of the module)."""
    from safetensors.torch import save as st_save

    return {"dims": model.dims(), "weights": st_save({k: v.detach().contiguous() for k, v in model.state_dict().items()})}


def from_bytes(data: dict) -> ProgressScorer:
    from safetensors.torch import load as st_load

    d = data["dims"]
    model = ProgressScorer(int(d["obs_dim"]), int(d["action_dim"]), int(d["horizon"]), int(d["hidden"]),
                           int(d.get("image_size", 0)))
    model.load_state_dict(st_load(data["weights"]))
    model.eval()
    return model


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
