"""The review stage without a browser (issue 26): the `reviews` table and its rules, the queue's order,
the writers' lock under threads, the server's API and its refusals, and where the counts show
(`carf annotate --list`, `carf info`). The page itself is driven in tests/test_review_web.py."""

from __future__ import annotations

import json
import threading
import urllib.error
import urllib.request

import polars as pl
import pytest
from typer.testing import CliRunner
from view_factory import TAU1, TAU2, make_scored_dataset

from carf_cli.app import app
from carf_data.annotate import annotations, reviews
from carf_data.core import schema as S
from carf_data.core.errors import CarfError
from carf_data.core.store import Dataset
from carf_data.review import data, queue
from carf_data.review.server import Review, make_server


def _failed(ds: Dataset) -> list[str]:
    return sorted(ds.read(S.EPISODES).filter(pl.col(S.SUCCESS) == False)[S.EPISODE_ID].to_list())  # noqa: E712


def _successful(ds: Dataset) -> str:
    return ds.read(S.EPISODES).filter(pl.col(S.SUCCESS))[S.EPISODE_ID][0]


def test_accept_reopen_and_the_status_of_every_failed_episode(tmp_path):
    ds = make_scored_dataset(tmp_path / "ds", n_failed=3)
    a, b, c = _failed(ds)
    annotations.add(ds, a, 0, 10, S.PROGRESSIVE, author="x")
    reviews.accept(ds, b, author="y")
    reviews.accept(ds, b, author="z")  # again: the first row stays
    assert reviews.read(ds).select(S.EPISODE_ID, S.AUTHOR).rows() == [(b, "y")]
    assert reviews.status(ds).rows() == [(a, reviews.CORRECTED), (b, reviews.ACCEPTED), (c, reviews.OPEN)]
    assert reviews.counts(ds) == {"failed": 3, "reviewed": 2, "corrected": 1, "accepted": 1, "open": 1}
    stage = dict(ds.manifest["stages"]["score"])
    reviews.accept(ds, c)
    assert Dataset.open(ds.path).manifest["stages"]["score"]["status"] == stage["status"]  # accepting changes no class
    assert reviews.reopen(ds, c)[S.EPISODE_ID].to_list() == [c]
    assert reviews.reopen(ds, c).is_empty()
    assert reviews.counts(ds)["open"] == 1


@pytest.mark.parametrize("episode, needle", [("nope", "no episode 'nope'"), (None, "is not a failed episode")])
def test_accept_refuses_what_is_not_a_failed_episode_and_writes_nothing(tmp_path, episode, needle):
    ds = make_scored_dataset(tmp_path / "ds", n_failed=1)
    parts = ds.manifest["tables"].get(S.REVIEWS)
    with pytest.raises(CarfError, match=needle):
        reviews.accept(ds, episode or _successful(ds))
    assert Dataset.open(ds.path).manifest["tables"].get(S.REVIEWS) == parts


def test_the_queue_puts_open_episodes_first_then_the_most_uncertain(tmp_path):
    ds = make_scored_dataset(tmp_path / "ds", n_failed=4, num_steps=60)
    scored = data.load(ds)
    q = queue.order(scored, reviews.status(ds))
    # near: recomputed here from g and the thresholds the factory recorded
    g = scored.scores.with_columns(((pl.col(S.IMPORTANCE) - TAU1).abs() < 0.25 * (TAU1 - TAU2))
                                   .or_((pl.col(S.IMPORTANCE) - TAU2).abs() < 0.25 * (TAU1 - TAU2)).alias("n"))
    near = dict(g.group_by(S.EPISODE_ID).agg(pl.col("n").sum()).rows())
    assert dict(q.select(S.EPISODE_ID, queue.NEAR).rows()) == near
    assert (q[queue.AGAINST] > 0).any()  # the factory's failure step at 30 falls inside classes that contradict it
    assert q[queue.PRIORITY].to_list() == sorted(q[queue.PRIORITY].to_list(), reverse=True)
    top = q[S.EPISODE_ID][0]
    reviews.accept(ds, top)
    q2 = queue.order(scored, reviews.status(ds))
    assert q2[S.EPISODE_ID][-1] == top and q2["status"][-1] == reviews.ACCEPTED  # looked at: to the end
    assert q2[S.EPISODE_ID].head(3).to_list() == q[S.EPISODE_ID][1:].to_list()


def test_threads_adding_at_once_lose_no_row(tmp_path):
    ds_path = (make_scored_dataset(tmp_path / "ds", n_failed=1, num_steps=60)).path
    ep = _failed(Dataset.open(ds_path))[0]
    errors = []

    def add(i):
        try:  # each thread with a Dataset of its own, as each request of the server has
            annotations.add(Dataset.open(ds_path), ep, i, i + 1, S.INDETERMINATE, note=str(i), author="t")
        except Exception as e:  # noqa: BLE001
            errors.append(e)

    threads = [threading.Thread(target=add, args=(i,)) for i in range(16)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    ann = annotations.read(Dataset.open(ds_path))
    assert ann[S.ANNOTATION_ID].to_list() == list(range(1, 17))
    assert sorted(ann[S.START_STEP].to_list()) == list(range(16))


def test_processes_adding_at_once_lose_no_row(tmp_path):
    """`carf annotate` beside a running `carf review`: two processes, each adding in a loop."""
    import subprocess
    import sys

    ds = make_scored_dataset(tmp_path / "ds", n_failed=1, num_steps=60)
    ep, n = _failed(ds)[0], 10
    code = ("import sys; from carf_data.annotate import annotations; from carf_data.core.store import Dataset\n"
            "k = int(sys.argv[1]); sys.stdin.readline()\n"
            f"for i in range({n}): annotations.add(Dataset.open({str(ds.path)!r}), {ep!r}, i, i + 1, 'indeterminate', "
            "note=str(k), author='p')\n")
    procs = [subprocess.Popen([sys.executable, "-c", code, str(k)], stdin=subprocess.PIPE, text=True) for k in range(2)]
    for p in procs:  # both are started (imports done or not): go
        p.stdin.write("go\n")
        p.stdin.flush()
    assert [p.wait(120) for p in procs] == [0, 0]
    ann = annotations.read(Dataset.open(ds.path))
    assert ann[S.ANNOTATION_ID].to_list() == list(range(1, 2 * n + 1))
    assert sorted(ann[S.NOTE].to_list()) == ["0"] * n + ["1"] * n


@pytest.fixture
def served(tmp_path):
    ds = make_scored_dataset(tmp_path / "ds", n_failed=2, num_steps=60)
    from carf_data.review.config import ReviewConfig

    server = make_server(Review(ds.path, author="api", cfg=ReviewConfig(port=0)))
    t = threading.Thread(target=server.serve_forever, daemon=True)
    t.start()
    yield ds, server.url
    server.shutdown()
    server.server_close()


def _call(url, body=None, headers=None):
    req = urllib.request.Request(url, data=None if body is None else json.dumps(body).encode(),
                                 headers={"Content-Type": "application/json", **(headers or {})})
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, r.headers.get("Content-Type"), r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.headers.get("Content-Type"), e.read()


def test_the_api_serves_the_page_an_episode_its_frames_and_saves_marks(served):
    ds, url = served
    assert url.startswith("http://127.0.0.1:")
    code, ctype, body = _call(url)
    assert code == 200 and ctype.startswith("text/html") and b"/assets/review.js" in body
    for asset in ("review.js", "review.css"):
        assert _call(url + "assets/" + asset)[0] == 200
    state = json.loads(_call(url + "api/state")[2])
    first = state["queue"][0]["episode_id"]
    ep = json.loads(_call(url + f"api/episode?id={first}")[2])
    assert ep["num_steps"] == 60 and len(ep["g"]) == 60 and ep["frames"]["front"][:2] == [0, 3]
    code, ctype, jpeg = _call(url + f"api/frame?camera=front&episode={first}&step=3")
    stored = ds.read(S.frames_table("front")).filter((pl.col(S.EPISODE_ID) == first) & (pl.col(S.STEP) == 3))
    assert code == 200 and ctype == "image/jpeg" and jpeg == stored[S.IMAGE][0]  # the stored bytes, as stored
    code, _, out = _call(url + "api/annotate", {"episode": first, "start": 3, "end": 9, "class": "Failure-Critical"})
    out = json.loads(out)
    assert code == 200 and out["episode"]["person"][3:10] == [S.FAILURE_CRITICAL] * 6 + [None]
    assert out["state"]["agreement"]["chunks"] == 6 and out["state"]["counts"]["corrected"] == 1
    row = annotations.read(Dataset.open(ds.path)).row(0, named=True)
    assert (row[S.EPISODE_ID], row[S.START_STEP], row[S.END_STEP], row[S.CLASS], row[S.AUTHOR]) == (
        first, 3, 9, S.FAILURE_CRITICAL, "api")


@pytest.mark.parametrize("body, needle", [
    ({"start": 3, "end": 9, "class": "bogus"}, "unknown class 'bogus'"),
    ({"start": 9, "end": 3, "class": "progressive"}, "not a range inside the episode"),
    ({"start": "3", "end": 9, "class": "progressive"}, "start '3' is not a step number"),
    ({"episode": "SUCCESS", "start": 3, "end": 9, "class": "progressive"}, "is a successful episode"),
])
def test_the_api_refuses_invalid_marks_with_one_line_and_writes_nothing(served, body, needle):
    ds, url = served
    body = {"episode": _failed(ds)[0], **body}
    if body["episode"] == "SUCCESS":
        body["episode"] = _successful(ds)
    code, _, out = _call(url + "api/annotate", body)
    err = json.loads(out)["error"]
    assert code == 400 and needle in err and "\n" not in err
    assert annotations.read(Dataset.open(ds.path)).is_empty()


def test_the_api_refuses_other_hosts_and_non_json_posts(served):
    ds, url = served
    assert _call(url + "api/state", headers={"Host": "evil.example:80"})[0] == 403
    ep = _failed(ds)[0]
    req = urllib.request.Request(url + "api/accept", data=f"episode={ep}".encode(),
                                 headers={"Content-Type": "application/x-www-form-urlencoded"})
    with pytest.raises(urllib.error.HTTPError) as e:
        urllib.request.urlopen(req, timeout=10)
    assert e.value.code == 415
    assert reviews.read(Dataset.open(ds.path)).is_empty()


def test_the_page_loads_nothing_from_outside():
    from importlib import resources

    for name in ("index.html", "review.js", "review.css"):
        text = resources.files("carf_data.review").joinpath("assets", name).read_text()
        assert "http://" not in text and "https://" not in text and "//cdn" not in text, name


def test_annotate_list_and_info_show_how_many_are_reviewed(tmp_path):
    ds = make_scored_dataset(tmp_path / "ds", n_failed=3)
    a, b, _ = _failed(ds)
    annotations.add(ds, a, 0, 10, S.PROGRESSIVE, author="x")
    reviews.accept(ds, b)
    runner = CliRunner()
    out = runner.invoke(app, ["annotate", str(ds.path), "--list"], env={"COLUMNS": "200"})
    assert out.exit_code == 0, out.output
    assert "2 of 3 failed episodes reviewed (1 corrected, 1 accepted as is)" in out.output
    out = runner.invoke(app, ["info", str(ds.path), "--json"], env={"COLUMNS": "200"})
    assert out.exit_code == 0, out.output
    assert json.loads(out.output)["reviewed"] == {"failed": 3, "reviewed": 2, "corrected": 1, "accepted": 1, "open": 1}


def test_review_refuses_a_dataset_that_is_not_scored(tmp_path):
    from dataset_factory import make_dataset

    ds = make_dataset(tmp_path / "ds", n_failed=1)
    out = CliRunner().invoke(app, ["review", str(ds.path), "--no-open", "--port", "0"])
    assert out.exit_code == 2 and "has no scores yet" in out.output and "carf score DS" in out.output


def test_a_port_in_use_is_one_line(served):
    ds, url = served
    from carf_data.review.config import ReviewConfig

    port = int(url.rsplit(":", 1)[1].strip("/"))
    with pytest.raises(CarfError, match=f"port {port} on 127.0.0.1 is in use"):
        make_server(Review(ds.path, cfg=ReviewConfig(port=port)))
