"""Demonstrations: resampling a recording to another rate, and limiting a set's sample rate."""

import numpy as np
import pytest

from coarm.demonstrations import (
    ArmTrajectory,
    Demonstration,
    DemonstrationSet,
    cell_average,
    limit_sample_rate,
    resample_demonstration,
)
from coarm.errors import SettingsError
from coarm.geometry import quaternion_angle
from coarm.scenarios import peg_transfer


def recording(rate, seconds=2.0, label="a", source=None):
    """A smooth two-arm recording with a scalar channel, sampled at ``rate``."""
    t = np.arange(int(round(seconds * rate)) + 1) / rate
    arms = {}
    for k, name in enumerate(("leader", "follower")):
        angle = 0.8 * np.sin(1.3 * t + k)
        pose = np.column_stack([0.1 * np.sin(t + k), 0.05 * t, 0.02 * np.cos(2 * t), np.cos(angle / 2),
                                np.zeros_like(t), np.sin(angle / 2), np.zeros_like(t)])  # fmt: skip
        arms[name] = ArmTrajectory(pose, {"grip": 0.3 * t} if name == "follower" else {})
    lines = np.arange(len(t)) + 2 if source else None
    return Demonstration(label, t, arms, source=source, lines=lines)


def test_a_straight_line_is_kept_exactly_and_noise_averages_out():
    rng = np.random.default_rng(3)
    t = np.sort(rng.uniform(0.0, 2.0, 1999))
    t = np.r_[0.0, t, 2.0]  # uneven stamps, 1 kHz on average
    line = np.column_stack([0.3 + 0.2 * t, -0.1 * t])
    grid = np.linspace(0.0, 2.0, 251)
    np.testing.assert_allclose(cell_average(t, line, grid, 0.004), np.column_stack([0.3 + 0.2 * grid, -0.1 * grid]),
                               rtol=0, atol=1e-12)  # fmt: skip
    noise = rng.normal(0.0, 1.0, (len(t), 1))
    inner = slice(2, -2)
    assert np.std(cell_average(t, noise, grid, 0.004)[inner]) < 0.5  # eight samples a cell: about 1/sqrt(8)
    # against the mean of the interpolant sampled densely, cell by cell
    dense = np.linspace(-0.004, 0.004, 4001)
    for k in (5, 100, 249):
        want = np.mean(np.interp(grid[k] + dense, t, noise[:, 0]))
        assert cell_average(t, noise, grid[k : k + 1], 0.004)[0, 0] == pytest.approx(want, abs=1e-3)


def test_a_1khz_recording_resampled_to_125hz_averages_each_8ms():
    d = DemonstrationSet([recording(1000.0, source="rec.csv")])[0]
    r = resample_demonstration(d, 0.008)
    assert r.n_samples == 251 and r.t[-1] == pytest.approx(d.t[-1])
    np.testing.assert_allclose(np.diff(r.t), 0.008, rtol=1e-9)
    for name in d.arms:  # a smooth motion: the cell mean is the sample to within its curvature
        np.testing.assert_allclose(r.arms[name].position, d.arms[name].position[::8], atol=2e-6)
        assert quaternion_angle(r.arms[name].orientation, d.arms[name].orientation[::8]).max() < 1e-4
        np.testing.assert_allclose(np.linalg.norm(r.arms[name].orientation, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(r.arms["follower"].scalars["grip"], d.arms["follower"].scalars["grip"][::8])
    # error messages still point at the recording's lines
    assert r.source == "rec.csv" and r.where(3) == ("rec.csv", int(d.lines[24]))


def test_limit_sample_rate_brings_a_set_to_one_rate():
    slow = DemonstrationSet([recording(100.0, label="a"), recording(105.0, label="b")])
    same, resampled, target = limit_sample_rate(slow, 125.0)
    assert (
        same is slow and resampled == [] and target == pytest.approx(100.0)
    )  # within RATE_KEPT of the slowest: as recorded
    apart = DemonstrationSet([recording(100.0, label="a"), recording(125.0, label="b")])
    assert limit_sample_rate(apart, 125.0)[1] == [("b", pytest.approx(125.0))]
    fast = DemonstrationSet([recording(1000.0, label="a"), recording(125.0, label="b"), recording(500.0, label="c")])
    out, resampled, target = limit_sample_rate(fast, 125.0)
    assert [label for label, _ in resampled] == ["a", "c"] and target == 125.0
    assert [round(rate) for _, rate in resampled] == [1000, 500]
    assert out.sample_period == pytest.approx(0.008)
    assert limit_sample_rate(out, 125.0)[1] == []  # the result is at the rate: not resampled again
    # a slower recording sets the rate for all: the database compares at one period
    mixed = DemonstrationSet([recording(1000.0, label="a"), recording(30.0, label="b")])
    out, resampled, target = limit_sample_rate(mixed, 125.0)
    assert [label for label, _ in resampled] == ["a"] and target == pytest.approx(30.0)
    assert np.diff(out["a"].t) == pytest.approx(1 / 30.0)
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(SettingsError):
            limit_sample_rate(slow, bad)


def test_built_in_demonstrations_recorded_at_1khz_resample_to_those_recorded_at_125hz():
    fast = peg_transfer(seed=0, rate=1000.0)
    native = peg_transfer(seed=0, rate=125.0)
    out, resampled, _ = limit_sample_rate(fast, 125.0)
    assert len(resampled) == len(fast)
    for a, b in zip(out, native):
        n = min(a.n_samples, b.n_samples)
        assert abs(a.n_samples - b.n_samples) <= 1
        gap = np.abs(a.arms["leader"].position[:n] - b.arms["leader"].position[:n]).max()
        assert gap < 1e-5, gap  # the 8 ms cell mean of the same motion: within 10 µm
