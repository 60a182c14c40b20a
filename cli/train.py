"""`carf train DS --method M` and `carf eval RUN --task T | --dataset DS`: parse, call carf_train, print.

Defaults come from carf_train.config (TrainConfig, PRESETS, EvalConfig); torch is imported only when a
command runs, so `carf --help` stays fast."""

import os
from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape

from carf_cli.common import JSON_HELP, console, err_console, print_json, progress_bar


def register(app: typer.Typer) -> None:
    """Add `train` and `eval` to the carf app."""
    from carf_train.config import IMAGE_SIZE, METHODS, PRESETS, REPELLING, EvalConfig, TrainConfig

    t = TrainConfig()
    e = EvalConfig()

    def d(value) -> str:  # options left unset take the preset's value, else the TrainConfig default
        return f"(default: {value})"

    @app.command("train")
    def train_cmd(
        dataset: Annotated[Path, typer.Argument(metavar="DS", help="A carf dataset with a `curated` table (after "
                                                "`carf score`).")],
        method: Annotated[str, typer.Option("--method", "-m", help=f"One of: {', '.join(METHODS)}.")] = t.method,
        out: Annotated[Path | None, typer.Option("--out", "-o", help="Run folder. (default: DS/runs/<method>)")] = None,
        seed: Annotated[int, typer.Option(help="Seed of weights, batches and noise: same seed, same run.")] = t.seed,
        preset: Annotated[str, typer.Option(help=f"One of: {', '.join(PRESETS)} (paper: AdamW lr 1e-5, "
                                            "batch 64, 50 epochs).")] = "default",
        steps: Annotated[int | None, typer.Option(help=f"Optimiser steps, the same for every method. "
                                                  f"{d(t.steps)}")] = None,
        epochs: Annotated[int | None, typer.Option(help="Passes over the method's chunks instead of --steps "
                                                   "(the budget then grows with the data).")] = None,
        lr: Annotated[float | None, typer.Option(help=f"AdamW learning rate of the velocity network. {d(t.lr)}")] = None,
        batch_size: Annotated[int | None, typer.Option(help=f"Successful-episode chunks per step and process, "
                                                       f"the same for every method. {d(t.batch_size)}")] = None,
        fail_batch_size: Annotated[int | None, typer.Option(help="Failed-episode chunks per step, on top of "
                                                            "--batch-size (methods that use failed episodes). "
                                                            "(default: half of --batch-size)")] = None,
        n_obs: Annotated[int | None, typer.Option(help=f"Observed steps: t and those before. {d(t.n_obs)}")] = None,
        pad: Annotated[str | None, typer.Option(help=f"Chunks past an episode's end: repeat_last | drop. "
                                                f"{d(t.pad)}")] = None,
        balance: Annotated[str | None, typer.Option(help="Failed sub-batches: quota | uniform. (default: quota for "
                                                    "carf, attract_only, repel_only, carf_chunk, carf_soft; "
                                                    "else uniform)")] = None,
        lambda1: Annotated[float | None, typer.Option(help=f"Attraction weight. {d(t.lambda1)}")] = None,
        lambda2: Annotated[float | None, typer.Option(help=f"Repulsion weight. {d(t.lambda2)}")] = None,
        repulsion_margin: Annotated[float | None, typer.Option(
            help="The repulsion's reference m: R = ReLU(m sg(L_suc|fail) - L_fail|fail); 1 is the paper's, larger "
                 f"lets R act while failure-critical chunks are fitted less than m times worse. {d(t.repulsion_margin)}"
        )] = None,
        hidden: Annotated[int | None, typer.Option(help=f"Velocity network width. {d(t.hidden)}")] = None,
        blocks: Annotated[int | None, typer.Option(help=f"FiLM residual blocks. {d(t.blocks)}")] = None,
        flow_steps: Annotated[int | None, typer.Option(help=f"Euler steps when sampling. {d(t.flow_steps)}")] = None,
        n_action_steps: Annotated[int | None, typer.Option(help=f"Actions run per plan. {d(t.n_action_steps)}")] = None,
        guidance_scale: Annotated[float | None, typer.Option(help=f"cgfm guidance. {d(t.guidance_scale)}")] = None,
        threads: Annotated[int | None, typer.Option(help=f"torch CPU threads, 0: torch's default. "
                                                    f"{d(t.threads)}")] = None,
        camera: Annotated[list[str] | None, typer.Option(
            "--camera", help="A visuomotor policy: it sees this camera's frames (repeat for more) and the "
                             "proprioceptive state ([fields] proprio), not the whole state.")] = None,
        image_size: Annotated[int | None, typer.Option(
            help=f"Frames decoded at this size (--camera). (default: the recorded size, at most {IMAGE_SIZE})")] = None,
        holdout_fraction: Annotated[float, typer.Option(
            help="Leave this share of the successful and of the failed episodes out of training (the same ones "
                 "for every method and seed; named in RUN/config.json), for `carf eval RUN --dataset DS`. "
                 f"(default: {t.holdout_fraction:g}, every episode trains)")] = t.holdout_fraction,
        as_json: Annotated[bool, typer.Option("--json", help=JSON_HELP)] = False,
    ) -> None:
        """Train a flow-matching policy on DS's chunks (after `carf score`): weights, norm stats, config, metrics, curves."""
        from carf_train.config import make_config
        from carf_train.train import default_run, train

        cfg = make_config(preset, method=method, seed=seed, steps=steps, epochs=epochs, lr=lr, batch_size=batch_size,
                          fail_batch_size=fail_batch_size,
                          n_obs=n_obs, pad=pad, balance=balance, lambda1=lambda1, lambda2=lambda2,
                          repulsion_margin=repulsion_margin, hidden=hidden,
                          blocks=blocks, flow_steps=flow_steps, n_action_steps=n_action_steps,
                          guidance_scale=guidance_scale, threads=threads, cameras=tuple(camera or ()) or None,
                          image_size=image_size, holdout_fraction=holdout_fraction or None)
        run = out or default_run(dataset, method)
        if int(os.environ.get("RANK", "0")) != 0:  # under torchrun only rank 0 draws and prints
            train(dataset, run, cfg)
            return
        with progress_bar() as bar:
            r = train(dataset, run, cfg, progress=bar)
        for w in r.warnings or []:
            err_console.print(f"[yellow]warning:[/] {escape(w)}", highlight=False, soft_wrap=True)
        last = r.metrics[-1]
        drawn = r.batch_class_counts or {}
        held = cfg.extra.get("held_out") or {}
        if as_json:
            print_json({"method": cfg.method, "run": str(run), "class_counts": r.class_counts, "steps": r.steps,
                        "epochs": r.epochs, "world_size": r.world_size, "seconds": r.seconds,
                        "samples_per_s": r.samples_per_s, "last_epoch": last, "batch_class_counts": drawn,
                        "repulsion_active": r.repulsion_active, "repulsion_ratio": r.repulsion_ratio,
                        "cameras": list(cfg.cameras), "image_size": cfg.image_size, "held_out": held,
                        "warnings": r.warnings or []})
            return
        terms = "  ".join(f"{k} {last[k]:.4g}" for k in ("loss", "L_suc", "L_suc|fail", "L_fail|fail", "repulsion",
                                                          "classifier") if last.get(k) is not None)
        counts = ", ".join(f"{k} {v}" for k, v in r.class_counts.items() if v)
        procs = f"{r.world_size} processes" if r.world_size > 1 else "1 process"
        console.print(f"trained {cfg.method} on chunks: {counts} ({r.steps} steps = {r.epochs:.1f} epochs, {procs}, "
                      f"{r.seconds:.1f} s, {r.samples_per_s:.0f} samples/s)")
        console.print(f"last epoch: {terms}")
        per = ", ".join(f"{k} {v['mean']:.1f}" for k, v in drawn.get("per_step", {}).items() if v["max"] > 0)
        console.print(f"chunks per step: {per} ({drawn.get('success_batch_size')} successful + "
                      f"{drawn.get('fail_batch_size')} failed-episode chunks)")
        if cfg.method in REPELLING and r.repulsion_active is not None:
            if r.repulsion_active == 0.0:
                err_console.print("note: the repulsion was 0 in every batch (L_fail|fail stayed above "
                                  "L_suc|fail): on this data it trained like its attraction-only twin",
                                  highlight=False)
            else:
                console.print(f"repulsion active in {100 * r.repulsion_active:.1f}% of batches, "
                              f"mean lambda2 R / L_suc {r.repulsion_ratio:.2e}")
        if cfg.cameras:
            console.print(f"cameras: {', '.join(cfg.cameras)} at {cfg.image_size} px")
        if held:
            console.print(f"held out for `carf eval RUN --dataset DS`: {len(held.get('success', []))} successful, "
                          f"{len(held.get('failed', []))} failed episodes (listed in {run / 'config.json'})",
                          highlight=False, soft_wrap=True)
        console.print(f"run: {run}")

    @app.command("eval")
    def eval_cmd(
        run: Annotated[Path, typer.Argument(help="A run folder written by `carf train`.")],
        task: Annotated[str | None, typer.Option("--task", "-t", help=f"MuJoCo task (see `carf sim`): closed-loop "
                                                 f"rollouts. (default: {e.task}, unless --dataset)")] = None,
        dataset: Annotated[Path | None, typer.Option(
            "--dataset", "-d", metavar="DS", help="Offline instead, no simulator: the policy's sampled chunks against "
            "the recorded ones of the run's held-out episodes of DS, the dataset it trained on (`carf train "
            "--holdout-fraction`).")] = None,
        episodes: Annotated[int, typer.Option("--episodes", "-n", help="Closed-loop rollouts.")] = e.episodes,
        seed: Annotated[int, typer.Option(help="Initial conditions (offline: the sampling noise): the same for "
                                               "every method.")] = e.seed,
        record: Annotated[int, typer.Option(help="Write this many rollouts as a Rerun .rrd.")] = e.record,
        batch_envs: Annotated[int, typer.Option(help="Task instances stepped side by side.")] = e.batch_envs,
        samples_per_chunk: Annotated[int, typer.Option(help="--dataset: chunks sampled per recorded chunk, each "
                                                       "from its own noise.")] = e.samples,
        flow_steps: Annotated[int | None, typer.Option(help="Euler steps. (default: the run's)")] = None,
        n_action_steps: Annotated[int | None, typer.Option(help="Actions per plan. (default: the run's)")] = None,
        guidance_scale: Annotated[float | None, typer.Option(help="cgfm only. (default: the run's)")] = None,
        out: Annotated[Path | None, typer.Option("--out", "-o", help="Result JSON. (default: RUN/eval/<task>_seed<S>"
                                                 ".json; with --dataset RUN/eval/offline_seed<S>.json)")] = None,
        threads: Annotated[int, typer.Option(help="torch CPU threads, 0: torch's default.")] = e.threads,
        as_json: Annotated[bool, typer.Option("--json", help=JSON_HELP)] = False,
    ) -> None:
        """Roll a trained policy out in a MuJoCo task: success rate with a Wilson 95% interval, saved as JSON;
        or, with --dataset, compare its chunks with recorded episodes it did not train on (no simulator)."""
        from carf_data.core.errors import CarfError

        if task is not None and dataset is not None:
            raise CarfError("give --task (closed loop in a simulator) or --dataset (offline, on recorded "
                            "episodes), not both", hint="see `carf eval --help`")
        cfg = EvalConfig(episodes=episodes, seed=seed, record=record, batch_envs=batch_envs, flow_steps=flow_steps,
                         n_action_steps=n_action_steps, guidance_scale=guidance_scale, task=task or e.task,
                         threads=threads, samples=samples_per_chunk)
        if dataset is not None:
            _offline(run, dataset, cfg, out, as_json)
            return
        from carf_train.evaluate import evaluate

        with progress_bar() as bar:
            r = evaluate(run, cfg.task, cfg, progress=bar, out=out)
        if as_json:
            from dataclasses import asdict

            print_json(asdict(r))
            return
        lo, hi = r.wilson95
        console.print(f"{r.method} on {r.task}: {r.successes}/{r.episodes} = {100 * r.success_rate:.1f}% "
                      f"(Wilson 95% {100 * lo:.1f}-{100 * hi:.1f}%), seed {r.seed}, {r.steps_per_s:.0f} steps/s")
        tm = r.timing or {}
        if tm.get("render_s"):
            console.print(f"per step: policy {tm['policy_ms_per_step']:.2f} ms, sim {tm['sim_ms_per_step']:.2f} ms, "
                          f"render {tm['render_ms_per_step']:.2f} ms")
        if r.recording:
            err_console.print(f"rollouts: {r.recording} (open with `rerun {r.recording}`)")
        console.print(f"saved: {r.saved}")


def _offline(run: Path, dataset: Path, cfg, out: Path | None, as_json: bool) -> None:
    """`carf eval RUN --dataset DS`: the offline numbers (carf_train.offline_eval), printed."""
    import json

    from carf_train.offline_eval import offline_evaluate

    r = offline_evaluate(run, dataset, cfg, out=out)
    if as_json:
        print_json(json.loads(r.to_json()))
        return
    s = r.success
    dims = " ".join(f"{x:.3f}" for x in s["rmse_per_dim"])
    console.print(f"{r.method} offline on {r.dataset}, {len(s['episodes'])} held-out successful episodes "
                  f"({s['chunks']} chunks x {r.samples} samples, seed {r.seed}): action RMSE {s['rmse']:.3f} "
                  f"(mean-action predictor {s['baseline_rmse']:.3f}), in training stds", highlight=False,
                  soft_wrap=True)
    console.print(f"  per action dimension: {dims}", highlight=False, soft_wrap=True)
    f = r.failed
    if f is None:
        console.print("  failed episodes: none held out (the run holds out failed episodes only when the dataset "
                      "has 2 or more)", highlight=False, soft_wrap=True)
    else:
        def part(c: str) -> str:
            v = f[c]
            return "no chunks" if v["rmse"] is None else f"{v['rmse']:.3f} over {v['chunks']} chunks"

        ratio = "n/a" if f["ratio"] is None else f"{f['ratio']:.2f}"
        base = "n/a" if f["baseline_ratio"] is None else f"{f['baseline_ratio']:.2f}"
        console.print(f"{len(f['episodes'])} held-out failed episodes: RMSE to the recorded chunk at failure-critical "
                      f"chunks {part('failure_critical')}, at progressive chunks {part('progressive')}; "
                      f"ratio failure-critical / progressive {ratio} (mean-action predictor {base}; higher: further "
                      "from what failed)", highlight=False, soft_wrap=True)
    console.print(f"saved: {r.saved}")
