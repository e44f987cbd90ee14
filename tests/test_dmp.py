"""Follower DMPs (DESIGN §4.4): reproduction, speed changes, halts, switches, model arrays.

The demonstrations are generated here at a realistic scale: 20 s at 125 Hz,
10 cm minimum-jerk moves separated by dwells, rotations of 15-40 degrees per
move, a grasper opening to 0.9 rad and closing again within about a second.
"""

import glob
import io
import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import settings as hsettings
from hypothesis import strategies as st

from coarm.compiled import HAVE_NUMBA
from coarm.demonstrations import ArmTrajectory, Demonstration, DemonstrationSet, Task
from coarm.dmp import (
    DMPIntegrator,
    DMPSettings,
    FollowerDMPs,
    angular_velocity,
    basis_count,
    basis_features,
    basis_width,
    fit_dmp,
    fit_follower_dmps,
    forcing_term,
    rollout,
)
from coarm.errors import InputError, ModelFileError, SettingsError
from coarm.geometry import (
    normalize_quaternions,
    quaternion_angle,
    quaternion_exp,
    quaternion_from_matrix,
    quaternion_product,
)
from coarm.io import write_npz
from conftest import shared_data

RATE = 125.0
DT = 1.0 / RATE

# ---------------------------------------------------------------------------------------
# demonstrations
# ---------------------------------------------------------------------------------------


def _minimum_jerk(u):
    u = np.clip(u, 0.0, 1.0)
    return u**3 * (10.0 - 15.0 * u + 6.0 * u * u)


def _moves(t, starts, durations, targets, start):
    """Piecewise minimum-jerk profile from ``start`` through ``targets`` (one move each)."""
    out = np.tile(np.asarray(start, float), (len(t), 1))
    current = np.asarray(start, float)
    for s, d, v in zip(starts, durations, targets):
        v = np.asarray(v, float)
        out += _minimum_jerk((t - s) / d)[:, None] * (v - current)
        current = v
    return out


def follower_demo(
    seed=0, duration=20.0, rate=RATE, jitter=0.0, label=None, followers=("follower",), time_scale=1.0, offset=0.0
):
    """A demonstration with smooth follower motion at a realistic scale.

    ``time_scale`` stretches the same motion in time (a slower operator),
    ``offset`` shifts the follower's positions (metres), ``jitter`` moves
    each time stamp by up to that fraction of a sample period (non-uniform).
    """
    rng = np.random.default_rng(seed)
    n = int(round(duration * rate)) + 1
    t = np.arange(n) / rate
    if jitter:
        t = np.sort(t + rng.uniform(-jitter, jitter, n) / rate)
        t[0] = 0.0
    ts = t / time_scale
    arms = {}
    for arm_index, name in enumerate(followers):
        starts, durations = [], []
        clock = 0.8
        while True:
            d = rng.uniform(0.6, 2.0)
            if clock + d > duration / time_scale - 0.8:
                break
            starts.append(clock)
            durations.append(d)
            clock += d + rng.uniform(0.3, 1.5)
        k = len(starts)
        p0 = np.array([0.1 * arm_index, 0.0, 0.05]) + offset
        steps = rng.normal(size=(k, 3))
        steps *= 0.1 / np.linalg.norm(steps, axis=1, keepdims=True)  # 10 cm moves
        position = _moves(ts, starts, durations, p0 + np.cumsum(steps, axis=0), p0)
        axes = rng.normal(size=(k, 3))
        axes /= np.linalg.norm(axes, axis=1, keepdims=True)
        angles = np.radians(rng.uniform(15.0, 40.0, k))
        q = np.tile(normalize_quaternions(np.array([0.9, 0.1, -0.3, 0.2])), (n, 1))
        for i in range(k):
            frac = _minimum_jerk((ts - starts[i]) / durations[i])
            q = quaternion_product(quaternion_exp(0.5 * frac[:, None] * axes[i] * angles[i]), q)
        g_starts, g_durations, g_targets = [], [], []
        for s0 in starts[::2]:  # open to 0.9 rad in 0.5 s, close in 0.4 s
            g_starts += [s0, s0 + 0.9]
            g_durations += [0.5, 0.4]
            g_targets += [[0.9], [0.0]]
        grasper = _moves(ts, g_starts, g_durations, g_targets, [0.0])[:, 0]
        arms[name] = ArmTrajectory(pose=np.concatenate([position, q], axis=1), scalars={"grasper": grasper})
    leader = np.stack([0.05 * np.sin(0.3 * t), 0.02 * t / duration, np.zeros_like(t)], axis=1)
    arms["leader"] = ArmTrajectory(pose=np.concatenate([leader, np.tile([1.0, 0, 0, 0], (n, 1))], axis=1))
    return Demonstration(label or f"demo{seed}", t, arms)


def demo_set(demos, followers=("follower",)):
    return DemonstrationSet(demos, Task(("leader",), followers))


@pytest.fixture(scope="module")
def demos():
    return demo_set([follower_demo(seed) for seed in (0, 1, 2)])


@pytest.fixture(scope="module")
def dmps(demos):
    return fit_follower_dmps(demos)


@pytest.fixture(scope="module")
def variants():
    """One task demonstrated three times: at demo speed, 25 % slower and 3 mm off, 20 % faster."""
    return demo_set(
        [
            follower_demo(0, label="a"),
            follower_demo(0, label="b", duration=25.0, time_scale=1.25, offset=np.array([0.003, -0.002, 0.001])),
            follower_demo(0, label="c", duration=16.0, time_scale=0.8),
        ]
    )


@pytest.fixture(scope="module")
def variant_dmps(variants):
    return fit_follower_dmps(variants)


def reproduction_errors(dmps, r, j=0, arm=0):
    """Position (m), orientation (rad) and scalar errors of a roll-out against the demo at the same progress."""
    lin, _, q, _ = dmps.demonstrated(j, r["progress"])
    position = np.linalg.norm(r["pose"][:, arm, :3] - lin[:, 3 * arm : 3 * arm + 3], axis=1)
    orientation = quaternion_angle(r["pose"][:, arm, 3:], q[:, arm])
    scalars = r["scalars"] - lin[:, 3 * dmps.n_arms :]
    return position, orientation, scalars


def rms(x):
    return float(np.sqrt(np.mean(np.square(x))))


# ---------------------------------------------------------------------------------------
# reproduction
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("dt", [DT, 0.002])
def test_open_loop_reproduction_at_demo_speed(demos, dmps, dt):
    for j in range(len(demos)):
        n = int(round(dmps.duration[j] / dt))
        r = rollout(dmps, j, dt, np.ones(n))
        assert r["progress"][-1] == pytest.approx(1.0, abs=1e-9)
        pos, ori, sca = reproduction_errors(dmps, r, j)
        grasper_range = np.ptp(demos[j].arms["follower"].scalars["grasper"])
        assert rms(pos) <= 0.5e-3
        assert math.degrees(rms(ori)) <= 0.5
        assert rms(sca[:, 0]) <= 0.01 * grasper_range


def test_reproduction_with_non_uniform_time_stamps():
    # time stamps moved by up to 30 % of a period: differentiated as recorded, no resampling
    demos = demo_set([follower_demo(4, jitter=0.3)])
    assert np.ptp(np.diff(demos[0].t)) > 0.5 * DT
    dmps = fit_follower_dmps(demos)
    r = rollout(dmps, 0, 0.002, np.ones(int(round(dmps.duration[0] / 0.002))))
    pos, ori, sca = reproduction_errors(dmps, r)
    assert rms(pos) <= 0.5e-3
    assert math.degrees(rms(ori)) <= 0.5
    assert rms(sca) <= 0.009


def test_two_follower_arms_with_a_grasper_each():
    followers = ("left", "right")
    demos = demo_set([follower_demo(5, followers=followers)], followers=followers)
    dmps = fit_follower_dmps(demos)
    assert dmps.arms == followers
    assert dmps.scalar_channels == ("left.grasper", "right.grasper")
    assert dmps.n_linear == 8 and dmps.weights.shape[1] == 8 + 6
    r = rollout(dmps, 0, DT, np.ones(int(round(dmps.duration[0] / DT))))
    assert r["pose"].shape[1:] == (2, 7) and r["scalars"].shape[1] == 2
    for arm in range(2):
        pos, ori, sca = reproduction_errors(dmps, r, arm=arm)
        assert rms(pos) <= 0.5e-3
        assert math.degrees(rms(ori)) <= 0.5
        assert rms(sca[:, arm]) <= 0.009
    # the arms are independent channels: the right arm's pose is its own, not the left one's
    assert np.linalg.norm(r["pose"][-1, 0, :3] - r["pose"][-1, 1, :3]) > 0.05


@pytest.fixture(scope="module")
def peg_transfer():
    from coarm.scenarios import peg_transfer

    demos = peg_transfer()
    return demos, fit_follower_dmps(demos)


def test_reproduction_on_the_builtin_peg_transfer(peg_transfer):
    demos, dmps = peg_transfer
    dt = demos.sample_period
    for j in range(len(demos)):
        r = rollout(dmps, j, dt, np.ones(int(round(dmps.duration[j] / dt))))
        pos, ori, sca = reproduction_errors(dmps, r, j)
        assert rms(pos) <= 0.5e-3
        assert math.degrees(rms(ori)) <= 0.5
        assert rms(sca[:, 0]) <= 0.01 * np.ptp(demos[j].arms["follower"].scalars["grasper"])


def test_peg_transfer_re_timed_stays_on_path(peg_transfer):
    _, dmps = peg_transfer
    nu, _ = smooth_nu_profile(3500, np.random.default_rng(7))
    r = rollout(dmps, 2, DT, nu)
    pos, ori, _ = reproduction_errors(dmps, r, 2)
    assert r["progress"][-1] > 0.5
    assert pos.max() <= 0.5e-3 and math.degrees(ori.max()) <= 0.5


def test_more_basis_functions_resolve_finer_time():
    # the time resolution is physical: too coarse a basis cannot follow a 0.4 s grasper closing
    demos = demo_set([follower_demo(0)])
    errors = []
    for per_second in (2.0, 4.0, 8.0):
        dmps = fit_follower_dmps(demos, DMPSettings(basis_per_second=per_second))
        assert dmps.n_basis[0] == basis_count(20.0, DMPSettings(basis_per_second=per_second))
        r = rollout(dmps, 0, DT, np.ones(2500))
        errors.append(rms(reproduction_errors(dmps, r)[2]))
    assert errors[0] > errors[1] > errors[2]
    assert errors[0] > 0.01 * 0.9 > errors[2]


def test_quaternion_sign_of_the_goal_and_samples_does_not_matter(demos):
    d = demos[0]
    values = np.concatenate([d.arms["follower"].position, d.arms["follower"].scalars["grasper"][:, None]], axis=1)
    q = d.arms["follower"].orientation[:, None, :]
    flipped = q.copy()
    flipped[-1] *= -1.0  # goal in the other hemisphere
    flipped[::7] *= -1.0  # and scattered sign flips
    a = fit_dmp(d.t, values, q)
    b = fit_dmp(d.t, values, flipped)
    np.testing.assert_allclose(b["weights"], a["weights"], rtol=0, atol=1e-9 * np.abs(a["weights"]).max())
    np.testing.assert_allclose(b["rate"], a["rate"], atol=1e-12)


def test_angular_velocity_of_a_uniform_rotation_on_non_uniform_samples():
    rng = np.random.default_rng(3)
    t = np.cumsum(rng.uniform(0.005, 0.012, 200))
    omega = np.array([0.3, -1.1, 0.7])
    q = quaternion_exp(0.5 * t[:, None] * omega)
    np.testing.assert_allclose(angular_velocity(t, q), np.tile(omega, (200, 1)), atol=1e-9)


def test_windowed_basis_equals_the_full_sum():
    n_basis = 161
    width = basis_width(n_basis, 0.5)
    progress = np.linspace(0.0, 1.0, 1001)
    full = np.exp(-width * (progress[:, None] - np.arange(n_basis) / (n_basis - 1)) ** 2)
    full /= full.sum(axis=1, keepdims=True)
    np.testing.assert_allclose(basis_features(progress, n_basis, width).toarray(), full, rtol=0, atol=1e-15)
    w = np.random.default_rng(0).normal(size=(n_basis, 3))
    f = forcing_term(progress, w, width)
    np.testing.assert_allclose(f, np.exp(-np.log(100.0) * progress)[:, None] * (full @ w), atol=1e-12)


# ---------------------------------------------------------------------------------------
# the weight fit: banded solve, basis count cap, singular fits
# ---------------------------------------------------------------------------------------


def dense_reference_weights(t, values, settings, n_basis):
    """The ridge fit of the 1-D channels done the obvious way: every basis function, dense solve."""
    e = t - t[0]
    tau = e[-1]
    yd = np.gradient(values, e, axis=0)
    ydd = np.gradient(yd, e, axis=0)
    target = tau**2 * ydd - settings.alpha_z * (settings.beta_z * (values[-1] - values) - tau * yd)
    p = e / tau
    width = basis_width(n_basis, settings.basis_overlap)
    psi = np.exp(-width * (p[:, None] - np.arange(n_basis) / (n_basis - 1)) ** 2)
    centre_x = np.exp(-np.log(100.0) * np.arange(n_basis) / (n_basis - 1))
    design = np.exp(-np.log(100.0) * p)[:, None] * psi / psi.sum(axis=1, keepdims=True) / centre_x
    h = np.diff(e)
    sw = np.r_[h, 0.0] / 2 + np.r_[0.0, h] / 2
    gram = design.T @ (sw[:, None] / sw.sum() * design)
    rhs = design.T @ (sw[:, None] / sw.sum() * target)
    gram += settings.regularization * np.mean(np.diag(gram)) * np.eye(n_basis)
    return np.linalg.solve(gram, rhs) / centre_x[:, None]


@hsettings(max_examples=40, deadline=None)
@given(
    n=st.integers(20, 300),
    basis_fraction=st.floats(0.05, 0.5),
    overlap=st.floats(0.1, 0.9),
    regularization=st.sampled_from([1e-6, 1e-4, 1e-2, 1.0]),
    seed=st.integers(0, 2**32 - 1),
)
def test_banded_fit_equals_a_dense_solve(n, basis_fraction, overlap, regularization, seed):
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(0.2, 1.0, n)) * rng.uniform(0.001, 1.0)  # non-uniform, any duration
    values = np.cumsum(rng.normal(size=(n, 2)), axis=0) * 0.01
    q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1, 1))  # constant orientation: zero orientation forcing
    n_basis = max(2, int(basis_fraction * n))
    settings = DMPSettings(n_basis=n_basis, basis_overlap=overlap, regularization=regularization)
    fit = fit_dmp(t, values, q, settings)
    reference = dense_reference_weights(t, values, settings, n_basis)
    assert fit["weights"].shape == (n_basis, 5)
    scale = np.abs(reference).max(axis=0)
    np.testing.assert_allclose(fit["weights"][:, :2], reference, rtol=0, atol=1e-8 * scale.max())
    np.testing.assert_array_equal(fit["weights"][:, 2:], 0.0)


def test_basis_count_is_capped_at_one_per_two_samples():
    d = follower_demo(0, duration=20.0, rate=5.0)  # 101 samples; 8 per second would be 161
    assert basis_count(d.duration, DMPSettings()) == 161
    assert basis_count(d.duration, DMPSettings(), d.n_samples) == 50
    assert basis_count(d.duration, DMPSettings(n_basis=100000), d.n_samples) == 50
    assert basis_count(d.duration, DMPSettings(n_basis=30), d.n_samples) == 30
    dmps = fit_follower_dmps(demo_set([d]), DMPSettings(n_basis=100000))
    assert dmps.n_basis[0] == 50
    # the 125 Hz demonstrations are far below the cap: 8 per second as asked
    assert dmps.n_basis[0] < basis_count(20.0, DMPSettings())


def test_a_long_recording_fits_in_memory_linear_in_its_length():
    import tracemalloc

    # 30 minutes at 30 Hz: 54 001 samples, 14 401 basis functions; the dense normal
    # equations alone would be 14 401^2 doubles (1.7 GB)
    t = np.arange(54001) / 30.0
    values = np.stack([0.05 * np.sin(t / 7.0), 0.05 * np.cos(t / 3.0), 0.01 * np.sin(t), 0.45 - 0.45 * np.cos(t)], 1)
    q = quaternion_exp(0.5 * np.stack([np.sin(t / 50.0), np.cos(t / 20.0), 0.3 * t / t[-1]], 1))[:, None, :]
    tracemalloc.start()
    try:
        fit = fit_dmp(t, values, q)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert fit["weights"].shape == (14401, 7) and np.all(np.isfinite(fit["weights"]))
    # and it is the fit: the forcing term meets the targets (smooth motion, 4 samples per basis function)
    e = fit["elapsed"]
    yd = np.gradient(values, e, axis=0)
    target = e[-1] ** 2 * np.gradient(yd, e, axis=0) - 25.0 * (6.25 * (values[-1] - values) - e[-1] * yd)
    f = forcing_term(e / e[-1], fit["weights"][:, :4], fit["width"])
    assert np.abs(f - target)[100:-100].max() < 1e-4 * np.abs(target).max()  # measured 5.5e-6
    assert peak < 200e6, f"peak {peak / 1e6:.0f} MB"


def test_no_regularization_on_sparse_samples_fits(tmp_path):
    # a 5 Hz recording: 8 basis functions per second would out-number the samples
    d = follower_demo(0, duration=20.0, rate=5.0, jitter=0.3)
    dmps = fit_follower_dmps(demo_set([d]), DMPSettings(regularization=0.0))
    assert dmps.n_basis[0] == d.n_samples // 2
    assert np.all(np.isfinite(dmps.weights))
    ridge = fit_follower_dmps(demo_set([d]), DMPSettings())
    np.testing.assert_allclose(dmps.weights, ridge.weights, rtol=0, atol=1e-3 * np.abs(ridge.weights).max())


def gap_demo():
    """A demonstration with 10 s without samples: basis functions there have no data."""
    d = follower_demo(0, duration=20.0, rate=25.0)
    keep = (d.t < 5.0) | (d.t > 15.0)
    arms = {
        name: ArmTrajectory(pose=a.pose[keep], scalars={k: v[keep] for k, v in a.scalars.items()})
        for name, a in d.arms.items()
    }
    return Demonstration("gappy", d.t[keep], arms, source="rec.csv")


def test_a_singular_fit_is_one_clear_error():
    demos = demo_set([gap_demo()])
    fit_follower_dmps(demos)  # the default regularization decides the weights in the gap
    with pytest.raises(InputError) as e:
        fit_follower_dmps(demos, DMPSettings(regularization=0.0))
    message = str(e.value)
    assert message.startswith("rec.csv: demo 'gappy': ") and "\n" not in message
    assert "singular" in message and "--regularization" in message and "--basis-per-second" in message


def test_a_singular_fit_is_one_line_on_the_command_line(tmp_path, capsys):
    from coarm import cli
    from coarm.io import write_demonstrations

    path = tmp_path / "demos.csv"
    write_demonstrations(path, demo_set([follower_demo(1, duration=12.0, rate=25.0, label="fine"), gap_demo()]))
    status = cli.main(["fit", str(path), "-o", str(tmp_path / "m.npz"), "--regularization", "0"])
    err = capsys.readouterr().err
    errors = [line for line in err.splitlines() if line.startswith("coarm fit: error: ")]
    assert status != 0 and len(errors) == 1 and "Traceback" not in err, err
    assert "demo 'gappy'" in errors[0] and errors[0] == err.strip().splitlines()[-1]


def test_a_capped_model_and_an_uncapped_older_one_load(tmp_path, monkeypatch):
    import coarm
    import coarm.dmp

    # one model's demonstrations share a rate: two at 5 Hz, the longer one capped
    demos = demo_set([follower_demo(0, duration=12.0, rate=5.0), follower_demo(1, duration=2.0, rate=5.0)])
    capped = coarm.fit(demos)
    assert list(capped.dmps.n_basis) == [30, 5]
    capped.save(tmp_path / "capped.npz")
    assert list(coarm.load(tmp_path / "capped.npz").dmps.n_basis) == [30, 5]
    # a model fitted before the cap: 97 and 17 basis functions for the 61 and 11 samples
    uncapped = coarm.dmp.basis_count
    monkeypatch.setattr(coarm.dmp, "basis_count", lambda duration, settings, n=None: uncapped(duration, settings))
    coarm.fit(demos).save(tmp_path / "old.npz")
    monkeypatch.undo()
    assert list(coarm.load(tmp_path / "old.npz").dmps.n_basis) == [97, 17]


# ---------------------------------------------------------------------------------------
# speed changes and halts
# ---------------------------------------------------------------------------------------


def smooth_nu_profile(n, rng, halts=2, halt_ticks=150, ramp_ticks=60):
    """Rate 1/nu as a smoothed random walk in [0.3, 3] with smooth ramps into exact halts."""
    walk = np.cumsum(rng.normal(0.0, 0.08, n))
    kernel = np.hanning(101)
    walk = np.convolve(walk - walk.mean(), kernel / kernel.sum(), mode="same")
    rate = np.exp(np.clip(walk, np.log(0.3), np.log(3.0)))
    halted = np.zeros(n, dtype=bool)
    for start in rng.choice(np.arange(ramp_ticks, n - halt_ticks - 2 * ramp_ticks), size=halts, replace=False):
        ramp = 0.5 + 0.5 * np.cos(np.linspace(0.0, np.pi, ramp_ticks))  # 1 -> 0
        rate[start - ramp_ticks : start] *= ramp
        rate[start : start + halt_ticks] = 0.0
        halted[start : start + halt_ticks] = True
        rate[start + halt_ticks : start + halt_ticks + ramp_ticks] *= ramp[::-1]
    with np.errstate(divide="ignore"):
        nu = np.where(rate > 0.0, 1.0 / np.maximum(rate, 1e-300), np.inf)
    return nu, halted


@pytest.mark.parametrize("seed", [0, 1])
def test_varying_nu_stays_on_the_demonstrated_path(dmps, seed):
    rng = np.random.default_rng(seed)
    nu, halted = smooth_nu_profile(4000, rng)
    r = rollout(dmps, seed, DT, nu)
    pos, ori, sca = reproduction_errors(dmps, r, seed)
    assert r["progress"][-1] > 0.5  # it went a good way along the demonstration
    assert pos.max() <= 0.5e-3  # re-timed, the path is the demonstrated one
    assert math.degrees(ori.max()) <= 0.5
    # a halt holds everything exactly still and commands zero velocity
    ticks = np.flatnonzero(halted) + 1
    assert len(ticks) == 300
    for key in ("pose", "scalars", "progress"):
        run = r[key][ticks]
        assert np.array_equal(run[1:150], np.broadcast_to(run[0], run[1:150].shape))
    assert np.all(r["velocity"][ticks] == 0.0) and np.all(r["scalar_rates"][ticks] == 0.0)


def test_nu_scales_velocity_not_position(dmps):
    it = DMPIntegrator(dmps)
    for _ in range(500):
        it.step(DT, 1.0)
    v1 = it.velocity.copy()
    pose = it.pose.copy()
    it.step(1e-9, 0.25)  # a vanishing step at 4x the rate: same state, 4x the commanded velocity
    np.testing.assert_allclose(it.velocity, 4.0 * v1, rtol=1e-6)
    np.testing.assert_allclose(it.pose, pose, atol=1e-9)
    pose = it.pose.copy()
    it.step(DT, math.inf)
    assert np.all(it.velocity == 0.0) and it.rate == 0.0
    np.testing.assert_array_equal(it.pose, pose)


def test_fast_replay_substeps_and_stays_on_path(dmps):
    # ten times faster (nu = 0.1) at 125 Hz: 80 ms of demonstration per tick, integrated in substeps
    r = rollout(dmps, 1, DT, np.full(250, 0.1))
    assert r["progress"][-1] == pytest.approx(1.0, abs=1e-9)
    pos, ori, _ = reproduction_errors(dmps, r, 1)
    assert pos.max() <= 0.5e-3 and math.degrees(ori.max()) <= 0.5


def test_reset_mid_demo_puts_the_demonstrated_state_and_tracks_on(dmps):
    it = DMPIntegrator(dmps)
    it.reset(2, 0.37)
    lin, lrate, q, om = dmps.demonstrated(2, 0.37)
    np.testing.assert_allclose(it.position[0], lin[0, :3], atol=1e-15)
    np.testing.assert_allclose(it.orientation[0], q[0, 0], atol=1e-15)
    it.step(1e-9, 1.0)
    np.testing.assert_allclose(it.velocity[0, :3], lrate[0, :3], atol=1e-6)
    np.testing.assert_allclose(it.velocity[0, 3:], om[0, 0], atol=1e-6)
    progress, error = [], []
    for _ in range(800):
        it.step(DT, 1.0)
        progress.append(it.progress)
        error.append(np.linalg.norm(it.position[0] - dmps.demonstrated(2, it.progress)[0][0, :3]))
    assert it.progress == pytest.approx(0.37 + 800 * DT / dmps.duration[2], abs=1e-9)
    assert max(error) <= 0.5e-3


# ---------------------------------------------------------------------------------------
# switching
# ---------------------------------------------------------------------------------------


def _accelerations(r, dt):
    v = r["velocity"][:, 0, :3]
    return np.linalg.norm(np.diff(v, axis=0), axis=1) / dt


def test_switch_keeps_position_and_velocity_continuous_and_acceleration_bounded(variants, variant_dmps):
    dmps = variant_dmps
    dt, n = 0.002, 2500
    plain = rollout(dmps, 0, dt, np.ones(n))
    at = 500 + int(np.argmax(_accelerations(plain, dt)[500:1800]))  # mid-move, accelerating hardest
    r = rollout(dmps, 0, dt, np.ones(n), switches={at: (1, None)})
    assert r["demo"][at] == 0 and r["demo"][at + 1] == 1
    assert r["progress"][at + 1] == pytest.approx(r["progress"][at] + dt / dmps.duration[1], rel=1e-9)
    v = r["velocity"][:, 0, :3]
    speed = np.linalg.norm(v, axis=1)
    assert speed[at] > 0.02  # really moving
    # position: the step over the switch tick is what the velocity gives, no jump
    steps = np.linalg.norm(np.diff(r["pose"][:, 0, :3], axis=0), axis=1)
    assert steps[at] <= dt * max(speed[at], speed[at + 1]) * 1.01
    # velocity: no jump either (b is a and the same motion, 25 % slower: what changes is the acceleration)
    acc = _accelerations(r, dt)
    # Acceleration bound: after the switch the commanded acceleration blends from the old
    # DMP's to the new DMP's. Each is its demonstration's acceleration at that progress plus
    # the transformation system's pull on the state's mismatch with that demonstration,
    # (alpha_z beta_z |dy| + alpha_z tau |dv|) / tau^2. Fitting error is a few percent.
    peak = max(np.abs(np.gradient(dmps.sample_rate[lo:hi, :3], dmps.sample_elapsed[lo:hi], axis=0)).max() * 3**0.5
               for lo, hi in zip(dmps.sample_offset[:-1], dmps.sample_offset[1:]))  # fmt: skip
    window = slice(at, at + int(round(0.2 / dt)))
    lin, lrate, _, _ = dmps.demonstrated(1, r["progress"][window])
    dy = np.linalg.norm(r["pose"][window, 0, :3] - lin[:, :3], axis=1).max()
    dv = np.linalg.norm(v[window] - lrate[:, :3], axis=1).max()
    tau = dmps.duration[1]
    bound = 1.1 * peak + (dmps.alpha_z * dmps.beta_z * dy + dmps.alpha_z * tau * dv) / tau**2
    assert acc[window].max() <= bound
    # and it changes smoothly: the largest acceleration change per tick is no larger across the
    # switch than in the motion before it, while an instant switch (no cross-fade) jumps
    jerk = np.abs(np.diff(acc))
    instant = rollout(dmps, 0, dt, np.ones(n), settings=DMPSettings(crossfade_time=0.0), switches={at: (1, None)})
    jerk_instant = np.abs(np.diff(_accelerations(instant, dt)))
    assert jerk[at - 5 : at + 60].max() <= 1.5 * jerk[at - 200 : at - 5].max()
    assert jerk_instant[at - 2 : at + 2].max() > 5 * jerk[at - 2 : at + 2].max()


def test_switch_during_a_crossfade_is_continuous(variant_dmps):
    dmps = variant_dmps
    dt, n = 0.002, 1400
    switches = {1000: (1, None), 1015: (2, None), 1030: (0, None)}  # every 30 ms, fades overlap
    r = rollout(dmps, 0, dt, np.ones(n), switches=switches)
    assert list(r["demo"][[1000, 1001, 1016, 1031]]) == [0, 1, 2, 0]
    v = r["velocity"][:, 0, :3]
    dv = np.linalg.norm(np.diff(v, axis=0), axis=1)
    quiet = dv[800:995].max()
    assert dv[995:1200].max() <= 3.0 * quiet + 1e-6
    steps = np.linalg.norm(np.diff(r["pose"][:, 0, :3], axis=0), axis=1)
    speed = np.linalg.norm(v, axis=1)
    assert np.all(steps[995:1200] <= dt * np.maximum(speed[995:1200], speed[996:1201]) * 1.01 + 1e-12)


def test_switch_rescales_velocity_by_the_durations(variant_dmps):
    it = DMPIntegrator(variant_dmps, DMPSettings(crossfade_time=0.05))
    for _ in range(300):
        it.step(DT, 1.0)
    v = it.velocity.copy()
    _, before = it.get_state()
    it.switch(1, it.progress)
    # same physical velocity (read-out uses the new duration) and same pose
    np.testing.assert_allclose(it.velocity, v, rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(it.get_state()[1][:3], before[:3])
    assert it.fading and it.demo == 1
    for _ in range(int(0.05 / DT) + 1):
        it.step(DT, 1.0)
    assert not it.fading


# ---------------------------------------------------------------------------------------
# backends
# ---------------------------------------------------------------------------------------


def _scenario(dmps, backend, seed=0):
    rng = np.random.default_rng(seed)
    nu, _ = smooth_nu_profile(3000, rng, halts=2, halt_ticks=80, ramp_ticks=30)
    nu[500:520] = 0.2  # fast, substepped
    switches = {700: (1, None), 712: (2, 0.4), 1500: (0, None), 2100: (2, None)}
    return rollout(dmps, 0, DT, nu, settings=DMPSettings(backend=backend), switches=switches)


@pytest.mark.skipif(not HAVE_NUMBA, reason="numba is not installed: only the NumPy backend exists")
def test_numba_kernel_agrees_with_the_numpy_reference(dmps):
    a = _scenario(dmps, "numpy")
    b = _scenario(dmps, "numba")
    for key in ("pose", "velocity", "scalars", "scalar_rates", "progress"):
        np.testing.assert_allclose(b[key], a[key], rtol=0, atol=1e-12, err_msg=key)
    assert np.array_equal(a["demo"], b["demo"])


@pytest.mark.skipif(not HAVE_NUMBA, reason="numba is not installed")
def test_numba_step_allocates_nothing(dmps):
    import tracemalloc

    it = DMPIntegrator(dmps, DMPSettings(backend="numba"))
    for _ in range(10):
        it.step(DT, 1.0)
    pose, velocity = np.empty((1, 7)), np.empty((1, 6))
    tracemalloc.start()
    snapshot = tracemalloc.take_snapshot()
    for _ in range(2000):
        it.step(DT, 1.0)
        it.read_pose(pose)
        it.read_velocity(velocity)
    grown = sum(s.size_diff for s in tracemalloc.take_snapshot().compare_to(snapshot, "filename") if s.size_diff > 0)
    tracemalloc.stop()
    assert grown < 2000  # bytes, over 2000 ticks: nothing per tick


# ---------------------------------------------------------------------------------------
# continuity property
# ---------------------------------------------------------------------------------------

_EVENT = st.one_of(
    st.tuples(st.just("step"), st.floats(0.0005, 0.02), st.one_of(st.just(math.inf), st.floats(0.05, 20.0))),
    st.tuples(st.just("switch"), st.integers(0, 2), st.one_of(st.none(), st.floats(0.0, 1.2))),
)


@given(events=st.lists(_EVENT, min_size=1, max_size=120), start=st.integers(0, 2), progress=st.floats(0.0, 1.0))
@hsettings(max_examples=60)
def test_state_is_continuous_under_any_nu_sequence_and_switches(variant_dmps, events, start, progress):
    dmps = variant_dmps
    # The bound: the DMP's velocity is its demonstration's plus the decaying response to any
    # mismatch of the state; for demonstrations of one task that stays well within twice the
    # fastest demonstrated speed (measured worst 1.25x over random switches and jumps).
    v_max = 2.0 * np.linalg.norm(dmps.sample_rate[:, :3], axis=1).max()
    w_max = 2.0 * np.linalg.norm(dmps.sample_rate[:, 4:7], axis=1).max()
    it = DMPIntegrator(dmps)
    it.reset(start, progress)
    pose = it.pose.copy()
    for event in events:
        if event[0] == "switch":
            _, demo, p = event
            it.switch(demo, it.progress if p is None else p)
            np.testing.assert_array_equal(it.pose, pose)  # a switch never moves the arm
            continue
        _, dt, nu = event
        s_before = it.clock
        it.step(dt, nu)
        new = it.pose
        assert np.all(np.isfinite(new)) and np.all(np.isfinite(it.velocity))
        rate = 0.0 if nu == math.inf else 1.0 / nu
        assert it.clock == pytest.approx(s_before + rate * dt, rel=1e-12, abs=1e-15)
        assert np.linalg.norm(new[0, :3] - pose[0, :3]) <= rate * dt * v_max + 1e-15
        assert quaternion_angle(new[0, 3:], pose[0, 3:]) <= rate * dt * w_max + 1e-7
        assert abs(np.linalg.norm(new[0, 3:]) - 1.0) < 1e-12
        assert np.dot(new[0, 3:], pose[0, 3:]) > 0.0  # sign-continuous
        if rate == 0.0:
            np.testing.assert_array_equal(new, pose)
        pose = new.copy()


# ---------------------------------------------------------------------------------------
# cross-check against movement-primitives
# ---------------------------------------------------------------------------------------


def test_same_path_as_movement_primitives(demos, dmps):
    pytest.importorskip("pytransform3d", reason="movement_primitives.dmp needs pytransform3d (test extra)")
    mp = pytest.importorskip("movement_primitives.dmp", reason="movement-primitives is not installed")
    d = demos[0]
    # copies: its imitate() rewrites the array it is given (quaternions renormalized in place)
    t, pose = d.t.copy(), d.arms["follower"].pose.copy()
    grasper = d.arms["follower"].scalars["grasper"].copy()
    n_basis = int(dmps.n_basis[0])
    # Same demonstration and settings: N basis functions, alpha_z = 25, beta_z = 6.25, alpha_x = ln 100.
    # Its basis functions are Gaussians in the phase with overlap 0.8, ours in progress; its
    # targets force a zero final velocity; its position step is RK4 and its quaternion step Euler
    # (int_dt = dt here). Weights are not comparable: trajectories are.
    cart = mp.CartesianDMP(execution_time=t[-1], dt=DT, n_weights_per_dim=n_basis, int_dt=DT)
    cart.imitate(t, pose)
    _, theirs = cart.open_loop()
    grip = mp.DMP(1, execution_time=t[-1], dt=DT, n_weights_per_dim=n_basis, int_dt=DT)
    grip.imitate(t, grasper[:, None])
    _, their_grip = grip.open_loop()
    n = len(theirs)
    ours = rollout(dmps, 0, DT, np.ones(n))

    def differences(shift):
        a = theirs[: n - shift]
        b = ours["pose"][shift:n, 0]
        return (
            np.linalg.norm(a[:, :3] - b[:, :3], axis=1).max(),
            math.degrees(quaternion_angle(a[:, 3:], b[:, 3:]).max()),
            np.abs(their_grip[: n - shift, 0] - ours["scalars"][shift:n, 0]).max(),
        )

    # Its step from t_{i-1} to t_i evaluates the phase at t_i .. t_i + dt: it runs one tick
    # ahead, so its row i is our row i + 1. Tolerance: half of the reproduction targets
    # (0.25 mm, 0.25 deg), 1 % of the grasper range: each reproduces the demo well within them.
    pos, ori, grip_err = differences(1)
    assert pos <= 0.25e-3 and ori <= 0.25 and grip_err <= 0.01 * np.ptp(grasper)
    pos0, ori0, _ = differences(0)
    assert pos0 > 5 * pos and ori0 > 2 * ori  # the shift is real


# ---------------------------------------------------------------------------------------
# model arrays
# ---------------------------------------------------------------------------------------


def _npz_bytes(arrays, tmp_path, name):
    path = tmp_path / name
    write_npz(path, arrays)
    return path.read_bytes()


def test_arrays_round_trip_and_are_byte_identical(demos, dmps, tmp_path):
    arrays = dmps.to_arrays()
    assert all(k.startswith("dmp.") for k in arrays)
    assert all(np.asarray(v).dtype.kind in "fiU" for v in arrays.values())
    again = fit_follower_dmps(demos).to_arrays()
    for key in arrays:
        assert arrays[key].dtype == again[key].dtype and np.array_equal(arrays[key], again[key]), key
    assert _npz_bytes(arrays, tmp_path, "a.npz") == _npz_bytes(again, tmp_path, "b.npz")
    back = FollowerDMPs.from_arrays({**arrays, "hdb.something": np.zeros(3)})
    nu = np.r_[np.ones(300), np.full(50, np.inf), np.full(300, 0.5)]
    a = rollout(dmps, 1, DT, nu)
    b = rollout(back, 1, DT, nu)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])


def _broken(arrays, key, value):
    out = dict(arrays)
    if value is None:
        del out[key]
    else:
        out[key] = value
    return out


@pytest.mark.parametrize(
    "key, make, message",
    [
        ("dmp.weights", lambda a: None, "missing"),
        ("dmp.weights", lambda a: np.where(np.arange(a.size).reshape(a.shape) == 5, np.nan, a), "not finite"),
        ("dmp.weights", lambda a: a[:, :-1], "columns"),
        ("dmp.weights", lambda a: a.astype(str), "numbers"),
        ("dmp.basis_offset", lambda a: a[::-1].copy(), "does not split"),
        ("dmp.basis_offset", lambda a: a.astype(float), "integers"),
        ("dmp.goal", lambda a: a[:-1], "shape"),
        ("dmp.duration", lambda a: -a, "positive"),
        ("dmp.sample_value", lambda a: a * 1.5, "not unit"),
        ("dmp.sample_elapsed", lambda a: a[::-1].copy(), "strictly"),
        ("dmp.format_version", lambda a: a + 1, "version"),
        ("dmp.arms", lambda a: np.array([1.0]), "names"),
        ("dmp.scalar_channels", lambda a: np.array(["nobody.grasper"]), "does not belong"),
        ("dmp.alpha_z", lambda a: np.array([[25.0]]), "dimensions"),
        ("dmp.beta_z", lambda a: -a, "positive"),
    ],
)
def test_inconsistent_arrays_raise_model_file_error(dmps, key, make, message):
    arrays = dmps.to_arrays()
    with pytest.raises(ModelFileError, match=message):
        FollowerDMPs.from_arrays(_broken(arrays, key, make(arrays[key])))


def test_model_arrays_survive_an_npz_file(dmps, tmp_path):
    from coarm.io import read_npz

    write_npz(tmp_path / "m.npz", dmps.to_arrays())
    back = FollowerDMPs.from_arrays(read_npz(tmp_path / "m.npz"))
    assert back.arms == dmps.arms and back.scalar_channels == dmps.scalar_channels
    np.testing.assert_array_equal(back.weights, dmps.weights)
    buf = io.BytesIO()
    np.savez(buf, **dmps.to_arrays())  # and plain numpy reads it without pickle
    buf.seek(0)
    with np.load(buf, allow_pickle=False) as z:
        assert set(z.files) == set(dmps.to_arrays())


# ---------------------------------------------------------------------------------------
# bad input
# ---------------------------------------------------------------------------------------


def test_read_outs_cannot_be_written_into(dmps):
    it = DMPIntegrator(dmps)
    for view in (it.pose, it.position, it.orientation, it.scalars, it.velocity, it.scalar_rates):
        with pytest.raises(ValueError):
            view[...] = 0.0


def test_bad_calls_raise_one_line_errors(dmps):
    it = DMPIntegrator(dmps)
    for nu in (0.0, -1.0, math.nan):
        with pytest.raises(InputError, match="speed factor nu"):
            it.step(DT, nu)
    for dt in (0.0, -DT, math.inf, math.nan):
        with pytest.raises(InputError, match="time step"):
            it.step(dt, 1.0)
    with pytest.raises(InputError, match="demo index"):
        it.switch(7, 0.0)
    with pytest.raises(InputError, match="demo index"):
        it.reset(True)
    with pytest.raises(InputError, match="progress"):
        it.reset(0, -0.1)
    with pytest.raises(InputError, match="progress"):
        it.switch(1, math.nan)


@pytest.mark.parametrize(
    "changes",
    [
        {"n_basis": 1},
        {"basis_per_second": 0.0},
        {"regularization": -1.0},
        {"alpha_z": 0.0},
        {"crossfade_time": -0.1},
        {"basis_overlap": 1.0},
        {"backend": "cuda"},
    ],
)
def test_bad_settings_are_refused(changes):
    with pytest.raises(SettingsError):
        DMPSettings().replace(**changes)


# ---------------------------------------------------------------------------------------
# real data
# ---------------------------------------------------------------------------------------


def _jigsaws_trial(path):
    """Tool right leads, tool left (pose and gripper angle) follows; 30 Hz."""
    k = np.loadtxt(path)
    t = np.arange(len(k)) / 30.0

    def arm(column):
        rotation = k[:, column + 3 : column + 12].reshape(-1, 3, 3)
        pose = np.concatenate([k[:, column : column + 3], quaternion_from_matrix(rotation)], axis=1)
        return ArmTrajectory(pose=pose, scalars={"grasper": k[:, column + 18]})

    return Demonstration(path.rsplit("/", 1)[-1].split(".")[0], t, {"leader": arm(57), "follower": arm(38)})


def test_reproduction_on_real_jigsaws_motion():
    folder = shared_data("jigsaws", "Knot_Tying", "kinematics", "AllGestures")
    files = sorted(glob.glob(str(folder / "Knot_Tying_B00*.txt.gz")))[:4]
    demos = DemonstrationSet([_jigsaws_trial(f) for f in files])
    dmps = fit_follower_dmps(demos)
    for j in range(len(demos)):
        dt = 1.0 / 30.0
        r = rollout(dmps, j, dt, np.ones(int(round(dmps.duration[j] / dt))))
        pos, ori, sca = reproduction_errors(dmps, r, j)
        # Real hand motion sampled at 30 Hz, one to two minutes per trial: with tau_j ~ 60 s the
        # DMP's spring is weak (natural frequency 12.5 / tau_j ~ 0.2 rad/s), so velocity
        # estimation noise (finite differences of 30 Hz kinematics) persists for seconds. We
        # ask for the smooth-demo position target and twice the others.
        assert rms(pos) <= 0.5e-3
        assert math.degrees(rms(ori)) <= 1.0
        assert rms(sca) <= 0.02 * np.ptp(demos[j].arms["follower"].scalars["grasper"])


# ---------------------------------------------------------------------------------------
# benchmark function (shape of the report only: targets live in `coarm bench`, not in tests)
# ---------------------------------------------------------------------------------------


def test_dmp_benchmark_reports_every_backend():
    from coarm.bench import bench_dmp_step

    result = bench_dmp_step(quick=True)
    backends = ["numba", "numpy"] if HAVE_NUMBA else ["numpy"]
    assert sorted(result["dmp_step_us_by_backend"]) == sorted(backends)
    for stats in [result["dmp_step_us"], *result["dmp_step_us_by_backend"].values()]:
        assert 0.0 < stats["median"] <= stats["p99"]
    speedup = result["dmp_speedup_vs_movement_primitives"]
    assert speedup is None or speedup > 0.0
    assert result["dmp_settings"]["n_basis"] == 161


@pytest.mark.parametrize("how", ["deepcopy", "pickle"])
def test_a_copied_integrator_is_independent_and_in_the_same_state(dmps, how):
    # the read-outs are views of the buffers the kernels fill: a copy must rebuild them on its own buffers
    import copy
    import pickle

    it = DMPIntegrator(dmps)
    for _ in range(300):
        it.step(DT, 1.0)
    twin = copy.deepcopy(it) if how == "deepcopy" else pickle.loads(pickle.dumps(it))
    for k in range(300):
        nu = 1.0 + 0.5 * math.sin(k / 30.0)
        it.step(DT, nu)
        twin.step(DT, nu)
        for name in ("pose", "position", "orientation", "velocity", "scalars", "scalar_rates"):
            assert np.array_equal(getattr(twin, name), getattr(it, name)), name
    for name in ("pose", "position", "orientation", "velocity", "scalars", "scalar_rates"):
        assert not getattr(twin, name).flags.writeable
    pose = it.pose.copy()
    twin.step(DT, 1.0)
    assert np.array_equal(it.pose, pose) and not np.array_equal(twin.pose, pose)


@hsettings(max_examples=60, deadline=None)
@given(j=st.integers(0, 2), progress=st.floats(-0.2, 1.2))
def test_the_demonstrated_state_at_one_progress_is_the_vectorized_one(dmps, j, progress):
    # the float path a switch takes on its tick, against the vectorized reference
    lin, lrate, q, om = dmps.demonstrated(j, progress)
    lin1, lrate1, q1, om1 = dmps.demonstrated_one(j, progress)
    np.testing.assert_allclose(lin1, lin[0], rtol=0, atol=1e-15)
    np.testing.assert_allclose(lrate1, lrate[0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(q1, q[0], rtol=0, atol=1e-15)
    np.testing.assert_allclose(om1, om[0].reshape(-1), rtol=0, atol=1e-12)
