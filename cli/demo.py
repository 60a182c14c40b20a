"""`carf demo`: the whole pipeline on the bundled sample, end to end.

It runs the very commands a user would type (ingest, info, label, score, audit, view, train, eval), in
this process, so what the demo shows is what the commands do; then it prints one summary table.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import typer
from rich.table import Table

from carf_cli.common import console

# The bundled sample lives beside the package folders in the repository (`pip install -e .`).
SAMPLES = Path(__file__).resolve().parent.parent / "samples"
DEMO_EPOCHS = 10  # ~6 s on the sample, ~80% success on pick_lift; `carf train` defaults to 2500 steps (~30 epochs here)
DEMO_ROLLOUTS = 20
DEMO_RECORDED = 2  # rollouts written as a Rerun recording


def _run(app: typer.Typer, title: str, args: list[str]) -> float:
    """Run one carf command in-process, as the user would type it; return its wall time."""
    console.rule(f"[bold]carf {' '.join(args)}", style="cyan")
    t0 = time.perf_counter()
    try:
        typer.main.get_command(app).main(args, prog_name="carf", standalone_mode=False)
    except typer.Exit as e:  # a command that ends with typer.Exit(0)
        if e.exit_code:
            raise
    except typer.TyperException as e:  # a usage error: shown as the command line would show it
        e.show()
        raise SystemExit(e.exit_code) from None
    return time.perf_counter() - t0


def register(app: typer.Typer) -> None:
    @app.command()
    def demo(
        out: Path = typer.Option(Path("carf-demo"), "--out", "-o", help="Where the dataset, report, views and run go."),
        samples: Path = typer.Option(SAMPLES, help="The recordings to use (default: the bundled sample)."),
        epochs: int = typer.Option(DEMO_EPOCHS, help="Policy training epochs (small: this is a demo)."),
        rollouts: int = typer.Option(DEMO_ROLLOUTS, help="Closed-loop evaluation rollouts."),
        train: bool = typer.Option(True, "--train/--no-train", help="Go on to train and evaluate a policy."),
        fresh: bool = typer.Option(False, "--fresh", help="Delete OUT first (otherwise finished stages are reused)."),
    ) -> None:
        """Run ingest, label, score, audit, view, train and eval on the bundled pick-and-lift sample."""
        from carf_data.errors import CarfError

        mapping = samples / "mapping.toml"
        if not mapping.is_file():
            raise CarfError("no mapping.toml: not a carf sample folder", path=str(samples),
                            hint="pass --samples DIR (recordings + mapping.toml), or run from a checkout of carf")
        if fresh and out.exists():
            shutil.rmtree(out)
        ds, run = out / "ds", out / "run-carf"
        times: dict[str, float] = {}
        times["ingest"] = _run(app, "ingest", ["ingest", str(samples), "--mapping", str(mapping), "--out", str(ds)])
        _run(app, "info", ["info", str(ds)])
        times["label"] = _run(app, "label", ["label", str(ds)])
        times["score"] = _run(app, "score", ["score", str(ds)])
        times["audit"] = _run(app, "audit", ["audit", str(ds)])
        views = out / "views"
        times["view"] = _run(app, "view", ["view", str(ds), "--rrd", str(views)])
        if train:
            times["train"] = _run(app, "train", ["train", str(ds), "--method", "carf", "--epochs", str(epochs),
                                                 "--out", str(run)])
            times["eval"] = _run(app, "eval", ["eval", str(run), "--task", "pick_lift", "--episodes", str(rollouts),
                                               "--seed", "0", "--record", str(min(DEMO_RECORDED, rollouts))])
        _summary(ds, run if train else None, views, times)

    def _summary(ds: Path, run: Path | None, views: Path, times: dict[str, float]) -> None:
        manifest = json.loads((ds / "carf.json").read_text())
        score = manifest.get("metrics", {}).get("score", {})
        audit = manifest.get("metrics", {}).get("audit", {})
        table = Table(title="carf demo: the bundled pick-and-lift sample", show_header=True)
        table.add_column("stage")
        table.add_column("result", overflow="fold")  # paths must stay whole to be copied
        table.add_column("seconds", justify="right")
        classes = score.get("classes", {})

        def chunks(c: str) -> str:
            v = classes.get(c, {})
            return f"{v.get('chunks', 0)} chunks / {v.get('episodes', 0)} episodes"

        table.add_row("ingest", f"{len(manifest.get('sources', {}))} recordings -> {ds}", f"{times['ingest']:.1f}")
        label_cfg = manifest.get("stages", {}).get("label", {}).get("config", {})
        table.add_row("label", f"beta {label_cfg.get('beta')}, t0 {label_cfg.get('t0')}", f"{times['label']:.1f}")
        if score:
            table.add_row("score", f"val MSE {score.get('val_mse', float('nan')):.4f} "
                          f"(constant predictor {score.get('constant_mse', float('nan')):.4f}); "
                          f"held-out recall {score.get('recall', float('nan')):.2f}, "
                          f"false alarm {score.get('false_alarm', float('nan')):.3f}", f"{times['score']:.1f}")
            for c in ("success", "progressive", "failure_critical", "indeterminate"):
                table.add_row(f"  {c}", chunks(c), "")
        for task, rec in audit.get("recommended", {}).items():
            table.add_row("audit", f"{task}: recommended tau1 {rec['tau1']:.3f}, tau2 {rec['tau2']:.3f} "
                          f"(recall {rec['recall']:.2f}, false alarm {rec['false_alarm']:.3f}); "
                          f"report {audit.get('report')}", f"{times['audit']:.1f}")
        table.add_row("view", f"open with: rerun {views}", f"{times['view']:.1f}")
        if run is not None:
            result = json.loads((run / "eval" / "pick_lift_seed0.json").read_text())
            lo, hi = result["wilson95"]
            table.add_row("train", f"carf policy -> {run}", f"{times['train']:.1f}")
            table.add_row("eval", f"pick_lift: {result['successes']}/{result['episodes']} "
                          f"({result['success_rate']:.0%}, Wilson 95% {lo:.0%}-{hi:.0%})", f"{times['eval']:.1f}")
            if result.get("recording"):
                table.add_row("  rollouts", f"watch: rerun {result['recording']}", "")
        console.print(table)
