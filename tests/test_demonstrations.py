"""Demonstrations: resampling a recording to another rate, and limiting a set's sample rate."""

import numpy as np
import pytest

from coarm.demonstrations import (
    ArmTrajectory,
    Demonstration,
    DemonstrationSet,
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


def test_resampling_at_the_recorded_period_keeps_every_sample():
    d = DemonstrationSet([recording(100.0)])[0]
    same = resample_demonstration(d, 0.01)
    np.testing.assert_allclose(same.t, d.t, rtol=0, atol=1e-12)
    for name in d.arms:
        np.testing.assert_allclose(same.arms[name].pose, d.arms[name].pose, rtol=0, atol=1e-12)


def test_a_1khz_recording_resampled_to_125hz_is_its_every_eighth_sample():
    d = DemonstrationSet([recording(1000.0, source="rec.csv")])[0]
    r = resample_demonstration(d, 0.008)
    assert r.n_samples == 251 and r.t[-1] == pytest.approx(d.t[-1])
    np.testing.assert_allclose(np.diff(r.t), 0.008, rtol=1e-9)
    for name in d.arms:
        np.testing.assert_allclose(r.arms[name].position, d.arms[name].position[::8], atol=1e-12)
        assert quaternion_angle(r.arms[name].orientation, d.arms[name].orientation[::8]).max() < 1e-6
        np.testing.assert_allclose(np.linalg.norm(r.arms[name].orientation, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(r.arms["follower"].scalars["grip"], d.arms["follower"].scalars["grip"][::8])
    # error messages still point at the recording's lines
    assert r.source == "rec.csv" and r.where(3) == ("rec.csv", int(d.lines[24]))


def test_resampling_between_samples_interpolates():
    d = DemonstrationSet([recording(1000.0)])[0]
    r = resample_demonstration(d, 0.0075)  # between the recorded stamps, mostly
    want = np.column_stack([np.interp(r.t, d.t, d.arms["leader"].position[:, i]) for i in range(3)])
    np.testing.assert_allclose(r.arms["leader"].position, want, atol=1e-12)
    assert r.t[-1] <= d.t[-1] and d.t[-1] - r.t[-1] < 0.0075


def test_limit_sample_rate_resamples_only_what_is_faster():
    slow = DemonstrationSet([recording(100.0, label="a"), recording(125.0, label="b")])
    same, resampled = limit_sample_rate(slow, 125.0)
    assert same is slow and resampled == []
    mixed = DemonstrationSet([recording(1000.0, label="a"), recording(125.0, label="b"), recording(500.0, label="c")])
    out, resampled = limit_sample_rate(mixed, 125.0)
    assert [label for label, _ in resampled] == ["a", "c"]
    assert [round(rate) for _, rate in resampled] == [1000, 500]
    assert out.sample_period == pytest.approx(0.008)
    assert limit_sample_rate(out, 125.0)[1] == []  # the result is at the rate: not resampled again
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(SettingsError):
            limit_sample_rate(slow, bad)


def test_built_in_demonstrations_recorded_at_1khz_resample_to_those_recorded_at_125hz():
    fast = peg_transfer(seed=0, rate=1000.0)
    native = peg_transfer(seed=0, rate=125.0)
    out, resampled = limit_sample_rate(fast, 125.0)
    assert len(resampled) == len(fast)
    for a, b in zip(out, native):
        n = min(a.n_samples, b.n_samples)
        assert abs(a.n_samples - b.n_samples) <= 1
        gap = np.abs(a.arms["leader"].position[:n] - b.arms["leader"].position[:n]).max()
        assert gap < 1e-9, gap
