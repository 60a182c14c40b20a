"""Every command's --help follows one convention (issue 24, item 7; cli/conventions.py): a flag shows no
value, arguments are in capitals (DS, RUN), one default style, every option has a help text."""

from __future__ import annotations

import json
import re

import pytest
import typer
from typer.testing import CliRunner

from carf_cli.app import app


def _commands() -> list[tuple[str, ...]]:
    out = []

    def walk(cmd, path: tuple[str, ...]) -> None:
        if hasattr(cmd, "commands"):  # a group (Typer 0.29 ships its own click)
            for name, sub in cmd.commands.items():
                walk(sub, (*path, name))
        else:
            out.append(path)

    walk(typer.main.get_command(app), ())
    return out


COMMANDS = _commands()


def test_every_command_is_walked():
    assert ("view",) in COMMANDS and ("score",) in COMMANDS and ("train",) in COMMANDS and len(COMMANDS) >= 12


@pytest.mark.parametrize("path", COMMANDS, ids=" ".join)
def test_help_follows_the_conventions(path):
    res = CliRunner().invoke(app, [*path, "--help"], env={"COLUMNS": "200"})
    assert res.exit_code == 0, res.output
    text = res.stdout
    assert "<bool>" not in text  # a flag takes no value (`--serve=false` is rejected)
    assert "[default:" not in text  # one style: (default: x)
    usage = next(line for line in text.splitlines() if "Usage:" in line)
    for arg in re.findall(r"[{\[]([^}\]]+)[}\]]", usage.split("[OPTIONS]")[-1]):
        assert arg.rstrip(".") == arg.rstrip(".").upper(), usage  # DS, RUN, SRC...: as the README writes them
    cmd = typer.main.get_command(app)
    for name in path:
        cmd = cmd.commands[name]
    for p in cmd.params:
        if p.param_type_name == "option" and p.name != "help":
            assert p.help, f"{' '.join(path)} {p.opts[0]} has no help"


def test_the_dataset_is_ds_everywhere_and_serve_can_be_turned_off():
    for path in (("view",), ("score",), ("train",), ("label",), ("audit",), ("info",), ("export",)):
        usage = CliRunner().invoke(app, [*path, "--help"], env={"COLUMNS": "200"}).stdout
        assert "{DS}" in usage, path
    for path in (("view",), ("score",)):
        assert "--no-serve" in CliRunner().invoke(app, [*path, "--help"], env={"COLUMNS": "200"}).stdout


# ---- issue 24: --json on every command that prints a result ----------------------------------------------------
# The commands without --json, each with the reason; a new command that prints a result fails the test below.
NO_JSON = {
    ("demo",): "a walk-through: it prints each command's own output as that command does (each has --json), "
               "then a summary table of what they wrote",
}


def _json_option(path: tuple[str, ...]):
    cmd = typer.main.get_command(app)
    for name in path:
        cmd = cmd.commands[name]
    return next((p for p in cmd.params if "--json" in getattr(p, "opts", ())), None)


def test_every_command_that_prints_a_result_has_json():
    missing = [" ".join(p) for p in COMMANDS if p not in NO_JSON and _json_option(p) is None]
    assert not missing, f"add --json (one JSON object on stdout) to: {missing}, or list it in NO_JSON with a reason"
    assert all(p in COMMANDS for p in NO_JSON)  # no stale exemption
    for p in COMMANDS:
        opt = _json_option(p)
        if opt is not None:
            assert opt.is_flag and not opt.secondary_opts and opt.default is False, p  # a plain flag, off


def _json(args: list[str]) -> dict:
    res = CliRunner().invoke(app, args, env={"COLUMNS": "80"})
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout)  # one JSON object, nothing else on stdout


def test_train_and_closed_loop_eval_print_json(tmp_path):
    from train_factory import make_pick_lift_dataset

    ds = make_pick_lift_dataset(tmp_path / "pl", n_success=3, n_failed=2)
    run = tmp_path / "run"
    tiny = ["--steps", "5", "--hidden", "16", "--blocks", "1", "--batch-size", "16", "--out", str(run)]
    out = _json(["train", str(ds.path), "--method", "carf", *tiny, "--holdout-fraction", "0.25", "--json"])
    cfg = json.loads((run / "config.json").read_text())
    assert out["method"] == "carf" and out["steps"] == 5 and out["run"] == str(run)
    assert out["class_counts"] == cfg["extra"]["class_counts"] and out["held_out"] == cfg["extra"]["held_out"]
    assert len(out["held_out"]["success"]) == 1 and len(out["held_out"]["failed"]) == 1
    assert set(out["last_epoch"]) >= {"loss", "L_suc", "L_suc|fail", "L_fail|fail", "repulsion"}
    human = CliRunner().invoke(app, ["train", str(ds.path), "--method", "carf", *tiny, "--holdout-fraction", "0.25"])
    assert human.exit_code == 0 and "trained carf on chunks" in human.stdout and "held out for" in human.stdout
    assert "{" not in human.stdout  # the human output is unchanged by --json's existence

    res = _json(["eval", str(run), "--task", "pick_lift", "--episodes", "2", "--batch-envs", "2", "--json"])
    saved = json.loads((run / "eval" / "pick_lift_seed0.json").read_text())
    assert res["saved"] == str(run / "eval" / "pick_lift_seed0.json") and res["successes"] == saved["successes"]
    assert res["episodes"] == 2 and res["wilson95"] == saved["wilson95"]


def test_sim_record_view_and_experiment_print_json(tmp_path):
    from pathlib import Path

    from view_factory import make_scored_dataset

    rec = _json(["sim", "record", "--task", "pick_lift", "--success", "1", "--no-images", "--out",
                 str(tmp_path / "rec"), "--json"])
    assert rec["task"] == "pick_lift" and len(rec["paths"]) == 1 and Path(rec["paths"][0]).is_file()
    assert rec["tried"] >= 1 and Path(rec["mapping"]).is_file()

    ds = make_scored_dataset(tmp_path / "ds", n_success=1, n_failed=1, num_steps=40, camera=None, ee_pos=False)
    view = _json(["view", str(ds.path), "--rrd", str(tmp_path / "views"), "--json"])
    assert view["recordings"] >= 1 and Path(view["path"]).is_dir() and view["message"]

    root = Path(__file__).resolve().parents[1] / "experiments"
    report = _json(["experiment", "report", str(root / "pick_place.toml"), "--out", str(tmp_path / "r.md"), "--json"])
    assert report["markdown"] == str(tmp_path / "r.md") and Path(report["figure"]).is_file()
    assert report["report"] == (tmp_path / "r.md").read_text() and "Success-only IL" in report["report"]
    plan = _json(["experiment", "run", str(root / "pick_place.toml"), "--dry-run", "--json"])
    assert plan["dry_run"] is True and plan["done"] == [] and isinstance(plan["planned"], list)


def test_review_prints_its_address_as_json_then_serves(tmp_path):
    import subprocess
    import urllib.request

    from review_process import review_process
    from view_factory import make_scored_dataset

    ds = make_scored_dataset(tmp_path / "ds", n_success=1, n_failed=1, num_steps=40, camera=None, ee_pos=False)
    with review_process(ds.path, "--author", "tester", "--json", columns=80, stderr=subprocess.PIPE) as proc:
        lines = []
        while not lines or lines[-1].rstrip() != "}":  # print_json: one indented object, closed by "}"
            line = proc.stdout.readline()
            assert line, "".join(lines) + proc.stderr.read()
            lines.append(line)
        out = json.loads("".join(lines))
        assert out["author"] == "tester" and out["url"].startswith("http://127.0.0.1:")
        with urllib.request.urlopen(out["url"], timeout=10) as page:
            assert page.status == 200
