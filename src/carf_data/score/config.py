"""The score stage's settings and the scorer's hyper-parameters, in a module of their own so that reading the
defaults (the CLI's help) imports neither torch nor polars nor pyarrow."""

from __future__ import annotations

from dataclasses import dataclass, field

from carf_data.core import defaults
from carf_data.executor import cluster
from carf_data.label import synthetic_kinds as SK

TAU1_SCALE = 0.25  # c1: tau1 = c1 / K (score.thresholds)
TAU2_SCALE = 0.25  # c2: tau2 = -c2 / K

BLIND_SPOT_EPOCHS = 3  # epochs of each held-out-kind scorer of the estimated blind spot (score.blind_spot)

IMAGE_SIZE = 32  # side of the frames the scorer's image encoder sees (`--camera`; 96-pixel sim frames / 3)


def default_object_state(kinds: tuple[str, ...] | list[str], objects: tuple[int, ...] | list[int]) -> bool:
    """`carf score`'s object-aware state when neither --object-state nor --no-object-state is given: on where
    the dataset's synthetic failures move an object (`carf label`'s default where the objects are known,
    label.config.OBJECT_KINDS; chosen together in docs/method.md §2.7), off for the paper's flips."""
    return bool(objects) and SK.OBJECT_OFFSET in kinds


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


@dataclass(frozen=True)
class ScoreConfig:
    """Everything `carf score` runs with; the CLI reads its defaults from here."""

    scorer: ScorerConfig = field(default_factory=ScorerConfig)
    tau1: float | None = None  # None: the default formula tau1 = c1 / K
    tau2: float | None = None  # None: the default formula tau2 = -c2 / K
    tau1_scale: float = TAU1_SCALE
    tau2_scale: float = TAU2_SCALE
    use_gripper: bool = True  # append `gripper` to the observation
    # Object-aware state: append, for each object `carf label` recorded (the mapping's or --objects), its position
    # minus the end effector's (`ee_pos`), so "the object is in the hand" is one feature away (issue 16).
    # None: default_object_state() of the labelled dataset's kinds (resolved before anything is recorded).
    object_state: bool | None = None
    # The scorer also sees this camera's frame of o_t through a small image encoder (scorer.ImageEncoder).
    camera: str | None = None
    # Train/validate without the synthetic chunks whose inputs equal their source's but whose label is 0
    # (after a flipped window ends): see score_bank.unambiguous.
    drop_ambiguous_synthetic: bool = True
    # The estimated blind spot (score.blind_spot): one extra scorer per synthetic kind, trained without it for
    # blind_spot_epochs epochs; costs nothing on a dataset with a single kind (the paper's flips).
    blind_spot: bool = True
    blind_spot_epochs: int = BLIND_SPOT_EPOCHS
    # Run the inference as Ray tasks, one per group of episodes (an address as in carf_data.executor.cluster); how the
    # work runs, not what it computes: not part of any fingerprint.
    ray: str | None = None
    ray_retries: int = cluster.RETRIES  # re-runs of a task whose worker died, before the run fails (nothing published)
