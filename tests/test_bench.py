"""``coarm bench``: the report's structure, never its timings (targets live in the benchmark itself)."""

import json
import math

import numpy as np
import pytest

from coarm import bench
from coarm.cli import main
from coarm.follower import FOLLOWER_STATUS


@pytest.fixture(scope="module")
def controller():
    """The peg-transfer model and its standard executions (fitted once for the module)."""
    return bench.controller_inputs()


def _strict_json(path):
    """Parse JSON, refusing NaN and infinities (``allow_nan=False`` on the writing side)."""

    def refuse(name):
        raise ValueError(f"non-finite number {name} in {path}")

    with open(path) as f:
        return json.load(f, parse_constant=refuse)


def _value(results, dotted):
    value = results
    for key in dotted.split("."):
        assert isinstance(value, dict) and key in value, f"missing {dotted} (at {key})"
        value = value[key]
    return value


#: Every headline number of the report: present, a finite positive number.
HEADLINE = [
    "database_build.1x.build_s.median",
    "database_build.1x.build_s.max",
    "database_build.1x.peak_mib",
    "tree_shape.1x.levels",
    "recognition_us.1x.median",
    "recognition_us.1x.p99",
    "speedup_vs_bruteforce.1x_w3.speedup",
    "speedup_vs_bruteforce.1x_w5.speedup",
    "online_recognition_us.median",
    "online_recognition_us.p99",
    "dmp_step_us.median",
    "dmp_step_us.p99",
    "dmp_speedup_vs_movement_primitives",
    "tick_us.median",
    "tick_us.p99",
    "tick_us.p99_recognition_ticks",
    "tick_us.cpu_us.p99",
    "tick.tick_us_numpy.p99",
    "tick.numpy_over_default.median",
    "tick.tick_us_gc_disabled.p99",
    "follow_realtime.steady.wall_s.median",
    "follow_realtime.steady.realtime_factor",
    "follow_realtime.long.wall_s.median",
    "follow_realtime.long.realtime_factor",
    "follow_realtime.steady.cpu_realtime_factor",
    "follow_realtime.startup_s",
    "follow_realtime.startup_cpu_s",
    "machine.cpu_count",
]


def test_quick_bench_writes_every_key_as_finite_json(tmp_path, capsys):
    pytest.importorskip("movement_primitives")  # the DMP speed-up's reference
    pytest.importorskip("numba")  # the numpy / numba ratio
    out = tmp_path / "out.json"
    plots = tmp_path / "plots"
    assert main(["bench", "--quick", "--json", str(out), "--plots", str(plots)]) == 0
    results = _strict_json(out)
    assert results["quick"] is True
    for key in HEADLINE:
        value = _value(results, key)
        assert isinstance(value, (int, float)) and not isinstance(value, bool), key
        assert math.isfinite(value) and value > 0, (key, value)
    machine = results["machine"]
    for key in ("python", "numpy", "numba", "backend", "date"):
        assert machine[key], key
    assert results["tick"]["backend"] == machine["backend"]
    # the quick run measures every execution of the suite, and recognition answers on about a quarter of the ticks
    assert results["tick_us"]["n"] == results["tick"]["ticks_per_pass"] * results["tick"]["repeats"]
    assert 0 < results["tick_us"]["n_recognition_ticks"] < results["tick_us"]["n"]
    assert results["tick_us"]["p99"] >= results["tick_us"]["median"]
    targets = {t["key"]: t for t in results["targets"]}
    assert {"recognition_us.1x.p99", "tick_us.p99", "follow_realtime.steady.realtime_factor"} <= set(targets)
    assert all(isinstance(t["met"], bool) for t in targets.values())
    printed = capsys.readouterr().out
    assert "tick p99, recognition + follower" in printed and "measured" in printed
    assert (plots / "latency-tick.png").stat().st_size > 1000
    assert (plots / "latency-online-recognition.png").stat().st_size > 1000


def test_soak_reports_memory_and_latency_windows(controller, tmp_path):
    model, executions = controller
    n = 3000
    windows = {}
    result = bench.soak_benchmark(n, model, executions, warmup=0.1, samples=windows)
    assert [len(v) for v in windows.values()] == [300, 300]
    assert [p.name for p in bench.plot_latencies(tmp_path, {}, windows)] == ["latency-soak.png"]
    assert result["ticks"] == n
    assert result["warmup_ticks"] == 300
    assert result["first"]["n"] == result["last"]["n"] == 300
    assert result["tick_us"]["n"] == n
    # continuous 500 Hz time stamps from 0: the last one is (n - 1) ticks in
    assert result["stream_s"] == pytest.approx((n - 1) / 500.0)
    for key in ("p99_ratio", "median_ratio", "p99_ratio_cpu"):
        assert math.isfinite(result[key]) and result[key] > 0
    assert len(result["p99_by_decile_us"]) == 10
    mem = result["memory"]
    assert mem["tracemalloc"] is True
    assert result["aligned"] is False and result["last_window"] == [2700, 3000]  # shorter than one cycle
    assert mem["traced_ticks"] == n - 600
    assert isinstance(mem["traced_growth_bytes"], int) and mem["traced_peak_bytes"] >= mem["traced_growth_bytes"]
    assert mem["rss_before_mib"] > 0 and isinstance(mem["rss_growth_bytes"], int)
    assert sum(result["status_ticks"].values()) == n
    assert set(result["status_ticks"]) == set(FOLLOWER_STATUS)
    assert 0 < result["recognitions"] < n
    json.dumps(result, allow_nan=False)


def test_soak_loops_executions_without_resetting(controller):
    """More ticks than the whole suite: the executions play again, time keeps increasing."""
    model, executions = controller
    short = {name: ex for name, ex in list(executions.items())[:2]}
    total = sum(len(ex.t) for ex in short.values())
    first = next(iter(short.values()))
    cut = {name: _truncated(ex, 400) for name, ex in short.items()}
    result = bench.soak_benchmark(1000, model, cut, trace_memory=False)
    assert result["executions_played"] == pytest.approx(2.5)
    # the last window starts where the first did in the suite's cycle of 800 ticks
    assert result["suite_cycle_ticks"] == 800
    assert result["aligned"] is True and result["last_window"] == [800, 900]
    assert result["memory"]["traced_growth_bytes"] is None
    assert result["stream_s"] == pytest.approx(999 / 500.0)
    assert total > 1000 and len(first.t) > 400


def _truncated(execution, k):
    import dataclasses

    fields = {f.name for f in dataclasses.fields(execution)}
    changes = {name: getattr(execution, name)[:k] for name in ("t", "states") if name in fields}
    return dataclasses.replace(execution, **changes)


def test_soak_rejects_too_few_ticks(controller):
    model, executions = controller
    with pytest.raises(ValueError, match="at least 10"):
        bench.soak_benchmark(5, model, executions)


def test_looped_execution_is_one_continuous_stream(controller):
    _, executions = controller
    t, states = bench.looped_execution(executions, duration=60.0)
    period = np.diff(t)
    assert np.allclose(period, 0.002)
    assert t[0] == 0.0 and 59.99 < t[-1] <= 60.0
    assert states.shape == (len(t), 7)
    t2, _ = bench.looped_execution(executions, n_ticks=30_000)
    assert len(t2) == 30_000 and np.all(np.diff(t2) > 0)


def test_model_with_backend_shares_the_fit(controller):
    model, _ = controller
    slow = bench.model_with_backend(model, "numpy")
    assert slow.database is model.database and slow.dmps is model.dmps
    assert slow.settings.recognition.backend == "numpy" and slow.settings.dmp.backend == "numpy"
    assert slow.follower().recognizer.backend == "numpy"


def test_targets_are_checked_where_measured():
    results = {
        "recognition_us": {"1x": {"p99": 120.0}},
        "tick_us": {"p99": 80.0},
        "soak": {"memory": {"traced_growth_bytes": 2**20, "rss_growth_bytes": 0}, "p99_ratio": 1.5},
    }
    rows = {r["key"]: r for r in bench.check_targets(results)}
    assert set(rows) == {
        "recognition_us.1x.p99",
        "tick_us.p99",
        "soak.memory.traced_growth_bytes",
        "soak.memory.rss_growth_bytes",
        "soak.p99_ratio",
    }
    assert rows["recognition_us.1x.p99"]["met"] is False
    assert rows["tick_us.p99"]["met"] is True
    assert rows["soak.memory.traced_growth_bytes"]["met"] is False  # 1 MiB is not under 1 MiB
    assert rows["soak.memory.rss_growth_bytes"]["met"] is True
    assert rows["soak.p99_ratio"]["met"] is True
    # the long stream's row names its length: 10 s with --quick, where start-up weighs more than in 60 s
    results["follow_realtime"] = {"long": {"realtime_factor": 11.9, "stream_s": 10.0}}
    row = {r["key"]: r for r in bench.check_targets(results)}["follow_realtime.long.realtime_factor"]
    assert row["name"] == "coarm follow, 10 s stream (#6)" and row["met"] is False


@pytest.mark.parametrize("scale", ["0", "1,x", ""])
def test_bad_scale_is_a_usage_error(scale, capsys):
    with pytest.raises(SystemExit) as stop:
        main(["bench", "--scale", scale])
    assert stop.value.code == 2
    assert "scale" in capsys.readouterr().err


def test_soak_ticks_below_ten_is_one_line_error(capsys, tmp_path):
    out = tmp_path / "soak.json"
    assert main(["bench", "--soak", "--soak-ticks", "3", "--json", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--soak-ticks" in err[0]
    assert not out.exists()
