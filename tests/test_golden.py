"""Golden runs: today's code must write the bytes recorded in tests/golden/ (see its README).

The loopback and Zenoh runs must match what the learning carries byte for byte, and what
CPU-specific kernels compute for the record to 1e-12 (see KERNEL_COLUMNS); the fast path, which
sums in another order, to 1e-9 on every logged number.
"""

from __future__ import annotations

import csv
import json
import math
import os

import numpy as np
import pytest

from runtime.config import load_config

GOLDEN = os.path.join(os.path.dirname(__file__), "golden")
UNTIMED = ("steps_per_s", "wall_s", "transport", "endpoint", "run_id", "engine", "mode")
CASES = {  # folder: (preset, steps)
    "paper-seed7-3000": ("paper", 3000),
    "oracle-seed7-1000": ("oracle", 1000),  # recorded when this was the tuned preset
    "paper-seed7-1000": ("paper", 1000),
    "pid-seed7-1000": ("pid", 1000),  # recorded when these were the tuned preset's values
}


def config(name):
    preset, steps = CASES[name]
    return load_config(preset, None, {"seed": 7, "steps": steps})


def read(path, mode="rb"):
    with open(path, mode) as fh:
        return fh.read()


# Keys the summary gained after the first files were recorded: checked by value, then left out of
# the comparison with the recording (the files recorded later hold them)
ADDED = {"game": "cournot", "evaluation": "exact", "lp_market": [0, 1, 2, 3, 4],
         "completed": True}


def summary_of(path):
    path = str(path)
    s = json.loads(read(os.path.join(path, "summary.json"), "r"))
    for k, v in ADDED.items():
        if k in s or not path.startswith(GOLDEN):
            assert s.pop(k) == v, k
    return {k: v for k, v in s.items() if k not in UNTIMED}


# What is computed for the record with kernels chosen for the CPU at hand (OpenBLAS's, and
# numpy's own SIMD loops): the exact evaluation (J, G: a least-squares solve), the critic
# disagreement (a sum of squares) and the policy tables (a matrix product). Their last bits
# differ from one CPU to another (measured: 2.2e-15 relative at most, an AMD EPYC with AVX2
# against the machine that recorded the files), so they are compared to 1e-12. Everything the
# learning carries (the rounds, the market, every multiplier and the spread) is compared byte
# for byte.
KERNEL_COLUMNS = ("J", "G", "critic_disagreement")
KERNEL_TOL = 1e-12


def close(a, b) -> bool:
    """Equal, floats to KERNEL_TOL (relative, and absolute near zero), containers throughout."""
    if isinstance(a, float) and isinstance(b, float):
        return a == b or math.isclose(a, b, rel_tol=KERNEL_TOL, abs_tol=KERNEL_TOL)
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(close(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(close(x, y) for x, y in zip(a, b))
    return type(a) is type(b) and a == b


def assert_same_run(out, name):
    gold = os.path.join(GOLDEN, name)
    got, want = rows(out), rows(gold)
    assert got[0] == want[0] and len(got) == len(want)
    kernel = {i for i, col in enumerate(want[0]) if col in KERNEL_COLUMNS}
    for g, w in zip(got[1:], want[1:]):
        for i, (a, b) in enumerate(zip(g, w)):
            if i in kernel and a and b:
                assert close(float(a), float(b)), (g[0], want[0][i], a, b)
            else:
                assert a == b, (g[0], want[0][i], a, b)
    p, q = np.load(os.path.join(out, "policy.npy")), np.load(os.path.join(gold, "policy.npy"))
    assert p.shape == q.shape and p.dtype == q.dtype
    assert np.allclose(p, q, rtol=0, atol=KERNEL_TOL)
    assert close(summary_of(out), summary_of(gold))


@pytest.mark.parametrize("name", ["paper-seed7-3000", "oracle-seed7-1000", "pid-seed7-1000"])
def test_loopback_run_is_golden(tmp_path, name):
    from cmarl.loopback_run import run_loopback

    run_loopback(config(name), str(tmp_path), quiet=True, figures=False)
    assert_same_run(str(tmp_path), name)


@pytest.mark.zenoh
@pytest.mark.run
def test_zenoh_run_is_golden(tmp_path):
    """`cmarl run` over Zenoh, every role its own process: the recorded bytes, which are the
    loopback run's (test_loopback_run_is_golden records the same code path)."""
    from zhelpers import Launched

    out = str(tmp_path / "run")
    run = Launched(out, "--steps", "1000", "--seed", "7")
    assert run.wait() == 0, run.stderr_text
    assert_same_run(out, "paper-seed7-1000")
    s = run.summary()
    assert s["transport"] == "zenoh" and s["live_agents"] == [0, 1, 2, 3, 4]
    assert s["dropped_messages"] == 0
    assert not [f for f in os.listdir(out) if f.endswith(".png")]  # --no-figures
    # every agent wrote its checkpoint on clean exit, at the end of the run
    for n in range(5):
        with np.load(os.path.join(out, "checkpoints", f"agent-{n}.npz")) as z:
            assert int(z["round"]) == 1000


def rows(path):
    with open(os.path.join(path, "metrics.csv"), newline="") as fh:
        return list(csv.reader(fh))


@pytest.mark.parametrize("name", ["paper-seed7-3000", "oracle-seed7-1000", "pid-seed7-1000"])
def test_fast_path_is_golden_to_1e9(tmp_path, name):
    from lab.fast import run_fast

    run_fast(config(name), str(tmp_path), figures=False)
    got, want = rows(str(tmp_path)), rows(os.path.join(GOLDEN, name))
    assert got[0] == want[0] and len(got) == len(want)
    checked = 0
    for g, w in zip(got[1:], want[1:]):
        for a, b in zip(g, w):
            if b == "":
                assert a == ""
            else:
                assert math.isclose(float(a), float(b), rel_tol=0, abs_tol=1e-9), (g[0], a, b)
                checked += 1
    assert checked >= 9 * (len(want) - 1)  # every agent's multiplier and the spreads, every row


@pytest.mark.zenoh
@pytest.mark.run
def test_the_pid_dual_is_the_same_on_every_transport(tmp_path):
    """The tuned preset gossips the tracker y_n as well: loopback and Zenoh write the same
    bytes, and the fast path the same numbers to 1e-9."""
    from cmarl.launcher import run_zenoh
    from cmarl.loopback_run import run_loopback
    from lab.fast import run_fast

    cfg = load_config("tuned", None, {"seed": 3, "steps": 1500})
    assert cfg.dual == "pid" and cfg.pid_kp > 0
    run_loopback(cfg, str(tmp_path / "loopback"), quiet=True, figures=False)
    run_zenoh(cfg, str(tmp_path / "zenoh"), quiet=True, figures=False)
    run_fast(cfg, str(tmp_path / "fast"), figures=False)
    for f in ("metrics.csv", "policy.npy"):
        assert read(tmp_path / "zenoh" / f) == read(tmp_path / "loopback" / f), f
    assert summary_of(tmp_path / "zenoh") == summary_of(tmp_path / "loopback")
    got, want = rows(tmp_path / "fast"), rows(tmp_path / "loopback")
    assert got[0] == want[0] and len(got) == len(want) == 1 + 1500 // cfg.log_every + 1
    for g, w in zip(got[1:], want[1:]):
        for a, b in zip(g, w):
            assert (a == b == "") or math.isclose(float(a), float(b), rel_tol=0, abs_tol=1e-9)
