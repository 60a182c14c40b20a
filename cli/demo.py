"""`carf demo`: the whole pipeline on the bundled sample, end to end.

It runs the very commands a user would type (ingest, info, label, score, annotate, audit, view, train,
eval), in this process, so what the demo shows is what the commands do; then it prints one summary table.
The annotation is the one a person might add after looking at the first failed episode: the steps
around its recorded failure are failure-critical; `carf score` then applies it and `carf audit` says how
well the thresholds agree with it.
"""

from __future__ import annotations

import json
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
DEMO_AUTHOR = "carf demo"  # the demo's annotation is added once per dataset, under this author
DEMO_HALF_WIDTH = 10  # the annotation spans the recorded failure step +- this many steps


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
        ctx: typer.Context,
        out: Path = typer.Option(Path("carf-demo"), "--out", "-o", help="Where the dataset, report, views and run go."),
        samples: Path = typer.Option(SAMPLES, help="The recordings to use (default: the bundled sample)."),
        epochs: int = typer.Option(DEMO_EPOCHS, help="Policy training epochs (small: this is a demo)."),
        rollouts: int = typer.Option(DEMO_ROLLOUTS, help="Closed-loop evaluation rollouts."),
        train: bool = typer.Option(True, "--train/--no-train", help="Go on to train and evaluate a policy."),
        fresh: bool = typer.Option(False, "--fresh", help="Remove what an earlier demo wrote in OUT first (otherwise finished stages are reused); nothing else is touched."),
    ) -> None:
        """Run ingest, label, score, audit, view, train and eval on the bundled pick-and-lift sample."""
        from carf_data.core import outputs
        from carf_data.core.errors import CarfError

        mapping = samples / "mapping.toml"
        if not mapping.is_file():
            raise CarfError("no mapping.toml: not a carf sample folder", path=str(samples),
                            hint="pass --samples DIR (recordings + mapping.toml), or run from a checkout of carf")
        folder = outputs.claim(out, "demo", "--out")  # new, empty or an earlier demo's: never a folder of the user's
        if fresh:
            outputs.remove_listed(out, folder.previous)  # only what the earlier demo wrote
        outputs.begin(folder)
        ctx.call_on_close(lambda: outputs.write_marker(out, "demo", outputs.list_files(out)))  # also when a stage fails
        ds, run = out / "ds", out / "run-carf"
        times: dict[str, float] = {}
        times["ingest"] = _run(app, "ingest", ["ingest", str(samples), "--mapping", str(mapping), "--out", str(ds)])
        _run(app, "info", ["info", str(ds)])
        times["label"] = _run(app, "label", ["label", str(ds)])
        times["score"] = _run(app, "score", ["score", str(ds)])
        note = _demo_annotation(ds)
        if note is not None:
            times["annotate"] = _run(app, "annotate", ["annotate", str(ds), *note, "--author", DEMO_AUTHOR])
            times["score"] += _run(app, "score", ["score", str(ds)])  # applies it: a re-classification
        times["audit"] = _run(app, "audit", ["audit", str(ds)])
        views = out / "views"
        times["view"] = _run(app, "view", ["view", str(ds), "--rrd", str(views)])
        if train:
            times["train"] = _run(app, "train", ["train", str(ds), "--method", "carf", "--epochs", str(epochs),
                                                 "--out", str(run)])
            times["eval"] = _run(app, "eval", ["eval", str(run), "--task", "pick_lift", "--episodes", str(rollouts),
                                               "--seed", "0", "--record", str(min(DEMO_RECORDED, rollouts))])
        _summary(ds, run if train else None, views, times)
        console.print(f"review the failed episodes in your browser: carf review {ds}", highlight=False, soft_wrap=True)

    def _demo_annotation(ds: Path) -> list[str] | None:
        """EPISODE START:END CLASS --note NOTE for the first failed episode, or None if the demo's
        annotation is there already (a demo run again on its folder)."""
        import polars as pl

        from carf_data.annotate import annotations
        from carf_data.core import schema as S
        from carf_data.core.store import Dataset

        dataset = Dataset.open(ds)
        if (annotations.read(dataset)[S.AUTHOR] == DEMO_AUTHOR).any():
            return None
        failed = dataset.read(S.EPISODES).filter(pl.col(S.SUCCESS) == False).sort(S.EPISODE_ID)  # noqa: E712
        if failed.is_empty():
            return None
        ep = failed.row(0, named=True)
        n = int(ep[S.NUM_STEPS])
        at = ep.get(S.FAILURE_STEP)
        at = n // 2 if at is None or not 0 <= at < n else int(at)
        a, b = max(0, at - DEMO_HALF_WIDTH), min(n, at + DEMO_HALF_WIDTH)
        return [ep[S.EPISODE_ID], f"{a}:{b}", S.FAILURE_CRITICAL, "--note",
                "the demo's correction: the steps around the recorded failure are failure-critical"]

    def _summary(ds: Path, run: Path | None, views: Path, times: dict[str, float]) -> None:
        manifest = json.loads((ds / "carf.json").read_text())
        score = manifest.get("metrics", {}).get("score", {})
        audit = manifest.get("metrics", {}).get("audit", {})
        from carf_data.audit.config import AuditConfig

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
        table.add_row("label", f"beta {label_cfg.get('beta')}, t0 {label_cfg.get('t0')}; synthetic kinds "
                      f"{','.join(label_cfg.get('kinds') or [])}", f"{times['label']:.1f}")
        if score:
            table.add_row("score", f"val MSE {score.get('val_mse', float('nan')):.4f} "
                          f"(constant predictor {score.get('constant_mse', float('nan')):.4f}); "
                          f"held-out recall {score.get('recall', float('nan')):.2f}, "
                          f"false alarm {score.get('false_alarm', float('nan')):.3f}", f"{times['score']:.1f}")
            for c in ("success", "progressive", "failure_critical", "indeterminate"):
                table.add_row(f"  {c}", chunks(c), "")
            from carf_data.score import blind_spot
            from carf_data.score import failure_position as fp

            table.add_row("  blind spot", blind_spot.headline(score.get(blind_spot.KEY)), "")
            stage = manifest.get("stages", {}).get("score", {})
            rate = (stage.get(fp.KEY) or {}).get(fp.HEADLINE)
            if rate is not None:  # the sample records its failure steps: the estimate's truth
                table.add_row("  post-failure", f"{rate:.2f} of the chunks after a recorded failure step called "
                              f"progressive (object-aware state "
                              f"{'on' if stage.get('config', {}).get('object_state') else 'off'})", "")
        ann = score.get("annotations") or {}
        if ann.get("annotations"):
            table.add_row("annotate", f"{ann['annotations']} annotation(s): {ann['chunks']} chunks labelled by a person, "
                          f"{ann['changed']} of them differ from the scorer", f"{times.get('annotate', 0.0):.1f}")
        for task, rec in audit.get("recommended", {}).items():
            table.add_row("audit", f"{task}: recommended tau1 {rec['tau1']:.3f}, tau2 {rec['tau2']:.3f} "
                          f"(recall {rec['recall']:.2f}, false alarm {rec['false_alarm']:.3f}); "
                          f"report {audit.get('report')}", f"{times['audit']:.1f}")
            n = audit.get("annotated", {}).get(task, {}).get("chunks", 0)
            if n:
                cur = audit.get("current", {}).get(task, {})
                table.add_row("  agreement", f"{n} annotated chunks: {_num(cur.get('agreement'))} agreed with at the "
                              f"pair in use, kappa {_num(cur.get('kappa'))} (kappa needs annotated chunks of several "
                              f"classes, at least {AuditConfig().min_annotated_chunks}, to be trusted)", "")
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


def _num(v) -> str:
    return "–" if v is None else f"{v:.2f}"
