"""`carf eval RUN --task T --episodes N --seed S`: closed-loop rollouts of a trained policy in a
MuJoCo task, success rate with a Wilson 95% interval.

Same initial conditions for every method: episode i of seed S starts from ``task.reset(s_i)``
with ``s_i = SeedSequence(S).generate_state(N)[i]``, which depends on (S, i) only, never on the
run; the policy's sampling noise comes from a generator per episode seeded with s_i as well, so
an episode's rollout does not depend on the batch it runs in, and all methods share the noise.

Episodes run side by side in groups of ``batch_envs`` task instances so that the policy samples
one batch of chunks for all of them at each re-plan (receding horizon: ``n_action_steps`` of the H
actions, then re-plan). An episode ends at its first success or after ``task.max_steps`` steps.

A **camera run** (``carf train --camera``) sees what training showed it: every task instance renders
each of its cameras (by the recordings' names: ``front``, ``wrist``, the task's ``cameras``) at the
recorded frame size, every ``every`` control steps as the recordings had frames (the run's
``extra.vision``), before acting, as ``carf sim record`` does; each rendered frame is encoded as the
training frames were stored (``camera.encode_like``: the same JPEG quantization tables
and chroma subsampling) and decoded by the same ``frames.decode`` to the run's image size; a step sees
the latest frame, as in training. The recorded rollouts show these decoded frames, what the policy saw
(two cameras side by side, in the run's order).
The result's ``timing`` splits the wall time into policy (planning), simulation and rendering
(render + encode + decode), per control step of one episode.
"""

from __future__ import annotations

import json
import os
import time
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file

from carf_data.core import outputs
from carf_data.core.errors import CarfError
from carf_data.core.intervals import WILSON_Z, wilson_interval  # noqa: F401 - carf_train's name for it
from carf_train.cgfm import guided_velocity
from carf_train.chunks import NormStats
from carf_train.config import CGFM, EvalConfig, TrainConfig
from carf_train.policy import RecedingHorizon, euler_sample
from carf_train.train import FlowModel


def episode_seeds(seed: int, episodes: int) -> list[int]:
    """The initial-condition seed of each episode: a function of (seed, episode index) only."""
    return [int(s) for s in np.random.SeedSequence(seed).generate_state(episodes)]


class Policy:
    """A trained run, ready to act: raw state history (E, n_obs, state_dim) (and, for a camera run,
    the frames {camera: (E, n_obs, 3, S, S) uint8}) -> raw chunk (E, H, action_dim)."""

    def __init__(self, run: str | os.PathLike, flow_steps: int | None = None, guidance_scale: float | None = None,
                 weights: str = "model.safetensors"):
        run = Path(run)
        for name in ("config.json", weights, "norm.safetensors"):
            if not (run / name).is_file():
                raise CarfError(f"is not a training run (no {name})", path=str(run),
                                hint="train one with `carf train DS --method M --out RUN`")
        self.cfg = TrainConfig.from_dict(json.loads((run / "config.json").read_text()))
        self.norm = NormStats.load(run / "norm.safetensors")
        self.state_dim, self.action_dim = int(self.cfg.extra["state_dim"]), int(self.cfg.extra["action_dim"])
        vision = self.cfg.extra.get("vision") or {}
        if self.cfg.cameras and not vision.get("cameras"):
            raise CarfError("is a camera run without the cameras' codec in config.json", path=str(run),
                            hint="train it again with this carf version")
        cols = vision.get("proprio_columns")
        self.columns = None if cols is None else torch.as_tensor(cols, dtype=torch.long)  # None: the whole state
        self.camera_info: dict[str, Any] = vision.get("cameras") or {}
        obs_width = self.state_dim if self.columns is None else len(self.columns)
        self.model = FlowModel(self.cfg, self.cfg.n_obs * obs_width, self.action_dim)
        self.model.load_state_dict(load_file(str(run / weights)))
        self.model.eval().requires_grad_(False)
        self.flow_steps = self.cfg.flow_steps if flow_steps is None else flow_steps
        scale = self.cfg.guidance_scale if guidance_scale is None else guidance_scale
        self.velocity = self.model.velocity
        if self.cfg.method == CGFM:
            self.velocity = guided_velocity(self.model.velocity, self.model.classifier, scale)
        self.generator = torch.Generator().manual_seed(0)  # only used when plan() is given no noise

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(self.cfg.cameras)

    def plan(self, history: torch.Tensor, x0: torch.Tensor | None = None,
             images: dict[str, torch.Tensor] | None = None) -> torch.Tensor:
        """Chunks for a batch of raw state histories (and, for a camera run, frame histories);
        ``x0``: the initial noise (drawn if None)."""
        obs = self.norm.norm_state(history.float())
        if self.columns is not None:
            obs = obs[..., self.columns]
        obs = obs.flatten(1)
        if self.cameras:
            if images is None:
                raise ValueError("a camera policy plans from frames too")
            with torch.no_grad():
                obs = self.model.observe({"obs": obs, "images": images})  # encoded once per plan, not per Euler step
        x = euler_sample(self.velocity, obs, (self.cfg.horizon, self.action_dim), self.flow_steps, self.generator,
                         x0=x0)
        return self.norm.denorm_action(x)


@dataclass
class EvalResult:
    run: str
    method: str
    task: str
    seed: int
    episodes: int
    successes: int
    success_rate: float
    wilson95: tuple[float, float]
    steps: int
    seconds: float
    steps_per_s: float
    per_episode: list[bool] = field(default_factory=list)
    episode_steps: list[int] = field(default_factory=list)
    initial_seeds: list[int] = field(default_factory=list)
    recording: str | None = None
    saved: str | None = None
    timing: dict[str, float] | None = None  # seconds in policy / sim / render (+ per control step of one episode)

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2)


def _default_factory(task: str, image_size: int = 96) -> Callable[[bool], Any]:
    from carf_train.sim import make_task

    try:
        make_task(task, render=False)  # fail now, with the list of tasks, rather than inside the loop
    except (ValueError, KeyError, ImportError) as e:
        raise CarfError(f"cannot make task {task!r}: {e}") from None
    return lambda render=False: make_task(task, render=render, image_size=image_size)


def evaluate(run: str | os.PathLike, task: str, cfg: EvalConfig | None = None, progress=None,
             task_factory: Callable[[bool], Any] | None = None, out: str | os.PathLike | None = None) -> EvalResult:
    """Roll the run's policy out in ``task`` for ``cfg.episodes`` episodes; save and return the result.

    ``task_factory(render)`` builds one task instance (default: ``carf_train.sim.make_task``); the
    recorded episodes run in instances made with ``render=True`` and log their camera frames;
    the JSON goes to ``out`` (default ``RUN/eval/<task>_seed<S>.json``)."""
    cfg = cfg or EvalConfig()
    if min(cfg.episodes, cfg.batch_envs, 1 if cfg.flow_steps is None else cfg.flow_steps) < 1:
        raise CarfError("--episodes, --batch-envs and --flow-steps must be >= 1")
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    run = Path(run)
    out = Path(out) if out else run / "eval" / f"{task}_seed{cfg.seed}.json"
    blocked = next((p for p in out.parents if p.exists() and not p.is_dir()), None)
    if blocked is not None:  # checked before the rollouts, not after them
        raise CarfError("is a file, so the result JSON cannot go inside it", path=str(blocked),
                        hint="pass another --out")
    if out.is_dir():
        raise CarfError("is a folder; --out names the result JSON file", path=str(out), hint="e.g. --out RUN/eval.json")
    outputs.claim_file(out, "--out", ours=_is_result)  # an earlier result is replaced, a file of the user's never
    if cfg.record > 0:
        outputs.claim_file(out.with_suffix(".rrd"), "the recording (--out with .rrd)",
                           ours=lambda p: _is_result(out) and Path(json.loads(out.read_text()).get("recording")
                                                                   or "").name == p.name)
    policy = Policy(run, cfg.flow_steps, cfg.guidance_scale)
    eyes = Eyes(policy, task, run) if policy.cameras else None
    if cfg.record > 0 or eyes is not None:
        os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; read when mujoco is first imported
    factory = task_factory or _default_factory(task, eyes.render_size if eyes is not None else 96)
    n_act = policy.cfg.n_action_steps if cfg.n_action_steps is None else cfg.n_action_steps
    if not 0 < n_act <= policy.cfg.horizon:
        raise CarfError(f"--n-action-steps {n_act} must be in 1..H={policy.cfg.horizon}", path=str(run))
    seeds = episode_seeds(cfg.seed, cfg.episodes)
    success = np.zeros(cfg.episodes, bool)
    ep_steps = np.zeros(cfg.episodes, np.int64)
    recorded: list[dict[str, np.ndarray]] = []
    if eyes is not None:  # every instance renders: the policy sees its camera
        envs = [eyes.make(factory) for _ in range(min(cfg.batch_envs, cfg.episodes))]
        rec_envs = envs[:min(cfg.record, cfg.episodes)]  # their recordings show the policy's frames
    else:
        envs = [factory(False) for _ in range(min(cfg.batch_envs, cfg.episodes))]
        rec_envs = [_render_env(factory) for _ in range(min(cfg.record, cfg.episodes))]
    _check_dims(envs[0], policy, task, run)
    t_policy = t_sim = t_render = 0.0
    bar = progress.add_task(f"eval {policy.cfg.method} on {task}", total=cfg.episodes) if progress else None
    start = time.perf_counter()
    for g0 in range(0, cfg.episodes, len(envs)):
        ids = list(range(g0, min(g0 + len(envs), cfg.episodes)))
        group = [rec_envs[i] if i < len(rec_envs) else envs[k] for k, i in enumerate(ids)]
        first = [env.reset(seeds[i]) for env, i in zip(group, ids, strict=True)]
        states = torch.from_numpy(np.stack(first).astype(np.float32))
        # Each episode draws its sampling noise from its own generator: its rollout does not depend on
        # which episodes share its batch, and every method sees the same noise (common random numbers).
        gens = [torch.Generator().manual_seed(seeds[i]) for i in ids]
        shape = (policy.cfg.horizon, policy.action_dim)

        def plan(history: torch.Tensor, images: dict[str, torch.Tensor] | None = None, gens=gens,
                 shape=shape) -> torch.Tensor:
            return policy.plan(history, torch.stack([torch.randn(shape, generator=g) for g in gens]), images)

        rh = RecedingHorizon(plan, policy.cfg.n_obs, n_act)
        done = np.zeros(len(ids), bool)
        seen = None
        if eyes is not None:
            t0 = time.perf_counter()
            seen = eyes.look(group, done)
            t_render += time.perf_counter() - t0
        rh.reset(states, seen)
        keep = [k for k, i in enumerate(ids) if i < cfg.record]
        # per recorded episode: states, actions, frames, ee positions (copies: `states` is updated in place)
        traj = {k: ([states[k].numpy().copy()], [], [_frame(group[k]) if eyes is None else eyes.frame(seen, k)],
                    [_ee(group[k])]) for k in keep}
        max_steps = int(group[0].max_steps)
        for t in range(max_steps):
            if eyes is not None and t > 0:
                if t % eyes.every == 0:  # a new frame, as the recordings had them; else the latest one
                    t0 = time.perf_counter()
                    seen = eyes.look(group, done, seen)
                    t_render += time.perf_counter() - t0
                for k in traj:
                    if not done[k]:  # frame_t pairs with state_t and action_t
                        traj[k][2].append(eyes.frame(seen, k))
            t0 = time.perf_counter()
            actions = rh.act(states, seen).numpy()
            t1 = time.perf_counter()
            t_policy += t1 - t0
            for k, env in enumerate(group):
                if done[k]:
                    continue  # finished episodes keep their last state; the batch stays whole
                states[k] = torch.from_numpy(np.asarray(env.step(actions[k]), np.float32))
                ep_steps[ids[k]] += 1
                if k in traj:
                    traj[k][0].append(states[k].numpy().copy())
                    traj[k][1].append(actions[k].copy())
                    if eyes is None:  # a camera run's frames: what the policy saw, above
                        traj[k][2].append(_frame(env))
                    traj[k][3].append(_ee(env))
                if env.success():
                    done[k] = True
            t_sim += time.perf_counter() - t1
            if done.all():
                break
        success[ids] = done
        for k in keep:
            st, ac, frames, ee = traj[k]
            n = len(ac)  # state_t, frame_t, ee_t pair with action_t; the final state closes the list
            recorded.append({"episode": ids[k], "states": np.stack(st[:n]) if n else np.stack(st),
                             "actions": np.stack(ac) if n else np.zeros((0, policy.action_dim)),
                             "frames": frames[:max(n, 1)], "ee": ee[:max(n, 1)],
                             "success": bool(done[k]), "media_type": "image/jpeg" if eyes is None else "image/png"})
        if bar is not None:
            progress.advance(bar, len(ids))
    seconds = time.perf_counter() - start
    k = int(success.sum())
    lo, hi = wilson_interval(k, cfg.episodes)
    total = int(ep_steps.sum())
    result = EvalResult(str(run), policy.cfg.method, task, cfg.seed, cfg.episodes, k, k / cfg.episodes, (lo, hi),
                        total, seconds, total / max(seconds, 1e-9), success.tolist(), ep_steps.tolist(), seeds,
                        timing=_timing(t_policy, t_sim, t_render, total, cfg.episodes, len(envs)))
    out.parent.mkdir(parents=True, exist_ok=True)
    if recorded:
        rrd = out.with_suffix(".rrd")
        write_recording(rrd, recorded, policy.cfg.method, task, float(getattr(group[0], "control_hz", 20.0)))
        result.recording = str(rrd)
    result.saved = str(out)
    out.write_text(result.to_json())
    outputs.add_files([out, *([Path(result.recording)] if result.recording else [])])
    return result


def _timing(policy: float, sim: float, render: float, steps: int, episodes: int, batch: int) -> dict[str, float]:
    """Where the rollouts' time went: seconds in all, and milliseconds per control step of one episode
    (a batched step of ``batch`` episodes shares one plan and one render pass)."""
    per = 1e3 / max(steps, 1)
    return {"policy_s": policy, "sim_s": sim, "render_s": render, "policy_ms_per_step": policy * per,
            "sim_ms_per_step": sim * per, "render_ms_per_step": render * per, "batch_envs": batch}


class Eyes:
    """A camera run's view of the task: renders, encodes and decodes the frames the policy sees (module
    docstring), {camera: (E, 3, S, S) uint8} for a group of task instances."""

    def __init__(self, policy: Policy, task: str, run: Path):
        info = policy.camera_info
        self.task, self.run = task, run
        self.cameras = tuple(policy.cameras)
        self.codecs = {c: info[c]["codec"] for c in self.cameras}
        sizes = {tuple(int(v) for v in self.codecs[c]["size"]) for c in self.cameras}
        every = {int(info[c].get("every", 1)) for c in self.cameras}
        if len(sizes) > 1 or len(every) > 1:
            seen = ", ".join(f"{c}: {self.codecs[c]['size']} every {info[c].get('every', 1)}" for c in self.cameras)
            raise CarfError(f"the run's cameras were recorded at different sizes or rates ({seen}); a task renders "
                            "every camera at one size and rate", path=str(run),
                            hint="evaluate on a task recorded with these cameras")
        (w, h), = sizes
        if w != h:
            raise CarfError(f"the run's frames are {w}x{h}; the task renders square frames",
                            path=str(run), hint="evaluate on a task recorded with this camera")
        self.render_size, self.every = int(w), every.pop()
        self.size = int(policy.cfg.image_size)

    def make(self, factory: Callable[[bool], Any]) -> Any:
        try:
            env = factory(True)
        except Exception as e:  # noqa: BLE001 - mujoco raises FatalError without GL
            raise CarfError(f"cannot render the task ({e}), which a camera policy needs",
                            hint="set MUJOCO_GL=egl or osmesa before starting") from None
        has = tuple(getattr(env, "cameras", ()))
        missing = [c for c in self.cameras if c not in has]
        if missing:
            env.close()
            raise CarfError(f"the run sees camera(s) {', '.join(self.cameras)}; task {self.task} renders "
                            f"{', '.join(has) or 'none'}, not {', '.join(missing)}", path=str(self.run),
                            hint="evaluate on the task whose recordings the run was trained on "
                                 "(`carf sim record --camera` names them)")
        return env

    def look(self, group: list[Any], done: np.ndarray, seen: dict[str, torch.Tensor] | None = None
             ) -> dict[str, torch.Tensor]:
        """The current frames of the instances not done (a finished one keeps its last frame)."""
        from carf_data.core import frames as F
        from carf_train.camera import encode_like

        live = [k for k in range(len(group)) if not done[k]]
        out = {}
        for c in self.cameras:
            decoded = torch.from_numpy(F.decode(
                [encode_like(np.asarray(group[k].render(c)), self.codecs[c]) for k in live], self.size))
            if seen is None:
                out[c] = decoded
            else:
                out[c] = seen[c].clone()
                out[c][live] = decoded
        return out

    def frame(self, seen: dict[str, torch.Tensor], k: int) -> bytes:
        """Instance k's current frame as the policy sees it, PNG-encoded (lossless) for the recording."""
        import io

        from PIL import Image

        buf = io.BytesIO()
        view = np.concatenate([seen[c][k].permute(1, 2, 0).numpy() for c in self.cameras], axis=1)
        Image.fromarray(view).save(buf, format="PNG")
        return buf.getvalue()


def _is_result(path: Path) -> bool:
    """Whether ``path`` holds an earlier `carf eval` result (which a new one may replace)."""
    try:
        d = json.loads(path.read_text())
    except (OSError, ValueError):
        return False
    return isinstance(d, dict) and {"method", "task", "successes", "episodes", "success_rate"} <= d.keys()


def _render_env(factory: Callable[[bool], Any]) -> Any:
    """A task instance that renders, or one that does not if no OpenGL context can be made here."""
    try:
        return factory(True)
    except Exception as e:  # noqa: BLE001 - mujoco raises FatalError without GL: record without frames
        warnings.warn(f"cannot render ({e}); recording rollouts without camera frames "
                      "(set MUJOCO_GL=egl or osmesa before starting)", stacklevel=3)
        return factory(False)


def _frame(env: Any) -> bytes | None:
    """The task camera's current frame as JPEG, if the task renders (``render()``, made with render=True)."""
    if getattr(env, "_renderer", None) is None or not hasattr(env, "render"):
        return None
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.asarray(env.render())).save(buf, format="JPEG", quality=80)
    return buf.getvalue()


def _ee(env: Any) -> np.ndarray | None:
    return np.asarray(env.ee_pos(), np.float32) if hasattr(env, "ee_pos") else None


def _check_dims(env: Any, policy: Policy, task: str, run: Path) -> None:
    if int(env.state_dim) != policy.state_dim or int(env.action_dim) != policy.action_dim:
        raise CarfError(f"task {task} has state/action dims {env.state_dim}/{env.action_dim} but the policy was "
                        f"trained on {policy.state_dim}/{policy.action_dim}", path=str(run),
                        hint="evaluate on the task the training data was recorded in")


def write_recording(path: Path, rollouts: list[dict[str, Any]], method: str, task: str, control_hz: float) -> None:
    """Write rollouts as a Rerun recording, per episode on a ``step`` timeline (and ``time``, in
    seconds at the task's control rate): the state and action vectors as scalar series, the camera
    frames (JPEG) and the end-effector position and path in 3-D, where the task provides them."""
    import rerun as rr

    rec = rr.RecordingStream("carf_eval", recording_id=f"{method}-{task}-{path.stem}")
    rec.save(str(path))
    for r in rollouts:
        base = f"rollouts/episode_{r['episode']:03d}"
        for name in ("states", "actions"):
            x = np.asarray(r[name], np.float64)
            if len(x) == 0:
                continue
            steps = np.arange(len(x))
            rec.send_columns(f"{base}/{name[:-1]}",
                             indexes=[rr.TimeColumn("step", sequence=steps),
                                      rr.TimeColumn("time", duration=steps / control_hz)],
                             columns=rr.Scalars.columns(scalars=x.reshape(-1)).partition([x.shape[1]] * len(x)))
        n = len(r["actions"])
        steps = np.arange(n)
        index = [rr.TimeColumn("step", sequence=steps), rr.TimeColumn("time", duration=steps / control_hz)]
        frames = r["frames"][:n]
        if n and all(f is not None for f in frames):
            media = r.get("media_type", "image/jpeg")  # PNG: a camera run's frames, as its policy saw them
            rec.send_columns(f"{base}/camera", indexes=index,
                             columns=rr.EncodedImage.columns(blob=frames, media_type=[media] * n))
        ee = r["ee"][:n]
        if n and all(e is not None for e in ee):
            ee = np.stack(ee)
            rec.send_columns(f"{base}/ee", indexes=index,
                             columns=rr.Points3D.columns(positions=ee).partition([1] * n))
            rec.log(f"{base}/ee_path", rr.LineStrips3D([ee]), static=True)
        rec.log(f"{base}/success", rr.TextDocument(f"success: {r['success']}"), static=True)
    rec.flush()
    rec.disconnect()
