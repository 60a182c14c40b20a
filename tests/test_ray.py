"""`carf ingest --ray`: one Ray task per recording on a local Ray instance (127.0.0.1 only), the same
tables as the local path bit for bit; a worker killed mid-task leaves the dataset as it was (or is retried),
and a re-run finishes it."""

from __future__ import annotations

import importlib.util
import threading
import time
from contextlib import ExitStack
from pathlib import Path

import psutil
import pytest
from ingest_fixtures import RIG_MAPPING, write_rig_mcap

from carf_data.core import schema as S
from carf_data.core.errors import CarfError
from carf_data.core.store import Dataset
from carf_data.executor import cluster
from carf_data.ingest.mapping import load_mapping
from carf_data.ingest.stage import IngestConfig, ingest

# Not imported here: carf_data.executor.cluster sets Ray's loopback-only switch before the first import.
pytestmark = pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="needs carf[ray]")


@pytest.fixture(scope="module")
def ray_local():
    """One local Ray instance (2 CPUs, loopback) for the module: carf uses an initialised Ray as it is.
    Two tries: Ray gives its agents a fixed 15 s to start, which a loaded 2-core machine can miss."""
    with ExitStack() as stack:
        try:
            ray = stack.enter_context(cluster.connected(cluster.LOCAL, num_cpus=2))
        except CarfError:
            ray = stack.enter_context(cluster.connected(cluster.LOCAL, num_cpus=2))
        assert {n["NodeManagerAddress"] for n in ray.nodes()} == {"127.0.0.1"}
        yield ray


def _recordings(root: Path, n: int, steps: int, camera_every: int = 3, first: int = 0) -> Path:
    for i in range(first, first + n):
        write_rig_mcap(root / ("success" if i % 2 else "failure") / f"ep_{i:04d}.mcap", ep=i, n=steps,
                       camera_every=camera_every)
    return root


def _same_bytes(a: Dataset, b: Dataset) -> None:
    """Every table lists the same parts, and each part file holds the same bytes."""
    assert a.tables() == b.tables()
    for t in a.tables():
        assert a.parts(t) == b.parts(t), t
        for pa_, pb in zip(a.part_paths(t), b.part_paths(t), strict=True):
            assert Path(pa_).read_bytes() == Path(pb).read_bytes(), (t, pa_)
    assert a.manifest["sources"].keys() == b.manifest["sources"].keys()


def test_ray_ingest_matches_the_local_path_bit_for_bit(tmp_path, ray_local):
    rec = _recordings(tmp_path / "rec", 5, 20)
    (rec / "failure" / "broken.mcap").write_bytes(b"not an mcap at all")
    (tmp_path / "rig.toml").write_text(RIG_MAPPING)
    m = load_mapping(tmp_path / "rig.toml")
    local = ingest([rec], tmp_path / "local", m)
    on_ray = ingest([rec], tmp_path / "ray", m, IngestConfig(ray=cluster.LOCAL))
    assert sorted(on_ray.ingested) == sorted(local.ingested) and len(on_ray.ingested) == 5
    assert [p for p, _ in on_ray.bad] == [p for p, _ in local.bad]
    a, b = Dataset.open(tmp_path / "local"), Dataset.open(tmp_path / "ray")
    _same_bytes(a, b)
    for t in (S.EPISODES, S.STEPS, S.frames_table("front")):
        assert a.read(t).equals(b.read(t)), t
    # Incremental on Ray too: nothing changed, nothing touched.
    manifest = (tmp_path / "ray" / "carf.json").read_bytes()
    again = ingest([rec], tmp_path / "ray", m, IngestConfig(ray=cluster.LOCAL))
    assert again.unchanged == 6 - 1 and not again.changed
    assert (tmp_path / "ray" / "carf.json").read_bytes() == manifest


def _kill_a_worker_mid_task(ray, stop: threading.Event, killed: list[int], task: str = "ingest_unit") -> None:
    """SIGKILL the first Ray worker seen running ``task`` (its process title is ray::<task>)."""
    me = psutil.Process()
    while not stop.is_set() and not killed:
        for p in psutil.process_iter(["pid", "cmdline"]):
            cmd = " ".join(p.info["cmdline"] or [])
            if f"ray::{task}" in cmd and p.pid != me.pid:
                try:
                    p.kill()
                    killed.append(p.pid)
                except psutil.NoSuchProcess:
                    continue
                return
        time.sleep(0.01)


def _ingest_with_a_kill(ray, srcs, out, m, retries: int):
    stop, killed = threading.Event(), []
    killer = threading.Thread(target=_kill_a_worker_mid_task, args=(ray, stop, killed))
    killer.start()
    try:
        return ingest(srcs, out, m, IngestConfig(ray=cluster.LOCAL, ray_retries=retries)), killed
    finally:
        stop.set()
        killer.join()


@pytest.mark.slow
def test_a_killed_ray_worker_leaves_the_dataset_as_it_was_and_a_rerun_finishes(tmp_path, ray_local):
    rec = _recordings(tmp_path / "rec", 3, 20)
    (tmp_path / "rig.toml").write_text(RIG_MAPPING)
    m = load_mapping(tmp_path / "rig.toml")
    out = tmp_path / "ds"
    ingest([rec], out, m)
    manifest = (out / "carf.json").read_bytes()
    _recordings(tmp_path / "more", 30, 200, camera_every=60, first=100)
    more = [rec, tmp_path / "more"]

    # No retries: the run fails with one CarfError and publishes nothing.
    with pytest.raises(CarfError, match="Ray worker died"):
        r, killed = _ingest_with_a_kill(ray_local, more, out, m, retries=0)
    assert (out / "carf.json").read_bytes() == manifest
    assert Dataset.open(out).read(S.EPISODES).height == 3

    # The re-run (with retries, and one more kill) finishes; the result equals the local path's.
    r, killed = _ingest_with_a_kill(ray_local, more, out, m, retries=cluster.RETRIES)
    assert killed, "no Ray worker was seen running ingest_unit"
    assert r.bad == [] and r.unchanged == 3 and len(r.ingested) == 30
    ingest(more, tmp_path / "local", m)
    _same_bytes(Dataset.open(tmp_path / "local"), Dataset.open(out))


# ---- carf score --ray: the inference as one Ray task per group of episodes ---------------------------------
def _scored_tables(ds: Dataset) -> dict[str, object]:
    return {t: ds.read(t).sort(S.EPISODE_ID, S.START_STEP) for t in (S.SCORES, S.SEGMENTS, S.CURATED)}


def _labelled(path: Path, n_success: int = 8, n_failed: int = 6, steps: int = 60):
    from score_factory import make_labelled

    return make_labelled(path, variants=2, n_success=n_success, n_failed=n_failed, num_steps=steps, changes=(30,))


def test_ray_score_matches_the_local_path_bit_for_bit(tmp_path, ray_local, monkeypatch):
    from carf_data.score import parts as score_parts
    from carf_data.score.config import ScorerConfig
    from carf_data.score.stage import ScoreConfig, score_dataset

    monkeypatch.setattr(score_parts, "GROUP_ROWS", 200)  # several groups, so several tasks
    local = _labelled(tmp_path / "local")
    _labelled(tmp_path / "ray")
    on_ray = Dataset.open(tmp_path / "ray")
    cfg = ScoreConfig(scorer=ScorerConfig(epochs=1, hidden=16))
    a = score_dataset(local, cfg)
    b = score_dataset(on_ray, ScoreConfig(scorer=cfg.scorer, ray=cluster.LOCAL))
    assert len(on_ray.parts(S.SCORES)) > 2 and len(on_ray.parts(S.SCORES)) == len(local.parts(S.SCORES))
    ta, tb = _scored_tables(Dataset.open(tmp_path / "local")), _scored_tables(Dataset.open(tmp_path / "ray"))
    for t in ta:
        assert ta[t].equals(tb[t]), t
    assert a.metrics["class_fractions"] == b.metrics["class_fractions"]
    assert a.failure_position == b.failure_position and a.summary.equals(b.summary)
    # the stage record does not depend on where the inference ran: nothing changed, nothing to do
    assert score_dataset(on_ray, cfg).path == "unchanged"


@pytest.mark.slow
def test_a_killed_ray_scoring_worker_leaves_the_dataset_as_it_was_and_a_rerun_finishes(tmp_path, ray_local,
                                                                                        monkeypatch):
    from carf_data.score import parts as score_parts
    from carf_data.score.config import ScorerConfig
    from carf_data.score.stage import ScoreConfig, score_dataset

    monkeypatch.setattr(score_parts, "GROUP_ROWS", 2000)
    ds = _labelled(tmp_path / "ds", n_success=30, n_failed=30, steps=300)
    cfg = ScoreConfig(scorer=ScorerConfig(epochs=1, hidden=16))
    score_dataset(ds, cfg)  # scored once here: the state a failed re-run must leave as it was
    manifest = (tmp_path / "ds" / "carf.json").read_bytes()
    files = sorted(p.relative_to(tmp_path) for p in (tmp_path / "ds").rglob("*"))

    def run(retries: int):
        stop, killed = threading.Event(), []
        killer = threading.Thread(target=_kill_a_worker_mid_task, args=(ray_local, stop, killed, "score_group"))
        killer.start()
        try:
            return score_dataset(Dataset.open(tmp_path / "ds"), ScoreConfig(
                scorer=cfg.scorer, tau1=0.2, ray=cluster.LOCAL, ray_retries=retries), retrain=True), killed
        finally:
            stop.set()
            killer.join()

    with pytest.raises(CarfError, match="Ray worker died"):
        run(retries=0)
    assert (tmp_path / "ds" / "carf.json").read_bytes() == manifest
    assert sorted(p.relative_to(tmp_path) for p in (tmp_path / "ds").rglob("*")) == files  # no part left behind
    r, killed = run(retries=cluster.RETRIES)
    assert killed, "no Ray worker was seen running score_group"
    local = _labelled(tmp_path / "local", n_success=30, n_failed=30, steps=300)
    score_dataset(local, ScoreConfig(scorer=cfg.scorer, tau1=0.2))
    ta, tb = _scored_tables(Dataset.open(tmp_path / "local")), _scored_tables(Dataset.open(tmp_path / "ds"))
    for t in ta:
        assert ta[t].equals(tb[t]), t
