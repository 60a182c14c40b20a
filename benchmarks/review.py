"""Benchmark of the review page (issue 26, item 7): time from `carf review DS` to the page's first paint,
and the page's memory in the browser.

For each dataset, --repeat times: start `carf review DS --port 0 --no-open` (a fresh process, as a user
types it), load the address it prints in headless Chromium (Debian's, driven by Playwright; the browser
is started before the clock, as a user's browser is already open) and wait until the page has drawn its
first episode (``body[data-ready]``, set after the queue, the episode and its timeline are drawn). Then
the time to open the next episode (key ``n``) and the page's JS heap (CDP ``Performance.getMetrics``).

Datasets:
- ``sample``: the bundled pick-and-lift sample, ingested, labelled and scored by `carf demo --no-train`
  (built once in --work; not timed);
- ``N``: a synthetic scored dataset of N failed episodes x --steps steps with one camera of real JPEGs
  (``benchmarks/view.py``'s ``make_bench_dataset``).

    python benchmarks/review.py                          # sample and 200 episodes, 3 repeats
    python benchmarks/review.py --datasets 200 1000 --json out.json
    python benchmarks/review.py --datasets sample --repeat 1 --screenshots docs   # docs/review-*.png

``--screenshots DIR`` then saves the page on the first dataset as a user sees it: first opened
(``review-open.png``), and after a drag over the steps around the recorded failure and the key ``2``
(failure-critical; ``review-marked.png``). That mark is written to the benchmark's copy of the dataset.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from machine import machine_line  # benchmarks/machine.py (run as python benchmarks/X.py)

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT / "benchmarks"), str(ROOT / "tests")]


def build(name: str, work: Path, steps: int) -> Path:
    if name == "sample":
        out = work / "sample"
        if not (out / "ds" / "carf.json").is_file():
            subprocess.run([sys.executable, "-m", "carf_cli.app", "demo", "--no-train", "--out", str(out)], check=True,
                           stdout=subprocess.DEVNULL, env={**os.environ, "MUJOCO_GL": "egl"})
        return out / "ds"
    from view import make_bench_dataset

    path = work / f"bench_{name}"
    if not (path / "carf.json").is_file():
        make_bench_dataset(path, int(name), steps, fps=20.0, camera_hz=10.0, image_size=128)
    return path


def once(browser, ds: Path) -> dict:
    page = browser.new_page(viewport={"width": 1600, "height": 900})
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "carf_cli.app", "review", str(ds), "--port", "0", "--no-open"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        line = proc.stdout.readline()
        if not line.startswith("review page at "):
            raise RuntimeError(line + proc.stdout.read())
        t_url = time.perf_counter()
        page.goto(line.split()[3])
        page.wait_for_selector("body[data-ready='1']", timeout=120_000)
        t_paint = time.perf_counter()
        first = page.evaluate("carfReview.episode")
        t = time.perf_counter()
        page.keyboard.press("n")
        page.wait_for_function("e => carfReview.episode !== e", arg=first, timeout=60_000)
        t_next = time.perf_counter() - t
        cdp = page.context.new_cdp_session(page)
        cdp.send("Performance.enable")
        metrics = {m["name"]: m["value"] for m in cdp.send("Performance.getMetrics")["metrics"]}
        queue = page.eval_on_selector_all("#queue li", "els => els.length")
    finally:
        proc.terminate()
        proc.wait(10)
        page.close()
    return {"to_address_s": t_url - t0, "to_first_paint_s": t_paint - t0, "next_episode_s": t_next,
            "js_heap_used_mb": metrics["JSHeapUsedSize"] / 2**20, "js_heap_total_mb": metrics["JSHeapTotalSize"] / 2**20,
            "dom_nodes": int(metrics["Nodes"]), "queue": queue}


def screenshots(browser, ds: Path, folder: Path) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    page = browser.new_page(viewport={"width": 1600, "height": 900})
    proc = subprocess.Popen([sys.executable, "-m", "carf_cli.app", "review", str(ds), "--port", "0", "--no-open",
                             "--author", "a reviewer"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        page.goto(proc.stdout.readline().split()[3])
        page.wait_for_selector("body[data-ready='1']", timeout=120_000)
        page.wait_for_function("[...document.images].every(i => i.complete)")
        page.screenshot(path=str(folder / "review-open.png"))
        f = page.evaluate("carfReview.cursor")  # the page opens an episode at its recorded failure
        y = page.evaluate("carfReview.laneY('g')")
        page.mouse.move(page.evaluate(f"carfReview.stepX({max(0, f - 6)})"), y)
        page.mouse.down()
        page.mouse.move(page.evaluate(f"carfReview.stepX({f + 24})"), y, steps=10)
        page.mouse.up()
        page.fill("#note", "grasp slips off here")
        page.focus("#timeline")
        page.keyboard.press("2")
        page.wait_for_function("document.getElementById('status').textContent.startsWith('saved')")
        page.wait_for_function("[...document.images].every(i => i.complete)")
        page.screenshot(path=str(folder / "review-marked.png"))
    finally:
        proc.terminate()
        proc.wait(10)
        page.close()
    print(f"screenshots: {folder / 'review-open.png'}, {folder / 'review-marked.png'}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--datasets", nargs="+", default=["sample", "200"], help="'sample' or a number of episodes")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--work", type=Path, default=None, help="where the datasets are built (default: a temp folder)")
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    ap.add_argument("--screenshots", type=Path, default=None, help="save the page on the first dataset here")
    args = ap.parse_args()
    print(machine_line(), flush=True)
    from playwright.sync_api import sync_playwright
    from web_browser import ARGS, CHROMIUM

    work = args.work or Path(tempfile.mkdtemp(prefix="carf-review-bench-"))
    results = {}
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
        for name in args.datasets:
            ds = build(name, work, args.steps)
            runs = [once(browser, ds) for _ in range(args.repeat)]
            med = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
            results[name] = {"runs": runs, "median": med}
            print(f"{name:>8}: {med['queue']:.0f} failed episodes; `carf review` to address {med['to_address_s']:.2f} s, "
                  f"to first paint {med['to_first_paint_s']:.2f} s; next episode {med['next_episode_s']:.2f} s; "
                  f"JS heap {med['js_heap_used_mb']:.1f} MB used ({med['js_heap_total_mb']:.1f} MB total), "
                  f"{med['dom_nodes']:.0f} DOM nodes (median of {args.repeat})", flush=True)
        if args.screenshots:
            screenshots(browser, build(args.datasets[0], work, args.steps), args.screenshots)
        browser.close()
    if args.json:
        args.json.write_text(json.dumps({"steps": args.steps, "results": results}, indent=2))


if __name__ == "__main__":
    main()
