"""The Python API validates its arguments at the boundary: one clear error naming the argument.

Wrong types give a TypeError naming the argument and the type expected; bad
values a coarm error (InputError, SettingsError) saying what is wrong; never an
AttributeError, IndexError or bare ValueError from deep inside.
"""

import json

import numpy as np
import pytest

import coarm
from coarm import ArmTrajectory, Demonstration, DemonstrationSet, InputError, SettingsError, Task, scenarios
from coarm.database import DatabaseSettings
from coarm.evaluation import score_run
from coarm.follower import FollowerSettings
from coarm.geometry import POSE_CHANNELS
from coarm.io import read_demonstrations, write_demonstrations
from coarm.recognition import RecognitionSettings


@pytest.fixture(scope="module")
def demos():
    return scenarios.peg_transfer()


@pytest.fixture(scope="module")
def model(demos):
    return coarm.fit(demos)


def subsampled(demos, k):
    """Each demonstration of ``demos`` at ``k`` samples spread over its duration."""
    out = []
    for d in demos:
        idx = np.linspace(0, d.n_samples - 1, k).round().astype(int)
        arms = {
            a: ArmTrajectory(d.arms[a].pose[idx], {c: v[idx] for c, v in d.arms[a].scalars.items()}) for a in d.arms
        }
        out.append(Demonstration(d.label, d.t[idx], arms))
    return out


# -- 1. scalar channel names ------------------------------------------------------------------


@pytest.mark.parametrize("name", [*POSE_CHANNELS, "", " ", "g.x", "a,b", "two words", "1st", 3, None])
def test_bad_scalar_channel_name_refused(demos, name):
    pose = demos[0].arms["follower"].pose
    with pytest.raises(InputError, match="scalar channel name"):
        ArmTrajectory(pose, {name: np.zeros(len(pose))})


def test_good_scalar_channel_names_round_trip(demos, tmp_path):
    d = demos[0]
    n = d.n_samples
    arms = {
        "leader": d.arms["leader"],
        "follower": ArmTrajectory(d.arms["follower"].pose, {"grasper": np.zeros(n), "wrist-roll_2": np.ones(n)}),
    }
    ds = DemonstrationSet([Demonstration("a", d.t, arms)])
    path = tmp_path / "demos.csv"
    write_demonstrations(path, ds)
    back = read_demonstrations(path)
    assert back.scalar_channels("follower") == ["grasper", "wrist-roll_2"]


def test_scalar_name_changed_after_construction_refused(demos):
    d = demos[0]
    follower = ArmTrajectory(d.arms["follower"].pose, {"grasper": d.arms["follower"].scalars["grasper"]})
    follower.scalars["x"] = np.zeros(d.n_samples)  # a pose channel's name, slipped in later
    with pytest.raises(InputError, match="arm 'follower': scalar channel name 'x'"):
        DemonstrationSet([Demonstration("a", d.t, {"leader": d.arms["leader"], "follower": follower})])


def test_csv_scalar_channel_name_located(tmp_path):
    header = ["demo", "t", *(f"{a}.{c}" for a in ("leader", "follower") for c in POSE_CHANNELS), "follower.g x"]
    row = ["a", "0", "0", "0", "0", "1", "0", "0", "0", "0", "0", "0", "1", "0", "0", "0", "0.5"]
    path = tmp_path / "demos.csv"
    path.write_text(",".join(header) + "\n" + ",".join(row) + "\n")
    with pytest.raises(InputError, match="scalar channel name 'g x'") as e:
        read_demonstrations(path)
    assert e.value.line == 1 and e.value.column == "follower.g x"


# -- 2. wrong argument types ----------------------------------------------------------------


def test_fit_needs_a_demonstration_set(demos):
    with pytest.raises(TypeError, match="demos must be a coarm.DemonstrationSet, got list"):
        coarm.fit([demos[0], demos[1]])


@pytest.mark.parametrize("settings", [FollowerSettings(), DatabaseSettings(), {}, "defaults"])
def test_fit_needs_settings(demos, settings):
    with pytest.raises(TypeError, match="settings must be a coarm.Settings"):
        coarm.fit(demos, settings)


def test_follower_takes_a_whole_settings(model):
    s = model.settings.replace(feedforward=False, unknown_distance=0.03)
    f = model.follower(settings=s)
    assert f.settings == s.follower and f.recognizer.settings == s.recognition
    assert model.follower(settings=coarm.Settings()).settings == FollowerSettings()


def test_follower_refuses_other_fit_settings(model):
    with pytest.raises(SettingsError, match="database settings differ"):
        model.follower(settings=model.settings.replace(spread_threshold=0.01))
    with pytest.raises(SettingsError, match="'spread_threshold' is a database setting"):
        model.follower(spread_threshold=0.01)


def test_follower_says_its_step_comes_from_the_time_stamps(model):
    # DESIGN §6 sketches model.follower(dt=0.002): the answer says where the step comes from instead
    with pytest.raises(SettingsError, match="no dt setting.*time stamps"):
        model.follower(dt=0.002)
    with pytest.raises(SettingsError, match="unknown setting 'dtt'"):
        model.follower(dtt=0.002)


def test_follower_changes_apply_on_top_of_given_settings(model):
    f = model.follower(settings=FollowerSettings(), feedforward=False)
    assert f.settings.feedforward is False
    f = model.follower(recognition=RecognitionSettings(), unknown_distance=0.03)
    assert f.recognizer.settings.unknown_distance == 0.03


@pytest.mark.parametrize(
    "kw", [{"settings": {}}, {"settings": RecognitionSettings()}, {"recognition": coarm.Settings()}]
)
def test_follower_settings_types(model, kw):
    with pytest.raises(TypeError, match=f"{next(iter(kw))} must be a"):
        model.follower(**kw)


def test_demonstration_set_types(demos):
    d = demos[0]
    with pytest.raises(TypeError, match=r"demonstrations\[0\] must be a coarm.Demonstration, got int"):
        DemonstrationSet([1, 2])
    with pytest.raises(TypeError, match="got one"):
        DemonstrationSet(d)
    with pytest.raises(TypeError, match="demonstrations must be a sequence"):
        DemonstrationSet(5)
    with pytest.raises(TypeError, match="task must be a coarm.Task, got str"):
        DemonstrationSet([d], task="leader")
    with pytest.raises(TypeError, match="arm 'leader' must be a coarm.ArmTrajectory, got ndarray"):
        DemonstrationSet([Demonstration("a", d.t, {"leader": d.arms["leader"].pose, "follower": d.arms["follower"]})])
    with pytest.raises(TypeError, match="scalars must be a dict"):
        ArmTrajectory(d.arms["follower"].pose, [1, 2])


def test_values_that_are_not_numbers_named(demos):
    d = demos[0]
    follower = ArmTrajectory(d.arms["follower"].pose, {"grasper": "x"})
    with pytest.raises(InputError, match="channel follower.grasper must be numbers") as e:
        DemonstrationSet([Demonstration("a", d.t, {"leader": d.arms["leader"], "follower": follower})])
    assert e.value.column == "follower.grasper"
    with pytest.raises(InputError, match="time stamps must be numbers"):
        DemonstrationSet([Demonstration("a", ["a"] * d.n_samples, dict(d.arms))])


# -- 3. NumPy scalars as setting values -----------------------------------------------------------


def test_numpy_scalars_accepted_as_settings(model):
    f = model.follower(missing_timeout=np.float32(0.1), blend_demos=np.int64(3))
    assert type(f.settings.missing_timeout) is float and f.settings.missing_timeout == pytest.approx(0.1)
    assert type(f.settings.blend_demos) is int and f.settings.blend_demos == 3
    json.loads(f.settings.to_json())
    s = FollowerSettings(feedforward=np.True_, blend_demos=np.float64(3.0))
    assert s.feedforward is True and type(s.blend_demos) is int
    assert json.loads(s.to_json())["feedforward"] is True


@pytest.mark.parametrize(
    "value", [True, np.True_, "3", None, np.inf, pytest.param(10**400, id="huge"), pytest.param(2**63, id="int64"), 2.5]
)
def test_bad_int_setting_refused(value):
    with pytest.raises(SettingsError, match="setting blend_demos"):
        FollowerSettings(blend_demos=value)


def test_a_count_past_the_kernels_integers_is_refused_not_a_numba_error(model):
    # max_kept reached the compiled search as a 64-bit integer: 2**63 was a numba TypingError, not a SettingsError
    with pytest.raises(SettingsError, match="setting max_kept must be <= 2147483647"):
        model.follower(max_kept=2**63)
    assert model.follower(max_kept=2**31 - 1).recognizer.settings.max_kept == 2**31 - 1


def test_bool_setting_refuses_numbers():
    with pytest.raises(SettingsError, match="true or false"):
        FollowerSettings(feedforward=1)


# -- 4. sample counts -----------------------------------------------------------------------------


@pytest.mark.parametrize("min_samples", [0, -1, 1.5, True, "3"])
def test_min_samples_validated(demos, min_samples):
    with pytest.raises(SettingsError, match="min_samples must be a whole number >= 1"):
        DemonstrationSet(list(demos), min_samples=min_samples)


@pytest.mark.parametrize("k", [1, 2])
def test_fit_refuses_too_short_demonstrations(demos, k):
    short = DemonstrationSet(subsampled(demos, k), min_samples=1)
    with pytest.raises(InputError, match=f"demo {demos.labels[0]!r} has {k} sample.*at least 3"):
        coarm.fit(short)


def test_fit_needs_the_recognition_window(demos):
    from coarm.model import FIT_MIN_SAMPLES, fit_min_samples

    assert fit_min_samples() == max(FIT_MIN_SAMPLES, RecognitionSettings().window) == 3
    short = DemonstrationSet(subsampled(demos, 4), min_samples=1)
    coarm.fit(short)  # 4 samples: enough for the default window of 3
    with pytest.raises(InputError, match="has 4 samples; fitting needs at least 5"):
        coarm.fit(short, coarm.Settings().replace(window=5))


def test_fit_at_the_minimum_follows(demos):
    from coarm.model import fit_min_samples

    short = DemonstrationSet(subsampled(demos, fit_min_samples()), min_samples=1)
    m = coarm.fit(short)
    d = short[0]
    t = np.arange(0.0, 1.2 * d.duration, 0.01)
    idx = np.minimum(np.searchsorted(d.t, t + d.t[0]), d.n_samples - 1)
    run = m.follower().run(t, d.arms["leader"].pose[idx])
    assert (run.status != 0).any()  # it leaves "starting"


# -- 5. scenarios and evaluation ------------------------------------------------------------------


@pytest.mark.parametrize("seed", [-1, 1.5, True])
def test_standard_executions_seed(demos, seed):
    with pytest.raises(SettingsError, match="seed must be a whole number >= 0"):
        scenarios.standard_executions(demos, seed=seed)
    with pytest.raises(SettingsError, match="seed must be a whole number >= 0"):
        scenarios.peg_transfer(seed=seed)


def test_standard_executions_rate(demos):
    with pytest.raises(SettingsError, match="control rate"):
        scenarios.standard_executions(demos, rate=-5)


def test_score_run_of_another_execution(demos, model):
    ex = scenarios.standard_executions(demos)
    run = model.follower().run(ex["steady"].t, ex["steady"].states)
    with pytest.raises(InputError, match=r"the run has \d+ ticks, execution 'fast' has \d+"):
        score_run(demos, ex["fast"], run)
    assert score_run(demos, ex["steady"], run)["ticks"] == ex["steady"].n_ticks
    other = scenarios.peg_transfer(seed=1)
    relabelled = DemonstrationSet(
        [Demonstration(f"other-{d.label}", d.t, dict(d.arms)) for d in other], Task(), min_samples=1
    )
    with pytest.raises(InputError, match="score it against the set it was simulated from"):
        score_run(relabelled, ex["steady"], run)


def test_step_refuses_complex_and_text_leader_states(demos):
    # a complex pose lost its imaginary part with only a ComplexWarning
    model = coarm.fit(demos)
    f = model.follower()
    pose = demos[0].arms["leader"].pose[0]
    for bad in (pose.astype(complex) + 1j, pose.astype(str), pose > 0):
        with pytest.raises(InputError, match="must be real numbers"):
            f.step(0.0, bad)
        with pytest.raises(InputError, match="must be real numbers"):
            f.step_into(0.0, bad)
    f.step(0.0, pose.astype(np.float32))  # any real dtype is fine
    f.step(0.002, list(pose))


def test_run_refuses_complex_text_and_boolean_streams(demos):
    # run() cast whole streams with dtype=float: an imaginary part dropped with a warning, "0.5" and
    # True read as numbers, where step() and step_into() refuse them
    f = coarm.fit(demos).follower()
    t = demos[0].t[:20] - demos[0].t[0]
    states = demos[0].arms["leader"].pose[:20]
    for bad_t, bad_states in ((t + 0j, states), (t, states + 1j), (t.astype(str), states), (t, states.astype(str)),
                              (t > 0, states), (t, states > 0), (t, np.ma.masked_array(states + 1j))):  # fmt: skip
        with pytest.raises(InputError, match="must be real numbers"):
            f.run(bad_t, bad_states)
    ok = f.run(t.astype(np.float32), states.astype(np.float32))  # any real dtype is fine
    assert ok.poses.shape[0] == 20
    f.run(list(t), states.tolist())


def test_a_leader_arm_name_given_as_a_string_is_one_arm(tmp_path):
    from coarm.io import read_leader_stream, write_leader_stream_csv

    path = tmp_path / "s.csv"
    write_leader_stream_csv(path, np.arange(5) * 0.01, np.tile([0, 0, 0, 1.0, 0, 0, 0], (5, 1)))
    assert read_leader_stream(path, leaders="leader").leaders == ("leader",)
    with pytest.raises(InputError, match="arm 'l'|no columns for arm"):
        read_leader_stream(path, leaders="leader,other")


def test_dir_shows_the_lazy_entry_points():
    assert {"fit", "load", "Model", "Settings", "Follower"} <= set(dir(coarm))


def test_a_task_without_leaders_or_followers_says_which():
    for leaders, followers, role in (((), ("b",), "leaders"), (("a",), [], "followers")):
        with pytest.raises(InputError, match=f"at least one of its {role}"):
            Task(leaders, followers)
    assert Task(iter(["a"]), (f for f in ["b"])) == Task("a", "b")
