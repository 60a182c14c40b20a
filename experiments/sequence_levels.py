"""Where a sequence policy fails: roll a run out on the experiment's scenes and count, per scene, how many
blocks of the stack are in place (at their level, within the task's XY_TOL of the pad) at the end and at
best, with the tolerance loosened too, and how many scenes ran out of steps.

    python experiments/sequence_levels.py RUN [--scenes 200] [--seed 1000] [--out levels.json]

It uses `carf eval`'s own rollout (carf_train.evaluate.evaluate) with a task that keeps these counts, so
the successes are the evaluation's.
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path

import numpy as np

from carf_train.config import EvalConfig
from carf_train.evaluate import evaluate
from carf_train.sim.sequence import ORDER, XY_TOL, Z_TOL, Sequence

LOOSE_XY = 0.03  # m: twice XY_TOL


class Counted(Sequence):
    """The sequence task, keeping per episode the stack's height in place (best and final)."""

    log: list[dict] = []

    def reset(self, seed):
        state = super().reset(seed)
        self.rec = {"seed": int(seed), "steps": 0, "best": 0}
        Counted.log.append(self.rec)
        return state

    def in_place(self, xy_tol: float = XY_TOL) -> int:
        n = 0
        for level, i in enumerate(ORDER):
            p = self.block_pos(i)
            if np.linalg.norm(p[:2] - self.pad[:2]) > xy_tol or abs(p[2] - self.level_z(level)) > Z_TOL:
                break
            n += 1
        return n

    def step(self, action):
        state = super().step(action)
        r = self.rec
        r["steps"] += 1
        r["final"], r["final_loose"] = self.in_place(), self.in_place(LOOSE_XY)
        r["best"] = max(r["best"], r["final"])
        return state


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--scenes", type=int, default=200)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    Counted.log = []
    ev = evaluate(a.run, "sequence", EvalConfig(episodes=a.scenes, seed=a.seed, threads=1, task="sequence"),
                  task_factory=lambda render=False: Counted(render=render), out=a.run / "eval" / "levels_eval.json")
    log = Counted.log
    max_steps = Sequence.max_steps
    out = {"run": str(a.run), "scenes": a.scenes, "seed": a.seed, "successes": ev.successes,
           "timeouts": sum(r["steps"] >= max_steps for r in log),
           "best_in_place": dict(sorted(Counter(r["best"] for r in log).items())),
           "final_in_place": dict(sorted(Counter(r["final"] for r in log).items())),
           f"final_in_place_within_{LOOSE_XY}m": dict(sorted(Counter(r["final_loose"] for r in log).items())),
           "stacks_within_loose_xy": sum(r["final_loose"] == len(ORDER) for r in log)}
    text = json.dumps(out, indent=1)
    print(text)
    if a.out:
        a.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
