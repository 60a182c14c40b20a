"""The claims section of `carf experiment report`: verdicts from paired tests of current records."""

from types import SimpleNamespace

import numpy as np

from carf_train.experiment import claims
from carf_train.experiment.stats import paired_test


def _rec(outcomes):
    return {"outcomes": list(outcomes), "initial_seeds_digest": "d", "successes": int(sum(outcomes)),
            "scenes": len(outcomes), "repulsion_active": 0.01}


def _paired(a, b):
    seeds = sorted(set(a) & set(b))
    return paired_test(np.array([a[s]["outcomes"] for s in seeds]), np.array([b[s]["outcomes"] for s in seeds]))


def test_verdict_needs_the_interval_and_the_p_value_on_one_side():
    rng = np.random.default_rng(0)
    low = (rng.random((3, 200)) < 0.3).astype(int)
    high = np.maximum(low, (rng.random((3, 200)) < 0.3).astype(int))  # A succeeds wherever B does, and more
    t = paired_test(high, low)
    assert claims.verdict(t, +1) == claims.SUPPORTED
    assert claims.verdict(t, -1) == claims.CONTRADICTED
    assert claims.verdict(paired_test(low, low), +1) == claims.UNCLEAR
    noisy = paired_test(low, (rng.random((3, 200)) < 0.3).astype(int))  # same rate, independent outcomes
    assert claims.verdict(noisy, +1) == claims.UNCLEAR


def test_section_judges_each_cell_and_skips_methods_without_current_records():
    rng = np.random.default_rng(1)
    base = (rng.random((3, 100)) < 0.3).astype(int)
    better = np.maximum(base, (rng.random((3, 100)) < 0.4).astype(int))
    worse = base * (rng.random((3, 100)) < 0.3).astype(int)
    cells = [SimpleNamespace(key="a-stop", task=SimpleNamespace(name="a"), setting="stop"),
             SimpleNamespace(key="b-stop", task=SimpleNamespace(name="b"), setting="stop")]
    per = {"success_only": base, "carf": better, "all_data": worse, "cgfm": base, "attract_only": better,
           "repel_only": base}
    current = {("a-stop", m): {s: _rec(x[s]) for s in range(3)} for m, x in per.items()}
    current[("b-stop", "success_only")] = {0: _rec(base[0])}  # b: success_only only, one seed
    lines, numbers = claims.section(cells, current, _paired, 3)
    a = numbers["cells"]["a-stop"]
    assert a["CARF > success-only"] == claims.SUPPORTED
    assert a["all-data < success-only"] == claims.SUPPORTED
    assert a["CGFM < success-only"] == claims.UNCLEAR  # identical outcomes
    assert a[claims.COMPLEMENTARY] == claims.UNCLEAR  # CARF = attraction only: the repulsion adds nothing
    assert set(numbers["cells"]["b-stop"].values()) == {claims.NOT_RUN}
    text = "\n".join(lines)
    assert "| a `stop` | supported (" in text and "| b `stop` | not run |" in text
    assert "- CARF > success-only: supported in 1 of the 1 cells run; 1 not run." in text
