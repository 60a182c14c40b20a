"""`carf label`'s settings, in a module of their own so that reading the defaults (the CLI's help) imports
neither polars nor pyarrow (the constants come from the modules that use them, which need numpy only)."""

from __future__ import annotations

from dataclasses import dataclass, replace

from carf_data.core.errors import CarfError
from carf_data.label import progress as P
from carf_data.label import subtasks as ST
from carf_data.label import synthetic as SY
from carf_data.label import synthetic_kinds as SK

# The paper's synthetic failures: gripper flips only (`carf label --kinds flip`).
PAPER_KINDS: tuple[str, ...] = (SK.FLIP,)
# carf's default where the objects are known (the mapping's `[fields] objects`, or --objects): chosen in
# docs/method.md §2.7 by the rule of issue 16 (the lowest held-out post-failure progressive rate whose false
# alarms stay within `carf audit`'s budget on every task), with `carf score`'s object-aware state
# (score.config.ScoreConfig.object_state: on by default where these kinds move an object).
OBJECT_KINDS: tuple[str, ...] = (SK.FLIP, SK.OBJECT_OFFSET)


def default_kinds(objects: tuple[int, ...]) -> tuple[str, ...]:
    """The synthetic kinds `carf label` uses when none are given: OBJECT_KINDS where objects are known."""
    return OBJECT_KINDS if objects else PAPER_KINDS


@dataclass(frozen=True)
class LabelConfig:
    """Every knob of `carf label`, with its default (the CLI reads its defaults from here)."""

    beta: float = P.BETA  # eq. (3) curvature; paper: 1
    t0: int = P.T0  # ramp length in steps; paper: 30
    close_threshold: float = ST.CLOSE_THRESHOLD  # hysteresis: closed once g >= this
    open_threshold: float = ST.OPEN_THRESHOLD  # ... open once g <= this
    min_dwell: float = ST.MIN_DWELL_S  # seconds: a gripper state held shorter is chatter (per-episode step rate)
    rescale: bool = True  # stretch each episode's gripper range to 0..1 before thresholding
    min_swing: float = ST.MIN_SWING  # an episode whose gripper moves less than this has K = 1
    variants: int = SY.VARIANTS  # synthetic failures per successful episode
    perturbations: int = SY.PERTURBATIONS  # flipped windows per variant
    width: int = SY.WIDTH  # steps per flipped window (and per window of the action kinds)
    seed: int = 0
    # Which synthetic failures, `variants` of each (carf_data.label.synthetic_kinds.KINDS). None: default_kinds()
    # of the objects (resolved() fills it in before anything records or fingerprints the config).
    kinds: tuple[str, ...] | None = None
    # State index of each object's position x (x, y, z follow): for the object_offset kind and the
    # scorer's object-aware state (`carf score --object-state`). Empty: the state names no object.
    objects: tuple[int, ...] = ()
    # object_offset's |shift|, MIN and MAX in units of the object's horizontal spread over the successful steps.
    object_shift: tuple[float, float] = (SK.OBJECT_MIN, SK.OBJECT_MAX)

    def resolved(self) -> LabelConfig:
        """This config with ``kinds`` filled in (default_kinds of ``objects`` when None)."""
        return self if self.kinds is not None else replace(self, kinds=default_kinds(self.objects))

    def validate(self) -> None:
        def bad(flag: str, why: str) -> CarfError:
            return CarfError(f"--{flag} {why}", hint="see `carf label --help` for the default")

        if not self.beta > 0:
            raise bad("beta", f"must be > 0 (got {self.beta})")
        if self.t0 < 1:
            raise bad("t0", f"must be >= 1 (got {self.t0})")
        if not 0.0 <= self.open_threshold < self.close_threshold <= 1.0:
            raise bad("open-threshold", f"must satisfy 0 <= open ({self.open_threshold}) < close "
                                        f"({self.close_threshold}) <= 1")
        if not self.min_dwell > 0:
            raise bad("min-dwell", f"must be > 0 seconds (got {self.min_dwell})")
        if not 0.0 < self.min_swing <= 1.0:
            raise bad("min-swing", f"must be in (0, 1] (got {self.min_swing})")
        if self.variants < 0:
            raise bad("variants", f"must be >= 0 (got {self.variants})")
        if self.perturbations < 1:
            raise bad("perturbations", f"must be >= 1 (got {self.perturbations})")
        if self.width < 1:
            raise bad("width", f"must be >= 1 (got {self.width})")
        kinds = self.resolved().kinds
        try:
            SK.parse_kinds(",".join(kinds))
        except ValueError as e:
            raise bad("kinds", str(e)) from None
        if any(k in SK.NEEDS_OBJECTS for k in kinds) and not self.objects:
            raise bad("kinds", "object_offset needs the objects' positions: name their state fields in the mapping "
                      "([fields] objects) or give each one's state index (--objects 4)")
        lo, hi = self.object_shift
        if not 0.0 < lo <= hi < float("inf"):
            raise bad("object-shift", f"must be MIN,MAX with 0 < MIN <= MAX (got {lo},{hi})")
        if any(i < 0 for i in self.objects):
            raise bad("objects", f"are state indices and must be >= 0 (got {list(self.objects)})")
