"""The benchmarks' own figures: CPU shares from /proc/stat, import times from -X importtime,
the lockstep prototype."""

from __future__ import annotations

import os

import pytest

from lab.bench import cpu_times, share
from lab.import_bench import after_site


def test_share_of_synthetic_times():
    before = {"busy": 10.0, "idle": 5.0, "steal": 1.0}
    after = {"busy": 16.0, "idle": 7.0, "steal": 3.0}
    assert share(before, after, "steal") == pytest.approx(2.0 / 10.0)
    assert share(before, after, "idle") == pytest.approx(2.0 / 10.0)
    assert share(before, after, "busy") == pytest.approx(6.0 / 10.0)
    assert share(before, before, "steal") is None  # no time passed: no share
    assert share(None, after, "steal") is None


def test_import_times_count_the_top_level_modules_after_site_only():
    lines = [
        "import time: self [us] | cumulative | imported package",
        "import time:       900 |       4000 |   certifi",
        "import time:      1000 |      45000 | site",
        "import time:       300 |      60000 |   numpy",
        "import time:       500 |      70000 | runtime.config",
        "Traceback or any other line",
        "import time:       200 |       3000 | runtime.shell",
        "import time:        50 |         50 | __main__",
    ]
    names, ms = after_site(lines)
    assert names == ["runtime.config", "runtime.shell", "__main__"]
    assert ms == pytest.approx(73.05)
    assert after_site(lines[:2]) == ([], 0.0)  # site never finished: nothing counted


@pytest.mark.skipif(not os.path.exists("/proc/stat"), reason="no /proc/stat on this system")
def test_cpu_times_grow_with_work():
    a = cpu_times()
    assert set(a) == {"busy", "idle", "steal"} and all(v >= 0 for v in a.values())
    x = 0
    while sum(cpu_times().values()) - sum(a.values()) < 0.05:  # until 5 ticks have passed
        x += sum(range(1000))
    b = cpu_times()
    assert all(b[k] >= a[k] for k in a)
    assert 0.0 <= share(a, b, "steal") <= 1.0


@pytest.mark.parametrize("learn", [False, True], ids=["no-work", "learning-code"])
def test_lockstep_prototype_runs_its_rounds(router, learn):
    """The floor benchmark runs every step of its lockstep to the end, in both modes, and
    leaves no process behind."""
    import multiprocessing as mp

    from lab.prototypes.lockstep import measure

    m = measure(router, agents=3, steps=150, learn=learn)
    assert m["actions_received"] == 151 * 3  # steps 0..150, every agent's action each step
    assert m["rounds_per_s"] > 0 and m["env_us"] > 0 and m["agent_us"] > 0
    assert not mp.active_children()


def test_lockstep_prototype_refuses_impossible_settings(router):
    from lab.prototypes.lockstep import measure

    for kw in ({"agents": 1}, {"steps": 0}, {"degree": 3, "agents": 3}, {"degree": 0}):
        with pytest.raises(ValueError):
            measure(router, **kw)


def test_lockstep_neighbours_send_and_receive_the_same_count():
    """Each agent waits for as many gossip messages as it receives: out-degree = in-degree."""
    from lab.prototypes.lockstep import _neighbours

    for agents in range(2, 9):
        for degree in range(1, agents):
            nb = [_neighbours(n, agents, degree) for n in range(agents)]
            for n in range(agents):
                assert len(set(nb[n])) == degree and n not in nb[n]
                assert sum(n in other for other in nb) == degree
