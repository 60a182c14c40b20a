"""`carf ingest s3://bucket/prefix` (and any fsspec URL): recordings read in place from a real S3 endpoint (moto's
server on 127.0.0.1, dummy credentials set for this module only) through real s3fs; the tables equal a local
ingest of the same files bit for bit; re-runs go by the objects' ETag / size / mtime; `--workers` and `--ray`
workers fetch their own objects; a bad URL, bucket, endpoint or credentials is one CarfError line."""

from __future__ import annotations

import importlib.util
import json
import socket
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
from ingest_fixtures import RIG_MAPPING, write_rig_mcap
from test_hdf5_ingest import ROBOMIMIC, write_robomimic

from carf_data.core import schema as S
from carf_data.core.errors import CarfError
from carf_data.core.store import Dataset
from carf_data.ingest.config import IngestConfig
from carf_data.ingest.mapping import lerobot_default, load_mapping, parse_mapping
from carf_data.ingest.remote import storage_options
from carf_data.ingest.stage import ingest

pytestmark = pytest.mark.skipif(importlib.util.find_spec("moto") is None or importlib.util.find_spec("s3fs") is None,
                                reason="needs moto[server] (the dev extra) and s3fs (carf[storage])")

BUCKET = "recordings"
DUMMY = {"AWS_ACCESS_KEY_ID": "carf-test", "AWS_SECRET_ACCESS_KEY": "carf-test-secret",
         "AWS_DEFAULT_REGION": "us-east-1", "AWS_EC2_METADATA_DISABLED": "true"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def endpoint():
    """A local S3 endpoint (moto's server, 127.0.0.1 only) with one bucket; the dummy credentials and the
    endpoint in the environment for this module (spawned --workers inherit them), restored afterwards."""
    from moto.server import ThreadedMotoServer

    port = _free_port()
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port)
    server.start()
    url = f"http://127.0.0.1:{port}"
    with pytest.MonkeyPatch.context() as mp:
        for k, v in {**DUMMY, "AWS_ENDPOINT_URL": url}.items():
            mp.setenv(k, v)
        _s3().mkdir(BUCKET)
        yield url
    server.stop()


def _s3():
    import s3fs

    return s3fs.S3FileSystem(skip_instance_cache=True)


def _upload(local: Path, prefix: str) -> str:
    """Every file under ``local`` to s3://BUCKET/<prefix>/ (same relative names); the prefix's URL."""
    fs = _s3()
    for p in sorted(q for q in local.rglob("*") if q.is_file()):
        fs.put_file(str(p), f"{BUCKET}/{prefix}/{p.relative_to(local).as_posix()}")
    return f"s3://{BUCKET}/{prefix}"


def _recordings(root: Path, n: int = 4, steps: int = 20) -> Path:
    for i in range(n):
        write_rig_mcap(root / ("success" if i % 2 else "failure") / f"ep_{i:04d}.mcap", ep=i, n=steps, camera_every=3)
    return root


def _same_tables(local: Dataset, remote: Dataset) -> None:
    """steps and frames: the same part files byte for byte; episodes: the same rows, but for `source` (a path
    there, the object's URL here)."""
    assert local.tables() == remote.tables()
    for t in local.tables():
        if t == S.EPISODES:
            continue
        a, b = local.part_paths(t), remote.part_paths(t)
        assert len(a) == len(b) and a, t
        for pa_, pb in zip(a, b, strict=True):
            assert Path(pa_).read_bytes() == Path(pb).read_bytes(), (t, pa_, pb)
    ea, eb = local.read(S.EPISODES), remote.read(S.EPISODES)
    assert ea.drop(S.SOURCE).equals(eb.drop(S.SOURCE))
    assert all(s.startswith("s3://") for s in eb[S.SOURCE].to_list())
    assert [s.rsplit("/", 1)[-1] for s in ea[S.SOURCE].to_list()] == [s.rsplit("/", 1)[-1]
                                                                       for s in eb[S.SOURCE].to_list()]


def _mcap_mapping(tmp_path: Path):
    """The rig's mapping, with the sidecar CSV first among the label sources."""
    text = RIG_MAPPING.replace('success = ["metadata", "path"]', 'success = ["csv", "metadata", "path"]')
    assert text != RIG_MAPPING
    (tmp_path / "rig.toml").write_text(text)
    return load_mapping(tmp_path / "rig.toml")


def test_mcap_on_s3_matches_a_local_ingest_and_reruns_by_etag(tmp_path, endpoint):
    rec = _recordings(tmp_path / "rec")
    (rec / "labels.csv").write_text("file,success\nfailure/ep_0000.mcap,true\n")  # the sidecar is fetched too
    url = _upload(rec, "mcap")
    m = _mcap_mapping(tmp_path)
    local = ingest([rec], tmp_path / "local", m)
    r = ingest([url], tmp_path / "remote", m)
    assert r.bad == [] and len(r.ingested) == 4 and r.episodes_added == 4
    assert sorted(r.ingested) == [f"{url}/{p}" for p in ("failure/ep_0000.mcap", "failure/ep_0002.mcap",
                                                          "success/ep_0001.mcap", "success/ep_0003.mcap")]
    _same_tables(Dataset.open(tmp_path / "local"), Dataset.open(tmp_path / "remote"))
    ep = Dataset.open(tmp_path / "remote").read(S.EPISODES)
    assert dict(zip(ep[S.EPISODE_ID].to_list(), ep[S.SUCCESS].to_list(), strict=True))["failure/ep_0000"] is True
    assert local.episodes_added == 4
    manifest = json.loads((tmp_path / "remote" / "carf.json").read_text())
    rec0 = manifest["sources"][f"{url}/failure/ep_0000.mcap"]
    assert rec0["root"] == url and rec0["object"].startswith("etag=") and "size=" in rec0["object"]
    assert rec0["sha256"] == json.loads((tmp_path / "local" / "carf.json").read_text())["sources"][
        str((rec / "failure" / "ep_0000.mcap").resolve())]["sha256"]

    # Nothing changed: nothing read, the dataset untouched.
    before = (tmp_path / "remote" / "carf.json").read_bytes()
    again = ingest([url], tmp_path / "remote", m)
    assert again.ingested == [] and again.unchanged == 4 and not again.changed
    assert (tmp_path / "remote" / "carf.json").read_bytes() == before

    # One object replaced: only it is read again, and the tables still equal a local ingest of the same files.
    write_rig_mcap(rec / "success" / "ep_0001.mcap", ep=7, n=25, camera_every=3)
    _s3().put_file(str(rec / "success" / "ep_0001.mcap"), f"{BUCKET}/mcap/success/ep_0001.mcap")
    changed = ingest([url], tmp_path / "remote", m)
    assert changed.ingested == [f"{url}/success/ep_0001.mcap"] and changed.unchanged == 3
    assert ingest([rec], tmp_path / "local", m).ingested == [str((rec / "success" / "ep_0001.mcap").resolve())]
    _same_tables(Dataset.open(tmp_path / "local"), Dataset.open(tmp_path / "remote"))

    # An edited labels CSV re-reads the files under it (as a local ingest does).
    (rec / "labels.csv").write_text("file,success\nfailure/ep_0000.mcap,false\n")
    _s3().put_file(str(rec / "labels.csv"), f"{BUCKET}/mcap/labels.csv")
    relabelled = ingest([url], tmp_path / "remote", m)
    assert len(relabelled.ingested) == 4
    ep = Dataset.open(tmp_path / "remote").read(S.EPISODES)
    assert dict(zip(ep[S.EPISODE_ID].to_list(), ep[S.SUCCESS].to_list(), strict=True))["failure/ep_0000"] is False


def test_hdf5_on_s3_with_two_workers_matches_a_local_ingest(tmp_path, endpoint):
    rec = tmp_path / "rec"
    write_robomimic(rec / "lift_ph.hdf5")
    write_robomimic(rec / "more" / "lift_mh.hdf5", lengths=(8, 6, 5))
    url = _upload(rec, "hdf5")
    m = parse_mapping(ROBOMIMIC)
    ingest([rec], tmp_path / "local", m)
    r = ingest([url], tmp_path / "remote", m, IngestConfig(workers=2))
    assert r.bad == [] and sorted(r.ingested) == [f"{url}/lift_ph.hdf5", f"{url}/more/lift_mh.hdf5"]
    assert r.episodes_added == 6
    _same_tables(Dataset.open(tmp_path / "local"), Dataset.open(tmp_path / "remote"))
    assert ingest([url], tmp_path / "remote", m, IngestConfig(workers=2)).unchanged == 2


def test_ros_bags_and_zarr_stores_on_s3_match_a_local_ingest(tmp_path, endpoint):
    """A rosbag2 folder (its .db3 with metadata.yaml), a ROS 1 .bag, a .zarr.zip and a .zarr folder store."""
    pytest.importorskip("rosbags", reason="the formats extra")
    pytest.importorskip("zarr", reason="the formats extra")
    from test_rosbag_ingest import MAPPING as BAGS
    from test_rosbag_ingest import write_bag, write_db3
    from test_zarr_ingest import MAPPING as ZARR
    from test_zarr_ingest import write_buffer

    from carf_data.ingest.mapping import loads_mapping

    bags = tmp_path / "bags"
    write_db3(bags / "success" / "ep_0000", 0)
    write_bag(bags / "failure" / "ep_0001.bag", 1)
    stores = tmp_path / "stores"
    write_buffer(stores / "success" / "umi.zarr.zip")
    write_buffer(stores / "failure" / "v3.zarr", zarr_format=3)
    for rec, text, n in ((bags, BAGS, 2), (stores, ZARR, 6)):
        m = loads_mapping(text.format(extra=""))
        ingest([rec], tmp_path / f"local_{rec.name}", m)
        url = _upload(rec, rec.name)
        r = ingest([url], tmp_path / f"remote_{rec.name}", m)
        assert r.bad == [] and r.episodes_added == n, r.bad
        _same_tables(Dataset.open(tmp_path / f"local_{rec.name}"), Dataset.open(tmp_path / f"remote_{rec.name}"))
        assert ingest([url], tmp_path / f"remote_{rec.name}", m).unchanged == 2


def test_one_object_url_and_a_corrupt_object(tmp_path, endpoint):
    rec = _recordings(tmp_path / "rec", n=2)
    (rec / "failure" / "broken.mcap").write_bytes(b"not an mcap at all")
    url = _upload(rec, "corrupt")
    m = _mcap_mapping(tmp_path)
    r = ingest([url], tmp_path / "ds", m)
    assert len(r.ingested) == 2 and [p for p, _ in r.bad] == [f"{url}/failure/broken.mcap"]
    cause = r.bad[0][1]
    assert cause.startswith(f"{url}/failure/broken.mcap: ") and "carf-fetch" not in cause and "\n" not in cause
    one = ingest([f"{url}/success/ep_0001.mcap"], tmp_path / "one", m)
    assert one.ingested == [f"{url}/success/ep_0001.mcap"]
    assert Dataset.open(tmp_path / "one").read(S.EPISODES)[S.EPISODE_ID].to_list() == ["ep_0001"]  # as for a file


def test_ray_workers_fetch_their_own_objects(tmp_path, endpoint):
    if importlib.util.find_spec("ray") is None:
        pytest.skip("needs carf[ray]")
    from carf_data.executor import cluster

    rec = _recordings(tmp_path / "rec", n=3)
    url = _upload(rec, "ray")
    m = _mcap_mapping(tmp_path)
    ingest([rec], tmp_path / "local", m)
    # The endpoint and credentials as storage options: they travel with each task, whatever Ray's workers' env.
    opts = (("endpoint_url", endpoint), ("key", DUMMY["AWS_ACCESS_KEY_ID"]), ("secret", DUMMY["AWS_SECRET_ACCESS_KEY"]))
    try:
        ctx = cluster.connected(cluster.LOCAL, num_cpus=2)
        ray = ctx.__enter__()
    except CarfError:  # Ray gives its agents a fixed 15 s to start, which a loaded 2-core machine can miss
        ctx = cluster.connected(cluster.LOCAL, num_cpus=2)
        ray = ctx.__enter__()
    try:
        assert {n["NodeManagerAddress"] for n in ray.nodes()} == {"127.0.0.1"}
        r = ingest([url], tmp_path / "ray", m, IngestConfig(ray=cluster.LOCAL, storage_options=opts))
    finally:
        ctx.__exit__(None, None, None)
    assert r.bad == [] and len(r.ingested) == 3
    _same_tables(Dataset.open(tmp_path / "local"), Dataset.open(tmp_path / "ray"))


def test_any_fsspec_url_memory_and_file(tmp_path):
    import fsspec

    rec = _recordings(tmp_path / "rec", n=2)
    m = _mcap_mapping(tmp_path)
    ingest([rec], tmp_path / "local", m)
    mem = fsspec.filesystem("memory")
    for p in sorted(q for q in rec.rglob("*.mcap")):
        mem.pipe_file(f"/carf-test/{p.relative_to(rec).as_posix()}", p.read_bytes())
    try:
        r = ingest(["memory://carf-test"], tmp_path / "mem", m)  # one process: the memory filesystem is its own
    finally:
        mem.rm("/carf-test", recursive=True)
    assert r.bad == [] and len(r.ingested) == 2
    ea = Dataset.open(tmp_path / "local").read(S.EPISODES)
    assert Dataset.open(tmp_path / "mem").read(S.STEPS).equals(Dataset.open(tmp_path / "local").read(S.STEPS))
    f = ingest([f"file://{rec}"], tmp_path / "file", m)
    assert f.bad == [] and len(f.ingested) == 2
    assert Dataset.open(tmp_path / "file").read(S.EPISODES).drop(S.SOURCE).equals(ea.drop(S.SOURCE))
    assert ingest([f"file://{rec}"], tmp_path / "file", m).unchanged == 2


def test_a_missing_bucket_is_one_line_from_the_cli(tmp_path, endpoint):
    (tmp_path / "rig.toml").write_text(RIG_MAPPING)
    url = f"s3://{BUCKET}-missing/prefix"
    out = subprocess.run([sys.executable, "-m", "carf_cli.app", "ingest", url, "--out", str(tmp_path / "ds"),
                          "--mapping", str(tmp_path / "rig.toml")], capture_output=True, text=True, timeout=300)
    lines = [ln for ln in out.stderr.strip().splitlines() if not ln.startswith("ingest ")]  # but the progress bar
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr
    assert len(lines) == 1 and lines[0].startswith(f"error: {url}: no such bucket"), out.stderr
    assert not (tmp_path / "ds").exists()  # nothing half-written


@pytest.mark.parametrize("case", ["no prefix", "no scheme", "no credentials", "no endpoint", "bad option",
                                  "lerobot"])
def test_a_bad_url_prefix_endpoint_or_credentials_is_one_carf_error(tmp_path, endpoint, monkeypatch, case):
    url, opts, want = f"s3://{BUCKET}/no/such/prefix", (), "no such bucket, prefix or object"
    if case == "no scheme":
        url, want = "nosuch://bucket/prefix", "unknown URL scheme nosuch://"
    elif case == "no credentials":
        for k in ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY"):
            monkeypatch.delenv(k)
        monkeypatch.setenv("AWS_CONFIG_FILE", str(tmp_path / "none"))
        monkeypatch.setenv("AWS_SHARED_CREDENTIALS_FILE", str(tmp_path / "none"))
        url, want = f"s3://{BUCKET}/prefix", "no credentials"
    elif case == "no endpoint":
        monkeypatch.setenv("AWS_ENDPOINT_URL", f"http://127.0.0.1:{_free_port()}")
        url, want = f"s3://{BUCKET}/prefix", "cannot reach the storage endpoint"
        opts = storage_options(["config_kwargs.retries.max_attempts=1", "config_kwargs.connect_timeout=2"])
    elif case == "lerobot":  # read as a local ingest would: its version is refused before anything is fetched
        _s3().pipe_file(f"{BUCKET}/lerobot/ds/meta/info.json", b"{}")
        url, want = f"s3://{BUCKET}/lerobot", "LeRobot dataset version ? is not supported"
    with pytest.raises(CarfError) as e:
        if case == "bad option":
            url, want = "", "is not key=value"
            storage_options(["endpoint_url"])
        m = lerobot_default() if case == "lerobot" else _mcap_mapping(tmp_path)
        ingest([url], tmp_path / "ds", m, IngestConfig(storage_options=opts))
    text = str(e.value)
    assert want in text and url in text and "\n" not in text, text
    assert not (tmp_path / "ds").exists()  # nothing half-written


def _episodes(ds: Path) -> dict[str, tuple]:
    """episode id -> (success, steps, task) of a dataset."""
    ep = Dataset.open(ds).read(S.EPISODES)
    return {e: (ok, n, t) for e, ok, n, t in ep.select(S.EPISODE_ID, S.SUCCESS, S.NUM_STEPS, S.TASK).iter_rows()}


def test_an_rlds_builder_folder_on_s3_matches_a_local_ingest_and_reruns_by_etag(tmp_path, endpoint):
    """One unit per shard, fetched with the builder's dataset_info.json and features.json; the same episode ids
    as a local ingest of the folder; a re-run fetches nothing; a rewritten shard is read again alone."""
    pytest.importorskip("crc32c", reason="the formats extra")
    from rlds_tfds_writer import episodes
    from test_rlds_ingest import NAME, copy, expected_id, mapping

    from carf_data.ingest.sources import rlds_records as R

    src = copy(tmp_path)
    shards = sorted(p.name for p in src.glob("*.tfrecord-*"))
    url = _upload(src, f"rlds/{NAME}/1.0.0")
    m = mapping()
    ingest([src], tmp_path / "local", m)
    r = ingest([url], tmp_path / "remote", m)
    assert r.bad == [] and sorted(r.ingested) == [f"{url}/{s}" for s in shards] and r.episodes_added == 6, r.bad
    _same_tables(Dataset.open(tmp_path / "local"), Dataset.open(tmp_path / "remote"))
    want = {expected_id(e): (e["success"], len(e["state"]), e["task"]) for e in episodes()}
    assert _episodes(tmp_path / "remote") == want == _episodes(tmp_path / "local")
    manifest = json.loads((tmp_path / "remote" / "carf.json").read_text())
    rec0 = manifest["sources"][f"{url}/{shards[0]}"]
    assert rec0["root"] == url and rec0["object"].startswith("3 objects ")  # the shard and the two JSON files
    assert rec0["sha256"] == json.loads((tmp_path / "local" / "carf.json").read_text())["sources"][
        str(src / shards[0])]["sha256"]

    before = (tmp_path / "remote" / "carf.json").read_bytes()
    again = ingest([url], tmp_path / "remote", m)
    assert again.ingested == [] and again.unchanged == 2 and not again.changed
    assert (tmp_path / "remote" / "carf.json").read_bytes() == before

    # One shard rewritten (its records in the other order: other bytes, the same episodes): only it is read again.
    shard = src / shards[1]
    shard.write_bytes(b"".join(R.frame(x) for x in [d for _at, d in R.records(shard)][::-1]))
    _s3().put_file(str(shard), f"{BUCKET}/rlds/{NAME}/1.0.0/{shards[1]}")
    changed = ingest([url], tmp_path / "remote", m)
    assert changed.ingested == [f"{url}/{shards[1]}"] and changed.unchanged == 1, changed.bad
    assert ingest([src], tmp_path / "local", m).ingested == [str(shard)]
    _same_tables(Dataset.open(tmp_path / "local"), Dataset.open(tmp_path / "remote"))

    # An edited dataset_info.json is read by every shard's unit: all are read again.
    info = json.loads((src / "dataset_info.json").read_text())
    _s3().pipe_file(f"{BUCKET}/rlds/{NAME}/1.0.0/dataset_info.json", json.dumps(info, indent=1).encode())
    assert len(ingest([url], tmp_path / "remote", m).ingested) == 2


def test_rlds_from_the_folder_above_with_two_workers_one_shard_and_no_name(tmp_path, endpoint):
    pytest.importorskip("crc32c", reason="the formats extra")
    from test_rlds_ingest import NAME, copy, mapping

    src = copy(tmp_path)
    shards = sorted(p.name for p in src.glob("*.tfrecord-*"))
    url = _upload(tmp_path / "data", "rlds_above")
    m = mapping()
    ingest([tmp_path / "data"], tmp_path / "local", m)
    r = ingest([url], tmp_path / "remote", m, IngestConfig(workers=2))
    assert r.bad == [] and sorted(r.ingested) == [f"{url}/{NAME}/1.0.0/{s}" for s in shards], r.bad
    _same_tables(Dataset.open(tmp_path / "local"), Dataset.open(tmp_path / "remote"))
    assert ingest([url], tmp_path / "remote", m, IngestConfig(workers=2)).unchanged == 2

    # One shard's URL: its builder's files are found beside it, as for a local shard.
    one = ingest([f"{url}/{NAME}/1.0.0/{shards[0]}"], tmp_path / "one", m)
    ingest([src / shards[0]], tmp_path / "one_local", m)
    assert one.bad == [] and one.episodes_added == 3
    assert _episodes(tmp_path / "one") == _episodes(tmp_path / "one_local")

    # A dataset_info.json without a name: the builder is named by the folder above its version folder, here too.
    info = json.loads((src / "dataset_info.json").read_text())
    (src / "dataset_info.json").write_text(json.dumps({k: v for k, v in info.items() if k != "name"}))
    bare = _upload(tmp_path / "data", "rlds_nameless")
    ingest([src], tmp_path / "nameless_local", m)
    ingest([f"{bare}/{NAME}/1.0.0"], tmp_path / "nameless", m)
    ids = _episodes(tmp_path / "nameless")
    assert ids == _episodes(tmp_path / "nameless_local") and all(e.startswith(f"{NAME}/") for e in ids)


def test_a_bad_rlds_shard_or_builder_file_on_s3_is_one_line(tmp_path, endpoint):
    pytest.importorskip("crc32c", reason="the formats extra")
    from test_rlds_ingest import NAME, copy, mapping

    src = copy(tmp_path)
    shards = sorted(p.name for p in src.glob("*.tfrecord-*"))
    b = bytearray((src / shards[1]).read_bytes())
    b[len(b) // 2] ^= 0x10
    (src / shards[1]).write_bytes(bytes(b))
    url = _upload(src, f"rlds_bad/{NAME}/1.0.0")
    r = ingest([url], tmp_path / "ds", mapping(), IngestConfig(skip_bad=True))
    assert [p for p, _ in r.bad] == [f"{url}/{shards[1]}"] and r.episodes_added == 3  # the other shard lands
    cause = r.bad[0][1]
    assert cause.startswith(f"{url}/{shards[1]}: ") and "does not match" in cause, cause
    assert "carf-fetch" not in cause and "\n" not in cause

    _s3().pipe_file(f"{BUCKET}/rlds_bad/{NAME}/1.0.0/features.json", b"{not json")
    r = ingest([url], tmp_path / "ds2", mapping(), IngestConfig(skip_bad=True))
    assert len(r.bad) == 2 and all(f"{url}/features.json: features.json is not valid JSON" in c for _p, c in r.bad)
    assert not any("carf-fetch" in c or "\n" in c for _p, c in r.bad), r.bad

    # A shard given alone, with no builder files beside it: one line from the CLI, nothing written.
    _s3().put_file(str(src / shards[0]), f"{BUCKET}/rlds_lone/{shards[0]}")
    lone = f"s3://{BUCKET}/rlds_lone/{shards[0]}"
    from test_rlds_ingest import MAPPING

    (tmp_path / "rlds.toml").write_text(MAPPING.format(labels=""))
    out = subprocess.run([sys.executable, "-m", "carf_cli.app", "ingest", lone, "--out", str(tmp_path / "lone"),
                          "--mapping", str(tmp_path / "rlds.toml")], capture_output=True, text=True, timeout=300)
    lines = [ln for ln in out.stderr.strip().splitlines() if not ln.startswith("ingest ")]
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr
    assert len(lines) == 1 and lines[0].startswith(f"error: {lone}: a TFRecord shard with no dataset_info.json"), lines
    assert not (tmp_path / "lone").exists()


def test_lerobot_v3_and_v21_datasets_on_s3_match_a_local_ingest(tmp_path, endpoint):
    """One unit per data file, fetched with its dataset's meta/info.json and tasks file; the episode ids, tasks
    and labels of a local ingest; a v3 dataset given by its own URL, a v2.1 one by the folder above it."""
    from test_lerobot_ingest import write_lerobot
    from test_lerobot_v21_ingest import write_v21

    m = lerobot_default()
    write_lerobot(tmp_path / "v3" / "koch_pick")
    write_v21(tmp_path / "v21" / "so100_pick")
    v3 = _upload(tmp_path / "v3" / "koch_pick", "lerobot_v3/koch_pick")
    v21 = _upload(tmp_path / "v21", "lerobot_v21")
    for src, url, n, workers in ((tmp_path / "v3" / "koch_pick", v3, 2, 1), (tmp_path / "v21", v21, 3, 2)):
        ingest([src], tmp_path / f"local_{src.name}", m)
        r = ingest([url], tmp_path / f"remote_{src.name}", m, IngestConfig(workers=workers))
        assert r.bad == [] and len(r.ingested) == n and r.episodes_added == 3, r.bad
        _same_tables(Dataset.open(tmp_path / f"local_{src.name}"), Dataset.open(tmp_path / f"remote_{src.name}"))
        assert _episodes(tmp_path / f"remote_{src.name}") == _episodes(tmp_path / f"local_{src.name}")
        assert ingest([url], tmp_path / f"remote_{src.name}", m).unchanged == n
    ids = sorted(_episodes(tmp_path / "remote_v21"))
    assert ids == [f"so100_pick/episode_{e:06d}" for e in range(3)]
    assert {t for _ok, _n, t in _episodes(tmp_path / "remote_koch_pick").values()} == {"pick cube", "open drawer"}

    # An edited tasks file is read with every data file: all of that dataset's units are read again.
    tasks = (tmp_path / "v21" / "so100_pick" / "meta" / "tasks.jsonl")
    tasks.write_text(tasks.read_text().replace("pick the cube", "pick the red cube"))
    _s3().put_file(str(tasks), f"{BUCKET}/lerobot_v21/so100_pick/meta/tasks.jsonl")
    assert len(ingest([v21], tmp_path / "remote_v21", m).ingested) == 3
    assert _episodes(tmp_path / "remote_v21")["so100_pick/episode_000000"][2] == "pick the red cube"


def test_a_local_ingest_imports_no_storage_library(tmp_path):
    rec = _recordings(tmp_path / "rec", n=1)
    (tmp_path / "rig.toml").write_text(RIG_MAPPING)
    probe = ("import sys; from carf_data.ingest.mapping import load_mapping; from carf_data.ingest.stage import ingest; "
             f"ingest([{str(rec)!r}], {str(tmp_path / 'ds')!r}, load_mapping({str(tmp_path / 'rig.toml')!r})); "
             "print([m for m in ('s3fs', 'gcsfs', 'botocore', 'aiobotocore') if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == "[]"


def test_a_lerobot_video_camera_on_object_storage_is_refused_with_the_fix(tmp_path, endpoint):
    """Video features are decoded from videos/, which a remote unit does not fetch: refused before any work,
    naming the feature and the fix (the same dataset without the camera ingests)."""
    pytest.importorskip("av")
    from test_lerobot_video import MAPPING, write_v21

    url = _upload(write_v21(tmp_path / "koch_video"), "lerobot_video/koch_video")
    with pytest.raises(CarfError, match=r"maps the video feature\(s\) observation.images.front: LeRobot videos are "
                                        r"read from a local or shared path only"):
        ingest([url], tmp_path / "ds", MAPPING)
    assert not (tmp_path / "ds").exists()
    r = ingest([url], tmp_path / "ds", replace(MAPPING, cameras={}))
    assert r.bad == [] and r.episodes_added == 3
