"""The policy's eyes: a small convolutional encoder with spatial-softmax keypoints, and random-shift
augmentation (issue 29).

For each camera and each of the ``n_obs`` observed frames, the encoder maps a (3, S, S) uint8 image to
``features`` numbers; the policy's observation is the proprioceptive state of the ``n_obs`` steps
followed by those features (``VisionObs``), and the velocity network (``policy.VelocityNet``) is
conditioned on it as on a state vector. The encoder is trained with the policy, from scratch (no
pretrained weights can be downloaded here), end to end through the flow-matching loss.

**Encoder** (after robomimic's VisualCore / Diffusion Policy's ResNet + spatial softmax, sized for a
2-core CPU)::

    x = image / 255 - 0.5
    conv 3x3/2 (32) - GroupNorm - ReLU - conv 3x3 (32) - GroupNorm - ReLU - conv 3x3/2 (64) - GroupNorm - ReLU
    conv 1x1 -> K keypoint maps  a_k(u, v)
    p_k = softmax_{u,v}(a_k)      (spatial softmax, learned temperature)
    (x_k, y_k) = sum_{u,v} p_k(u, v) (u, v)     u, v in [-1, 1]
    features = Linear(2K -> features)

A keypoint is where in the image one learned pattern sits (the block, the fingers): the policy gets
positions, not a pooled texture, which is what picking needs.

**Augmentation**: a random shift of up to ``pad`` pixels (replicate-pad by ``pad``, random crop back to
S x S, a new shift per image), the DrQ / Diffusion Policy "random crop" for small images. It acts only
in ``train()`` mode: ``eval()`` (``carf eval``, validation) sees the frame as recorded. ``carf train``
draws the shifts of each sub-batch from that sub-batch's own generator (``shift_offsets``, after its noise
and flow times), so that the success sub-batch of every method sees the same shifts (common random
numbers, as for the noise); without given offsets the shift draws from torch's global generator.

**Image size**: frames are decoded at ``image_size`` x ``image_size``; ``carf train --camera`` defaults to
the recorded size, at most ``IMAGE_SIZE`` = 64. Measured on the shared 2-core machine (one thread,
forward + backward of 192 images, a step of 64 + 32 chunks x 2 frames): 96 pixels ~6 s, 64 pixels
~1.1 s, 48 pixels ~0.6 s (noisy: the machine is shared; `benchmarks/vision.py` measures it again).
"""

from __future__ import annotations

import torch
from torch import nn

from carf_train.config import IMAGE_SIZE  # noqa: F401 - the default decoded size (module docstring)

IMAGE_FEATURES = 64  # per camera and observed frame
KEYPOINTS = 32
SHIFT_PAD = 4  # pixels of random shift at training time (for 64-96 pixel frames)


class SpatialSoftmax(nn.Module):
    """(B, K, H, W) keypoint maps -> (B, 2K) expected (x, y) of each map's softmax, in [-1, 1]."""

    def __init__(self, height: int, width: int):
        super().__init__()
        ys, xs = torch.meshgrid(torch.linspace(-1.0, 1.0, height), torch.linspace(-1.0, 1.0, width), indexing="ij")
        self.register_buffer("pos", torch.stack([xs.reshape(-1), ys.reshape(-1)], 1))  # (H*W, 2)
        self.log_temperature = nn.Parameter(torch.zeros(()))

    def forward(self, maps: torch.Tensor) -> torch.Tensor:
        b, k = maps.shape[:2]
        p = torch.softmax(maps.reshape(b, k, -1) / self.log_temperature.exp(), dim=-1)  # (B, K, H*W)
        return (p @ self.pos).reshape(b, 2 * k)


class ImageEncoder(nn.Module):
    """(B, 3, S, S) uint8 -> (B, features): conv stack, spatial-softmax keypoints, linear."""

    def __init__(self, image_size: int, features: int = IMAGE_FEATURES, keypoints: int = KEYPOINTS):
        super().__init__()
        self.image_size, self.features = image_size, features

        def block(cin: int, cout: int, stride: int) -> list[nn.Module]:
            return [nn.Conv2d(cin, cout, 3, stride=stride, padding=1), nn.GroupNorm(8, cout), nn.ReLU()]

        self.conv = nn.Sequential(*block(3, 32, 2), *block(32, 32, 1), *block(32, 64, 2),
                                  nn.Conv2d(64, keypoints, 1))
        side = (image_size + 3) // 4  # two stride-2 convs with padding 1
        self.keypoints = SpatialSoftmax(side, side)
        self.out = nn.Linear(2 * keypoints, features)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = images.float() / 255.0 - 0.5
        return self.out(self.keypoints(self.conv(x)))


def shift_offsets(n: int, pad: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """(n, 2) crop offsets (ox, oy) in [0, 2 pad] for ``random_shift``, in the order it draws them."""
    ox = torch.randint(0, 2 * pad + 1, (n,), generator=generator)
    oy = torch.randint(0, 2 * pad + 1, (n,), generator=generator)
    return torch.stack([ox, oy], 1)


def random_shift(images: torch.Tensor, pad: int, generator: torch.Generator | None = None,
                 offsets: torch.Tensor | None = None) -> torch.Tensor:
    """Each image of (B, C, S, S) shifted by its own random (dx, dy) in [-pad, pad]: replicate-pad by
    ``pad``, crop S x S at a random offset (one gather, no Python loop over images). ``offsets``: the
    (B, 2) crop offsets (``shift_offsets``), drawn here from ``generator`` when not given."""
    if pad <= 0:
        return images
    b, c, h, w = images.shape
    padded = nn.functional.pad(images.float(), (pad, pad, pad, pad), mode="replicate")
    ox, oy = (offsets if offsets is not None else shift_offsets(b, pad, generator)).unbind(1)
    rows = (oy[:, None] + torch.arange(h)[None, :])  # (B, S)
    cols = (ox[:, None] + torch.arange(w)[None, :])
    idx_r = rows[:, None, :, None].expand(b, c, h, padded.shape[3])
    out = padded.gather(2, idx_r)
    idx_c = cols[:, None, None, :].expand(b, c, h, w)
    return out.gather(3, idx_c).to(images.dtype)


class VisionObs(nn.Module):
    """The policy's observation from proprioception and camera frames.

    ``forward(proprio, images)``: proprio (B, n_obs * proprio_dim) normalised, images
    {camera: (B, n_obs, 3, S, S) uint8} -> (B, obs_dim) with
    ``obs_dim = n_obs * proprio_dim + n_obs * len(cameras) * features``. One encoder per camera, shared
    over the observed frames; the random shift applies in ``train()`` mode only, with the crop offsets
    ``shifts`` (B, cameras, n_obs, 2) when given (``shift_offsets``)."""

    def __init__(self, cameras: tuple[str, ...], image_size: int, n_obs: int, proprio_dim: int,
                 features: int = IMAGE_FEATURES, shift: int = SHIFT_PAD):
        super().__init__()
        self.cameras, self.n_obs, self.proprio_dim, self.shift = tuple(cameras), n_obs, proprio_dim, shift
        self.encoders = nn.ModuleDict({c: ImageEncoder(image_size, features) for c in self.cameras})
        self.obs_dim = n_obs * proprio_dim + n_obs * len(self.cameras) * features

    def forward(self, proprio: torch.Tensor, images: dict[str, torch.Tensor],
                shifts: torch.Tensor | None = None) -> torch.Tensor:
        parts = [proprio]
        for i, c in enumerate(self.cameras):
            x = images[c]
            b = x.shape[0]
            flat = x.reshape(b * self.n_obs, *x.shape[2:])
            if self.training:
                offsets = None if shifts is None else shifts[:, i].reshape(b * self.n_obs, 2)
                flat = random_shift(flat, self.shift, offsets=offsets)
            parts.append(self.encoders[c](flat).reshape(b, -1))
        return torch.cat(parts, 1)
