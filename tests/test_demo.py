"""`carf demo` on the bundled sample: the README's first command, run for real."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from carf_data.label.config import OBJECT_KINDS

ROOT = Path(__file__).resolve().parent.parent


def _demo(tmp_path, *extra):
    out = tmp_path / "demo"
    proc = subprocess.run([sys.executable, "-m", "carf_cli.app", "demo", "--out", str(out), *extra],
                          capture_output=True, text=True, timeout=600, cwd=tmp_path,
                          env={"MUJOCO_GL": "egl", "PATH": "/usr/bin:/bin", "OMP_NUM_THREADS": "1",
                               "COLUMNS": "200"})
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return out, proc.stdout


def test_demo_runs_ingest_to_view_on_the_sample(tmp_path):
    out, stdout = _demo(tmp_path, "--no-train")
    manifest = json.loads((out / "ds" / "carf.json").read_text())
    assert {"ingest", "label", "score", "audit"} <= set(manifest["stages"])
    assert all(s["status"] == "current" for s in manifest["stages"].values())
    classes = manifest["metrics"]["score"]["classes"]
    assert classes["success"]["episodes"] == 40
    assert sorted((out / "views").glob("*.rrd"))
    assert (out / "ds" / "audit" / "report.md").is_file()
    assert "carf demo: the bundled pick-and-lift sample" in stdout
    # The sample's mapping names the block: carf's default kinds and object-aware state, so there is an
    # estimated blind spot (two kinds), printed with the rate at the recorded failure steps it estimates.
    words = " ".join(stdout.split())
    assert manifest["stages"]["label"]["config"]["kinds"] == list(OBJECT_KINDS)
    assert manifest["stages"]["score"]["config"]["object_state"] is True
    est = manifest["metrics"]["score"]["blind_spot"]["estimated_blind_spot"]
    assert est is not None and f"estimated blind spot {est:.2f}:" in words
    assert "synthetic kinds " + ",".join(OBJECT_KINDS) in words
    rate = manifest["stages"]["score"]["failure_position"]["post_failure_progressive_rate"]
    assert f"{rate:.2f} of the chunks after a recorded failure step called progressive (object-aware state on)" in words
    # One annotation, applied by score, and the audit's agreement with it.
    assert manifest["stages"]["annotate"]["status"] == "current"
    ann = manifest["metrics"]["score"]["annotations"]
    assert ann["annotations"] == 1 and ann["chunks"] > 0
    assert f"agreement with {ann['chunks']} annotated chunk(s) in 1 episode(s): kappa" in stdout
    assert manifest["metrics"]["audit"]["annotated"]
    # It ends with the command that opens the review page.
    assert stdout.rstrip().splitlines()[-1] == f"review the failed episodes in your browser: carf review {out / 'ds'}"


@pytest.mark.slow
def test_demo_trains_and_evaluates(tmp_path):
    out, stdout = _demo(tmp_path, "--epochs", "1", "--rollouts", "2")
    result = json.loads((out / "run-carf" / "eval" / "pick_lift_seed0.json").read_text())
    assert result["episodes"] == 2
    assert "eval" in stdout
