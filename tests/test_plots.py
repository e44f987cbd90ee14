"""coarm.plots: every figure writes a real PNG, with one or several arms, atomically, leaving pyplot alone."""

import os
import struct
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from coarm import model as coarm_model
from coarm import plots, scenarios
from coarm.errors import InputError, SettingsError
from coarm.evaluation import VARIANTS, score_run

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def png_size(path):
    """(width, height) from a PNG's IHDR chunk, after checking the signature."""
    with open(path, "rb") as f:
        head = f.read(24)
    assert head[:8] == PNG_SIGNATURE, f"{path} is not a PNG"
    assert head[12:16] == b"IHDR"
    return struct.unpack(">II", head[16:24])


def assert_png(path):
    width, height = png_size(path)
    assert width == round(plots.WIDTH * plots.DPI)  # 1200 px: readable on a screen and in a README
    assert 300 <= height <= 2000
    assert os.path.getsize(path) > 20_000  # a drawn figure, not an empty canvas


class Case:
    """A fitted task with short executions (100 Hz, twice the demonstrated speed) and every follower variant."""

    def __init__(self, demos):
        self.demos = demos
        self.model = coarm_model.fit(demos)
        leaders = demos.task.leaders
        pause = scenarios.moving_phase(demos[1], leaders, 0.02, 0.3)
        self.paused = scenarios.simulate_operator(
            demos, 1, scenarios.OperatorProfile(speed=2.0, pauses=((pause, 0.6),)), rate=100.0, name="paused"
        )
        switch = scenarios.moving_phase(demos[0], leaders, 0.02, 0.25)
        self.intent = scenarios.simulate_operator(
            demos,
            0,
            scenarios.OperatorProfile(speed=2.0, switch_to=len(demos) - 1, switch_at_phase=switch),
            rate=100.0,
            name="intent",
        )
        self.runs = {
            v: {e.name: self.model.follower(**c).run(e.t, e.states) for e in (self.paused, self.intent)}
            for v, c in VARIANTS.items()
        }
        execs = {"paused": self.paused, "intent": self.intent}
        self.metrics = {v: {n: score_run(demos, execs[n], r) for n, r in rs.items()} for v, rs in self.runs.items()}

    def draw(self, figure, path):
        run = self.runs["coarm"]
        if figure == "database":
            return plots.plot_database(self.model, self.demos, path)
        if figure == "recognition":
            return plots.plot_recognition(self.model, self.demos, self.paused, run["paused"], path)
        if figure == "speed":
            return plots.plot_speed_adaptation(
                self.paused,
                run["paused"],
                path,
                no_adaptation=self.runs["no-speed-adaptation"]["paused"],
                pose_at_phase=self.runs["pose-at-phase"]["paused"],
                demos=self.demos,
            )
        if figure == "speed-alone":
            return plots.plot_speed_adaptation(self.paused, run["paused"], path)
        if figure == "intent":
            return plots.plot_intent_change(self.demos, self.intent, run["intent"], path, model=self.model)
        if figure == "intent-without-model":
            return plots.plot_intent_change(self.demos, self.intent, run["intent"], path)
        if figure == "metrics":
            return plots.plot_metrics(self.metrics, path)
        if figure == "latency":
            return plots.plot_latency({v: r["paused"].tick_seconds for v, r in self.runs.items()}, path, limit_us=150)
        raise AssertionError(figure)


FIGURES = (
    "database",
    "recognition",
    "speed",
    "speed-alone",
    "intent",
    "intent-without-model",
    "metrics",
    "latency",
)


@pytest.fixture(scope="module")
def peg():
    return Case(scenarios.peg_transfer())


@pytest.fixture(scope="module")
def endoscope():
    # two leader arms
    return Case(scenarios.endoscope_task())


@pytest.fixture(params=["peg", "endoscope"])
def case(request):
    return request.getfixturevalue(request.param)


@pytest.mark.parametrize("figure", FIGURES)
def test_every_figure_writes_a_png(case, figure, tmp_path):
    path = tmp_path / f"{figure}.png"
    out = case.draw(figure, path)
    assert out == str(path)
    assert_png(path)
    assert sorted(os.listdir(tmp_path)) == [path.name]  # no temporary file left beside it


@pytest.mark.parametrize("figure", FIGURES)
def test_a_missing_folder_raises_and_writes_nothing(peg, figure, tmp_path):
    path = tmp_path / "missing" / "fig.png"
    with pytest.raises(InputError, match="does not exist"):
        peg.draw(figure, path)
    assert os.listdir(tmp_path) == []


def test_a_folder_as_the_path_raises_and_is_left_alone(peg, tmp_path):
    (tmp_path / "keep.txt").write_text("x")
    with pytest.raises(InputError, match="is a folder"):
        peg.draw("latency", tmp_path)
    assert os.listdir(tmp_path) == ["keep.txt"]


def test_a_failed_write_keeps_the_old_file_and_leaves_no_partial_one(peg, tmp_path, monkeypatch):
    from matplotlib.figure import Figure

    path = tmp_path / "fig.png"
    path.write_bytes(b"previous")
    real = Figure.savefig

    def half_written(self, fname, **kwargs):
        with open(fname, "wb") as f:
            f.write(PNG_SIGNATURE)
        raise OSError("disk full")

    monkeypatch.setattr(Figure, "savefig", half_written)
    with pytest.raises(InputError, match="disk full"):
        peg.draw("database", path)
    assert path.read_bytes() == b"previous"
    assert os.listdir(tmp_path) == ["fig.png"]
    monkeypatch.setattr(Figure, "savefig", real)
    peg.draw("database", path)
    assert_png(path)


def test_mismatched_runs_and_bad_options_are_refused(peg, tmp_path):
    path = tmp_path / "fig.png"
    short = peg.runs["coarm"]["intent"]  # another execution's run: a different number of ticks
    assert len(short.t) != len(peg.paused.t)
    with pytest.raises(InputError, match="ticks"):
        plots.plot_recognition(peg.model, peg.demos, peg.paused, short, path)
    with pytest.raises(InputError, match="ticks"):
        plots.plot_speed_adaptation(peg.paused, peg.runs["coarm"]["paused"], path, no_adaptation=short)
    with pytest.raises(SettingsError, match="coordinate"):
        plots.plot_speed_adaptation(peg.paused, peg.runs["coarm"]["paused"], path, coordinate="w")
    with pytest.raises(SettingsError, match="arm"):
        plots.plot_speed_adaptation(peg.paused, peg.runs["coarm"]["paused"], path, arm="camera")
    with pytest.raises(SettingsError, match="nu_limits"):
        plots.plot_speed_adaptation(peg.paused, peg.runs["coarm"]["paused"], path, nu_limits=(2.0, 10.0))
    with pytest.raises(SettingsError, match="zoom_seconds"):
        plots.plot_speed_adaptation(peg.paused, peg.runs["coarm"]["paused"], path, zoom_seconds=0)
    with pytest.raises(SettingsError, match="view"):
        plots.plot_database(peg.model, peg.demos, path, views=("xx",))
    with pytest.raises(SettingsError, match="time_range"):
        plots.plot_intent_change(peg.demos, peg.intent, peg.runs["coarm"]["intent"], path, time_range=(500, 600))
    with pytest.raises(InputError):
        plots.plot_metrics({}, path)
    with pytest.raises(InputError, match="no positive finite"):
        plots.plot_latency({"tick": [np.nan, 0.0]}, path)
    assert not path.exists()


def test_options_change_the_figure(peg, tmp_path):
    a = plots.plot_database(peg.model, peg.demos, tmp_path / "a.png")
    b = plots.plot_database(peg.model, peg.demos, tmp_path / "b.png", views=("yz",))
    assert png_size(a)[1] > png_size(b)[1]  # one row of views instead of two
    c = plots.plot_intent_change(
        peg.demos, peg.intent, peg.runs["coarm"]["intent"], tmp_path / "c.png", coordinate="x", time_range=(0, 3)
    )
    assert_png(c)


def test_metrics_with_missing_values(peg, tmp_path):
    metrics = {v: {n: dict(m) for n, m in r.items()} for v, r in peg.metrics.items()}
    metrics["coarm"]["paused"]["pause_speed_mm_s"] = {"median": None, "p95": None, "max": None, "n": 0}
    metrics["coarm"]["intent"]["overtake_max"] = None
    del metrics["pose-at-phase"]["intent"]
    assert_png(plots.plot_metrics(metrics, tmp_path / "m.png"))


def test_latency_accepts_one_array(tmp_path):
    rng = np.random.default_rng(0)
    path = plots.plot_latency(rng.lognormal(np.log(20e-6), 0.5, 5000), tmp_path / "lat.png")
    assert_png(path)


def test_pyplot_and_the_backend_are_left_alone(tmp_path):
    # in a fresh interpreter: coarm.plots draws without importing pyplot or choosing a backend
    code = (
        "import sys, matplotlib, numpy as np\n"
        "before = matplotlib.rcParams._get_backend_or_none()\n"
        "import coarm.plots as p\n"
        f"p.plot_latency({{'tick': np.full(100, 2e-5)}}, {str(tmp_path / 'lat.png')!r})\n"
        "assert 'matplotlib.pyplot' not in sys.modules, 'pyplot imported'\n"
        "assert matplotlib.rcParams._get_backend_or_none() == before, 'backend changed'\n"
    )
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
    subprocess.run([sys.executable, "-c", code], check=True, env=env, timeout=120)
    assert_png(tmp_path / "lat.png")


def test_demonstration_colours_are_stable_and_keep_the_marker_colours_free():
    few, many = plots.demonstration_colors(3), plots.demonstration_colors(40)
    assert few == many[:3]
    assert len(set(plots.demonstration_colors(len(plots.DEMO_PALETTE)))) == len(plots.DEMO_PALETTE)
    reserved = {plots.NODE_COLOR, plots.OBSERVED_COLOR, plots.DEMONSTRATED_COLOR, "#000000"}
    assert not reserved & set(plots.DEMO_PALETTE)


def reference_intervals(mask):
    out, start = [], None
    for i, m in enumerate(mask):
        if m and start is None:
            start = i
        if not m and start is not None:
            out.append((start, i))
            start = None
    if start is not None:
        out.append((start, len(mask)))
    return out


@given(st.lists(st.booleans(), max_size=60))
def test_intervals_match_a_loop(mask):
    assert plots._intervals(np.array(mask, dtype=bool)) == reference_intervals(mask)


def test_majority_demo_against_counting(peg):
    db = peg.model.database
    nodes = np.arange(db.n_nodes)
    got = plots._majority_demo(db, nodes)
    for n, g in zip(nodes, got):
        demos = db.sample_demo[db.node_start[n] : db.node_stop[n]].tolist()
        winners = [j for j in set(demos) if demos.count(j) * 2 > len(demos)]
        assert g == (winners[0] if winners else -1)
    assert (got[db.level_offsets[-2] :] >= 0).any() and (got[: db.level_offsets[1]] == -1).all()  # root is shared
