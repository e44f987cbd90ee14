import os
import shutil
import sys

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from coarm import ArmTrajectory, CoarmError, Demonstration, DemonstrationSet, InputError, Task
from coarm.geometry import slerp
from coarm.io import (
    detect_format,
    follower_output_columns,
    read_demonstrations,
    read_leader_stream,
    write_leader_stream_csv,
)
from coarm.io import rosbag2 as rb
from coarm.io.rosbag2 import (
    BagLeaderStream,
    TopicMap,
    parse_topics,
    read_rosbag2,
    read_rosbag2_leader_stream,
    resample,
    topic_map,
    write_demonstrations_rosbag2,
    write_follower_output_bag,
    write_rosbag2,
)

pytest.importorskip("rosbags")
from rosbags.rosbag2 import StoragePlugin, Writer  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

TS = get_typestore(Stores.ROS2_HUMBLE)
T = TS.types
STORAGES = ["sqlite3", "mcap"]
ORIGIN = 1_700_000_000_000_000_000  # a stamp in 2023, in ns


# -- helpers: bags written with rosbags itself, message by message --------------------------


def _header(ns):
    return T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=int(ns // 10**9), nanosec=int(ns % 10**9)), frame_id="base"
    )


def _pose_msg(ns, pose):
    x, y, z, qw, qx, qy, qz = map(float, pose)
    return T["geometry_msgs/msg/PoseStamped"](
        header=_header(ns),
        pose=T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=x, y=y, z=z),
            orientation=T["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
        ),
    )


def _transform_msg(ns, pose):
    x, y, z, qw, qx, qy, qz = map(float, pose)
    return T["geometry_msgs/msg/TransformStamped"](
        header=_header(ns),
        child_frame_id="tool",
        transform=T["geometry_msgs/msg/Transform"](
            translation=T["geometry_msgs/msg/Vector3"](x=x, y=y, z=z),
            rotation=T["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
        ),
    )


def _joint_msg(ns, names, positions):
    return T["sensor_msgs/msg/JointState"](
        header=_header(ns),
        name=list(names),
        position=np.asarray(positions, dtype=np.float64),
        velocity=np.zeros(0),
        effort=np.zeros(0),
    )


def _float_msg(v):
    return T["std_msgs/msg/Float64"](data=float(v))


def _raw_bag(path, topics, storage="sqlite3"):
    """topics: {topic: (msgtype, [(receive_ns, msg), ...])}; messages stored in receive order."""
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=8, storage_plugin=plugin) as w:
        conns = {topic: w.add_connection(topic, msgtype, typestore=TS) for topic, (msgtype, _) in topics.items()}
        events = sorted((ns, topic, k) for topic, (_, msgs) in topics.items() for k, (ns, _) in enumerate(msgs))
        for ns, topic, k in events:
            msgtype, msgs = topics[topic]
            w.write(conns[topic], ns, TS.serialize_cdr(msgs[k][1], msgtype))
    return path


def _motion(t):
    """A smooth pose per time: position linear in t, rotation at constant angular velocity."""
    t = np.asarray(t, dtype=float)
    pos = np.stack([0.1 + 0.02 * t, -0.05 * t, 0.3 + 0.01 * t], axis=1)
    rot = Rotation.from_rotvec(np.outer(t, [0.3, -0.2, 0.5])).as_quat()
    return np.concatenate([pos, rot[:, [3, 0, 1, 2]]], axis=1)


def _quaternion_gap(a, b):
    """Largest component difference between two quaternion arrays, up to sign (arccos is too coarse near 0)."""
    a, b = np.atleast_2d(a), np.atleast_2d(b)
    return np.minimum(np.abs(a - b).max(axis=1), np.abs(a + b).max(axis=1)).max()


def _random_poses(n, seed):
    rng = np.random.default_rng(seed)
    q = Rotation.from_rotvec(np.cumsum(rng.normal(0, 0.05, (n, 3)), axis=0)).as_quat()[:, [3, 0, 1, 2]]
    return np.concatenate([rng.normal(0, 0.1, (n, 3)), q], axis=1)


# -- round trips ----------------------------------------------------------------------------


@pytest.mark.parametrize("storage", STORAGES)
@pytest.mark.parametrize("scalar_type", ["Float64", "JointState"])
def test_write_read_round_trip_is_exact(tmp_path, storage, scalar_type):
    n = 300
    t = np.arange(n) * 0.002
    leader, follower = _random_poses(n, 0), _random_poses(n, 1)
    grasper = np.sin(np.arange(n) * 0.1)
    bag = tmp_path / "demo_1"
    write_rosbag2(
        bag,
        t,
        {"leader": leader, "follower": follower},
        {"follower.grasper": grasper},
        storage=storage,
        scalar_type=scalar_type,
        time_origin_ns=ORIGIN,
    )
    assert sorted(os.listdir(bag)) == sorted(["metadata.yaml", f"demo_1.{'mcap' if storage == 'mcap' else 'db3'}"])
    assert detect_format(bag) == "rosbag2"
    demos = read_demonstrations(bag)
    assert demos.labels == ["demo_1"]
    d = demos[0]
    assert np.array_equal(np.rint(d.t * 1e9).astype(np.int64), np.rint(t * 1e9).astype(np.int64))
    assert np.array_equal(d.arms["leader"].pose, leader)
    assert np.array_equal(d.arms["follower"].pose, follower)
    assert np.array_equal(d.arms["follower"].scalars["grasper"], grasper)
    assert d.arms["leader"].scalars == {}


@pytest.mark.parametrize("storage", STORAGES)
def test_leader_stream_and_follower_output_keep_original_stamps(tmp_path, storage):
    rng = np.random.default_rng(2)
    ns = ORIGIN + np.cumsum(rng.integers(1_900_000, 2_100_000, 200))  # ~500 Hz with jitter, in ns
    poses = _random_poses(200, 3)
    bag = _raw_bag(
        tmp_path / "run",
        {"/psm2/pose": ("geometry_msgs/msg/PoseStamped", [(int(s), _pose_msg(int(s), p)) for s, p in zip(ns, poses)])},
        storage,
    )
    stream = read_leader_stream(bag, leaders=("leader",), topics="leader=/psm2/pose")
    assert isinstance(stream, BagLeaderStream)
    assert stream.time_origin_ns == int(ns[0])
    assert np.array_equal(np.rint(stream.t * 1e9).astype(np.int64), ns - ns[0])
    assert np.array_equal(stream.states, poses)

    columns = follower_output_columns(["follower"], {"follower": ["grasper"]})
    k = len(stream.t)
    numbers = np.column_stack(
        [stream.t, _random_poses(k, 4), np.linspace(0, 1, k), np.linspace(0, 1, k), np.linspace(0, 0.9, k), np.ones(k)]
    )
    labels = ["d1"] * (k // 2) + ["d2"] * (k - k // 2)
    out = tmp_path / "commands"
    write_follower_output_bag(
        out,
        columns,
        numbers,
        labels,
        topics="follower=/psm1/pose",
        storage=storage,
        time_origin_ns=stream.time_origin_ns,
    )
    back = read_rosbag2_leader_stream(out, leaders=("follower",), topics="follower=/psm1/pose")
    assert back.time_origin_ns == int(ns[0])
    assert np.array_equal(np.rint(back.t * 1e9).astype(np.int64), ns - ns[0])
    assert np.array_equal(back.states, numbers[:, 1:8])
    # the scalar channel and the diagnostics are there too, stamped with the tick times
    raw = _read_raw(out)
    assert [m.data for _, m in raw["/coarm/demo"]] == labels
    assert np.array_equal([m.data for _, m in raw["/coarm/nu"]], np.ones(k))
    assert np.array_equal([m.data for _, m in raw["/follower/grasper"]], numbers[:, 8])
    assert np.array_equal([s for s, _ in raw["/coarm/phase"]], ns)


def _read_raw(bag):
    from rosbags.rosbag2 import Reader

    out = {}
    with Reader(bag) as r:
        for conn, ns, data in r.messages():
            out.setdefault(conn.topic, []).append((ns, TS.deserialize_cdr(data, conn.msgtype)))
    return out


def test_demonstration_set_as_folder_of_bags_round_trips(tmp_path):
    rng = np.random.default_rng(5)
    demos = []
    for j in range(3):
        n = 40 + 10 * j
        t = np.cumsum(rng.uniform(0.005, 0.02, n))
        arms = {
            "tool_a": ArmTrajectory(_random_poses(n, 10 + j)),
            "tool_b": ArmTrajectory(_random_poses(n, 20 + j)),
            "camera": ArmTrajectory(_random_poses(n, 30 + j), {"zoom": rng.uniform(0, 1, n)}),
        }
        demos.append(Demonstration(f"demo-{j}", t, arms))
    task = Task(("tool_a", "tool_b"), ("camera",))
    original = DemonstrationSet(demos, task)
    folder = tmp_path / "bags"
    write_demonstrations_rosbag2(folder, original, storage="mcap")
    assert detect_format(folder) == "rosbag2"
    back = read_demonstrations(folder, task=task)
    assert back.labels == original.labels
    for a, b in zip(original, back):
        assert np.allclose(b.t, a.t - a.t[0], atol=1e-9, rtol=0)
        for arm in task.arms:
            assert np.array_equal(a.arms[arm].pose, b.arms[arm].pose)
        assert np.array_equal(a.arms["camera"].scalars["zoom"], b.arms["camera"].scalars["zoom"])


def test_single_storage_file_is_a_bag(tmp_path):
    n = 30
    write_rosbag2(
        tmp_path / "b",
        np.arange(n) * 0.01,
        {"leader": _random_poses(n, 6), "follower": _random_poses(n, 7)},
        storage="mcap",
    )
    single = tmp_path / "b" / "b.mcap"
    assert detect_format(single) == "rosbag2"
    assert read_demonstrations(single).labels == ["b"]


# -- ROS 1 bags: read as rosbag2 bags are ------------------------------------------------------

TS1 = get_typestore(Stores.ROS1_NOETIC)


def _to_ros1(msg):
    """A ROS 2 message object as its ROS 1 Noetic twin (a header gains ``seq`` 0)."""
    cls = TS1.types[msg.__msgtype__]
    fields = {}
    for name in cls.__dataclass_fields__:
        if name == "__msgtype__":
            continue
        value = getattr(msg, name) if hasattr(msg, name) else 0  # only a ROS 1 header's seq is missing
        fields[name] = _to_ros1(value) if hasattr(value, "__msgtype__") else value
    return cls(**fields)


def _ros1_twin(bag2, path):
    """Every message of a rosbag2 bag, in the same order and at the same receive times, in a ROS 1 bag."""
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import Reader

    with Reader(bag2) as r, Writer1(path) as w:
        conns = {c.topic: w.add_connection(c.topic, c.msgtype, typestore=TS1) for c in r.connections}
        for conn, ns, data in r.messages():
            msg = _to_ros1(TS.deserialize_cdr(data, conn.msgtype))
            w.write(conns[conn.topic], ns, TS1.serialize_ros1(msg, conn.msgtype))
    return path


def test_a_ros1_bag_reads_as_its_rosbag2_twin(tmp_path):
    rng = np.random.default_rng(8)
    demos = []
    for j in range(2):
        n = 30 + 7 * j
        t = np.cumsum(rng.uniform(0.005, 0.02, n))
        arms = {
            "leader": ArmTrajectory(_random_poses(n, 40 + j)),
            "follower": ArmTrajectory(_random_poses(n, 50 + j), {"grasper": rng.uniform(0, 1, n)}),
        }
        demos.append(Demonstration(f"trial-{j}", t, arms))
    original = DemonstrationSet(demos, Task())
    write_demonstrations_rosbag2(tmp_path / "ros2", original)
    (tmp_path / "ros1").mkdir()
    for label in original.labels:
        _ros1_twin(tmp_path / "ros2" / label, tmp_path / "ros1" / f"{label}.bag")
    single = tmp_path / "ros1" / "trial-0.bag"
    assert detect_format(tmp_path / "ros1") == detect_format(single) == "rosbag2"
    ros2, ros1 = read_demonstrations(tmp_path / "ros2"), read_demonstrations(tmp_path / "ros1")
    assert ros1.labels == ros2.labels == original.labels
    for a, b in zip(ros2, ros1):
        assert np.array_equal(a.t, b.t)
        for arm in ("leader", "follower"):
            assert np.array_equal(a.arms[arm].pose, b.arms[arm].pose)
        assert np.array_equal(a.arms["follower"].scalars["grasper"], b.arms["follower"].scalars["grasper"])
    assert read_demonstrations(single).labels == ["trial-0"]
    # a folder may hold both kinds
    (tmp_path / "mixed").mkdir()
    shutil.copytree(tmp_path / "ros2" / "trial-0", tmp_path / "mixed" / "trial-0")
    shutil.copy(tmp_path / "ros1" / "trial-1.bag", tmp_path / "mixed")
    mixed = read_demonstrations(tmp_path / "mixed")
    assert mixed.labels == original.labels
    assert all(np.array_equal(x.arms["leader"].pose, y.arms["leader"].pose) for x, y in zip(mixed, ros2))
    # the receive time too (a publisher that leaves header.stamp unset)
    a, b = read_rosbag2(tmp_path / "ros2", stamps="receive"), read_rosbag2(tmp_path / "ros1", stamps="receive")
    assert all(np.array_equal(x.t, y.t) for x, y in zip(a, b))


def test_follow_reads_a_ros1_leader_bag_as_its_rosbag2_twin(tmp_path, capsys):
    from coarm import cli
    from coarm.model import fit
    from test_bad_input import synthetic_set

    model = tmp_path / "m.npz"
    fit(synthetic_set((40, 44))).save(model)
    ns = ORIGIN + np.arange(60) * 8_000_000  # 125 Hz
    msgs = [(int(s), _pose_msg(int(s), p)) for s, p in zip(ns, _random_poses(60, 9))]
    bag2 = _raw_bag(tmp_path / "in", {"/leader/pose": ("geometry_msgs/msg/PoseStamped", msgs)})
    bag1 = _ros1_twin(bag2, tmp_path / "in.bag")
    outputs = []
    for src in (bag2, bag1):
        out = tmp_path / f"{src.name}.csv"
        capsys.readouterr()
        assert cli.main(["follow", str(model), str(src), "-o", str(out)]) == 0, capsys.readouterr().err
        outputs.append(out.read_bytes())
    assert outputs[0] == outputs[1] and len(outputs[0].splitlines()) == 61
    # coarm writes rosbag2: an output named .bag is refused before the run, leaving nothing behind
    capsys.readouterr()
    assert cli.main(["follow", str(model), str(bag1), "-o", str(tmp_path / "out.bag")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "ROS 1 .bag files are read, not written" in err[0], err
    assert not (tmp_path / "out.bag").exists()


def test_a_file_named_bag_that_is_not_one_is_one_clear_error(tmp_path, capsys):
    from coarm import cli

    broken = tmp_path / "broken.bag"
    broken.write_bytes(b"#ROSBAG V2.0\nnot really a bag")
    with pytest.raises(InputError, match="cannot open as a ROS 1 bag") as caught:
        read_demonstrations(broken)
    assert str(broken) in str(caught.value)
    capsys.readouterr()
    assert cli.main(["fit", str(broken), "-o", str(tmp_path / "m.npz")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot open as a ROS 1 bag" in err[0], err
    assert not (tmp_path / "m.npz").exists()


# -- resampling -----------------------------------------------------------------------------


@pytest.mark.parametrize("storage", STORAGES)
def test_topics_at_different_rates_are_resampled_onto_the_first_leader(tmp_path, storage):
    rng = np.random.default_rng(8)
    lead_ns = ORIGIN + np.arange(0, 2_000_000_000, 2_000_000)  # 500 Hz for 2 s
    # the follower starts later, ends earlier, at ~333 Hz with jitter, and arrives out of order
    foll_ns = ORIGIN + 100_000_000 + np.cumsum(rng.integers(2_500_000, 3_500_000, 500))
    foll_ns = foll_ns[foll_ns < ORIGIN + 1_800_000_000]
    jaw_ns = ORIGIN + 50_000_000 + np.arange(0, 1_900_000_000, 10_000_000)  # 100 Hz
    sec = lambda ns: (np.asarray(ns) - ORIGIN) / 1e9  # noqa: E731
    follower_msgs = [(int(s) + 5_000_000, _transform_msg(int(s), p)) for s, p in zip(foll_ns, _motion(sec(foll_ns)))]
    # message 10 arrives after message 11: a bag stores arrival order, coarm sorts by header stamp
    follower_msgs[10] = (follower_msgs[11][0] + 1, follower_msgs[10][1])
    bag = _raw_bag(
        tmp_path / "rates",
        {
            "/psm2/pose": (
                "geometry_msgs/msg/PoseStamped",
                [(int(s), _pose_msg(int(s), p)) for s, p in zip(lead_ns, _motion(sec(lead_ns)))],
            ),
            "/psm1/pose": ("geometry_msgs/msg/TransformStamped", follower_msgs),
            "/psm1/jaw": (
                "sensor_msgs/msg/JointState",
                [(int(s), _joint_msg(int(s), ["wrist", "jaw"], [9.0, 0.5 + sec(s)])) for s in jaw_ns],
            ),
        },
        storage,
    )
    demos = read_rosbag2(bag, topics="leader=/psm2/pose,follower=/psm1/pose,follower.grasper=/psm1/jaw:jaw")
    d = demos[0]
    kept = lead_ns[(lead_ns >= foll_ns[0]) & (lead_ns <= foll_ns[-1])]
    assert np.array_equal(np.rint(d.t * 1e9).astype(np.int64), kept - kept[0])
    truth = _motion(sec(kept))
    assert np.array_equal(d.arms["leader"].pose, truth)  # the base topic is copied, not interpolated
    follower = d.arms["follower"]
    # positions are linear in time: linear interpolation is exact up to rounding
    assert np.abs(follower.position - truth[:, :3]).max() < 1e-12
    # a constant angular velocity: slerp between two samples is the rotation in between
    assert _quaternion_gap(follower.orientation, truth[:, 3:]) < 1e-12
    assert np.abs(follower.scalars["grasper"] - (0.5 + sec(kept))).max() < 1e-12


def test_resample_copies_exact_hits_and_interpolates_between():
    t_src = np.array([0, 10, 20, 40], dtype=np.int64)
    values = np.array([[0.0], [1.0], [3.0], [7.0]])
    out = resample(t_src, values, np.array([0, 5, 10, 30, 40], dtype=np.int64))
    assert np.array_equal(out[:, 0], [0.0, 0.5, 1.0, 5.0, 7.0])
    q = Rotation.from_rotvec([[0, 0, 0], [0, 0, 1.0]]).as_quat()[:, [3, 0, 1, 2]]
    mid = resample(np.array([0.0, 1.0]), q, np.array([0.25, 1.0]), rotation=True)
    assert np.allclose(mid[0], Rotation.from_rotvec([0, 0, 0.25]).as_quat()[[3, 0, 1, 2]], atol=1e-12)
    assert np.array_equal(mid[1], q[1])


@given(
    st.lists(st.integers(1, 10**7), min_size=2, max_size=20),
    st.lists(st.floats(0.0, 1.0), min_size=1, max_size=20),
    st.integers(0, 2**32 - 1),
)
def test_resample_matches_a_sample_by_sample_reference(steps, where, seed):
    rng = np.random.default_rng(seed)
    t_src = ORIGIN + np.concatenate([[0], np.cumsum(steps)]).astype(np.int64)
    t_dst = t_src[0] + np.rint(np.asarray(where) * (t_src[-1] - t_src[0])).astype(np.int64)
    values = rng.normal(size=(len(t_src), 3))
    q = rng.normal(size=(len(t_src), 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    lin = resample(t_src, values, t_dst)
    rot = resample(t_src, q, t_dst, rotation=True)
    for k, s in enumerate(t_dst):
        i = int(np.searchsorted(t_src, s, side="right")) - 1
        if t_src[i] == s:
            assert np.array_equal(lin[k], values[i]) and np.array_equal(rot[k], q[i])
            continue
        f = (s - t_src[i]) / (t_src[i + 1] - t_src[i])
        assert np.allclose(lin[k], values[i] + f * (values[i + 1] - values[i]), rtol=0, atol=1e-12)
        assert _quaternion_gap(rot[k], slerp(q[i], q[i + 1], f)) < 1e-12


# -- time stamps ----------------------------------------------------------------------------


def test_float64_uses_receive_time_stamps_are_sorted_and_duplicates_keep_the_first(tmp_path):
    ns = ORIGIN + np.arange(50) * 10_000_000
    poses = _motion((ns - ORIGIN) / 1e9)
    pose_msgs = [(int(s), _pose_msg(int(s), p)) for s, p in zip(ns, poses)]
    pose_msgs.insert(20, (int(ns[20]) + 1, _pose_msg(int(ns[20]), poses[21])))  # same stamp again, later
    pose_msgs[30] = (int(ns[31]) + 1, pose_msgs[30][1])  # stamp 30 arrives after stamp 31
    bag = _raw_bag(
        tmp_path / "f64",
        {
            "/leader/pose": ("geometry_msgs/msg/PoseStamped", pose_msgs),
            "/follower/pose": (
                "geometry_msgs/msg/PoseStamped",
                [(int(s), _pose_msg(int(s), p)) for s, p in zip(ns, poses)],
            ),
            "/follower/grasper": ("std_msgs/msg/Float64", [(int(s), _float_msg((s - ORIGIN) / 1e9)) for s in ns]),
        },
    )
    demos = read_rosbag2(bag)  # topics found by name: /leader/pose, /follower/pose, /follower/grasper
    d = demos[0]
    assert d.n_samples == 50
    assert np.array_equal(d.arms["leader"].pose, poses)
    assert np.allclose(d.arms["follower"].scalars["grasper"], d.t, atol=1e-12)


def test_unset_header_stamps_are_reported_and_receive_time_reads_them(tmp_path):
    ns = ORIGIN + np.arange(30) * 10_000_000
    msgs = [(int(s), _pose_msg(0, p)) for s, p in zip(ns, _random_poses(30, 9))]
    bag = _raw_bag(
        tmp_path / "nostamp",
        {
            "/leader/pose": ("geometry_msgs/msg/PoseStamped", msgs),
            "/follower/pose": ("geometry_msgs/msg/PoseStamped", msgs),
        },
    )
    with pytest.raises(InputError, match=r"all 30 messages have the same time stamp .* stamps='receive'"):
        read_rosbag2(bag)
    demos = read_rosbag2(bag, stamps="receive")
    assert np.allclose(demos[0].t, np.arange(30) * 0.01, atol=1e-12)
    with pytest.raises(InputError, match="stamps must be"):
        read_rosbag2(bag, stamps="wall")


# -- errors ---------------------------------------------------------------------------------


@pytest.fixture()
def simple_bag(tmp_path):
    n = 20
    path = tmp_path / "simple"
    write_rosbag2(
        path,
        np.arange(n) * 0.01,
        {"leader": _random_poses(n, 11), "follower": _random_poses(n, 12)},
        {"follower.grasper": np.zeros(n)},
    )
    return path


def test_missing_topic_names_the_bag_and_lists_candidates(simple_bag):
    with pytest.raises(InputError) as e:
        read_rosbag2(simple_bag, topics="leader=/psm9/pose,follower=/follower/pose")
    msg = str(e.value)
    assert msg.startswith(f"{simple_bag}: no topic /psm9/pose (for leader) in the bag")
    assert "/follower/pose (geometry_msgs/msg/PoseStamped)" in msg


def test_wrong_message_type_is_named(simple_bag):
    with pytest.raises(InputError) as e:
        read_rosbag2(simple_bag, topics="leader=/follower/grasper,follower=/follower/pose")
    assert (
        "topic /follower/grasper (for leader) carries std_msgs/msg/Float64; an arm pose needs "
        "geometry_msgs/msg/PoseStamped or geometry_msgs/msg/TransformStamped"
    ) in str(e.value)
    with pytest.raises(InputError, match="a scalar channel needs sensor_msgs/msg/JointState or std_msgs/msg/Float64"):
        read_rosbag2(
            simple_bag,
            scalar_topics={"follower.grasper": "/leader/pose"},
            arm_topics={"leader": "/leader/pose", "follower": "/follower/pose"},
        )


def test_unmapped_arm_and_foreign_channel(simple_bag):
    with pytest.raises(InputError, match="no topic for arm 'follower'"):
        read_rosbag2(simple_bag, topics="leader=/leader/pose")
    with pytest.raises(InputError, match="names arm 'other', which is not in the task"):
        read_rosbag2(simple_bag, topics="leader=/leader/pose,follower=/follower/pose,other.x=/follower/grasper")


def test_empty_bag_and_topic_without_messages(tmp_path):
    empty = _raw_bag(tmp_path / "empty", {})
    with pytest.raises(InputError, match="bag has no topics"):
        read_rosbag2(empty)
    silent = _raw_bag(
        tmp_path / "silent",
        {
            "/leader/pose": ("geometry_msgs/msg/PoseStamped", []),
            "/follower/pose": ("geometry_msgs/msg/PoseStamped", []),
        },
    )
    with pytest.raises(InputError, match=r"topic /leader/pose \(for leader\) has no messages"):
        read_rosbag2(silent)


def test_bad_values_name_topic_message_and_stamp(tmp_path):
    ns = ORIGIN + np.arange(20) * 10_000_000
    poses = _random_poses(20, 13)
    bad = poses.copy()
    bad[7, 1] = np.nan
    zero_q = poses.copy()
    zero_q[3, 3:] = 0.0

    def bag(name, leader):
        return _raw_bag(
            tmp_path / name,
            {
                "/leader/pose": (
                    "geometry_msgs/msg/PoseStamped",
                    [(int(s), _pose_msg(int(s), p)) for s, p in zip(ns, leader)],
                ),
                "/follower/pose": (
                    "geometry_msgs/msg/PoseStamped",
                    [(int(s), _pose_msg(int(s), p)) for s, p in zip(ns, poses)],
                ),
            },
        )

    with pytest.raises(InputError) as e:
        read_rosbag2(bag("nan", bad))
    assert str(e.value) == (
        f"{tmp_path / 'nan'}: topic /leader/pose, message 8 (stamp {(ns[7]) / 1e9:.9f} s): "
        "leader.y is nan, not a finite number"
    )
    with pytest.raises(InputError, match=r"topic /leader/pose, message 4 .*: orientation quaternion has norm 0"):
        read_rosbag2(bag("zero", zero_q))


def test_joint_state_problems(tmp_path):
    ns = ORIGIN + np.arange(20) * 10_000_000
    poses = [(int(s), _pose_msg(int(s), p)) for s, p in zip(ns, _random_poses(20, 14))]
    bag = _raw_bag(
        tmp_path / "js",
        {
            "/leader/pose": ("geometry_msgs/msg/PoseStamped", poses),
            "/follower/pose": ("geometry_msgs/msg/PoseStamped", poses),
            "/follower/jaw": ("sensor_msgs/msg/JointState", [(int(s), _joint_msg(int(s), ["a"], [1.0])) for s in ns]),
            "/follower/none": ("sensor_msgs/msg/JointState", [(int(s), _joint_msg(int(s), [], [])) for s in ns]),
        },
    )
    base = "leader=/leader/pose,follower=/follower/pose,"
    assert np.array_equal(
        read_rosbag2(bag, topics=base + "follower.g=/follower/jaw")[0].arms["follower"].scalars["g"], np.ones(20)
    )
    with pytest.raises(InputError, match=r"JointState has no joint 'jaw' \(joints: a\)"):
        read_rosbag2(bag, topics=base + "follower.g=/follower/jaw:jaw")
    with pytest.raises(InputError, match="JointState has no positions"):
        read_rosbag2(bag, topics=base + "follower.g=/follower/none")


def test_topics_that_do_not_overlap(tmp_path):
    a = ORIGIN + np.arange(20) * 10_000_000
    b = a + 10**9
    bag = _raw_bag(
        tmp_path / "apart",
        {
            "/leader/pose": (
                "geometry_msgs/msg/PoseStamped",
                [(int(s), _pose_msg(int(s), p)) for s, p in zip(a, _random_poses(20, 1))],
            ),
            "/follower/pose": (
                "geometry_msgs/msg/PoseStamped",
                [(int(s), _pose_msg(int(s), p)) for s, p in zip(b, _random_poses(20, 2))],
            ),
        },
    )
    with pytest.raises(InputError, match="the topics do not overlap in time"):
        read_rosbag2(bag)


def test_topics_found_by_name_must_be_unambiguous(tmp_path):
    ns = ORIGIN + np.arange(20) * 10_000_000
    poses = [(int(s), _pose_msg(int(s), p)) for s, p in zip(ns, _random_poses(20, 3))]
    bag = _raw_bag(
        tmp_path / "two",
        {
            "/leader/measured": ("geometry_msgs/msg/PoseStamped", poses),
            "/leader/setpoint": ("geometry_msgs/msg/PoseStamped", poses),
            "/follower/pose": ("geometry_msgs/msg/PoseStamped", poses),
        },
    )
    with pytest.raises(
        InputError, match=r"several pose topics could be arm 'leader' \(/leader/measured, /leader/setpoint\)"
    ):
        read_rosbag2(bag)
    with pytest.raises(InputError, match=r"no pose topic names arm 'tool'"):
        read_rosbag2(bag, task=Task("tool", "follower"))


def test_paths_that_are_not_bags(tmp_path):
    with pytest.raises(InputError, match="holds no bag"):
        read_rosbag2(tmp_path)
    with pytest.raises(InputError, match="no such file or folder"):
        read_rosbag2(tmp_path / "missing")
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "metadata.yaml").write_text("rosbag2_bagfile_information: {version: 8}\n")
    with pytest.raises(InputError, match="cannot open as a rosbag2 bag"):
        read_rosbag2(broken)


def test_leader_stream_needs_one_bag(tmp_path, simple_bag):
    write_rosbag2(tmp_path / "second", np.arange(20) * 0.01, {"leader": _random_poses(20, 1)})
    with pytest.raises(InputError, match="holds 2 bags; a leader stream is one bag"):
        read_rosbag2_leader_stream(tmp_path)
    two = read_rosbag2_leader_stream(
        simple_bag,
        leaders=("follower", "leader"),
        topics="leader=/leader/pose,follower=/follower/pose,follower.grasper=/x",
    )
    assert two.states.shape == (20, 14)


def test_reader_options_are_checked_at_the_entry_point(tmp_path, simple_bag):
    csv = tmp_path / "leader.csv"
    write_leader_stream_csv(csv, np.arange(3) * 0.1, _random_poses(3, 0))
    with pytest.raises(InputError, match=r"option 'topics' \(--topics\) does not apply to format 'csv'"):
        read_leader_stream(csv, topics="leader=/a")
    with pytest.raises(InputError, match=r"option 'users' \(--users\) does not apply to format 'rosbag2'"):
        read_demonstrations(simple_bag, users="B")
    # an option left at None is not given: a command line may pass all of its options to any reader
    assert read_leader_stream(csv, topics=None).states.shape == (3, 7)
    assert len(read_demonstrations(simple_bag, users=None, rate=None, topics=None)) == 1


# -- topic maps -----------------------------------------------------------------------------


def test_parse_topics():
    tm = parse_topics(" leader=/psm2/pose, follower=psm1/pose ,follower.grasper=/psm1/jaw:jaw,")
    assert tm.arms == {"leader": "/psm2/pose", "follower": "/psm1/pose"}
    assert tm.scalars == {("follower", "grasper"): ("/psm1/jaw", "jaw")}
    assert parse_topics(str(tm)) == tm
    merged = topic_map("leader=/a", arm_topics={"follower": "/b"}, scalar_topics={"follower.g": "/c"})
    assert merged == TopicMap({"leader": "/a", "follower": "/b"}, {("follower", "g"): ("/c", None)})
    assert topic_map({"leader": "/a"}) == TopicMap({"leader": "/a"}, {})
    assert topic_map() is None
    for bad, why in [
        ("leader", "not KEY=TOPIC"),
        ("leader=/a,leader=/b", "given twice"),
        ("1x=/a", "not an arm name"),
        ("leader=/a b", "not a ROS topic name"),
        ("", "maps no topic"),
        ("a.=/x", "not a channel name"),
    ]:
        with pytest.raises(InputError, match=why):
            parse_topics(bad)
    with pytest.raises(InputError, match="is not ARM.CHANNEL"):
        topic_map(scalar_topics={"grasper": "/x"})


# -- writing --------------------------------------------------------------------------------


def test_writer_replaces_a_bag_and_refuses_anything_else(tmp_path):
    path = tmp_path / "out"
    write_rosbag2(path, np.arange(10) * 0.1, {"leader": _random_poses(10, 1)})
    write_rosbag2(path, np.arange(12) * 0.1, {"leader": _random_poses(12, 2)})
    assert read_rosbag2_leader_stream(path).states.shape == (12, 7)
    other = tmp_path / "notes"
    other.mkdir()
    (other / "a.txt").write_text("keep me")
    with pytest.raises(InputError, match="exists and is not a rosbag2 bag"):
        write_rosbag2(other, np.arange(10) * 0.1, {"leader": _random_poses(10, 1)})
    assert (other / "a.txt").read_text() == "keep me"
    with pytest.raises(InputError, match="a rosbag2 bag is a folder"):
        write_rosbag2(tmp_path / "x.mcap", np.arange(10) * 0.1, {"leader": _random_poses(10, 1)})
    assert sorted(os.listdir(tmp_path)) == ["notes", "out"]


def test_failed_write_leaves_nothing_behind(tmp_path, monkeypatch):
    calls = {"n": 0}
    real = TS.serialize_cdr

    def failing(msg, msgtype):
        calls["n"] += 1
        if calls["n"] > 15:
            raise OSError("disk full")
        return real(msg, msgtype)

    monkeypatch.setattr(rb._ros()["typestore"], "serialize_cdr", failing)
    with pytest.raises(OSError, match="disk full"):
        write_rosbag2(tmp_path / "out", np.arange(30) * 0.1, {"leader": _random_poses(30, 1)})
    assert os.listdir(tmp_path) == []


def test_writer_checks_its_input(tmp_path):
    t = np.arange(10) * 0.1
    p = _random_poses(10, 1)
    cases = [
        (dict(t=t[::-1]), "must increase strictly"),
        (dict(t=np.r_[t[:-1], np.nan]), "tick 10: time nan is not a finite number"),
        (dict(poses={"leader": p[:5]}), r"poses have shape \(5, 7\), expected \(10, 7\)"),
        (dict(poses={"leader": np.where(np.arange(10)[:, None] == 3, np.inf, p)}), "tick 4: leader.x is inf"),
        (dict(scalars={"leader.g": np.ones(3)}), "channel leader.g"),
        (dict(storage="bag1"), "storage must be one of sqlite3, mcap"),
        (dict(scalar_type="Int32"), "scalar_type must be"),
        (dict(time_origin_ns=-(10**12)), "before 1970"),
        (
            dict(topics="leader=/x", scalars={"leader.g": np.ones(10)}, scalar_topics={"leader.g": "/x"}),
            "topic /x would carry two channels",
        ),
    ]
    for change, why in cases:
        kwargs = dict(t=t, poses={"leader": p}) | change
        with pytest.raises(InputError, match=why):
            write_rosbag2(tmp_path / "out", **kwargs)
    assert os.listdir(tmp_path) == []


def test_missing_rosbags_is_one_clear_error(monkeypatch):
    monkeypatch.setattr(rb, "_ROS", {})
    monkeypatch.setitem(sys.modules, "rosbags.rosbag2", None)
    with pytest.raises(CoarmError, match=r"needs rosbags: pip install 'coarm\[ros\]'"):
        rb._ros()


def test_unit_tolerance_is_honoured(tmp_path):
    ns = ORIGIN + np.arange(20) * 10_000_000
    poses = _random_poses(20, 21)
    short = poses.copy()
    short[:, 3:] *= 0.99  # 1 % off unit norm

    def messages(values):
        return ("geometry_msgs/msg/PoseStamped", [(int(s), _pose_msg(int(s), p)) for s, p in zip(ns, values)])

    bag = _raw_bag(tmp_path / "short", {"/leader/pose": messages(short), "/follower/pose": messages(poses)})
    with pytest.raises(InputError, match="norm 0.99, not 1"):
        read_rosbag2(bag)
    demos = read_rosbag2(bag, unit_tolerance=0.02)
    assert np.allclose(np.linalg.norm(demos[0].arms["leader"].pose[:, 3:], axis=1), 1.0)


def test_follow_to_a_bag_checks_before_the_run(tmp_path, simple_bag, capsys):
    from coarm import cli
    from coarm.io import write_leader_stream_csv
    from coarm.model import fit
    from test_bad_input import synthetic_set

    model = tmp_path / "m.npz"
    fit(synthetic_set((40, 44))).save(model)
    t = np.arange(40) * 0.01
    states = _random_poses(40, 3)

    def follow(*args):
        capsys.readouterr()
        status = cli.main(["follow", str(model), *map(str, args)])
        return status, capsys.readouterr().err.strip().splitlines()

    # the output bag is the input bag, or holds it: refused, the input untouched
    before = sorted(os.listdir(simple_bag))
    for out in (simple_bag, simple_bag.parent):
        status, err = follow(simple_bag, "-o", out)
        assert status == 1 and len(err) == 1 and "reads its input from here" in err[0], err
    assert sorted(os.listdir(simple_bag)) == before
    # stamps a bag cannot hold, found before the run, naming the leader file's line
    repeated = tmp_path / "repeated.csv"
    write_leader_stream_csv(repeated, np.r_[t[:5], t[4], t[6:]], states)
    status, err = follow(repeated, "-o", tmp_path / "out")
    assert status == 1 and err == [
        f"coarm follow: error: {repeated}:7: column t: time does not increase (to the nanosecond) from the previous "
        "tick: a bag output needs strictly increasing stamps (a .csv output keeps such ticks, repeating the "
        "previous command)"
    ]
    assert not (tmp_path / "out").exists()
    negative = tmp_path / "negative.csv"
    write_leader_stream_csv(negative, t - 1.0, states)
    status, err = follow(negative, "-o", tmp_path / "out")
    assert status == 1 and "before 1970" in err[0] and not (tmp_path / "out").exists()
    status, err = follow(repeated, "-o", tmp_path / "no" / "out")
    assert status == 1 and "does not exist" in err[0]
    # the CSV output keeps every tick
    assert follow(repeated, "-o", tmp_path / "out.csv")[0] == 0


def test_follow_reads_receive_stamps_when_asked(tmp_path, capsys):
    from coarm import cli
    from coarm.model import fit
    from test_bad_input import synthetic_set

    model = tmp_path / "m.npz"
    fit(synthetic_set((40, 44))).save(model)
    ns = ORIGIN + np.arange(30) * 10_000_000
    msgs = [(int(s), _pose_msg(0, p)) for s, p in zip(ns, _random_poses(30, 9))]  # header.stamp left at 0
    bag = _raw_bag(tmp_path / "nostamp", {"/leader/pose": ("geometry_msgs/msg/PoseStamped", msgs)})
    capsys.readouterr()
    assert cli.main(["follow", str(model), str(bag), "-o", str(tmp_path / "a.csv")]) == 1
    assert "--stamps receive" in capsys.readouterr().err
    assert cli.main(["follow", str(model), str(bag), "-o", str(tmp_path / "a.csv"), "--stamps", "receive"]) == 0
    rows = (tmp_path / "a.csv").read_text().splitlines()
    assert len(rows) == 31


def test_a_bad_leader_sample_in_a_stream_bag_is_a_missing_sample(tmp_path):
    # as in a CSV stream and in Follower.step; a demonstration bag still refuses it (above)
    ns = ORIGIN + np.arange(20) * 10_000_000
    poses = _random_poses(20, 13)
    bad = poses.copy()
    bad[7, 1] = np.nan
    bad[11, 3:] = 0.0  # a tracker's zeros on dropout
    bag = _raw_bag(
        tmp_path / "stream",
        {"/leader/pose": ("geometry_msgs/msg/PoseStamped", [(int(s), _pose_msg(int(s), p)) for s, p in zip(ns, bad)])},
    )
    stream = read_rosbag2_leader_stream(bag)
    missing = ~np.isfinite(stream.states).all(axis=1)
    assert np.flatnonzero(missing).tolist() == [7, 11]
    assert np.allclose(stream.states[~missing], poses[~missing], atol=1e-12)


def test_topic_keys_outside_the_task_are_refused(tmp_path, simple_bag, capsys):
    from coarm import cli
    from coarm.model import fit
    from test_bad_input import synthetic_set

    with pytest.raises(InputError, match=r"topics: folower=\.\.\. names arm 'folower', which is not in the task"):
        read_rosbag2(simple_bag, topics="leader=/leader/pose,follower=/follower/pose,folower=/x")
    model = tmp_path / "m.npz"
    fit(synthetic_set((40, 44))).save(model)
    cases = [("folower=/out/pose", "names arm 'folower'"),
             ("follower.gripper=/out/jaw", "is not a channel of the model (follower.grasper)")]  # fmt: skip
    for topics, words in cases:
        capsys.readouterr()
        status = cli.main(["follow", str(model), str(simple_bag), "-o", str(tmp_path / "out"), "--topics", topics])
        err = capsys.readouterr().err.strip().splitlines()
        assert status == 1 and len(err) == 1 and words in err[0], err
        assert not (tmp_path / "out").exists()


def test_follow_keeps_the_input_stamps_across_formats(tmp_path, capsys):
    # a bag stream written to CSV repeats the bag's stamps (epoch seconds), not t from 0; a CSV
    # stamped at an epoch written to a bag gets each stamp to the nanosecond (floats of 1.7e9 s
    # would be off by up to 0.24 µs); the follower's commands are the same as from a stream
    # stamped from zero
    from decimal import Decimal

    from coarm import cli
    from coarm.model import fit
    from test_bad_input import synthetic_set

    model = tmp_path / "m.npz"
    fit(synthetic_set((40, 44))).save(model)
    n = 40
    ns = ORIGIN + 123_456_789 + np.arange(n) * 10_000_001  # 100 Hz and a nanosecond
    poses = _random_poses(n, 5)
    msgs = [(int(s), _pose_msg(int(s), p)) for s, p in zip(ns, poses)]
    bag = _raw_bag(tmp_path / "in", {"/leader/pose": ("geometry_msgs/msg/PoseStamped", msgs)})

    def follow(src, out):
        capsys.readouterr()
        assert cli.main(["follow", str(model), str(src), "-o", str(out)]) == 0, capsys.readouterr().err
        return out

    def rows(path):
        return [line.split(",") for line in path.read_text().splitlines()[1:]]

    from_bag = rows(follow(bag, tmp_path / "from_bag.csv"))
    assert [float(r[0]) for r in from_bag] == [float(Decimal(int(s)).scaleb(-9)) for s in ns]
    # the same ticks as a CSV at the epoch, written with every nanosecond, and from zero
    text = [str(Decimal(int(s)).scaleb(-9)) for s in ns]
    zero = [str(Decimal(int(s - ns[0])).scaleb(-9)) for s in ns]
    header = "t,leader.x,leader.y,leader.z,leader.qw,leader.qx,leader.qy,leader.qz"
    for name, stamps in (("epoch.csv", text), ("zero.csv", zero)):
        lines = [header] + [",".join([s, *map(repr, map(float, p))]) for s, p in zip(stamps, poses)]
        (tmp_path / name).write_text("\n".join(lines) + "\n")
    stream = read_leader_stream(tmp_path / "epoch.csv")
    assert stream.time_origin_ns == int(ns[0]) and stream.t[0] == 0.0
    assert np.array_equal(stream.stamps(), [float(s) for s in text])
    from_epoch = rows(follow(tmp_path / "epoch.csv", tmp_path / "from_epoch.csv"))
    from_zero = rows(follow(tmp_path / "zero.csv", tmp_path / "from_zero.csv"))
    assert [float(r[0]) for r in from_epoch] == [float(s) for s in text]
    assert [r[1:] for r in from_epoch] == [r[1:] for r in from_zero] == [r[1:] for r in from_bag]
    follow(tmp_path / "epoch.csv", tmp_path / "out")
    back = read_rosbag2_leader_stream(tmp_path / "out", topics="leader=/follower/pose")
    assert back.time_origin_ns == int(ns[0])
    assert np.array_equal(back.time_origin_ns + np.rint(back.t * 1e9).astype(np.int64), ns)


def test_follow_to_a_bag_refuses_millisecond_stamps(tmp_path, capsys):
    from coarm import cli
    from coarm.model import fit
    from test_bad_input import synthetic_set

    model = tmp_path / "m.npz"
    fit(synthetic_set((40, 44))).save(model)
    stream = tmp_path / "ms.csv"
    write_leader_stream_csv(stream, 1.7e12 + np.arange(40) * 10.0, _random_poses(40, 3))
    capsys.readouterr()
    assert cli.main(["follow", str(model), str(stream), "-o", str(tmp_path / "out")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{stream}:2: column t:" in err[0] and "milliseconds" in err[0], err
    assert not (tmp_path / "out").exists()


def test_evaluate_demos_reads_bags_with_the_options_fit_has(tmp_path, capsys):
    # coarm evaluate --demos had no --stamps (or --topics): the reader's error told the user to pass an
    # option the command then refused; these bags' publishers left header.stamp unset
    from coarm import cli

    folder = tmp_path / "bags"
    folder.mkdir()
    for j in range(3):
        ns = ORIGIN + np.arange(40) * 10_000_000
        lead = [(int(s), _pose_msg(0, p)) for s, p in zip(ns, _random_poses(40, 40 + j))]
        follow = [(int(s), _pose_msg(0, p)) for s, p in zip(ns, _random_poses(40, 50 + j))]
        _raw_bag(folder / f"demo-{j}", {"/tool/pose": ("geometry_msgs/msg/PoseStamped", lead),
                                        "/arm/pose": ("geometry_msgs/msg/PoseStamped", follow)})  # fmt: skip
    args = ["evaluate", "--demos", str(folder), "--leader", "tool", "--follower", "arm",
            "--topics", "tool=/tool/pose,arm=/arm/pose"]  # fmt: skip
    capsys.readouterr()
    assert cli.main(args) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "stamps" in err[0]
    assert cli.main([*args, "--stamps", "receive"]) == 0, capsys.readouterr().err
    out = capsys.readouterr().out
    assert "leave-one-demonstration-out" in out and all(f"demo-{j}" in out for j in range(3))


def test_a_follower_topics_hole_or_early_end_is_noted_for_the_fit_to_warn_of(tmp_path, simple_bag):
    # resampled onto the first leader's stamps, a 3 s hole in the follower topic was bridged in a straight
    # line and a follower topic stopping at 1 s cut a 5 s demonstration to 1 s, both without a word (the
    # same hole in the leader topic is in the demonstration's stamps, and warned of)
    from coarm.model import fit_warnings

    ns = ORIGIN + np.arange(500) * 10_000_000
    t = (ns - ORIGIN) / 1e9
    lead = [(int(s), _pose_msg(int(s), p)) for s, p in zip(ns, _random_poses(500, 61))]
    follow = [(int(s), _pose_msg(int(s), p)) for s, p in zip(ns, _random_poses(500, 62))]
    hole = [m for m, ti in zip(follow, t) if not 1.0 < ti < 4.0]
    early = [m for m, ti in zip(follow, t) if ti <= 1.0]
    for name, msgs, words in (("hole", hole, ["follower (/follower/pose) has no message for 3", "straight line"]),
                              ("early", early, ["the topics cover 1 s together of the 4.99 s", "cut"])):  # fmt: skip
        bag = _raw_bag(tmp_path / name, {"/leader/pose": ("geometry_msgs/msg/PoseStamped", lead),
                                         "/follower/pose": ("geometry_msgs/msg/PoseStamped", msgs)})  # fmt: skip
        demos = read_rosbag2(bag)
        (note,) = demos[0].notes
        assert all(w in note for w in words), note
        assert any(note in w and f"demo {name!r}" in w for w in fit_warnings(demos)), fit_warnings(demos)
    assert read_rosbag2(simple_bag)[0].notes == ()


def test_a_topic_map_that_leaves_out_a_channel_found_by_name_is_noted(simple_bag):
    # without a map /follower/grasper is read by its name; with a map naming only the poses it was
    # dropped without a word (the model had no follower.grasper)
    from coarm.model import fit_warnings

    assert read_rosbag2(simple_bag)[0].notes == ()
    demos = read_rosbag2(simple_bag, topics="leader=/leader/pose,follower=/follower/pose")
    assert "follower.grasper" not in demos[0].arms["follower"].scalars
    (note,) = demos[0].notes
    assert note.startswith("/follower/grasper is not read") and "follower.grasper=/follower/grasper" in note
    assert any(note in w for w in fit_warnings(demos))
    full = read_rosbag2(simple_bag, topics="leader=/leader/pose,follower=/follower/pose,"
                        "follower.grasper=/follower/grasper")  # fmt: skip
    assert full[0].notes == () and "grasper" in full[0].arms["follower"].scalars
