"""The review page in a real browser (issue 26): `carf review DS` as a user runs it, the page driven in
headless Chromium from Debian's packages with Playwright: drag over the timeline, press a class key,
remove a mark, accept an episode, reload; then the `annotations` and `reviews` tables are read back
row by row. A second test saves from two pages at once and checks that no row is lost.

Needs `apt-get install chromium` and the `browser` extra (playwright, no browser download); skipped
without them. Marked slow (the default `pytest` leaves them out); `.ci/run` installs both and runs them:
`python -m pytest -q -m slow tests/test_review_web.py`. `CARF_REVIEW_SCREENSHOTS=DIR` saves the page's screenshots there (docs/ uses them)."""

from __future__ import annotations

import os
from contextlib import contextmanager
from pathlib import Path

import polars as pl
import pytest
from review_process import review_process
from view_factory import make_scored_dataset
from web_browser import CHROMIUM

from carf_data.annotate import annotations, reviews
from carf_data.core import schema as S
from carf_data.core.store import Dataset

pytestmark = [
    pytest.mark.slow,  # about 25 s each on the loaded 2-core machine; .ci/run runs them on their own
    pytest.mark.skipif(not Path(CHROMIUM).is_file(), reason="needs Debian's chromium (apt-get install chromium)"),
]
AUTHOR = "tester"


@contextmanager
def review_server(ds: Dataset):
    """`carf review DS --port 0 --no-open` in a subprocess; yields the page's address."""
    with review_process(ds.path, "--author", AUTHOR) as proc:
        line = proc.stdout.readline()
        assert line.startswith("review page at http://127.0.0.1:"), line + proc.stdout.read()
        yield line.split()[3]


@pytest.fixture(scope="module")
def browser():
    """One headless Chromium for the module's tests (each test opens pages or contexts of its own)."""
    pw = pytest.importorskip("playwright.sync_api", reason="needs playwright (pip install -e '.[browser]')")
    from web_browser import ARGS

    with pw.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
        try:
            yield b
        finally:
            b.close()


VIEWPORT = {"width": 1600, "height": 900}


def _open(b, url: str):
    """A new page of ``b`` (a browser, or a browser context: a tab of its own) on the review page, drawn."""
    page = b.new_page(viewport=VIEWPORT) if hasattr(b, "new_context") else b.new_page()
    page.goto(url)
    page.wait_for_selector("body[data-ready='1']", timeout=30_000)
    return page


def _drag(page, a: int, b: int) -> None:
    """Press the mouse at step ``a`` of the g lane and let go at step ``b``."""
    y = page.evaluate("carfReview.laneY('g')")
    page.mouse.move(page.evaluate(f"carfReview.stepX({a})"), y)
    page.mouse.down()
    page.mouse.move(page.evaluate(f"carfReview.stepX({b})"), y, steps=8)
    page.mouse.up()


def _saved(page, text: str) -> None:
    page.wait_for_function("t => document.getElementById('status').textContent.includes(t)", arg=text, timeout=15_000)


def _shot(page, name: str) -> None:
    folder = os.environ.get("CARF_REVIEW_SCREENSHOTS")
    if folder:
        Path(folder).mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(Path(folder) / name))


def test_drag_mark_remove_accept_reload_and_the_tables_hold_every_row(tmp_path, browser):
    b = browser
    ds = make_scored_dataset(tmp_path / "ds", n_failed=3, num_steps=60)
    with review_server(ds) as url:
        page = _open(b, url)
        first = page.evaluate("carfReview.episode")
        queue = page.eval_on_selector_all("#queue li", "els => els.map(e => e.dataset.episode)")
        failed = sorted(e for e, ok in ds.read(S.EPISODES).select(S.EPISODE_ID, S.SUCCESS).iter_rows() if not ok)
        assert sorted(queue) == failed and first == queue[0]  # every failed episode, the first opened

        # a drag over steps 10..20, a note, then the failure-critical key
        _drag(page, 10, 20)
        assert page.evaluate("carfReview.selection") == [10, 21]
        page.fill("#note", "slips here")
        page.focus("#timeline")
        page.keyboard.press("2")
        _saved(page, "saved: steps 10:21")
        assert page.inner_text("#kappa").startswith("person vs scorer: Cohen's κ")
        _shot(page, "review-marked.png")

        # the keyboard alone: cursor to 30, start, 4 steps on, end, progressive; then x removes it
        page.keyboard.press("Home")
        for _ in range(3):
            page.keyboard.press("Shift+ArrowRight")
        page.keyboard.press("[")
        for _ in range(4):
            page.keyboard.press("ArrowRight")
        page.keyboard.press("]")
        assert page.evaluate("carfReview.selection") == [30, 35]
        page.keyboard.press("1")
        _saved(page, "saved: steps 30:35")
        page.keyboard.press("x")
        _saved(page, "removed #2 (30:35 progressive)")

        # invalid input is refused with one line and writes nothing
        out = page.evaluate("""async e => { const r = await fetch('/api/annotate', {method: 'POST',
            headers: {'Content-Type': 'application/json'}, body: JSON.stringify({episode: e, start: 5, end: 500,
            class: 'progressive'})}); return [r.status, (await r.json()).error]; }""", first)
        assert out[0] == 400 and "not a range inside the episode" in out[1] and "\n" not in out[1]

        # move on, accept the next episode as it is
        page.keyboard.press("n")
        page.wait_for_function("e => carfReview.episode && carfReview.episode !== e", arg=first)
        second = page.evaluate("carfReview.episode")
        page.keyboard.press("a")
        _saved(page, f"accepted {second}")
        _shot(page, "review-accepted.png")

        # reload: what the page shows comes back from disk
        page.goto(f"{url}#{first}")
        page.reload()
        page.wait_for_selector("body[data-ready='1']")
        assert page.evaluate("carfReview.episode") == first
        rows = page.eval_on_selector_all("#annotations tbody tr", "els => els.map(e => e.innerText)")
        assert len(rows) == 1 and "10:21" in rows[0] and "failure_critical" in rows[0] and "slips here" in rows[0]
        status = dict(zip(page.eval_on_selector_all("#queue li", "els => els.map(e => e.dataset.episode)"),
                          page.eval_on_selector_all("#queue li .badge", "els => els.map(e => e.textContent)"),
                          strict=True))
        assert status[first] == "corrected" and status[second] == "accepted"
        assert list(status.values()).count("open") == len(failed) - 2
        assert "2 of 3 failed episodes reviewed (1 corrected, 1 accepted as is)" in page.inner_text("#counts")
        _shot(page, "review-reloaded.png")

    ds = Dataset.open(ds.path)
    ann = annotations.read(ds)
    assert ann.select(S.ANNOTATION_ID, S.EPISODE_ID, S.START_STEP, S.END_STEP, S.CLASS, S.AUTHOR, S.NOTE).rows() == [
        (1, first, 10, 21, S.FAILURE_CRITICAL, AUTHOR, "slips here")]
    rev = reviews.read(ds)
    assert rev.select(S.EPISODE_ID, S.AUTHOR).rows() == [(second, AUTHOR)]
    assert ds.is_stale("score")  # the marks are applied by the next `carf score`, as after `carf annotate`


def test_two_pages_saving_at_once_lose_no_row(tmp_path, browser):
    b = browser
    ds = make_scored_dataset(tmp_path / "ds", n_failed=2, num_steps=60)
    n = 12  # marks per page, all sent at once from both pages
    with review_server(ds) as url:
        pages = [_open(b.new_context(viewport=VIEWPORT), url) for _ in range(2)]
        episode = pages[0].evaluate("carfReview.episode")
        for k, page in enumerate(pages):
            page.evaluate("""([e, k, n]) => { window.done = null; const at = Date.now() + 400;
                setTimeout(() => Promise.all([...Array(n).keys()].map(i => fetch('/api/annotate', {method: 'POST',
                  headers: {'Content-Type': 'application/json'},
                  body: JSON.stringify({episode: e, start: i, end: i + 1, class: 'indeterminate', note: `page ${k}`})
                }).then(r => r.status))).then(s => { window.done = s; }), at - Date.now()); }""", [episode, k, n])
        for page in pages:
            page.wait_for_function("window.done !== null", timeout=60_000)
            assert page.evaluate("window.done") == [200] * n
        # and a mark through each page's own keys, one after the other
        for k, page in enumerate(pages):
            page.reload()
            page.wait_for_selector("body[data-ready='1']")
            _drag(page, 40 + 5 * k, 42 + 5 * k)
            page.keyboard.press("2")
            _saved(page, f"saved: steps {40 + 5 * k}:{43 + 5 * k}")
    ann = annotations.read(Dataset.open(ds.path))
    assert ann[S.ANNOTATION_ID].to_list() == list(range(1, 2 * n + 3))  # every id once, none lost
    marks = ann.filter(pl.col(S.CLASS) == S.INDETERMINATE)
    for k in range(2):
        mine = marks.filter(pl.col(S.NOTE) == f"page {k}").sort(S.START_STEP)
        assert mine.select(S.START_STEP, S.END_STEP).rows() == [(i, i + 1) for i in range(n)]
    assert ann.filter(pl.col(S.CLASS) == S.FAILURE_CRITICAL).select(S.START_STEP, S.END_STEP).rows() == [(40, 43),
                                                                                                         (45, 48)]
