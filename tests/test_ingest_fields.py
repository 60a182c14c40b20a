"""Field paths and as-of alignment on arrays (no files): exact results against a reference."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from carf_data.core.errors import CarfError
from carf_data.ingest.sources import fields as F


def test_split_topic_takes_the_longest_topic_prefix():
    topics = ["/a", "/a/b", "observation.state", "observation"]
    assert F.split_topic("/a/b.x[0]", topics) == ("/a/b", "x[0]")
    assert F.split_topic("/a.x", topics) == ("/a", "x")
    assert F.split_topic("observation.state[0:3]", topics) == ("observation.state", "[0:3]")
    assert F.split_topic("/c.x", topics) is None


def test_parse_and_get_nested_paths():
    msg = {"pose": {"position": {"x": 1.5}}, "joints": [{"angle": 3.0}, {"angle": 4.0}], "v": [0, 1, 2, 3, 4]}
    get = lambda p: F.make_getter(F.parse_path(p))(msg)  # noqa: E731
    assert get("pose.position.x") == 1.5
    assert get("joints[1].angle") == 4.0
    assert get("v[1:4]") == [1, 2, 3] and get("v[-1]") == 4 and get("v[:2]") == [0, 1] and get("v") == [0, 1, 2, 3, 4]
    with pytest.raises(CarfError, match="bad index"):
        F.parse_path("v[a]")
    with pytest.raises(CarfError, match="bad field path"):
        F.parse_path("pose..x")


def _reference(steps: np.ndarray, msgs: np.ndarray, tol: int) -> np.ndarray | None:
    """As-of by hand: latest message at or before each step within tol; the leading-edge rule before the first."""
    out = []
    for t in steps:
        prev = [i for i, m in enumerate(msgs) if m <= t]
        if prev and t - msgs[prev[-1]] <= tol:
            out.append(prev[-1])
        elif t < msgs[0] and msgs[0] - t <= tol:
            out.append(0)
        else:
            return None
    return np.array(out)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(0, 1000), min_size=1, max_size=30), st.lists(st.integers(0, 1000), min_size=1, max_size=30),
       st.integers(0, 300))
def test_align_asof_matches_reference(steps, msgs, tol):
    steps, msgs = np.sort(np.array(steps, np.int64)), np.sort(np.array(msgs, np.int64))
    want = _reference(steps, msgs, tol)
    if want is None:
        with pytest.raises(CarfError, match=r"topic /t has no message within .* of step \d+"):
            F.align_asof(steps, msgs, tol, topic="/t", path="f.mcap", episode="e")
    else:
        got = F.align_asof(steps, msgs, tol, topic="/t", path="f.mcap", episode="e")
        # Equal message times are interchangeable: compare the times the steps picked.
        np.testing.assert_array_equal(msgs[got], msgs[want])


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(0, 60), min_size=1, max_size=30), st.lists(st.integers(0, 60), min_size=1, max_size=30),
       st.integers(0, 12))
def test_align_asof_is_polars_join_asof_to_the_message(steps, msgs, tol):
    """The numpy as-of (issue 30) picks the very message polars' backward join_asof picked (the last of equal
    times), wherever that finds one within the tolerance."""
    import polars as pl

    steps, msgs = np.sort(np.array(steps, np.int64)), np.sort(np.array(msgs, np.int64))
    joined = pl.DataFrame({"t": steps}).join_asof(pl.DataFrame({"t": msgs}).with_row_index("msg"), on="t",
                                                  strategy="backward", tolerance=tol, check_sortedness=False)
    want = joined["msg"].to_numpy(allow_copy=True).astype(np.float64)
    try:
        got = F.align_asof(steps, msgs, tol, topic="/t", path="f.mcap", episode="e").astype(np.float64)
    except CarfError:
        lead = np.isnan(want) & (steps < msgs[0]) & (msgs[0] - steps <= tol)
        assert (np.isnan(want) & ~lead).any()
        return
    found = ~np.isnan(want)
    np.testing.assert_array_equal(got[found], want[found])


def test_frame_steps_is_latest_step_at_or_before():
    steps = np.array([0, 10, 20, 30])
    np.testing.assert_array_equal(F.frame_steps(steps, np.array([-1, 0, 5, 10, 29, 31])), [-1, 0, 0, 1, 2, 3])


def test_stack_values_and_length_change():
    assert F.stack_values([1.0, 2.0], spec="s", path="p", episode="e").shape == (2, 1)
    np.testing.assert_array_equal(F.stack_values([[1, 2], [3, 4]], spec="s", path="p", episode="e"), [[1, 2], [3, 4]])
    with pytest.raises(CarfError, match="changes length within the episode: 2 at message 0, 1 at message 2"):
        F.stack_values([[1, 2], [3, 4], [5]], spec="s", path="p", episode="e")
    with pytest.raises(CarfError, match="is not numeric"):
        F.stack_values(["a", "b"], spec="s", path="p", episode="e")
