"""The scorer's hyper-parameters, in a module of their own so that reading the defaults (the CLI's
help, the score stage's config) does not import torch."""

from __future__ import annotations

from dataclasses import dataclass

from carf_data.core import defaults

IMAGE_SIZE = 32  # side of the frames the scorer's image encoder sees (`--camera`; 96-pixel sim frames / 3)


@dataclass(frozen=True)
class ScorerConfig:
    """Scorer hyper-parameters (paper section IV-A where it gives them)."""

    horizon: int = defaults.CHUNK_HORIZON  # H actions in, H progress values out
    hidden: int = 256  # width of the two hidden layers (the paper does not give it)
    lr: float = 3e-4  # AdamW learning rate (paper)
    weight_decay: float = 0.01  # AdamW default
    batch_size: int = 64  # paper
    epochs: int = 10  # paper
    val_share: float = 0.2  # share of successful episodes (with their synthetic variants) held out
    seed: int = 0
