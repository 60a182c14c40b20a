"""Synthetic failures beyond gripper flips, still built from successful demonstrations only.

The paper's "random state" augmentation (``synthetic.py``) flips the gripper: a scorer trained on it
learns "a wrong gripper state ends progress", and nothing about *where* the hand is. A grasp a few
centimetres off target closes, lifts and looks like progress to it (the blind spot measured by
``failure_position``). Each kind here perturbs another part of a successful episode, from one onset
step s drawn per variant (the counter-based hash of ``synthetic.perturbation_starts``, salted by
the kind), and, as for the flips, its progress is the source label before s and 0 from s on:

``action_offset``
    the non-gripper action dimensions over a window [s, s + width) move by a constant offset,
    delta = OFFSET_SCALE * sigma * u, u a random unit vector, sigma the per-dimension standard
    deviation of those actions over the successful steps: a motion that leaves the demonstrated path.
``time_shift``
    the actions over the window are the episode's own actions dt steps later or earlier,
    a_t <- a_{clip(t + dt)}, |dt| uniform in [SHIFT_MIN, SHIFT_MAX] steps: the right motion at the
    wrong time (closing before arriving, lifting before closing).
``replay``
    the actions over the window are another successful episode's at the same steps (its last action
    past its end): another scene's motion replayed from this state.
``object_offset`` (needs the state indices of object positions, ``objects``)
    one object's horizontal position in the *state* moves by a random direction times
    U(OBJECT_MIN, OBJECT_MAX) * sigma_xy (sigma_xy: the spread of that object's x, y over the
    successful steps) from s to the episode end: the hand does what it did, but the object is not
    where the hand is. Every step from s on is marked perturbed, so no chunk after s has its
    source's inputs (nothing ambiguous to drop).

A perturbation that does not change the inputs is not a failure: an action kind marks as perturbed
only the window steps whose action moved by more than MIN_CHANGE standard deviations in some
dimension (a time shift during a hold, or a replay of a near-identical motion, changes nothing), and
its progress drops from the first such step; a variant with none keeps its source's labels. The
object_offset state is stored only on the perturbed steps (null: the source's).

Why these scales: they are relative to the data (sigma of the actions, spread of the object over the
demonstrations), not to any failure mode of the simulator, so that a held-out failure is not scored
by a remedy tuned to it. The gripper is left as recorded in every kind here.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from carf_data.label.synthetic import perturbation_starts, variant_rows

FLIP = "flip"  # the paper's gripper flips (carf_data.label.synthetic)
ACTION_OFFSET, TIME_SHIFT, REPLAY, OBJECT_OFFSET = "action_offset", "time_shift", "replay", "object_offset"
KINDS = (FLIP, ACTION_OFFSET, TIME_SHIFT, REPLAY, OBJECT_OFFSET)
NEEDS_OBJECTS = (OBJECT_OFFSET,)

OFFSET_SCALE = 3.0  # action_offset: |delta| in units of the actions' per-dimension sigma
SHIFT_MIN, SHIFT_MAX = 16, 48  # time_shift: |dt| in steps (one to three chunks of H = 16)
# object_offset: |shift| in units of the object's horizontal spread. 0.25-3 (issue 27, docs/method.md §2.7): by the
# rule of issue 16 over four tasks, as the 1-3 before it (LEGACY_OBJECT_SHIFT), and it also covers misses smaller
# than the spread (a grasp a few cm off, the bundled sample's offset mode).
OBJECT_MIN, OBJECT_MAX = 0.25, 3.0
LEGACY_OBJECT_SHIFT = (1.0, 3.0)  # the shift before it was a knob: fingerprints made with it leave it out
MIN_CHANGE = 1.0  # an action step counts as perturbed if some dimension moved by more than this many sigma


@dataclass
class KindVariants:
    """Rows of one kind's variants, in order (episode, variant, step). ``state`` holds the perturbed
    state of the perturbed rows, in order (None when the kind leaves the state alone)."""

    row: np.ndarray
    episode: np.ndarray
    variant: np.ndarray
    step: np.ndarray
    action: np.ndarray
    perturbed: np.ndarray
    progress: np.ndarray
    state: np.ndarray | None = None


def _salt(kind: str) -> int:
    return int.from_bytes(hashlib.sha256(kind.encode()).digest()[:8], "little")


def _uniform(keys: np.ndarray, variants: int, draws: int, seed: int, kind: str) -> np.ndarray:
    """(E * variants, draws) uniforms in [0, 1) from the counter hash (same scheme as the onsets)."""
    big = np.full(len(keys), 1 << 40, np.int64)
    x = perturbation_starts(keys, big, variants, draws, (seed ^ _salt(kind + "/u")) & 0xFFFFFFFFFFFFFFFF)
    return x.astype(np.float64) / float(1 << 40)


def _unit(u: np.ndarray, k: int) -> np.ndarray:
    """Rows of 2k uniforms -> random unit vectors in k dimensions (Box-Muller, then normalised)."""
    r = np.sqrt(-2.0 * np.log(1.0 - u[:, :k]))
    z = r * np.cos(2 * np.pi * u[:, k:2 * k])
    return z / np.maximum(np.linalg.norm(z, axis=1, keepdims=True), 1e-12)


def make_kind(kind: str, action: np.ndarray, progress: np.ndarray, offsets: np.ndarray, keys: np.ndarray, *,
              action_index: int, variants: int, width: int, seed: int = 0, state: np.ndarray | None = None,
              objects: tuple[int, ...] = (), object_shift: tuple[float, float] = (OBJECT_MIN, OBJECT_MAX)
              ) -> KindVariants:
    """``variants`` copies per successful episode of one kind (see the module docstring).

    action (N, D), progress (N,) (and state (N, S) for object_offset) over the concatenated episodes
    ``offsets`` (E + 1); ``keys`` (E,) from ``synthetic.episode_key``; ``objects``: the state index of
    each object's x (x, y at index, index + 1); ``object_shift``: object_offset's (MIN, MAX) |shift| in units of
    the object's horizontal spread."""
    if kind not in KINDS or kind == FLIP:
        raise ValueError(f"unknown kind {kind!r} (kinds here: {', '.join(KINDS[1:])})")
    if variants < 1 or width < 1:
        raise ValueError("variants and width must be >= 1")
    offsets = np.asarray(offsets, np.int64)
    action = np.asarray(action, np.float32)
    lengths, pair_len, pair_row0, pair, step, row = variant_rows(offsets, variants)
    num_eps = len(lengths)
    ep = pair // variants
    onset = perturbation_starts(keys, lengths, variants, 1, (seed ^ _salt(kind)) & 0xFFFFFFFFFFFFFFFF)[:, 0]
    s = onset[pair]
    window = (step >= s) & (step < s + width)
    a = action[row]
    out_state = None
    u = _uniform(keys, variants, 8, seed, kind)  # per variant: 8 draws, enough for every kind
    move = np.ones(action.shape[1], bool)
    move[action_index] = False  # every dimension but the gripper command
    if kind == ACTION_OFFSET:
        sigma = action[:, move].std(0) if len(action) else np.ones(int(move.sum()))
        k = int(move.sum())
        z = _unit(_uniform(keys, variants, 2 * k, seed, kind + "/dir"), k) if k else np.zeros((len(u), 0))
        delta = (OFFSET_SCALE * sigma[None, :] * z).astype(np.float32)  # (pairs, k)
        cols = np.flatnonzero(move)
        a[np.ix_(window, cols)] += delta[pair[window]]
    elif kind == TIME_SHIFT:
        mag = np.floor(SHIFT_MIN + u[:, 0] * (SHIFT_MAX - SHIFT_MIN + 1)).astype(np.int64)
        dt = np.where(u[:, 1] < 0.5, -mag, mag)[pair]
        src = np.clip(step + dt, 0, lengths[ep] - 1)
        a[window] = action[(src + offsets[:-1][ep])[window]]
    elif kind == REPLAY:
        # Another episode: ep + 1 + floor(u * (E - 1)) mod E, never itself when E > 1.
        other = (np.arange(num_eps * variants) // variants + 1 + np.floor(u[:, 0] * max(num_eps - 1, 1)).astype(
            np.int64)) % num_eps if num_eps > 1 else np.zeros(num_eps * variants, np.int64)
        o = other[pair]
        src = offsets[:-1][o] + np.minimum(step, lengths[o] - 1)
        a[window] = action[src[window]]
    else:  # OBJECT_OFFSET
        if state is None or not objects:
            raise ValueError("object_offset needs the state and the object indices")
        state = np.asarray(state, np.float32)
        which = np.asarray(objects, np.int64)[np.minimum((u[:, 0] * len(objects)).astype(np.int64), len(objects) - 1)]
        spread = {i: float(np.sqrt(state[:, i:i + 2].var(0).mean())) for i in set(objects)}
        lo, hi = object_shift
        mag = (lo + u[:, 1] * (hi - lo)) * np.array([spread[int(i)] for i in which])
        ang = 2 * np.pi * u[:, 2]
        perturbed = step >= s
        rows = np.flatnonzero(perturbed)
        out_state = state[row[rows]].copy()
        col = which[pair[rows]]
        out_state[np.arange(len(rows)), col] += (mag * np.cos(ang))[pair[rows]].astype(np.float32)
        out_state[np.arange(len(rows)), col + 1] += (mag * np.sin(ang))[pair[rows]].astype(np.float32)
    if kind != OBJECT_OFFSET:
        sigma = action.std(0) if len(action) else np.ones(action.shape[1])
        sigma = np.where(sigma > 1e-6, sigma, 1.0)
        perturbed = window & (np.abs(a - action[row]) / sigma > MIN_CHANGE).any(1)
    # Progress: the source label before the first perturbed step of the variant, 0 from it on.
    first = np.full(num_eps * variants, np.iinfo(np.int64).max, np.int64)
    np.minimum.at(first, pair[perturbed], step[perturbed])
    p = np.asarray(progress, np.float32)[row]
    p[step >= first[pair]] = 0.0
    return KindVariants(row=row, episode=ep, variant=pair % variants, step=step, action=a, perturbed=perturbed,
                        progress=p, state=out_state)


FLIP_NAME = "syn"  # a flip variant's id is <episode>#syn<v> (as before there were kinds); another kind's <episode>#<kind><v>


def variant_name(kind: str) -> str:
    """The name in a variant id (``<episode>#<name><v>``) of ``kind``'s variants."""
    return FLIP_NAME if kind == FLIP else kind


def kind_of(variant_id: str) -> str:
    """The kind of the variant named ``variant_id`` (``variant_name``'s inverse)."""
    name = variant_id.rsplit("#", 1)[-1].rstrip("0123456789")
    return FLIP if name == FLIP_NAME else name


def parse_kinds(text: str) -> tuple[str, ...]:
    """'flip,object_offset' -> ('flip', 'object_offset'); unknown names raise ValueError."""
    kinds = tuple(k.strip() for k in text.split(",") if k.strip())
    bad = [k for k in kinds if k not in KINDS]
    if bad or not kinds:
        raise ValueError(f"unknown synthetic kind(s) {', '.join(bad) or '(none)'}: choose from {', '.join(KINDS)}")
    return tuple(dict.fromkeys(kinds))

