"""TrainConfig: the single source of the policy's hyper-parameters (and of every default `carf train`
and `carf eval` show in their ``--help``).

The paper's settings (section IV-A: AdamW, lr 1e-5, batch 64, 50 epochs) are the ``paper`` preset.
The defaults differ in learning rate and epochs only, because on a 2-core CPU and a few dozen
episodes lr 1e-5 does not get a flow-matching policy off the ground in a useful time; the
measurement that justifies them is in ``docs/method.md`` ("Why these defaults").
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any

# LAMBDA1: the attraction weight (paper, shared across tasks)
from carf_data.core.defaults import CHUNK_HORIZON, LAMBDA1
from carf_data.core.errors import CarfError

# ---- methods -----------------------------------------------------------------------------------
CARF = "carf"  # L_suc + l1 L_suc|fail + l2 ReLU(sg(L_suc|fail) - L_fail|fail)
SUCCESS_ONLY = "success_only"  # L_suc on successful chunks only
ALL_DATA = "all_data"  # one flow-matching loss over every chunk of every episode, indeterminate ones included
CGFM = "cgfm"  # all-data velocity + a success/failure classifier that guides sampling
ATTRACT_ONLY = "attract_only"  # L_suc + l1 L_suc|fail (ablation: no repulsion)
REPEL_ONLY = "repel_only"  # L_suc + l2 ReLU(sg(L_suc|fail) - L_fail|fail) (ablation: no attraction)
PAPER_METHODS = (CARF, SUCCESS_ONLY, ALL_DATA, CGFM, ATTRACT_ONLY, REPEL_ONLY)
# A peer method from outside the paper, what a LeRobot user would reach for instead of CARF:
RA_BC = "ra_bc"  # reward-aligned BC (LeRobot / SARM): every chunk weighted by its progress delta g (losses.py)
PEER_METHODS = (RA_BC,)
# carf's extensions beyond the paper (docs/method.md section 3, "Extensions"):
CARF_CHUNK = "carf_chunk"  # carf with a per-chunk margin: R = mean_{i in fc} ReLU(sg(L_suc|fail) - e_i)
CARF_SOFT = "carf_soft"  # every chunk of a failed episode, weighted by smooth functions of its importance g
EXTENSIONS = (CARF_CHUNK, CARF_SOFT)
METHODS = PAPER_METHODS + PEER_METHODS + EXTENSIONS

# Methods whose loss treats the failed classes differently: their failed sub-batches are class-balanced.
CLASS_AWARE = (CARF, ATTRACT_ONLY, REPEL_ONLY, CARF_CHUNK, CARF_SOFT)
# Methods with a repulsion term (their runs report how often it is active).
REPELLING = (CARF, REPEL_ONLY, CARF_CHUNK, CARF_SOFT)

# Which chunks of the failed episodes a method trains on, beside the successful episodes' chunks that
# every method shares (chunks.load_chunks): none; `curated`'s progressive and failure-critical ones;
# every chunk of `scores` with carf_soft's weights; every chunk of `scores` (indeterminate included).
FAILED_NONE, FAILED_CURATED, FAILED_SOFT, FAILED_ALL = "none", "curated", "soft", "all"
FAILED_CHUNKS = {SUCCESS_ONLY: FAILED_NONE, CARF: FAILED_CURATED, ATTRACT_ONLY: FAILED_CURATED,
                 REPEL_ONLY: FAILED_CURATED, CARF_CHUNK: FAILED_CURATED, CARF_SOFT: FAILED_SOFT,
                 ALL_DATA: FAILED_ALL, CGFM: FAILED_ALL, RA_BC: FAILED_ALL}

LAMBDA2 = 0.01  # repulsion weight (paper, shared across tasks)
# The repulsion's reference: R = ReLU(m sg(L_suc|fail) - L_fail|fail); m = 1 is the paper's. carf's extension (issue 28):
# with m > 1, R acts until the failure-critical chunks' error is m times the progressive ones' (the table's runs end
# at 3-20 times, where the paper's margin is closed), and R can exceed L_suc|fail.
REPULSION_MARGIN = 1.0

SOFT_WIDTH = 0.25  # carf_soft: w_att = sigmoid((g - tau1) / s), w_rep = sigmoid((tau2 - g) / s), s = 0.25 (tau1 - tau2)

# ra_bc (LeRobot's RA-BC defaults): w = 1 where g > kappa; eps in the soft weight's denominator.
RABC_KAPPA = 0.01
RABC_EPS = 1e-6

# The optimiser budget: a fixed number of steps, the same for every method (epochs are derived from
# it and the number of successful-episode chunks). 2500 is about the 30 epochs of the bundled sample's
# 84 batches before it.
STEPS = 2500

# A camera policy's frames are decoded at the recorded size, at most this (the measurement: carf_train.vision).
IMAGE_SIZE = 64

# TrainConfig's fields that exist only for a camera policy (left out of config.json without a camera).
VISION_FIELDS = ("cameras", "image_size")

# The most of a kind of episode (successful, failed) a run may hold out for `carf eval RUN --dataset DS`.
MAX_HOLDOUT = 0.5

BALANCE_QUOTA = "quota"
BALANCE_UNIFORM = "uniform"


@dataclass
class TrainConfig:
    """Everything that decides a training run. Saved as ``config.json`` in the run folder."""

    method: str = CARF
    # -- data
    horizon: int = CHUNK_HORIZON  # H: actions per chunk
    n_obs: int = 2  # observation = the state at t and the n_obs - 1 steps before it
    pad: str = "repeat_last"  # chunk padding past an episode's end: "repeat_last" | "drop"
    # Every step draws batch_size successful-episode chunks (the same for every method at a seed) and, for
    # a method that uses failed episodes, fail_batch_size of their chunks on top (None: batch_size // 2,
    # the most failed chunks the old class quota put in a batch: two classes at min_class_share 0.25).
    fail_batch_size: int | None = None
    balance: str | None = None  # failed sub-batch: "quota" | "uniform"; None: quota for class-aware methods
    min_class_share: float = 0.25  # quota: each present failed class gets at least this share of the sub-batch
    # -- loss
    lambda1: float = LAMBDA1
    lambda2: float = LAMBDA2
    repulsion_margin: float = REPULSION_MARGIN  # left out of config.json at the paper's 1 (fingerprints as before)
    soft_width: float = SOFT_WIDTH  # carf_soft: sigmoid width as a fraction of tau1 - tau2
    rabc_kappa: float = RABC_KAPPA  # ra_bc: chunks with g above this get weight 1
    # -- model (an MLP with FiLM conditioning, sized for a 2-core CPU)
    hidden: int = 256
    blocks: int = 3
    time_embed: int = 32
    cls_hidden: int = 128  # cgfm classifier width
    # -- optimiser
    lr: float = 1e-3
    weight_decay: float = 1e-4
    batch_size: int = 64  # successful-episode chunks per step, for every method
    steps: int | None = STEPS  # optimiser steps (None: ``epochs`` passes over the successful chunks instead)
    epochs: int | None = None  # only when steps is None (the paper's preset): the budget then depends on N
    grad_clip: float = 1.0
    ema_decay: float = 0.995
    seed: int = 0
    threads: int = 1  # torch CPU threads (0: torch's default); 1 measured fastest on a busy 2-core CPU
    # -- sampling / execution
    flow_steps: int = 10  # Euler steps from noise (t=0) to an action chunk (t=1)
    n_action_steps: int = 8  # receding horizon: execute this many of the H actions, then re-plan
    guidance_scale: float = 1.0  # cgfm only: weight of the classifier gradient at sampling time
    # -- vision (issue 29): the cameras the policy sees, with the proprioceptive state instead of the whole
    # state; empty: a state policy. image_size None: the recorded size, at most vision.IMAGE_SIZE. Both are
    # left out of config.json when no camera is named, so a state run's configuration reads as before.
    cameras: tuple[str, ...] = ()
    image_size: int | None = None
    # -- held out (issue 24): this share of the successful and of the failed episodes is left out of training,
    # the same episodes for every method and seed (chunks.held_out_episodes), for `carf eval RUN --dataset DS`;
    # 0: every episode trains (and offline evaluation is refused). Left out of config.json when 0, so that a
    # run's configuration reads (and fingerprints) as before; the episodes held out are in extra.held_out.
    holdout_fraction: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)  # provenance (dataset, preset), not hyper-parameters

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        self.cameras = tuple(self.cameras)
        if len(set(self.cameras)) != len(self.cameras):
            raise CarfError(f"--camera names a camera twice ({', '.join(self.cameras)})", hint="name each camera once")
        if self.image_size is not None and self.image_size < 8:
            raise CarfError(f"image_size={self.image_size} must be >= 8")
        if self.image_size is not None and not self.cameras:
            raise CarfError("--image-size is the size of the camera frames; it needs --camera",
                            hint="name a camera with --camera, or leave --image-size out")
        if self.method not in METHODS:
            raise CarfError(f"unknown method {self.method!r}", hint=f"use one of {', '.join(METHODS)}")
        if self.pad not in ("repeat_last", "drop"):
            raise CarfError(f"unknown chunk padding {self.pad!r}", hint="use repeat_last or drop")
        if self.balance not in (None, BALANCE_QUOTA, BALANCE_UNIFORM):
            raise CarfError(f"unknown batch balancing {self.balance!r}", hint="use quota or uniform")
        if not 0 < self.n_action_steps <= self.horizon:
            raise CarfError(f"n_action_steps={self.n_action_steps} must be in 1..H={self.horizon}")
        if (self.steps is None) == (self.epochs is None):
            raise CarfError("give the training budget as steps or as epochs, not both (or neither)")
        budget = self.steps if self.steps is not None else self.epochs
        if min(self.n_obs, self.horizon, self.flow_steps, self.batch_size, budget) < 1:
            raise CarfError("n_obs, horizon, flow_steps, batch_size and steps/epochs must be >= 1")
        if self.soft_width <= 0:
            raise CarfError(f"soft_width={self.soft_width} must be > 0")
        if not 0 < self.repulsion_margin < float("inf"):
            raise CarfError(f"repulsion_margin={self.repulsion_margin} must be > 0 and finite",
                            hint="1 is the paper's repulsion")
        if self.fail_batch_size is not None and self.fail_batch_size < 1:
            raise CarfError(f"fail_batch_size={self.fail_batch_size} must be >= 1")
        if not 0 <= self.holdout_fraction <= MAX_HOLDOUT:
            raise CarfError(f"holdout_fraction={self.holdout_fraction} must be in [0, {MAX_HOLDOUT}]",
                            hint="e.g. --holdout-fraction 0.2")

    @property
    def fail_size(self) -> int:
        """Failed-episode chunks per step (0 for a method that trains on successes only)."""
        if FAILED_CHUNKS[self.method] == FAILED_NONE:
            return 0
        return self.fail_batch_size if self.fail_batch_size is not None else max(1, self.batch_size // 2)

    @property
    def balance_mode(self) -> str:
        if self.balance is not None:
            return self.balance
        return BALANCE_QUOTA if self.method in CLASS_AWARE else BALANCE_UNIFORM

    def to_json(self) -> str:
        d = dataclasses.asdict(self)
        if not self.cameras:  # a state policy: the configuration reads (and fingerprints) as before issue 29
            for k in VISION_FIELDS:
                d.pop(k)
        if not self.holdout_fraction:  # nothing held out: as before issue 24's held-out split
            d.pop("holdout_fraction")
        if self.repulsion_margin == REPULSION_MARGIN:  # the paper's margin: as before issue 28's option
            d.pop("repulsion_margin")
        return json.dumps(d, indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        values = {k: v for k, v in d.items() if k in known}
        if values.get("epochs") is not None and "steps" not in values:  # a run folder from before steps
            values["steps"] = None
        return cls(**values)


@dataclass
class EvalConfig:
    """Defaults of `carf eval` (the paper evaluates 100 rollouts per task)."""

    episodes: int = 100
    seed: int = 0
    record: int = 0  # how many rollouts to write as a Rerun recording
    batch_envs: int = 25  # task instances stepped side by side (one policy batch)
    flow_steps: int | None = None  # None: the run's TrainConfig.flow_steps
    n_action_steps: int | None = None  # None: the run's TrainConfig.n_action_steps
    guidance_scale: float | None = None  # cgfm only; None: the run's TrainConfig.guidance_scale
    task: str = "pick_lift"
    threads: int = 1  # torch CPU threads (0: torch's default)
    samples: int = 4  # offline (--dataset): chunks sampled per recorded chunk, each from its own noise


# The paper's optimiser settings (section IV-A): a budget in epochs, so its step count grows with the data.
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {"lr": 1e-5, "batch_size": 64, "epochs": 50, "steps": None, "weight_decay": 1e-2},
    "default": {},
}


def make_config(preset: str = "default", **overrides: Any) -> TrainConfig:
    """The defaults, then a preset's values, then explicit overrides (None means "not given").

    The budget is steps or epochs: an explicit ``epochs`` without ``steps`` switches to epochs, an
    explicit ``steps`` to steps."""
    if preset not in PRESETS:
        raise CarfError(f"unknown preset {preset!r}", hint=f"use one of {', '.join(PRESETS)}")
    given = {k: v for k, v in overrides.items() if v is not None}
    values = {**PRESETS[preset], **given}
    if "epochs" in given and "steps" not in given:
        values["steps"] = None
    elif "steps" in given and "epochs" not in given:
        values["epochs"] = None
    cfg = TrainConfig(**values)
    cfg.extra = {**cfg.extra, "preset": preset}
    return cfg
