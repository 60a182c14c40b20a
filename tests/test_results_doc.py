"""docs/results.md's copied regions are what the committed reports say (no number typed by hand)."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_results_page_matches_the_reports():
    res = subprocess.run([sys.executable, str(ROOT / "experiments" / "sync_results_doc.py"), "--check"],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr + "\nrun: python experiments/sync_results_doc.py"
    assert "<!-- copied from experiments/results/table2.md: ## The paper's claims, per cell -->" in \
        (ROOT / "docs" / "results.md").read_text()


def test_a_region_behind_its_report_is_named(tmp_path, monkeypatch):
    sys.path.insert(0, str(ROOT / "experiments"))
    import sync_results_doc as srd

    report = tmp_path / "r.md"
    report.write_text("# r\n\n## A\n\nnew line\n\n## B\n\nother\n")
    monkeypatch.setattr(srd, "ROOT", tmp_path)
    doc = "x\n<!-- copied from r.md: ## A -->\nold line\n<!-- end of copy -->\ny\n"
    new, changed = srd.sync(doc)
    assert changed == ["r.md: ## A"]
    assert new == "x\n<!-- copied from r.md: ## A -->\n\nnew line\n\n<!-- end of copy -->\ny\n"
    assert srd.sync(new)[1] == []


def test_a_copied_sections_images_are_linked_from_the_page(tmp_path, monkeypatch):
    """A report's relative image path points from docs/results.md to the report's folder; URLs stay."""
    sys.path.insert(0, str(ROOT / "experiments"))
    import sync_results_doc as srd

    (tmp_path / "experiments" / "results" / "x").mkdir(parents=True)
    (tmp_path / "experiments" / "results" / "x" / "x.md").write_text(
        "## A\n\n![m](x-margin.png) and ![u](https://e.org/a.png)\n")
    monkeypatch.setattr(srd, "ROOT", tmp_path)
    doc = "<!-- copied from experiments/results/x/x.md: ## A -->\n<!-- end of copy -->\n"
    new, _ = srd.sync(doc, tmp_path / "docs" / "results.md")
    assert "![m](../experiments/results/x/x-margin.png)" in new and "![u](https://e.org/a.png)" in new
