"""The segment viewer: write a real view, read every .rrd back with Rerun's own reader, compare with
the tables (issue 6, item 7)."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import rerun as rr
from typer.testing import CliRunner
from view_factory import TAU1, TAU2, make_scored_dataset

from carf_data import view as V
from carf_data.core import schema as S
from carf_data.core.errors import CarfError
from carf_data.view import launch


def read_rrd(path: Path) -> dict[str, dict[str, list]]:
    """entity path -> {"static": [record batch ...], "temporal": [...]} of the file's one recording."""
    reader = rr.chunk.RrdReader(path)
    assert len(reader.recordings()) == 1
    out: dict[str, dict[str, list]] = defaultdict(lambda: {"static": [], "temporal": []})
    for chunk in reader.stream().collect().stream().to_chunks():
        out[chunk.entity_path.lstrip("/")]["static" if chunk.is_static else "temporal"].append(chunk.to_record_batch())
    return out


def column(batches: list, name: str, timeline: str = V.STEP_TIMELINE) -> tuple[np.ndarray, list]:
    """(step of each row, that row's values of component ``name``), over all chunks, sorted by step."""
    steps, values = [], []
    for rb in batches:
        steps += rb.column(timeline).to_pylist()
        values += rb.column(name).to_pylist()
    order = np.argsort(steps, kind="stable")
    return np.asarray(steps)[order], [values[i] for i in order]


def static_value(batches: list, name: str):
    for rb in batches:
        if name in rb.schema.names:
            return rb.column(name).to_pylist()[0]
    raise KeyError(name)


@pytest.fixture(scope="module")
def scored(tmp_path_factory):
    return make_scored_dataset(tmp_path_factory.mktemp("view") / "ds")


@pytest.fixture(scope="module")
def view(scored, tmp_path_factory):
    out = tmp_path_factory.mktemp("out") / "segments"
    result = V.show(scored, rrd=out)
    return result, {p.name: read_rrd(p) for p in sorted(out.glob("*.rrd"))}


def _episode_files(recs):
    return {k: v for k, v in recs.items() if k != V.DATASET_FILE}


def test_view_matches_the_tables(scored, view):
    result, recs = view
    episodes = scored.read(S.EPISODES)
    failed = episodes.filter(~pl.col(S.SUCCESS))[S.EPISODE_ID].to_list()
    assert result.path.is_dir() and result.message.endswith(f"open it with: rerun {result.path}")
    eps = _episode_files(recs)
    assert len(eps) == len(failed)  # failed episodes only by default
    # The layout travels once, in the first episode's file (and as carf.rbl beside the recordings).
    blueprints = [len(rr.chunk.RrdReader(result.path / name).blueprints()) for name in sorted(eps)]
    assert blueprints == [1] + [0] * (len(eps) - 1)
    assert (result.path / V.BLUEPRINT_FILE).is_file()
    scores = scored.read(S.SCORES)
    frames = scored.read(S.frames_table("front"))
    n_frames = 0
    for i, eid in enumerate(sorted(failed)):
        rec = eps[V.episode_file(i, eid)]
        for entity in (V.IMPORTANCE_G, V.TAU1_LINE, V.TAU2_LINE, V.PROGRESS_PREDICTED, V.GRIPPER_STATE, V.EVENTS,
                       V.camera_entity("front"), V.WORLD_PATH, V.WORLD_ARROWS, V.WORLD_EE, V.FAILURE_MARKER,
                       V.HISTOGRAM_BARS, V.HISTOGRAM_THRESHOLDS):
            assert entity in rec, (eid, entity)
        sc = scores.filter(pl.col(S.EPISODE_ID) == eid).sort(S.START_STEP)
        steps, g = column(rec[V.IMPORTANCE_G]["temporal"], "Scalars:scalars")
        assert steps.tolist() == sc[S.START_STEP].to_list()
        # g logged as float64 from the float32 table: exactly equal.
        np.testing.assert_array_equal(np.concatenate(g), sc[S.IMPORTANCE].to_numpy().astype(np.float64))
        _, colors = column(rec[V.IMPORTANCE_G]["temporal"], "SeriesLines:colors")
        want = [V.rgba(V.CLASS_COLORS[c]) for c in sc[S.SEGMENT_CLASS]]
        assert [c[0] for c in colors] == want
        assert {S.PROGRESSIVE, S.FAILURE_CRITICAL, S.INDETERMINATE} <= set(sc[S.SEGMENT_CLASS])
        # Both thresholds, as lines spanning the episode's chunks.
        for path, tau in ((V.TAU1_LINE, TAU1), (V.TAU2_LINE, TAU2)):
            st, vals = column(rec[path]["temporal"], "Scalars:scalars")
            assert st.tolist() == [0, sc[S.START_STEP].max()]
            np.testing.assert_allclose(np.concatenate(vals), [tau, tau])
            assert f"{tau:+.3f}" in static_value(rec[path]["static"], "SeriesLines:names")[0]
        # Frames: encoded bytes as stored, on both timelines.
        fr = frames.filter(pl.col(S.EPISODE_ID) == eid).sort(S.STEP)
        fsteps, blobs = column(rec[V.camera_entity("front")]["temporal"], "EncodedImage:blob")
        assert fsteps.tolist() == fr[S.STEP].to_list()
        assert [bytes(b[0]) for b in blobs] == fr[S.IMAGE].to_list()
        assert V.TIME_TIMELINE in rec[V.camera_entity("front")]["temporal"][0].schema.names
        n_frames += len(blobs)
        # The recorded failure step is marked.
        fs, _ = column(rec[V.FAILURE_MARKER]["temporal"], "Scalars:scalars")
        assert fs.tolist() == [episodes.filter(pl.col(S.EPISODE_ID) == eid)[S.FAILURE_STEP].item()]
    assert n_frames == frames.filter(pl.col(S.EPISODE_ID).is_in(failed)).height


def test_segment_events_and_3d_path_follow_the_segments(scored, view):
    _, recs = view
    segs = scored.read(S.SEGMENTS)
    eid = "failure/ep_002"
    rec = _episode_files(recs)[V.episode_file(0, eid)]
    seg = segs.filter(pl.col(S.EPISODE_ID) == eid).sort(S.START_STEP)
    steps, levels = column(rec[V.EVENTS]["temporal"], "TextLog:level")
    _, texts = column(rec[V.EVENTS]["temporal"], "TextLog:text")
    seg_rows = [(s, lv[0], t[0]) for s, lv, t in zip(steps, levels, texts, strict=True) if lv[0] in S.CLASSES]
    assert [(s, lv) for s, lv, _ in seg_rows] == list(zip(seg[S.START_STEP], seg[S.SEGMENT_CLASS], strict=True))
    for (_, _, text), row in zip(seg_rows, seg.iter_rows(named=True), strict=True):
        assert f"steps {row[S.START_STEP]}–{row[S.END_STEP] - 1}" in text and f"{row[S.MEAN_IMPORTANCE]:+.3f}" in text
    # One 3D strip per segment, coloured by its class, covering the path end to end.
    strips = static_value(rec[V.WORLD_PATH]["static"], "LineStrips3D:strips")
    colors = static_value(rec[V.WORLD_PATH]["static"], "LineStrips3D:colors")
    assert colors == [V.rgba(V.CLASS_COLORS[c]) for c in seg[S.SEGMENT_CLASS]]
    assert sum(len(s) for s in strips) == 60 + len(seg) - 1  # each strip repeats the next one's first point


def test_dataset_recording_histogram_and_segment_list(scored, view):
    _, recs = view
    rec = recs[V.DATASET_FILE]
    segs = scored.read(S.SEGMENTS).filter(pl.col(S.SEGMENT_CLASS) != S.SUCCESS_CLASS)
    _, texts = column(rec[V.DATASET_SEGMENTS]["temporal"], "TextLog:text", V.EPISODE_TIMELINE)
    assert len(texts) == len(segs)
    assert all(t[0].split(" · ")[0] in set(segs[S.EPISODE_ID]) for t in texts)  # each names its episode
    labels = static_value(rec[V.HISTOGRAM_THRESHOLDS]["static"], "LineStrips2D:labels")
    assert labels == [f"τ1 = {TAU1:+.3f}", f"τ2 = {TAU2:+.3f}"]
    failed = scored.read(S.SCORES).filter(pl.col(S.SEGMENT_CLASS) != S.SUCCESS_CLASS)
    for c in (S.PROGRESSIVE, S.FAILURE_CRITICAL, S.INDETERMINATE):
        _, n = column(rec[f"{V.DATASET_COUNTS}/{c}"]["temporal"], "Scalars:scalars", V.EPISODE_TIMELINE)
        assert sum(x[0] for x in n) == (failed[S.SEGMENT_CLASS] == c).sum()


def test_histogram_counts_every_failed_chunk_once():
    rng = np.random.default_rng(0)
    g = rng.normal(0, 0.1, 500)
    cls = np.where(g >= 0.05, S.PROGRESSIVE, np.where(g <= -0.05, S.FAILURE_CRITICAL, S.INDETERMINATE)).astype(object)
    h = V.histogram(g, cls, [(0.05, -0.05)], bins=20)
    assert h.total == 500
    assert h.lo < g.min() and h.hi > g.max()
    for c in (S.PROGRESSIVE, S.FAILURE_CRITICAL):
        assert h.counts[c].sum() == (cls == c).sum()
    # No progressive chunk falls in a bin wholly below tau1.
    assert h.counts[S.PROGRESSIVE][h.edges[1:] < 0.05].sum() == 0


def test_new_thresholds_reclassify_from_stored_g(scored, tmp_path):
    t1, t2 = 0.13, -0.001
    V.show(scored, rrd=tmp_path / "a", tau1=t1, tau2=t2)
    scores = scored.read(S.SCORES).sort(S.EPISODE_ID, S.START_STEP)
    for i, eid in enumerate(sorted(scores.filter(pl.col(S.SEGMENT_CLASS) != S.SUCCESS_CLASS)[S.EPISODE_ID].unique())):
        rec = read_rrd(tmp_path / "a" / V.episode_file(i, eid))
        g = scores.filter(pl.col(S.EPISODE_ID) == eid)[S.IMPORTANCE].to_numpy()
        want = np.where(g >= t1, S.PROGRESSIVE, np.where(g <= t2, S.FAILURE_CRITICAL, S.INDETERMINATE))
        _, colors = column(rec[V.IMPORTANCE_G]["temporal"], "SeriesLines:colors")
        assert [c[0] for c in colors] == [V.rgba(V.CLASS_COLORS[c]) for c in want]
        _, tau = column(rec[V.TAU1_LINE]["temporal"], "Scalars:scalars")
        assert tau[0] == [t1]
    # The stored tables are untouched; the default view name says which thresholds it shows.
    assert scored.read(S.SCORES).sort(S.EPISODE_ID, S.START_STEP).equals(scores)
    r = V.show(scored, tau1=t1, tau2=t2)
    assert r.path == scored.path / "views" / "tau1=0.13_tau2=-0.001"


def test_include_success_shows_label_beside_prediction(scored, tmp_path):
    V.show(scored, rrd=tmp_path / "v", include_success=True, episodes=["success/ep_000"])
    files = [p for p in (tmp_path / "v").glob("*.rrd") if p.name != V.DATASET_FILE]
    assert len(files) == 1
    rec = read_rrd(files[0])
    steps, label = column(rec[V.PROGRESS_LABEL]["temporal"], "Scalars:scalars")
    lab = scored.read(S.LABELS).filter(pl.col(S.EPISODE_ID) == "success/ep_000").sort(S.STEP)
    np.testing.assert_array_equal(np.concatenate(label), lab[S.PROGRESS].to_numpy().astype(np.float64))
    assert V.PROGRESS_PREDICTED in rec and V.FAILURE_MARKER not in rec
    # The success class has its own colour, not one of the three failure classes.
    _, colors = column(rec[V.IMPORTANCE_G]["temporal"], "SeriesLines:colors")
    assert {c[0] for c in colors} == {V.rgba(V.CLASS_COLORS[S.SUCCESS_CLASS])}


def test_without_ee_pos_or_camera_the_view_still_opens(tmp_path):
    ds = make_scored_dataset(tmp_path / "ds", n_success=1, n_failed=1, num_steps=40, camera=None, ee_pos=False)
    V.show(ds, rrd=tmp_path / "v")
    rec = read_rrd(tmp_path / "v" / V.episode_file(0, "failure/ep_001"))
    assert V.IMPORTANCE_G in rec
    assert not any(e.startswith((V.WORLD, V.CAMERA)) for e in rec)


def test_default_destination_without_display(scored, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    r = V.show(scored)
    assert r.path == scored.path / "views" / f"tau1={TAU1:g}_tau2={TAU2:g}"
    assert r.message.endswith(f"open it with: rerun {r.path}")
    assert (r.path / V.DATASET_FILE).is_file() and r.pid is None
    assert scored.stage("view")["config"]["name"] == f"tau1={TAU1:g}_tau2={TAU2:g}"


def test_stale_scores_are_shown_with_a_note(scored, tmp_path):
    import shutil

    from carf_data.core.store import Dataset

    shutil.copytree(scored.path, tmp_path / "ds")
    ds = Dataset.open(tmp_path / "ds")
    assert "the scores are stale" not in V.show(ds, rrd=tmp_path / "fresh").message
    ds.manifest["stages"]["score"]["status"] = "stale"  # what `carf label` does to it
    ds.save_manifest()
    assert "the scores are stale" in V.show(ds, rrd=tmp_path / "old").message


def test_user_mistakes_are_one_line_errors(scored, tmp_path):
    with pytest.raises(CarfError, match="no episode 'nope'"):
        V.show(scored, episodes=["nope"])
    with pytest.raises(CarfError, match="tau2 .* must be below tau1"):
        V.show(scored, tau1=0.0, tau2=0.1)
    from dataset_factory import make_dataset

    unscored = make_dataset(tmp_path / "raw", n_success=1, n_failed=1, num_steps=20)
    with pytest.raises(CarfError, match="has no scores yet.*carf score"):
        V.show(unscored)
    from carf_cli.app import app

    res = CliRunner().invoke(app, ["view", str(scored.path), "--episode", "nope"])
    assert res.exit_code == 2
    assert "no episode 'nope'" in res.output and "Traceback" not in res.output


def test_cli_writes_the_view(scored, tmp_path):
    from carf_cli.app import app

    out = tmp_path / "cli"
    res = CliRunner().invoke(app, ["view", str(scored.path), "--rrd", str(out), "--tau1", "0.1", "--tau2", "-0.1"])
    assert res.exit_code == 0, res.output
    assert len(list(out.glob("*.rrd"))) == 4  # 3 failed episodes + dataset.rrd


def test_serve_starts_the_web_viewer_on_localhost(view):
    import os
    import signal
    import socket
    import urllib.request

    result, _ = view
    ports = []
    for _ in range(2):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            ports.append(s.getsockname()[1])
    cfg = V.ViewConfig(web_port=ports[0], grpc_port=ports[1])
    pid, url = V.serve_web(sorted(result.path.glob("*.rrd")), cfg)
    try:
        assert url.startswith(f"http://127.0.0.1:{ports[0]}/")
        assert b"<html" in urllib.request.urlopen(f"http://127.0.0.1:{ports[0]}/", timeout=5).read().lower()
    finally:
        os.kill(pid, signal.SIGTERM)


def test_live_viewer_when_a_display_exists(scored, tmp_path, monkeypatch):
    monkeypatch.setenv("DISPLAY", ":0")
    opened = []
    # Our own launcher is replaced (a test machine has no screen); the recordings are real.
    monkeypatch.setattr(launch, "spawn_viewer", lambda path: opened.append(path) or 4242)
    r = V.show(scored)
    assert opened == [r.path] and r.pid == 4242 and r.message.endswith("opened it in the Rerun viewer")
    r = V.show(scored, rrd=tmp_path / "only-write")  # --rrd writes and opens nothing
    assert opened == [scored.path / "views" / f"tau1={TAU1:g}_tau2={TAU2:g}"] and r.pid is None


def _has_vulkan() -> bool:
    icd = Path("/usr/share/vulkan/icd.d")
    return icd.is_dir() and any(icd.glob("*.json"))


@pytest.mark.slow
@pytest.mark.skipif(not _has_vulkan(), reason="needs a Vulkan driver (apt-get install mesa-vulkan-drivers)")
def test_screenshot_of_the_default_layout(view, tmp_path):
    from PIL import Image

    result, _ = view
    png = V.screenshot(result.path, tmp_path / "shot.png")
    img = Image.open(png)
    assert img.size[0] >= 1280 and img.size[1] >= 720
    # Not a blank window: the class colours of the g series are on screen.
    rgb = np.asarray(img.convert("RGB")).reshape(-1, 3)
    for c in (S.PROGRESSIVE, S.FAILURE_CRITICAL):
        assert (np.abs(rgb.astype(int) - V.CLASS_COLORS[c]).sum(1) < 30).sum() > 200, c


def test_every_camera_is_logged(tmp_path):
    ds = make_scored_dataset(tmp_path / "ds", n_success=1, n_failed=1, num_steps=30)
    front = ds.read(S.frames_table("front"))
    ds.write(S.frames_table("wrist"), front)  # a second camera, with the same frames
    V.show(ds, rrd=tmp_path / "v")
    rec = read_rrd(tmp_path / "v" / V.episode_file(0, "failure/ep_001"))
    n = front.filter(pl.col(S.EPISODE_ID) == "failure/ep_001").height
    for cam in ("front", "wrist"):
        steps, _ = column(rec[V.camera_entity(cam)]["temporal"], "EncodedImage:blob")
        assert len(steps) == n, cam


def test_dataset_summary_shows_the_failure_position_shares(scored, view):
    from carf_data.score import failure_position as fp

    _, recs = view
    (text,) = static_value(recs[V.DATASET_FILE][V.DATASET_SUMMARY]["static"], "TextDocument:text")
    want = fp.summary(scored.read(S.SCORES), scored.read(S.EPISODES), 16)
    assert want is not None
    assert "\n".join(fp.markdown(want)) in text  # the headline and every mode / position row
    assert "post-failure progressive rate" in text and "| no_grasp | before |" in text


@pytest.mark.parametrize("failure_step", [True, False])
def test_screenshot_step_with_and_without_a_failure_step(tmp_path, failure_step):
    """`carf view DS --screenshot` on a dataset whose failed episodes record no failure_step (a CSV sidecar
    or a mask labelled them) pauses at the middle of the g series; the static style chunks carry no step
    (issue 24, item 1: a KeyError on 'step' before)."""
    from carf_data.view.headless import default_step

    ds = make_scored_dataset(tmp_path / "ds", n_success=1, n_failed=1, num_steps=40, failure_step=failure_step)
    result = V.show(ds, rrd=tmp_path / "v")
    rrd = tmp_path / "v" / V.episode_file(0, "failure/ep_001")
    assert result.path.is_dir() and rrd.is_file()
    recorded = ds.read(S.EPISODES).filter(pl.col(S.EPISODE_ID) == "failure/ep_001")[S.FAILURE_STEP][0]
    assert (recorded is not None) == failure_step
    steps, _ = column(read_rrd(rrd)[V.IMPORTANCE_G]["temporal"], "Scalars:scalars")
    assert default_step(rrd) == (recorded if failure_step else int(sorted(steps)[len(steps) // 2]))
