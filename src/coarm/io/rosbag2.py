"""ROS 2 bags (rosbag2, sqlite3 or mcap storage) in and out, ROS 1 bags (``.bag``) in, through ``rosbags``.

``rosbags`` is an optional dependency (``pip install 'coarm[ros]'``), imported
only when a bag is read or written. A ROS 1 bag (one ``.bag`` file, as ``rosbag
record`` writes it, e.g. a dVRK recording) reads as a rosbag2 bag does, with the
same topics, message types, stamps and resampling; what coarm writes is rosbag2.

Topics. Every arm is mapped to one pose topic and every scalar channel to one
scalar topic, e.g. ``leader=/psm2/pose, follower=/psm1/pose,
follower.grasper=/psm1/jaw`` (:func:`parse_topics` reads that string, as
``--topics`` gives it). Pose topics carry ``geometry_msgs/msg/PoseStamped`` or
``geometry_msgs/msg/TransformStamped``; scalar topics carry
``sensor_msgs/msg/JointState`` (the first joint's position, or the joint named
after a colon: ``/psm1/jaw:jaw``) or ``std_msgs/msg/Float64``. ROS quaternions
``x, y, z, w`` become coarm's ``w, x, y, z`` here, at the edge. Without a topic
map, an arm ``A`` is given the one pose topic with ``A`` as a path component
(``/A/pose``, ``/A/measured_cp``), and every scalar topic with ``A`` as a path
component becomes a channel named after the topic's last component
(``/A/grasper`` -> ``A.grasper``) -- which is how :func:`write_rosbag2` names
topics, so bags coarm writes read back without a map.

Time. Stamps come from the message headers (``header.stamp``), sorted (a bag
stores messages in arrival order); of messages with the same stamp the first
is kept. ``std_msgs/msg/Float64`` has no header: its messages are stamped with
the time the bag received them. ``stamps="receive"`` uses the receive time for
every topic (for publishers that leave ``header.stamp`` at zero). Times are
read as integer nanoseconds and reported in seconds since the first kept
sample, so they are exact to the nanosecond; the origin is kept
(:attr:`BagLeaderStream.time_origin_ns`) so that commands written back carry
the original stamps.

Resampling. Topics are not sampled at the same instants. Every channel is
resampled onto the time stamps of the first leader arm's pose topic: linearly
for positions and scalars, by slerp for orientations, and only within the time
span every topic covers (samples of the first leader outside it are dropped).
Samples that fall exactly on a recorded stamp are copied, not interpolated, so
the first leader's poses are exactly those recorded.

One bag is one demonstration, labelled by the bag's name; a folder of bags is
a set.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import tempfile
from dataclasses import dataclass

import numpy as np

from ..demonstrations import (
    HOLE_FACTOR,
    MIN_SAMPLES,
    NORM_SLACK,
    UNIT_TOLERANCE,
    ArmTrajectory,
    Demonstration,
    DemonstrationSet,
    Task,
    arm_names,
    resample,
)
from ..errors import CoarmError, InputError
from ..geometry import POSE_CHANNELS, POSE_SIZE
from .csvfiles import LeaderStream

#: Pose message types, with the field holding the pose.
POSE_TYPES = {
    "geometry_msgs/msg/PoseStamped": "pose",
    "geometry_msgs/msg/TransformStamped": "transform",
}
#: Scalar message types.
SCALAR_TYPES = ("sensor_msgs/msg/JointState", "std_msgs/msg/Float64")
#: Storage plugins the writer offers.
STORAGES = ("sqlite3", "mcap")
#: rosbag2 metadata version written: 8, the oldest the rosbags writer offers (ROS 2 Iron writes it).
BAG_VERSION = 8
#: Topics of the extra ``coarm follow`` outputs written by :func:`write_follower_output_bag`.
DIAGNOSTIC_TOPICS = {
    "demo": "/coarm/demo",
    "phase": "/coarm/phase",
    "leader_phase": "/coarm/leader_phase",
    "nu": "/coarm/nu",
}

_BAG_FILES = (".db3", ".mcap", ".bag")
#: A ROS 1 bag is one file with this ending.
_ROS1_SUFFIX = ".bag"
_NS = 1_000_000_000
_TOPIC = re.compile(r"^/?[A-Za-z0-9_~{}][A-Za-z0-9_/~{}]*$")
_ROS = {}


def _ros():
    """The parts of ``rosbags`` coarm uses, imported on first use."""
    if not _ROS:
        try:
            from rosbags.rosbag1 import Reader as Reader1
            from rosbags.rosbag2 import Reader, StoragePlugin, Writer
            from rosbags.typesys import Stores, get_typestore
        except ImportError:
            raise CoarmError("reading and writing rosbag2 bags needs rosbags: pip install 'coarm[ros]'") from None
        # the message definitions coarm reads (poses, joint states, Float64) are the same in every ROS 2
        # distribution, and in ROS 1 Noetic but for the header's seq (and ROS 1's own serialization)
        _ROS.update(
            Reader=Reader, Writer=Writer, StoragePlugin=StoragePlugin, typestore=get_typestore(Stores.ROS2_HUMBLE),
            Reader1=Reader1, typestore1=get_typestore(Stores.ROS1_NOETIC),
        )  # fmt: skip
    return _ROS


# -- topic maps -----------------------------------------------------------------------------


@dataclass(frozen=True)
class TopicMap:
    """Which topic carries which arm's pose and which scalar channel.

    Attributes
    ----------
    arms : dict of str to str
        Pose topic by arm name.
    scalars : dict of (str, str) to (str, str or None)
        ``(topic, joint)`` by ``(arm, channel)``; ``joint`` names the
        ``JointState`` joint to read (None: the first).
    """

    arms: dict
    scalars: dict

    def __str__(self):
        parts = [f"{a}={t}" for a, t in self.arms.items()]
        parts += [f"{a}.{c}={t}" + (f":{j}" if j else "") for (a, c), (t, j) in self.scalars.items()]
        return ",".join(parts)


def _topic_name(value, key):
    topic = str(value).strip()
    if not _TOPIC.match(topic) or "//" in topic:
        raise InputError(f"topics: {topic!r} (for {key}) is not a ROS topic name")
    return topic if topic.startswith("/") else "/" + topic


def _arm_name(name, key):
    if not re.match(r"^[A-Za-z_][A-Za-z0-9_\-]*$", name):
        raise InputError(f"topics: {key!r}: {name!r} is not an arm name")
    return name


def _add_scalar(scalars, key, value):
    arm, channel = key.split(".", 1)
    _arm_name(arm, key)
    if not re.match(r"^[A-Za-z_][A-Za-z0-9_\-]*$", channel):
        raise InputError(f"topics: {key!r}: {channel!r} is not a channel name")
    if isinstance(value, tuple):
        topic, joint = value
    else:
        topic, _, joint = str(value).partition(":")
    scalars[(arm, channel)] = (_topic_name(topic, key), joint.strip() if joint else None)


def parse_topics(text):
    """Parse a topic map as given on the command line.

    Parameters
    ----------
    text : str
        Comma-separated ``KEY=TOPIC`` items: ``ARM=TOPIC`` maps an arm's pose,
        ``ARM.CHANNEL=TOPIC`` a scalar channel, ``ARM.CHANNEL=TOPIC:JOINT``
        a named joint of a ``JointState`` topic. E.g.
        ``"leader=/psm2/pose,follower=/psm1/pose,follower.grasper=/psm1/jaw"``.

    Returns
    -------
    TopicMap

    Raises
    ------
    InputError
        For an item that is not ``KEY=TOPIC``, a bad name, or a key given twice.
    """
    arms, scalars = {}, {}
    for item in str(text).split(","):
        item = item.strip()
        if not item:
            continue
        key, eq, value = item.partition("=")
        key, value = key.strip(), value.strip()
        if not eq or not key or not value:
            raise InputError(f"topics: {item!r} is not KEY=TOPIC (e.g. leader=/psm2/pose)")
        if key in arms or any(f"{a}.{c}" == key for a, c in scalars):
            raise InputError(f"topics: {key!r} is given twice")
        if "." in key:
            _add_scalar(scalars, key, value)
        else:
            arms[_arm_name(key, key)] = _topic_name(value, key)
    if not arms and not scalars:
        raise InputError(f"topics: {text!r} maps no topic (e.g. leader=/psm2/pose,follower=/psm1/pose)")
    return TopicMap(arms, scalars)


def topic_map(topics=None, arm_topics=None, scalar_topics=None):
    """A :class:`TopicMap` from any of the accepted forms, or None if none is given.

    Parameters
    ----------
    topics : str or TopicMap or dict, optional
        A string for :func:`parse_topics`, a map, or a dict of ``KEY: TOPIC``
        in the same key syntax.
    arm_topics : dict of str to str, optional
        Pose topic by arm, e.g. ``{"leader": "/psm2/pose"}``.
    scalar_topics : dict of str to str, optional
        Scalar topic by ``"ARM.CHANNEL"``, e.g. ``{"follower.grasper": "/psm1/jaw"}``
        (``"/psm1/jaw:jaw"`` for a named joint).

    Returns
    -------
    TopicMap or None
    """
    if topics is None and arm_topics is None and scalar_topics is None:
        return None
    if isinstance(topics, TopicMap):
        base = topics
    elif isinstance(topics, dict):
        base = parse_topics(",".join(f"{k}={v}" for k, v in topics.items())) if topics else TopicMap({}, {})
    elif topics is not None:
        base = parse_topics(topics)
    else:
        base = TopicMap({}, {})
    arms, scalars = dict(base.arms), dict(base.scalars)
    for arm, topic in (arm_topics or {}).items():
        arms[_arm_name(str(arm), str(arm))] = _topic_name(topic, arm)
    for key, topic in (scalar_topics or {}).items():
        if "." not in str(key):
            raise InputError(f"scalar_topics: key {key!r} is not ARM.CHANNEL (e.g. follower.grasper)")
        _add_scalar(scalars, str(key), topic)
    return TopicMap(arms, scalars)


# -- finding bags ---------------------------------------------------------------------------


def _is_bag_dir(path):
    return os.path.isfile(os.path.join(path, "metadata.yaml"))


def _is_bag_file(path):
    return os.path.isfile(path) and path.lower().endswith(_BAG_FILES)


def _is_ros1(path):
    return os.path.isfile(path) and path.lower().endswith(_ROS1_SUFFIX)


def looks_like_rosbag2(path):
    """Whether a folder is a bag or a folder of bags (the format detector's probe).

    True for a folder holding ``metadata.yaml`` or a ``.db3`` / ``.mcap`` /
    ROS 1 ``.bag`` file, or holding folders that hold ``metadata.yaml``.
    """
    path = os.fspath(path)
    if _is_bag_dir(path):
        return True
    try:
        names = os.listdir(path)
    except OSError:
        return False
    return any(_is_bag_file(os.path.join(path, n)) or _is_bag_dir(os.path.join(path, n)) for n in names)


def rosbag2_bags(path):
    """The bags a path stands for, each with its demonstration label.

    Parameters
    ----------
    path : str or os.PathLike
        A bag (a folder with ``metadata.yaml``, or one ``.db3`` / ``.mcap``
        file, or a ROS 1 ``.bag`` file), or a folder of bags.

    Returns
    -------
    list of (str, str)
        ``(label, bag path)``, sorted by name; the label is the bag folder's
        name or the storage file's stem.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise InputError("no such file or folder", file=path)
    if _is_bag_file(path):
        return [(os.path.splitext(os.path.basename(path))[0], path)]
    if not os.path.isdir(path):
        raise InputError(
            "is not a bag (a rosbag2 folder with metadata.yaml, a .db3 or .mcap file, or a ROS 1 .bag file)", file=path
        )
    if _is_bag_dir(path):
        return [(os.path.basename(os.path.normpath(path)), path)]
    bags = {}
    for name in sorted(os.listdir(path)):
        child = os.path.join(path, name)
        if _is_bag_dir(child) or _is_bag_file(child):
            label = name if os.path.isdir(child) else os.path.splitext(name)[0]
            if label in bags:
                raise InputError(f"bag {label!r} is there twice, also as {os.path.basename(bags[label])}", file=child)
            bags[label] = child
    if not bags:
        raise InputError(
            "holds no bag (a rosbag2 folder with metadata.yaml, a .db3 or .mcap file, or a ROS 1 .bag file)", file=path
        )
    return list(bags.items())


# -- reading --------------------------------------------------------------------------------


@contextlib.contextmanager
def _open_reader(path):
    ros = _ros()
    ros1 = _is_ros1(path)
    try:
        reader = ros["Reader1" if ros1 else "Reader"](path)
        reader.open()
    except CoarmError:
        raise
    except Exception as e:  # rosbags, sqlite3 and yaml each raise their own kinds
        raise InputError(f"cannot open as a {'ROS 1' if ros1 else 'rosbag2'} bag: {e}", file=path) from None
    try:
        yield reader
    finally:
        with contextlib.suppress(Exception):
            reader.close()


def _bag_topics(reader):
    """``{topic: msgtype}``, and the connections of each topic."""
    types, conns = {}, {}
    for c in reader.connections:
        types.setdefault(c.topic, set()).add(c.msgtype)
        conns.setdefault(c.topic, []).append(c)
    return types, conns


def _describe_topics(types, wanted=None):
    items = sorted((t, "/".join(sorted(m))) for t, m in types.items() if wanted is None or m & set(wanted))
    return ", ".join(f"{t} ({m})" for t, m in items) or "none"


@dataclass
class _Request:
    topic: str
    kind: str  # "pose" or "scalar"
    key: str  # what it is for, e.g. "leader" or "follower.grasper"
    joint: str | None = None


def _stamp_ns(stamp):
    return int(stamp.sec) * _NS + int(stamp.nanosec)


def _decode(path, reader, requests, stamps, unit_tolerance=UNIT_TOLERANCE, missing_ok=False):
    """Decode the requested topics: ``{topic or (topic, joint): (stamps_ns (k,), values (k, d))}``."""
    types, conns = _bag_topics(reader)
    if not conns:
        raise InputError("bag has no topics (it is empty)", file=path)
    ros = _ros()
    # a ROS 1 bag's messages are in ROS 1's serialization, a rosbag2 bag's in CDR
    deserialize = ros["typestore1"].deserialize_ros1 if _is_ros1(path) else ros["typestore"].deserialize_cdr
    wanted = {}
    for r in requests:
        if r.topic not in types:
            kinds = POSE_TYPES if r.kind == "pose" else SCALAR_TYPES
            raise InputError(
                f"no topic {r.topic} (for {r.key}) in the bag; topics that could be: "
                f"{_describe_topics(types, kinds)}; all topics: {_describe_topics(types)}",
                file=path,
            )
        msgtypes = types[r.topic]
        allowed = tuple(POSE_TYPES) if r.kind == "pose" else SCALAR_TYPES
        if len(msgtypes) != 1 or not msgtypes <= set(allowed):
            what = "an arm pose" if r.kind == "pose" else "a scalar channel"
            raise InputError(
                f"topic {r.topic} (for {r.key}) carries {' and '.join(sorted(msgtypes))}; {what} needs "
                f"{' or '.join(allowed)}",
                file=path,
            )
        wanted.setdefault(r.topic, []).append(r)
    raw = {t: ([], []) for t in wanted}
    try:
        for conn, received, data in reader.messages(connections=[c for t in wanted for c in conns[t]]):
            raw[conn.topic][0].append(received)
            raw[conn.topic][1].append(data)
    except Exception as e:
        raise InputError(f"cannot read the bag's messages: {e}", file=path) from None
    out = {}
    for topic, reqs in wanted.items():
        received, blobs = raw[topic]
        msgtype = next(iter(types[topic]))
        if not blobs:
            raise InputError(f"topic {topic} (for {reqs[0].key}) has no messages", file=path)
        for r in reqs:
            key = topic if r.kind == "pose" else (topic, r.joint)
            if key not in out:
                out[key] = _decode_topic(
                    path, deserialize, r, msgtype, received, blobs, stamps, unit_tolerance, missing_ok
                )
    return out


def _decode_topic(path, deserialize, request, msgtype, received, blobs, stamps, unit_tolerance=UNIT_TOLERANCE,
                  missing_ok=False):  # fmt: skip
    topic = request.topic
    n = len(blobs)
    stamp = np.array(received, dtype=np.int64)
    header = stamps == "header" and msgtype != "std_msgs/msg/Float64"
    if request.kind == "pose":
        values = np.empty((n, POSE_SIZE))
        field = POSE_TYPES[msgtype]
    else:
        values = np.empty((n, 1))
    for i, blob in enumerate(blobs):
        try:
            msg = deserialize(blob, msgtype)
        except Exception as e:
            raise InputError(
                f"topic {topic}, message {i + 1}: cannot be decoded as {msgtype} ({e})", file=path
            ) from None
        if header:
            stamp[i] = _stamp_ns(msg.header.stamp)
        if request.kind == "pose":
            body = getattr(msg, field)
            p = body.position if field == "pose" else body.translation
            q = body.orientation if field == "pose" else body.rotation
            values[i] = (p.x, p.y, p.z, q.w, q.x, q.y, q.z)
        elif msgtype == "std_msgs/msg/Float64":
            values[i, 0] = msg.data
        else:
            values[i, 0] = _joint_position(path, topic, i, msg, request)
    if missing_ok and request.kind == "pose":
        # a leader stream: a non-finite pose or a quaternion off unit norm is a missing sample (NaN), as
        # in a CSV stream and in Follower.step, not a reason to refuse the whole recording
        with np.errstate(invalid="ignore"):
            off = ~np.isfinite(values).all(axis=1) | (
                np.abs(np.linalg.norm(values[:, 3:], axis=1) - 1.0) > unit_tolerance + NORM_SLACK
            )
        values[off] = np.nan
    bad = ~np.isfinite(values)
    if missing_ok:
        bad[:] = False
    if bad.any():
        i, c = np.argwhere(bad)[0]
        what = f"{request.key}.{POSE_CHANNELS[c]}" if request.kind == "pose" else request.key
        raise InputError(
            f"topic {topic}, message {i + 1} (stamp {stamp[i] / _NS:.9f} s): {what} is "
            f"{float(values[i, c])!r}, not a finite number",
            file=path,
        )
    if request.kind == "pose":
        norm = np.linalg.norm(values[:, 3:], axis=1)
        with np.errstate(invalid="ignore"):
            off = np.abs(norm - 1.0) > unit_tolerance + NORM_SLACK  # NaN rows (missing samples) compare False
        if off.any():
            i = int(np.flatnonzero(off)[0])
            raise InputError(
                f"topic {topic}, message {i + 1} (stamp {stamp[i] / _NS:.9f} s): orientation "
                f"quaternion has norm {norm[i]:.6g}, not 1",
                file=path,
            )
        values[:, 3:] = values[:, 3:] / np.where(np.abs(norm - 1.0) > 1e-12, norm, 1.0)[:, None]
    order = np.argsort(stamp, kind="stable")
    stamp, values = stamp[order], values[order]
    keep = np.concatenate([[True], np.diff(stamp) > 0])
    stamp, values = stamp[keep], values[keep]
    if len(stamp) == 1 and n > 1:
        hint = (
            " (publishers that leave header.stamp unset do this: read with --stamps receive,"
            " stamps='receive' in Python)"
        ) if header else ""  # fmt: skip
        raise InputError(
            f"topic {topic}: all {n} messages have the same time stamp {stamp[0] / _NS:.9f} s{hint}", file=path
        )
    return stamp, values


def _joint_position(path, topic, i, msg, request):
    positions = np.asarray(msg.position, dtype=float)
    if request.joint is None:
        if len(positions) == 0:
            raise InputError(f"topic {topic}, message {i + 1}: JointState has no positions", file=path)
        return positions[0]
    names = list(msg.name)
    if request.joint not in names:
        raise InputError(
            f"topic {topic}, message {i + 1}: JointState has no joint {request.joint!r} "
            f"(joints: {', '.join(names) or 'none'})",
            file=path,
        )
    k = names.index(request.joint)
    if k >= len(positions):
        raise InputError(
            f"topic {topic}, message {i + 1}: JointState has no position for joint {request.joint!r}", file=path
        )
    return positions[k]


def _discover(path, reader, arms):
    """The topic map a bag implies for some arms (see the module notes)."""
    types, _ = _bag_topics(reader)
    if not types:
        raise InputError("bag has no topics (it is empty)", file=path)

    pose_topics = [t for t, m in types.items() if m & set(POSE_TYPES)]
    found_arms = {}
    for arm in arms:
        cands = sorted(t for t in pose_topics if arm.lower() in _topic_parts(t))
        if len(cands) != 1:
            if cands:
                why = f"several pose topics could be arm {arm!r} ({', '.join(cands)})"
            else:
                why = f"no pose topic names arm {arm!r} (pose topics: {', '.join(sorted(pose_topics)) or 'none'})"
            raise InputError(f"{why}; give the topics, e.g. --topics {arm}=/{arm}/pose", file=path)
        found_arms[arm] = cands[0]
    return TopicMap(found_arms, _scalars_by_name(types, arms))


def _topic_parts(topic):
    """A topic's name parts, lower case: ``/PSM1/Pose`` is ``["psm1", "pose"]``."""
    return [p.lower() for p in topic.strip("/").split("/")]


def _scalars_by_name(types, arms):
    """``{(arm, channel): (topic, None)}``: the scalar topics ``/.../ARM/.../CHANNEL`` of a bag's topics."""
    found = {}
    for arm in arms:
        for t in sorted(t for t, m in types.items() if m & set(SCALAR_TYPES)):
            if arm.lower() in _topic_parts(t)[:-1]:
                channel = t.strip("/").split("/")[-1]
                if re.match(r"^[A-Za-z_][A-Za-z0-9_\-]*$", channel) and (arm, channel) not in found:
                    found[(arm, channel)] = (t, None)
    return found


def _check_map(tm, arms, path):
    missing = [a for a in arms if a not in tm.arms]
    if missing:
        raise InputError(f"no topic for arm {missing[0]!r} in topics {str(tm)!r}; add {missing[0]}=/TOPIC", file=path)
    for arm, channel in tm.scalars:
        if arm not in arms:
            raise InputError(
                f"topics: {arm}.{channel} names arm {arm!r}, which is not in the task ({', '.join(arms)})", file=path
            )


def check_topic_keys(topics, arms, channels=None):
    """Refuse a ``--topics`` map that names an arm or a channel the task does not have (a typo is silent otherwise).

    Parameters
    ----------
    topics : str or TopicMap or dict or None
    arms : sequence of str
        The task's arms.
    channels : sequence of str, optional
        The ``ARM.CHANNEL`` scalar channels there are (default: any channel of a known arm).
    """
    tm = topic_map(topics)
    if tm is None:
        return
    for arm in tm.arms:
        if arm not in arms:
            raise InputError(f"topics: {arm}=... names arm {arm!r}, which is not in the task ({', '.join(arms)})")
    for arm, channel in tm.scalars:
        if arm not in arms:
            raise InputError(
                f"topics: {arm}.{channel}=... names arm {arm!r}, which is not in the task ({', '.join(arms)})"
            )
        if channels is not None and f"{arm}.{channel}" not in channels:
            raise InputError(
                f"topics: {arm}.{channel}=... is not a channel of the model ({', '.join(channels) or 'none'})"
            )


def _check_stamps(stamps):
    if stamps not in ("header", "receive"):
        raise InputError(f"stamps must be 'header' or 'receive', got {stamps!r}")


def _read_synchronized(path, arms, tm, stamps, unit_tolerance=UNIT_TOLERANCE, missing_ok=False):
    """Every channel of one bag on the first arm's pose stamps, within the common span.

    Returns
    -------
    t_ns : ndarray of int64, shape (n,)
    poses : dict of arm to ndarray, shape (n, 7)
    scalars : dict of (arm, channel) to ndarray, shape (n,)
    """
    unread = ()
    with _open_reader(path) as reader:
        if tm is None:
            tm = _discover(path, reader, arms)
        else:
            # a map names its topics: scalar topics it leaves out are not read, where without one they would be
            mapped = {t for t, _ in tm.scalars.values()}
            by_name = _scalars_by_name(_bag_topics(reader)[0], arms)
            unread = tuple(
                f"{t} is not read (the topics given do not name it; {a}.{c}={t} would read it as channel {a}.{c})"
                for (a, c), (t, _) in sorted(by_name.items())
                if t not in mapped and (a, c) not in tm.scalars
            )
        _check_map(tm, arms, path)
        requests = [_Request(tm.arms[a], "pose", a) for a in arms]
        requests += [_Request(t, "scalar", f"{a}.{c}", j) for (a, c), (t, j) in tm.scalars.items()]
        streams = _decode(path, reader, requests, stamps, unit_tolerance, missing_ok)
    base_t = streams[tm.arms[arms[0]]][0]
    spans = {k: (s[0][0], s[0][-1]) for k, s in streams.items()}
    lo = max(a for a, _ in spans.values())
    hi = min(b for _, b in spans.values())
    keep = (base_t >= lo) & (base_t <= hi)
    if keep.sum() < 2:
        described = "; ".join(
            f"{k if isinstance(k, str) else k[0]}: {a / _NS:.3f} to {b / _NS:.3f} s" for k, (a, b) in spans.items()
        )
        raise InputError(
            f"the topics do not overlap in time for two samples of {tm.arms[arms[0]]} ({described})", file=path
        )
    t_ns = base_t[keep]
    notes = unread + _resampling_notes(streams, tm, arms, base_t, t_ns)
    poses = {}
    for a in arms:
        st, v = streams[tm.arms[a]]
        pos = resample(st, v[:, :3], t_ns)
        quat = resample(st, v[:, 3:], t_ns, rotation=True)
        poses[a] = np.concatenate([pos, quat], axis=1)
    scalars = {}
    for (a, c), (t, j) in tm.scalars.items():
        st, v = streams[(t, j)]
        scalars[(a, c)] = resample(st, v, t_ns)[:, 0]
    return t_ns, poses, scalars, notes


#: Seconds (the default ``max_gap`` a leader stream may leave between ticks): a step between a topic's
#: messages longer than this and than ``HOLE_FACTOR`` of its median periods is a hole the resampling bridges.
BRIDGED_GAP = 0.25


def _resampling_notes(streams, tm, arms, base_t, t_ns):
    """What resampling onto the first leader's stamps did that a fit should warn of, one sentence each.

    The first leader's own holes are in the demonstration's time stamps (the
    fit finds them there); another topic's are bridged in a straight line and
    would not show, nor would topics that end before it (the demonstration is cut
    to the span every topic covers).
    """
    notes = []
    names = {tm.arms[a]: a for a in arms}
    names.update({key: f"{a}.{c}" for (a, c), key in tm.scalars.items()})
    first = tm.arms[arms[0]]
    for key, (st, _) in streams.items():
        if key == first or len(st) < 3:
            continue
        inside = st[(st >= t_ns[0]) & (st <= t_ns[-1])]
        if len(inside) < 2:
            continue
        steps = np.diff(inside)
        i = int(np.argmax(steps))
        period = float(np.median(np.diff(st)))
        if steps[i] > max(HOLE_FACTOR * period, BRIDGED_GAP * _NS):
            topic = key if isinstance(key, str) else key[0]
            notes.append(
                f"{names.get(key, topic)} ({topic}) has no message for {steps[i] / _NS:.3g} s from "
                f"{(inside[i] - t_ns[0]) / _NS:.3g} s (median period {period / _NS:.3g} s): resampled onto "
                f"{first}, the gap is bridged in a straight line"
            )
    kept, whole = float(t_ns[-1] - t_ns[0]) / _NS, float(base_t[-1] - base_t[0]) / _NS
    if whole - kept > max(HOLE_FACTOR * float(np.median(np.diff(base_t))) / _NS, BRIDGED_GAP):
        notes.append(
            f"the topics cover {kept:.3g} s together of the {whole:.3g} s {first} spans: the demonstration is "
            "cut to that (a topic that starts late or stops early)"
        )
    return tuple(notes)


def read_rosbag2(
    path,
    task=None,
    topics=None,
    arm_topics=None,
    scalar_topics=None,
    stamps="header",
    min_samples=MIN_SAMPLES,
    unit_tolerance=UNIT_TOLERANCE,
):
    """Read demonstrations from rosbag2 (or ROS 1) bags: one bag, one demonstration.

    Parameters
    ----------
    path : str or os.PathLike
        A bag (folder with ``metadata.yaml``, a ``.db3`` / ``.mcap`` file, or a
        ROS 1 ``.bag`` file) or a folder of bags.
    task : Task, optional
        Leader and follower arms; default ``leader`` and ``follower``.
    topics : str or TopicMap or dict, optional
        The topic map (:func:`topic_map`), e.g.
        ``"leader=/psm2/pose,follower=/psm1/pose,follower.grasper=/psm1/jaw"``.
        Without any map, topics are found by name (module notes).
    arm_topics, scalar_topics : dict, optional
        The map as dicts; merged with ``topics``.
    stamps : {"header", "receive"}
        Time from message headers (``Float64`` always uses receive time), or
        the bag's receive time for every topic.
    min_samples, unit_tolerance : optional
        Passed to :class:`~coarm.demonstrations.DemonstrationSet`.

    Returns
    -------
    DemonstrationSet
        Labelled by bag name; ``t`` in seconds since each demonstration's
        first sample, on the stamps of the first leader's pose topic.

    Raises
    ------
    InputError
        Naming the bag and the topic: a missing topic, a wrong message type,
        an empty bag or topic, a bad value (with the message number and stamp).
    CoarmError
        If ``rosbags`` is not installed.
    """
    task = Task() if task is None else task
    _check_stamps(stamps)
    tm = topic_map(topics, arm_topics, scalar_topics)
    check_topic_keys(tm, task.arms)
    demos = []
    for label, bag in rosbag2_bags(path):
        t_ns, poses, scalars, notes = _read_synchronized(bag, task.arms, tm, stamps, unit_tolerance)
        arms = {a: ArmTrajectory(poses[a], {c: v for (arm, c), v in scalars.items() if arm == a}) for a in task.arms}
        t = (t_ns - t_ns[0]) / _NS
        demos.append(Demonstration(label, t, arms, source=bag, notes=notes))
    return DemonstrationSet(demos, task, min_samples=min_samples, unit_tolerance=unit_tolerance)


@dataclass(frozen=True, eq=False)
class BagLeaderStream(LeaderStream):
    """A leader stream read from a bag.

    Its ``time_origin_ns`` is the first stamp (nanoseconds since the epoch):
    give it to :func:`write_follower_output_bag` so the commands carry the
    original stamps (:meth:`~coarm.io.LeaderStream.stamps` gives them in seconds).
    """


def read_rosbag2_leader_stream(path, leaders=("leader",), topics=None, arm_topics=None, stamps="header"):
    """Read a leader stream for ``coarm follow`` from one bag.

    Parameters
    ----------
    path : str or os.PathLike
        One bag.
    leaders : sequence of str
        Leader arm names, as in the model.
    topics, arm_topics : optional
        The topic map, as for :func:`read_rosbag2`; only the leaders' pose
        topics are read (scalar channels in the map are ignored).
    stamps : {"header", "receive"}

    Returns
    -------
    BagLeaderStream
        ``t`` in seconds since ``time_origin_ns``, on the first leader's
        stamps within the span every leader topic covers.
    """
    _check_stamps(stamps)
    leaders = arm_names(leaders)
    bags = rosbag2_bags(path)
    if len(bags) != 1:
        raise InputError(f"holds {len(bags)} bags; a leader stream is one bag", file=os.fspath(path))
    label, bag = bags[0]
    tm = topic_map(topics, arm_topics)
    if tm is not None:
        tm = TopicMap(tm.arms, {})
    t_ns, poses, _, _ = _read_synchronized(bag, leaders, tm, stamps, missing_ok=True)
    states = np.concatenate([poses[a] for a in leaders], axis=1)
    origin = int(t_ns[0])
    return BagLeaderStream(
        t=(t_ns - origin) / _NS, states=states, leaders=leaders, source=bag, lines=None, time_origin_ns=origin
    )


# -- writing --------------------------------------------------------------------------------


@contextlib.contextmanager
def _atomic_bag(path):
    """Yield a temporary bag path beside ``path``; move it onto ``path`` when the block succeeds.

    An existing bag at ``path`` is replaced; anything else there is left alone
    (an error), and a failure leaves nothing behind.
    """
    path = os.path.abspath(os.fspath(path))
    if path.lower().endswith(_BAG_FILES):
        raise InputError(
            "a rosbag2 bag is a folder: give a folder name without .db3/.mcap/.bag (the storage is sqlite3;"
            " write_rosbag2(..., storage='mcap') in Python; ROS 1 .bag files are read, not written)",
            file=path,
        )
    parent = os.path.dirname(path)
    if not os.path.isdir(parent):
        raise InputError(f"cannot write {path}: folder {parent} does not exist")
    if os.path.exists(path) and not (os.path.isdir(path) and (_is_bag_dir(path) or not os.listdir(path))):
        raise InputError("exists and is not a rosbag2 bag; not overwriting it", file=path)
    base = os.path.basename(path)
    tmp = tempfile.mkdtemp(prefix=f".{base}.", suffix=".part", dir=parent)
    try:
        bag = os.path.join(tmp, base)
        yield bag
        old = None
        if os.path.exists(path):
            old = os.path.join(tmp, ".old")
            os.rename(path, old)
        try:
            os.rename(bag, path)
        except OSError:
            if old is not None:
                os.rename(old, path)
            raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _stamps_ns(t, time_origin_ns):
    t = np.asarray(t, dtype=float)
    if t.ndim != 1 or len(t) == 0:
        raise InputError(f"time stamps must be a non-empty 1-D array, got shape {t.shape}")
    bad = np.flatnonzero(~np.isfinite(t))
    if len(bad):
        raise InputError(f"tick {bad[0] + 1}: time {float(t[bad[0]])!r} is not a finite number")
    ns = int(time_origin_ns) + np.rint(t * _NS).astype(np.int64)
    if ns[0] < 0:
        raise InputError(f"time {float(t[0])!r} s is before 1970 and cannot be a bag stamp; give time_origin_ns")
    return ns


def _msg_builders(ts, frame_id):
    T = ts.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]

    def header(ns):
        return Header(stamp=Time(sec=int(ns // _NS), nanosec=int(ns % _NS)), frame_id=frame_id)

    def pose_stamped(ns, p):
        return T["geometry_msgs/msg/PoseStamped"](
            header=header(ns),
            pose=T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
                orientation=T["geometry_msgs/msg/Quaternion"](x=p[4], y=p[5], z=p[6], w=p[3]),
            ),
        )

    def transform_stamped(ns, p, child):
        return T["geometry_msgs/msg/TransformStamped"](
            header=header(ns),
            child_frame_id=child,
            transform=T["geometry_msgs/msg/Transform"](
                translation=T["geometry_msgs/msg/Vector3"](x=p[0], y=p[1], z=p[2]),
                rotation=T["geometry_msgs/msg/Quaternion"](x=p[4], y=p[5], z=p[6], w=p[3]),
            ),
        )

    def joint_state(ns, name, v):
        empty = np.zeros(0, dtype=np.float64)
        return T["sensor_msgs/msg/JointState"](
            header=header(ns), name=[name], position=np.array([v], dtype=np.float64), velocity=empty, effort=empty
        )

    return {
        "pose": pose_stamped,
        "transform": transform_stamped,
        "joint": joint_state,
        "float": lambda v: T["std_msgs/msg/Float64"](data=v),
        "string": lambda s: T["std_msgs/msg/String"](data=s),
    }


def write_rosbag2(
    path,
    t,
    poses,
    scalars=None,
    topics=None,
    arm_topics=None,
    scalar_topics=None,
    storage="sqlite3",
    pose_type="PoseStamped",
    scalar_type="Float64",
    frame_id="",
    time_origin_ns=0,
    extra=None,
):
    """Write arm poses and scalar channels to a new rosbag2 bag, atomically.

    Parameters
    ----------
    path : str or os.PathLike
        The bag folder to create (an existing bag there is replaced).
    t : ndarray, shape (n,)
        Seconds since ``time_origin_ns``; every message of sample ``i`` is
        stamped (header and bag receive time) ``time_origin_ns + round(t[i] * 1e9)``.
    poses : dict of str to ndarray, shape (n, 7)
        ``[x, y, z, qw, qx, qy, qz]`` per sample, by arm.
    scalars : dict, optional
        ``(n,)`` arrays by ``(arm, channel)`` or ``"arm.channel"``.
    topics, arm_topics, scalar_topics : optional
        The topic map (:func:`topic_map`); defaults ``/ARM/pose`` and
        ``/ARM/CHANNEL``.
    storage : {"sqlite3", "mcap"}
    pose_type : {"PoseStamped", "TransformStamped"}
    scalar_type : {"Float64", "JointState"}
        ``JointState`` messages carry one joint named after the channel (or
        the joint the topic map names).
    frame_id : str
        ``header.frame_id`` of every message (``TransformStamped``:
        ``child_frame_id`` is the arm name).
    time_origin_ns : int
        Stamp of ``t = 0``, nanoseconds since the epoch.
    extra : dict of str to sequence, optional
        More topics, one value per sample: floats become ``std_msgs/msg/Float64``,
        strings ``std_msgs/msg/String``.

    Raises
    ------
    InputError
        For inconsistent shapes, non-finite values, a bad option or a path
        that is not a bag and exists.
    """
    if storage not in STORAGES:
        raise InputError(f"storage must be one of {', '.join(STORAGES)}, got {storage!r}")
    if pose_type not in ("PoseStamped", "TransformStamped"):
        raise InputError(f"pose_type must be PoseStamped or TransformStamped, got {pose_type!r}")
    if scalar_type not in ("Float64", "JointState"):
        raise InputError(f"scalar_type must be Float64 or JointState, got {scalar_type!r}")
    ns = _stamps_ns(t, time_origin_ns)
    n = len(ns)
    if np.any(np.diff(ns) <= 0):
        i = int(np.flatnonzero(np.diff(ns) <= 0)[0]) + 1
        raise InputError(f"tick {i + 1}: time stamps must increase strictly (to the nanosecond)")
    scalars = {(k if isinstance(k, tuple) else tuple(str(k).split(".", 1))): v for k, v in (scalars or {}).items()}
    tm = topic_map(topics, arm_topics, scalar_topics) or TopicMap({}, {})
    arm_topic = {a: tm.arms.get(a, f"/{a}/pose") for a in poses}
    scalar_topic = {k: tm.scalars.get(k, (f"/{k[0]}/{k[1]}", None)) for k in scalars}
    used = list(arm_topic.values()) + [t for t, _ in scalar_topic.values()] + list(extra or {})
    if len(set(used)) != len(used):
        dup = next(t for t in used if used.count(t) > 1)
        raise InputError(f"topic {dup} would carry two channels")
    arrays = {}
    for a, p in poses.items():
        p = np.asarray(p, dtype=float)
        if p.shape != (n, POSE_SIZE):
            raise InputError(f"arm {a!r}: poses have shape {p.shape}, expected ({n}, 7)")
        if not np.isfinite(p).all():
            i, c = np.argwhere(~np.isfinite(p))[0]
            raise InputError(f"tick {i + 1}: {a}.{POSE_CHANNELS[c]} is {float(p[i, c])!r}, not a finite number")
        norm = np.linalg.norm(p[:, 3:], axis=1)
        if np.any(norm == 0.0):
            i = int(np.flatnonzero(norm == 0.0)[0])
            raise InputError(f"tick {i + 1}: {a} orientation quaternion is zero")
        p = p.copy()
        # rescale only what is measurably off unit, so unit input is written bit for bit
        p[:, 3:] /= np.where(np.abs(norm - 1.0) > 1e-12, norm, 1.0)[:, None]
        arrays[a] = p
    for k, v in scalars.items():
        v = np.asarray(v, dtype=float)
        if v.shape != (n,):
            raise InputError(f"channel {k[0]}.{k[1]}: shape {v.shape}, expected ({n},)")
        scalars[k] = v
    for topic, values in (extra or {}).items():
        _topic_name(topic, topic)
        if len(values) != n:
            raise InputError(f"topic {topic}: {len(values)} values for {n} samples")

    ros = _ros()
    ts = ros["typestore"]
    build = _msg_builders(ts, str(frame_id))
    plugin = ros["StoragePlugin"].MCAP if storage == "mcap" else ros["StoragePlugin"].SQLITE3
    pose_msgtype = f"geometry_msgs/msg/{pose_type}"
    scalar_msgtype = "std_msgs/msg/Float64" if scalar_type == "Float64" else "sensor_msgs/msg/JointState"
    with _atomic_bag(path) as tmp, ros["Writer"](tmp, version=BAG_VERSION, storage_plugin=plugin) as w:
        channels = []
        for a, p in arrays.items():
            conn = w.add_connection(arm_topic[a], pose_msgtype, typestore=ts)
            if pose_type == "PoseStamped":
                channels.append((conn, pose_msgtype, [build["pose"](ns[i], p[i]) for i in range(n)]))
            else:
                channels.append((conn, pose_msgtype, [build["transform"](ns[i], p[i], a) for i in range(n)]))
        for (a, c), v in scalars.items():
            topic, joint = scalar_topic[(a, c)]
            conn = w.add_connection(topic, scalar_msgtype, typestore=ts)
            if scalar_type == "Float64":
                msgs = [build["float"](float(x)) for x in v]
            else:
                msgs = [build["joint"](ns[i], joint or c, float(v[i])) for i in range(n)]
            channels.append((conn, scalar_msgtype, msgs))
        for topic, values in (extra or {}).items():
            strings = all(isinstance(x, str) for x in values)
            msgtype = "std_msgs/msg/String" if strings else "std_msgs/msg/Float64"
            conn = w.add_connection(_topic_name(topic, topic), msgtype, typestore=ts)
            msgs = [build["string"](x) for x in values] if strings else [build["float"](float(x)) for x in values]
            channels.append((conn, msgtype, msgs))
        # interleaved in time, as a recorder would have stored them
        for i in range(n):
            for conn, msgtype, msgs in channels:
                w.write(conn, int(ns[i]), ts.serialize_cdr(msgs[i], msgtype))


def write_follower_output_bag(
    path,
    columns,
    numbers,
    demo_labels,
    topics=None,
    storage="sqlite3",
    scalar_type="Float64",
    frame_id="",
    time_origin_ns=0,
    diagnostics=True,
):
    """Write ``coarm follow`` output as a bag: the same data as :func:`~coarm.io.write_follower_output_csv`.

    Every follower arm's commanded pose becomes a ``PoseStamped`` topic
    (default ``/ARM/pose``), every scalar channel a ``Float64`` (or
    ``JointState``) topic (default ``/ARM/CHANNEL``), stamped with the tick
    times; with ``diagnostics``, the recognized demonstration, the phases and
    ``nu`` go to :data:`DIAGNOSTIC_TOPICS`.

    Parameters
    ----------
    path : str or os.PathLike
        Bag folder to create.
    columns : list of str
        From :func:`~coarm.io.follower_output_columns`.
    numbers : ndarray, shape (k, len(columns) - 1)
        Every column but ``demo``, in column order.
    demo_labels : sequence of str, length k
    topics : optional
        Topic map for the follower arms and channels (:func:`topic_map`).
    storage, scalar_type, frame_id : optional
        As for :func:`write_rosbag2`.
    time_origin_ns : int
        Stamp of ``t = 0``: the leader stream's
        :attr:`BagLeaderStream.time_origin_ns` when it came from a bag.
    diagnostics : bool
        Also write ``demo``, ``phase``, ``leader_phase`` and ``nu``.
    """
    columns = list(columns)
    numeric = [c for c in columns if c != "demo"]
    numbers = np.asarray(numbers, dtype=float)
    if numbers.ndim != 2 or numbers.shape[1] != len(numeric):
        raise InputError(f"follower output has shape {numbers.shape}, expected (k, {len(numeric)})")
    col = {c: numbers[:, i] for i, c in enumerate(numeric)}
    poses, scalars = {}, {}
    for c in numeric:
        if "." in c:
            arm, channel = c.split(".", 1)
            if channel in POSE_CHANNELS:
                poses.setdefault(arm, None)
            else:
                scalars[(arm, channel)] = col[c]
    for arm in poses:
        poses[arm] = np.stack([col[f"{arm}.{ch}"] for ch in POSE_CHANNELS], axis=1)
    extra = None
    if diagnostics:
        extra = {DIAGNOSTIC_TOPICS["demo"]: [str(x) for x in demo_labels]}
        extra.update({DIAGNOSTIC_TOPICS[k]: col[k] for k in ("phase", "leader_phase", "nu") if k in col})
    write_rosbag2(
        path,
        col["t"],
        poses,
        scalars,
        topics=topics,
        storage=storage,
        scalar_type=scalar_type,
        frame_id=frame_id,
        time_origin_ns=time_origin_ns,
        extra=extra,
    )


def write_demonstrations_rosbag2(
    folder, demos, storage="sqlite3", topics=None, scalar_type="Float64", time_origin_ns=0
):
    """Write a demonstration set as a folder of bags, one per demonstration, named by label.

    Parameters
    ----------
    folder : str or os.PathLike
        Folder to create the bags in (created if missing; its parent must exist).
    demos : DemonstrationSet
    storage, topics, scalar_type, time_origin_ns : optional
        As for :func:`write_rosbag2`; each bag's stamps start at
        ``time_origin_ns`` plus the demonstration's own first time stamp.
    """
    folder = os.fspath(folder)
    for d in demos:
        if not re.match(r"^[A-Za-z0-9_.\-]+$", d.label) or d.label.startswith("."):
            raise InputError(f"demo label {d.label!r} cannot name a bag folder (use letters, digits, _ . -)")
    if not os.path.isdir(folder):
        parent = os.path.dirname(os.path.abspath(folder))
        if not os.path.isdir(parent):
            raise InputError(f"cannot write {folder}: folder {parent} does not exist")
        os.mkdir(folder)
    for d in demos:
        poses = {a: d.arms[a].pose for a in demos.task.arms}
        scalars = {(a, c): d.arms[a].scalars[c] for a in demos.task.arms for c in demos.scalar_channels(a)}
        write_rosbag2(
            os.path.join(folder, d.label),
            d.t,
            poses,
            scalars,
            topics=topics,
            storage=storage,
            scalar_type=scalar_type,
            time_origin_ns=time_origin_ns,
        )
