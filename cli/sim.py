"""`carf sim record`: record scripted-expert episodes (and injected failures) of a MuJoCo task as MCAP."""

from __future__ import annotations

from pathlib import Path

import typer

from carf_cli import common


def register(app: typer.Typer) -> None:
    """Add `carf sim ...` to the carf app."""
    from carf_train.sim.failures import FailureConfig
    from carf_train.sim.recorder import RecordConfig

    d, fd = RecordConfig(), FailureConfig()
    sim = typer.Typer(name="sim", help="MuJoCo tasks: record expert and failed episodes as ROS 2 MCAP.",
                      no_args_is_help=True)

    @sim.command("record")
    def record(
        task: str = typer.Option(..., "--task", "-t", help="Task name: pick_lift, pick_place, sequence or metaworld/<env>-v3."),
        out: Path = typer.Option(..., "--out", "-o", help="Output folder (success/, failure/, mapping.toml)."),
        success: int = typer.Option(10, "--success", "-s", help="Successful expert episodes to record."),
        failures: int = typer.Option(0, "--failures", "-f", help="Episodes with an injected failure."),
        natural: int = typer.Option(0, "--natural", help="Natural failures: episodes a near-miss expert "
                                    "(grasp and place points off by --natural-sigma) fails by itself."),
        natural_sigma: float = typer.Option(d.natural_grasp_sigma, "--natural-sigma",
                                            help="The near-miss expert's grasp-point error, m (std per axis)."),
        seed: int = typer.Option(d.seed, "--seed", help="Base seed (success i uses seed+i, failure j seed+100000+j, "
                                 "natural failure k seed+200000+k)."),
        mode: str = typer.Option(fd.mode, "--mode", help="After a failure: 'continue' to the time limit or 'stop' soon after."),
        stop_after: int = typer.Option(fd.stop_after, "--stop-after", help="Steps kept after a failure in stop mode."),
        kinds: str = typer.Option("", "--failure-kinds", help="Comma-separated failure kinds (default: all the task supports, "
                                  "in turn, except the keypoint perturbations translation, close_early, close_late and "
                                  "open_early, which are recorded only when named; docs/sim.md)."),
        translation: str = typer.Option(f"{fd.translation_min},{fd.translation_max}", "--translation-range",
                                        help="MIN,MAX: the size of a `translation` keypoint perturbation, m."),
        images: bool = typer.Option(d.images, "--images/--no-images", help="Record camera frames."),
        camera: list[str] | None = typer.Option(None, "--camera", help="A camera to record (repeat for more): front "
                                                 "or wrist, the gripper's eye-in-hand view (MetaWorld: front only). "
                                                 f"(default: {', '.join(d.cameras)})"),
        image_size: int = typer.Option(d.image_size, "--image-size", help="Camera image side (pixels)."),
        image_hz: float = typer.Option(d.image_hz, "--image-hz", help="Camera rate (Hz), at most the control rate."),
        jpeg_quality: int = typer.Option(d.jpeg_quality, "--jpeg-quality", help="JPEG quality."),
        noise: float | None = typer.Option(d.noise, "--noise",
                                           help="Expert action noise std in m. (default: the expert's own)"),
        as_json: bool = typer.Option(False, "--json", help=common.JSON_HELP),
    ) -> None:
        """Record N successful and M failed episodes of a task, one MCAP per episode, plus mapping.toml."""
        from dataclasses import replace

        from carf_data.core.errors import CarfError
        from carf_train.sim import FAILURE_KINDS, TASKS
        from carf_train.sim.recorder import record as run_record

        if not task.startswith("metaworld/") and task not in TASKS:
            raise CarfError(f"unknown task {task!r}", hint=f"choose from {', '.join(TASKS)} or metaworld/<env>-v3")
        if mode not in ("continue", "stop"):
            raise CarfError(f"unknown --mode {mode!r}", hint="use 'continue' or 'stop'")
        kind_list = tuple(k.strip() for k in kinds.split(",") if k.strip())
        bad = [k for k in kind_list if k not in FAILURE_KINDS]
        if bad:
            raise CarfError(f"unknown failure kind(s) {', '.join(bad)}", hint=f"choose from {', '.join(FAILURE_KINDS)}")
        try:
            t_lo, t_hi = (float(x) for x in translation.split(","))
        except ValueError:
            raise CarfError(f"--translation-range {translation!r} is not MIN,MAX", hint="e.g. 0.005,0.03") from None
        if not (0 <= t_lo <= t_hi < 1):
            raise CarfError(f"--translation-range {translation!r}: need 0 <= MIN <= MAX < 1 (metres)",
                            hint="e.g. 0.005,0.03")
        cameras = tuple(dict.fromkeys(camera)) if camera else d.cameras
        cfg = replace(d, seed=seed, images=images, cameras=cameras, image_size=image_size, image_hz=image_hz, jpeg_quality=jpeg_quality,
                      noise=noise, failure_kinds=kind_list, natural_grasp_sigma=natural_sigma,
                      failure=replace(fd, mode=mode, stop_after=stop_after, translation_min=t_lo,
                                      translation_max=t_hi))
        if natural and natural_sigma == 0:
            raise CarfError("--natural needs a near-miss expert", hint="give --natural-sigma > 0 (e.g. 0.012)")
        total = success + failures + natural
        with common.progress_bar() as bar:
            job = bar.add_task(f"recording {task}", total=total)
            try:
                summary = run_record(task, success, failures, out, cfg, on_episode=lambda p: bar.advance(job),
                                     n_natural=natural)
            except (ValueError, ImportError) as e:  # a task/failure that does not fit, a missing extra
                raise CarfError(str(e), path=str(out)) from e
        if as_json:
            from dataclasses import asdict

            common.print_json({"task": task, "out": str(out), "mapping": str(Path(out) / "mapping.toml"),
                               "success": success, "failures": failures, "natural": natural,
                               **asdict(summary)})
            return
        common.console.print(
            f"wrote {len(summary.paths)} episodes to {out} ({success} success, {failures} failure"
            f"{f', {natural} natural failure' if natural else ''}) + mapping.toml; "
            f"simulated {summary.tried}: {summary.expert_misses} expert misses and "
            f"{summary.failures_that_succeeded} failures that still succeeded were dropped"
        )
        if natural:
            common.console.print(
                f"natural failures: {summary.natural_kept} of {summary.natural_tried} near-miss episodes failed "
                f"({summary.natural_with_step} with a detected failure step)")

    app.add_typer(sim, name="sim")
