"""`cmarl sweep` and `cmarl bench` (lab/sweep.py, lab/bench.py), run through the CLI as a user would."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from cmarl.cli import main
from recorder.plots import read_metrics
from lab.bench import feasible_b
from lab.sweep import parse_grid, parse_seeds


def test_parse_seeds_and_grid():
    assert parse_seeds("0-4") == [0, 1, 2, 3, 4]
    assert parse_seeds("3,0-1,3") == [0, 1, 3]
    assert parse_grid(["beta0=1,2.5", "topology=ring,complete"]) == [
        ("beta0", [1, 2.5]), ("topology", ["ring", "complete"])]


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep")
    code = main(["sweep", "--preset", "tuned", "--seeds", "0-1", "--steps", "300",
                 "--grid", "beta0=1,3", "--workers", "2", "--quiet", "--out", str(out)])
    assert code == 0
    return out


def read_csv(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_the_fast_paths_seeds_of_a_point_run_as_batches_that_keep_every_worker_busy():
    from lab.sweep import plan_tasks

    def runs(points, seeds, engine="fast"):
        return [{"name": p, "mode": "distributed", "engine": engine}
                for p in points for _ in range(seeds)]

    assert plan_tasks(runs("a", 5), 2) == [[0, 1, 2], [3, 4]]
    assert plan_tasks(runs("ab", 5), 2) == [[0, 1, 2, 3, 4], [5, 6, 7, 8, 9]]
    assert plan_tasks(runs("ab", 2), 4) == [[0], [1], [2], [3]]
    assert plan_tasks(runs("a", 4), 1) == [[0, 1, 2, 3]]
    assert plan_tasks(runs("a", 3, "loopback"), 1) == [[0], [1], [2]]


def test_sweep_writes_a_run_directory_per_run(sweep):
    for point in ("beta0=1", "beta0=3"):
        for seed in (0, 1):
            d = sweep / point / f"seed{seed}"
            for name in ("metrics.csv", "summary.json", "config.toml", "policy.npy"):
                assert (d / name).exists(), d / name
            with open(d / "summary.json") as fh:
                s = json.load(fh)
            assert s["seed"] == seed and s["steps"] == 300 and s["engine"] == "fast"
            assert f"beta0 = {float(point.split('=')[1])!r}" in (d / "config.toml").read_text()
            rows = read_csv(d / "metrics.csv")
            assert [int(r["round"]) for r in rows] == list(range(0, 301, 10))


def test_sweep_aggregate_holds_the_medians_over_seeds(sweep):
    table = {r["point"]: r for r in read_csv(sweep / "aggregate.csv")}
    assert set(table) == {"beta0=1", "beta0=3"}
    for point, row in table.items():
        finals, gbs = [], []
        for seed in (0, 1):
            cols = read_metrics(str(sweep / point / f"seed{seed}" / "metrics.csv"))
            finals.append(cols["J"][-1])
            gbs.append(cols["G"][-1] - 0.75)
        assert int(row["seeds"]) == 2
        assert float(row["J_median"]) == pytest.approx(np.median(finals), abs=1e-12)
        assert float(row["J_q25"]) == pytest.approx(np.percentile(finals, 25), abs=1e-12)
        assert float(row["J_q75"]) == pytest.approx(np.percentile(finals, 75), abs=1e-12)
        assert float(row["G_minus_b_median"]) == pytest.approx(np.median(gbs), abs=1e-12)
        assert float(row["G_minus_b_max"]) == pytest.approx(max(gbs), abs=1e-12)
    # the curves: at every evaluated round, the median over seeds of that round's J
    curves = [r for r in read_csv(sweep / "curves.csv") if r["point"] == "beta0=3"]
    assert [int(r["round"]) for r in curves] == [0, 300]
    cols = [read_metrics(str(sweep / "beta0=3" / f"seed{s}" / "metrics.csv")) for s in (0, 1)]
    assert float(curves[0]["J_median"]) == pytest.approx(np.median([c["J"][0] for c in cols]))
    md = (sweep / "aggregate.md").read_text()
    assert "| beta0=1 | 2 | 300 |" in md and "| beta0=3 | 2 | 300 |" in md
    assert (sweep / "aggregate.png").stat().st_size > 0
    assert (sweep / "beta0=1" / "seed0" / "objective.png").exists()


def test_sweep_over_modes(tmp_path):
    code = main(["sweep", "--preset", "tuned", "--seeds", "0", "--steps", "200",
                 "--mode", "distributed,independent", "--workers", "1", "--quiet",
                 "--no-run-figures", "--out", str(tmp_path)])
    assert code == 0
    table = {r["point"]: r for r in read_csv(tmp_path / "aggregate.csv")}
    assert set(table) == {"mode=distributed", "mode=independent"}
    assert not (tmp_path / "mode=independent" / "seed0" / "objective.png").exists()
    assert float(table["mode=independent"]["lambda_spread_median"]) > \
        float(table["mode=distributed"]["lambda_spread_median"])


@pytest.mark.parametrize("argv,needle", [
    (["--seeds", "4-1"], "--seeds"),
    (["--grid", "nonsense=1,2"], "unknown config key"),
    (["--grid", "seed=1,2"], "cannot vary seed"),
    (["--mode", "solo"], "--mode must be one of"),
    (["--mode", "centralized", "--engine", "loopback"], "fast path only"),
])
def test_sweep_refuses_bad_arguments(tmp_path, capsys, argv, needle):
    code = main(["sweep", "--steps", "10", "--out", str(tmp_path / "x"), *argv])
    assert code == 2
    assert needle in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_feasible_b_puts_the_uniform_policy_on_the_bound():
    assert feasible_b(5) == pytest.approx(0.75, abs=1e-12)  # the seed's b
    assert feasible_b(20) > 0.75 * 2  # g = m x grows with N


def test_bench_prints_the_figures(tmp_path, capsys):
    out = tmp_path / "bench.json"
    code = main(["bench", "--sizes", "3,5", "--steps", "200", "--loopback-steps", "100",
                 "--no-zenoh", "--json", str(out)])
    assert code == 0
    text = capsys.readouterr().out
    assert "uniform policy sits exactly on the bound" in text
    lines = [ln for ln in text.splitlines() if ln.startswith("| 3 |") or ln.startswith("| 5 |")]
    assert len(lines) == 2
    data = json.loads(out.read_text())
    assert [r["agents"] for r in data["rows"]] == [3, 5]
    for r in data["rows"]:
        for engine in ("fast", "loopback"):
            assert "error" not in r[engine], r[engine]
            assert r[engine]["rounds_per_s"] > 0 and r[engine]["peak_rss_mb"] > 10
        assert r["exact_s"] > 0
        assert r["lambda_max"] >= 1.5 * r["lambda_star"]
    assert data["rows"][1]["b"] == pytest.approx(0.75)
