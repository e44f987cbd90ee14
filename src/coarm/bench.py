"""Benchmarks behind ``coarm bench``: self-contained functions returning plain dicts.

Each benchmark builds what it needs (the built-in peg transfer at paper scale
and ten times that, see :func:`scaled_demonstrations`, unless given a
:class:`~coarm.demonstrations.DemonstrationSet`), measures with
:func:`time.perf_counter_ns` and reports medians and 99th percentiles: the
machine is shared and noisy, so single timings mean little and speed
comparisons are ratios measured in the same run. Every function takes a
``quick`` flag that shrinks the work to a few seconds for tests and CI.

Hierarchical database and recognition:

* :func:`database_build_benchmark` -- build time and peak traced memory at
  paper scale (about 11 000 samples) and 10x.
* :func:`recognition_benchmark` -- per-search latency of the hierarchical search
  on windows taken from noisy, speed-varied executions of the demonstrations.
* :func:`speedup_vs_bruteforce` -- the paper's brute-force enumeration (NumPy,
  the matrix G) against the fast path, same database and windows.
* :func:`pruning_survival` -- how often the pruned search keeps the leaf the
  unpruned search would pick.
* :func:`tree_shape` -- levels, nodes and the phase resolution of the leaves.
* :func:`hdb_benchmarks` -- all of the above as one dict.

Follower DMPs:

* :func:`bench_dmp_step` -- the per-tick cost of one follower's DMPs (position,
  orientation, grasper) for every available backend, against the
  ``movement-primitives`` CartesianDMP step (a test-only dependency; reported
  as ``None`` where it is not installed).
"""

from __future__ import annotations

import dataclasses
import math
import time
import tracemalloc

import numpy as np

from .demonstrations import ArmTrajectory, Demonstration, DemonstrationSet
from .geometry import quaternion_exp, quaternion_product, slerp

#: Paper scale: four demonstrations of about 22 s at 125 Hz (m = 11 135 in the paper).
PAPER_DEMOS = 4
PAPER_RATE = 125.0


# -- synthetic demonstrations ---------------------------------------------------------------------


def _min_jerk(s):
    """Minimum-jerk profile 10 s^3 - 15 s^4 + 6 s^5 on [0, 1]."""
    return s**3 * (10.0 - 15.0 * s + 6.0 * s * s)


def _rotation(axis_angle):
    """Unit quaternion of a rotation vector (radians)."""
    return quaternion_exp(0.5 * np.asarray(axis_angle, dtype=float))


def _via_point_motion(points, quats, move_times, dwell_times, rate):
    """Piecewise minimum-jerk motion through poses, dwelling at each one.

    Parameters
    ----------
    points : ndarray, shape (k, 3)
    quats : ndarray, shape (k, 4)
    move_times : ndarray, shape (k - 1,)
        Seconds to move from pose i to pose i + 1.
    dwell_times : ndarray, shape (k,)
        Seconds to hold pose i before moving on.
    rate : float
        Samples per second.

    Returns
    -------
    pose : ndarray, shape (n, 7)
    """
    pieces = []
    for i in range(len(points)):
        n_dwell = int(round(dwell_times[i] * rate))
        if n_dwell:
            pieces.append(np.tile(np.concatenate([points[i], quats[i]]), (n_dwell, 1)))
        if i + 1 < len(points):
            n_move = max(int(round(move_times[i] * rate)), 2)
            s = _min_jerk(np.arange(n_move) / n_move)
            p = points[i] + s[:, None] * (points[i + 1] - points[i])
            q = slerp(quats[i], quats[i + 1], s)
            pieces.append(np.concatenate([p, q], axis=1))
    return np.concatenate(pieces, axis=0)


def synthetic_demonstrations(n_demos=PAPER_DEMOS, rate=PAPER_RATE, seed=0, noise=1e-4, wobble=1.5e-3):
    """Peg-transfer-like bimanual demonstrations for benchmarks and tests.

    Each demonstration starts and ends at the same rest pose (shared by all
    demonstrations), reaches a ring at its own place (with a tool rotation of
    20-40 degrees), dwells to grasp it, carries it to a handover point shared by
    all demonstrations, dwells there and returns to rest: smooth 3-D motion
    with orientation changes, dwells and shared start/end poses, about 22 s at
    125 Hz per demonstration (four of them give the paper's m of about 11 000).
    The follower mirrors the task on the other side of the board.

    Parameters
    ----------
    n_demos : int
        Number of demonstrations (4 = paper scale, 40 = 10x).
    rate : float
        Samples per second.
    seed : int
        Seed of the ring places, timings and the human wobble.
    noise : float
        Standard deviation of white sensor noise on positions, metres.
    wobble : float
        Amplitude of slow, smooth deviation from the ideal path, metres.

    Returns
    -------
    DemonstrationSet
        Arms ``leader`` and ``follower`` (with a ``grasper`` channel).
    """
    rng = np.random.default_rng(seed)
    rest = np.array([-0.06, 0.0, 0.08])
    handover = np.array([0.0, 0.02, 0.06])
    q_rest = _rotation([0.0, 0.0, 0.0])
    demos = []
    for j in range(n_demos):
        # rings on an arc on the leader's side of the board, ~3 cm apart for 4 demos
        angle = np.pi * (0.2 + 0.6 * (j + rng.uniform(-0.3, 0.3)) / max(n_demos - 1, 1))
        ring = np.array([-0.07 + 0.05 * np.cos(angle), 0.05 * np.sin(angle) - 0.02, 0.02])
        above = ring + np.array([0.0, 0.0, 0.025])
        tilt = np.deg2rad(rng.uniform(20.0, 40.0))
        q_grasp = _rotation([tilt * np.cos(angle), tilt * np.sin(angle), 0.3 * tilt])
        q_hand = _rotation([0.0, np.deg2rad(-30.0), np.deg2rad(15.0)])
        points = np.array([rest, above, ring, above, handover, handover + [0.0, 0.0, 0.015], rest])
        quats = np.array([q_rest, q_grasp, q_grasp, q_grasp, q_hand, q_hand, q_rest])
        speed = rng.uniform(0.85, 1.15)
        move = speed * np.array([3.8, 2.0, 2.0, 4.2, 1.5, 4.2])
        dwell = speed * np.array([1.0, 0.0, 1.2, 0.0, 1.5, 0.0, 1.0])
        leader = _via_point_motion(points, quats, move, dwell, rate)
        n = len(leader)
        t = np.arange(n) / rate
        # slow human wobble: a few random low-frequency sinusoids per axis
        freq = rng.uniform(0.1, 0.6, size=(3, 3))
        phase = rng.uniform(0.0, 2 * np.pi, size=(3, 3))
        amp = wobble * rng.uniform(0.3, 1.0, size=(3, 3)) / 3.0
        drift = np.sum(amp[None] * np.sin(2 * np.pi * freq[None] * t[:, None, None] + phase[None]), axis=2)
        leader[:, :3] += drift + noise * rng.standard_normal((n, 3))
        twist = np.deg2rad(2.0) * np.sin(2 * np.pi * 0.3 * t + j)
        leader[:, 3:] = quaternion_product(leader[:, 3:], _rotation(np.stack([0 * t, 0 * t, twist], 1)))
        # follower: mirror image of the leader through x = 0, and a grasper that closes at the handover
        follower = leader.copy()
        follower[:, 0] *= -1.0
        follower[:, 5:] *= -1.0  # the rotation mirrored through the y-z plane
        grasper = np.where(t > t[-1] * 0.6, 0.1, 0.8)
        arms = {
            "leader": ArmTrajectory(pose=leader),
            "follower": ArmTrajectory(pose=follower, scalars={"grasper": grasper}),
        }
        demos.append(Demonstration(f"ring{j + 1}", t, arms, source="synthetic"))
    return DemonstrationSet(demos)


def execution_windows(
    demonstrations, n_windows, window=3, period=None, speed=(0.5, 2.0), noise=5e-4, angle_noise=None, seed=0
):
    """Sliding windows taken from simulated executions of the demonstrations.

    An operator repeating demonstration ``j`` at speed ``s`` (uniform in
    ``speed``) produces, after resampling to the database's sample period
    ``dt``, leader states at demo times ``tau, tau + s dt, ..., tau + (w - 1) s dt``;
    each is interpolated (positions linearly, orientations by slerp) and then
    disturbed by sensor noise.

    Parameters
    ----------
    demonstrations : DemonstrationSet
    n_windows : int
    window : int
        Samples per window ``w``.
    period : float, optional
        Sample period of the windows (default: the set's sample period).
    speed : (float, float)
        Range of operator speeds relative to the demonstration.
    noise : float
        Standard deviation of position noise per axis, metres.
    angle_noise : float, optional
        Standard deviation of orientation noise per axis, radians (default 0.5 deg).
    seed : int

    Returns
    -------
    windows : ndarray, shape (n_windows, w, 7 L)
    demo : ndarray of int64, shape (n_windows,)
        Demonstration each window was taken from.
    elapsed : ndarray, shape (n_windows,)
        Demo time of the newest sample of each window, seconds.
    """
    rng = np.random.default_rng(seed)
    angle_noise = np.deg2rad(0.5) if angle_noise is None else float(angle_noise)
    period = demonstrations.sample_period if period is None else float(period)
    leaders = demonstrations.task.leaders
    n_arms = len(leaders)
    demo = rng.integers(0, len(demonstrations), n_windows)
    s = rng.uniform(speed[0], speed[1], n_windows)
    out = np.empty((n_windows, window, 7 * n_arms))
    newest = np.empty(n_windows)
    for j in range(len(demonstrations)):
        rows = np.flatnonzero(demo == j)
        if not len(rows):
            continue
        d = demonstrations[j]
        span = (window - 1) * s[rows] * period
        start = rng.uniform(0.0, 1.0, len(rows)) * np.maximum(d.duration - span, 0.0)
        times = start[:, None] + np.arange(window)[None, :] * (s[rows] * period)[:, None]
        times = np.minimum(times, d.duration).reshape(-1)
        newest[rows] = times.reshape(len(rows), window)[:, -1]
        t = d.elapsed
        i = np.clip(np.searchsorted(t, times, side="right") - 1, 0, len(t) - 2)
        f = np.clip((times - t[i]) / (t[i + 1] - t[i]), 0.0, 1.0)
        for a, name in enumerate(leaders):
            pose = d.arms[name].pose
            pos = pose[i, :3] + f[:, None] * (pose[i + 1, :3] - pose[i, :3])
            quat = slerp(pose[i, 3:], pose[i + 1, 3:], f)
            pos = pos + noise * rng.standard_normal(pos.shape)
            quat = quaternion_product(quat, quaternion_exp(0.5 * angle_noise * rng.standard_normal((len(quat), 3))))
            block = np.concatenate([pos, quat], axis=1).reshape(len(rows), window, 7)
            out[rows, :, 7 * a : 7 * a + 7] = block
    return out, demo.astype(np.int64), newest


# -- hierarchical database and recognition benchmarks ---------------------------------------------


def scaled_demonstrations(scale=1, source="peg-transfer"):
    """Benchmark demonstrations at paper scale (``scale = 1``, about 11 000 leader samples) or a multiple.

    Parameters
    ----------
    scale : int
        Multiple of the paper's sample count.
    source : {"peg-transfer", "synthetic"}
        ``"peg-transfer"``: the built-in peg transfer
        (:func:`coarm.scenarios.peg_transfer`); scale ``k`` joins its seeds
        ``0 .. k-1``, as if every ring had been demonstrated ``k`` times.
        ``"synthetic"``: :func:`synthetic_demonstrations` with ``4 k`` rings at
        ``4 k`` places.

    Returns
    -------
    DemonstrationSet
    """
    if source == "synthetic":
        return synthetic_demonstrations(n_demos=PAPER_DEMOS * scale, seed=scale)
    if source != "peg-transfer":
        raise ValueError(f"unknown benchmark source {source!r}: peg-transfer or synthetic")
    from .scenarios import peg_transfer

    if scale == 1:
        return peg_transfer(seed=0)
    sets = [peg_transfer(seed=k) for k in range(scale)]
    demos = [dataclasses.replace(d, label=f"{d.label}-seed{k}") for k, ds in enumerate(sets) for d in ds]
    return DemonstrationSet(demos, sets[0].task)


def _configurations(scales, demonstrations):
    """``(key, demonstration set)`` per scale; a given set is scale 1 only."""
    if isinstance(demonstrations, DemonstrationSet):
        return [("1x", demonstrations)]
    source = "peg-transfer" if demonstrations is None else demonstrations
    return [(f"{scale}x", scaled_demonstrations(scale, source)) for scale in scales]


def _percentiles_us(ns):
    ns = np.asarray(ns, dtype=float)
    return {"median": float(np.median(ns) / 1e3), "p99": float(np.percentile(ns, 99) / 1e3), "n": int(len(ns))}


def tree_shape(database):
    """Shape of a database and how finely its leaves resolve the phase.

    Returns
    -------
    dict
        :meth:`~coarm.database.HierarchicalDatabase.describe` plus
        ``leaf_phase_span``: for every run of consecutive samples of one
        demonstration inside one last-level node, its duration as a fraction of
        the demonstration's (median and 90th percentile over runs, and the
        median weighted by samples: dwells make long runs whatever the leaf size).
    """
    info = database.describe()
    last = database.level_nodes(-1)
    node = np.empty(database.n_samples, np.int64)
    node[database.sample_original] = database.sample_nodes(-1)
    demo = np.empty(database.n_samples, np.int64)
    demo[database.sample_original] = database.sample_demo
    elapsed = np.empty(database.n_samples)
    elapsed[database.sample_original] = database.sample_elapsed
    # runs: maximal stretches of input order with one demo and one last-level node
    new_run = np.ones(database.n_samples, bool)
    new_run[1:] = (node[1:] != node[:-1]) | (demo[1:] != demo[:-1])
    starts = np.flatnonzero(new_run)
    ends = np.concatenate([starts[1:], [database.n_samples]]) - 1
    span = (elapsed[ends] - elapsed[starts]) / database.demo_durations[demo[starts]]
    size = ends - starts + 1
    order = np.argsort(span)
    weighted = span[order][np.searchsorted(np.cumsum(size[order]), 0.5 * size.sum())]
    info["leaf_phase_span"] = {
        "median": float(np.median(span)),
        "p90": float(np.percentile(span, 90)),
        "sample_weighted_median": float(weighted),
    }
    info["last_level_range"] = [last.start, last.stop]
    return info


def database_build_benchmark(scales=(1, 10), repeats=5, quick=False, demonstrations=None, settings=None):
    """Build time and peak memory of the hierarchical database.

    Parameters
    ----------
    scales : sequence of int
        1 = paper scale (about 11 000 samples), 10 = ten times the samples
        (see :func:`scaled_demonstrations`).
    repeats : int
        Builds timed per scale; the median is reported.
    quick : bool
        Paper scale only, two builds.
    demonstrations : DemonstrationSet or str, optional
        A set to measure (then scale 1 only), or the source of
        :func:`scaled_demonstrations` (default ``"peg-transfer"``).
    settings : DatabaseSettings, optional

    Returns
    -------
    dict
        Per scale (``"1x"``, ``"10x"``): ``samples``, ``build_s`` {median, min},
        ``peak_mib`` (tracemalloc peak of one build, inputs excluded),
        ``bytes_per_sample``, ``levels``, ``last_level_nodes``.
    """
    from .database import database_from_demonstrations

    if quick:
        scales, repeats = (1,), 2
    out = {}
    for key, demos in _configurations(scales, demonstrations):
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            db = database_from_demonstrations(demos, settings)
            times.append(time.perf_counter() - t0)
        tracemalloc.start()
        database_from_demonstrations(demos, settings)
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        out[key] = {
            "samples": db.n_samples,
            "build_s": {"median": float(np.median(times)), "min": float(np.min(times))},
            "peak_mib": peak / 2**20,
            "bytes_per_sample": peak / db.n_samples,
            "levels": db.n_levels,
            "last_level_nodes": len(db.level_nodes(-1)),
        }
    return out


def recognition_benchmark(scales=(1, 10), window=3, n_windows=5000, quick=False, demonstrations=None, settings=None):
    """Latency of one hierarchical search (the call the online recognizer makes every tick).

    Windows come from :func:`execution_windows` (operator speed 0.5-2x, noise
    0.5 mm / 0.5 deg). Each call is timed alone with ``perf_counter_ns``.

    Parameters
    ----------
    scales : sequence of int
    window : int
    n_windows : int
    quick : bool
        Paper scale only, 300 windows.
    demonstrations : DemonstrationSet or str, optional
        A set to measure (then scale 1 only), or the source of
        :func:`scaled_demonstrations` (default ``"peg-transfer"``).
    settings : RecognitionSettings, optional
        ``window`` overrides its window.

    Returns
    -------
    dict
        Per scale: ``recognition_us`` {median, p99, n}, ``backend``,
        ``kept_nodes`` (median over windows of the nodes kept on all levels),
        ``last_level_nodes``.
    """
    from .database import database_from_demonstrations
    from .recognition import HierarchicalSearch, RecognitionSettings

    if quick:
        scales, n_windows = (1,), 300
    settings = (RecognitionSettings() if settings is None else settings).replace(window=window)
    out = {}
    for key, demos in _configurations(scales, demonstrations):
        db = database_from_demonstrations(demos)
        search = HierarchicalSearch(db, settings)
        windows, _, _ = execution_windows(demos, n_windows, window=window, seed=100)
        for w in windows[:20]:
            search.search(w)
        ns = np.empty(n_windows)
        kept = np.empty(n_windows)
        clock = time.perf_counter_ns
        for k, w in enumerate(windows):
            t0 = clock()
            result = search.search(w)
            ns[k] = clock() - t0
            kept[k] = result._counts.sum()
        out[key] = {
            "recognition_us": _percentiles_us(ns),
            "backend": search.backend,
            "kept_nodes": float(np.median(kept)),
            "last_level_nodes": len(db.level_nodes(-1)),
        }
    return out


def _bruteforce_sequences(db, result, first_level, w):
    """Number of sequences the brute-force search scores for a window: sum over levels of n_l^w."""
    total = 0
    for level in range(first_level, db.n_levels + 1):
        if level == first_level:
            n = int(db.level_offsets[level] - db.level_offsets[level - 1])
        else:
            n = int(db.node_child_count[result.kept_at_level(level - 1)].sum())
        total += n**w
    return total


def speedup_vs_bruteforce(
    scales=(1, 10), windows=(3, 5), n_windows=40, budget_s=30.0, quick=False, demonstrations=None
):
    """The paper's brute-force enumeration (NumPy) against the fast path, same database and windows.

    Both searches keep exactly the same nodes (tests/test_recognition.py), so
    they do the same work in two ways. For each window the fast path (default
    backend) is timed as the median of 20 calls and the brute force once, in
    the same run. The brute force costs a few ns per scored sequence and
    scores ``sum_l n_l^w`` of them (known exactly from the fast search, which
    considers the same nodes), which at 10x scale and ``w = 5`` can reach
    minutes per window: windows are measured cheapest first until the next
    one is predicted (from its sequence count and the measured ns per
    sequence) to overrun ``budget_s``. The measured median is therefore a
    lower bound when not every window was measured; ``estimated_speedup_all``
    models the rest.

    Parameters
    ----------
    scales : sequence of int
    windows : sequence of int
        Window lengths ``w``.
    n_windows : int
        Windows per configuration.
    budget_s : float
        Brute-force seconds per configuration.
    quick : bool
        Paper scale, 6 windows, 3 s budget.
    demonstrations : DemonstrationSet or str, optional
        A set to measure (then scale 1 only), or the source of
        :func:`scaled_demonstrations` (default ``"peg-transfer"``).

    Returns
    -------
    dict
        ``"{scale}x_w{w}"``: ``speedup`` (median over measured windows of brute
        time / fast time), ``measured_windows``, ``bruteforce_ms`` and
        ``fast_us`` (medians over measured windows), also ``numpy_maxmarginal_speedup``
        (brute force / the NumPy max-marginal reference), ``sequences`` (median
        sequences per window, all windows), ``ns_per_sequence``, and
        ``estimated_speedup_all`` (every window, measured or modelled).
    """
    from .database import database_from_demonstrations
    from .recognition import HierarchicalSearch, RecognitionSettings

    if quick:
        scales, n_windows, budget_s = (1,), 6, 3.0
    out = {}
    clock = time.perf_counter_ns
    for key, demos in _configurations(scales, demonstrations):
        db = database_from_demonstrations(demos)
        for w in windows:
            settings = RecognitionSettings(window=w)
            fast = HierarchicalSearch(db, settings)
            reference = HierarchicalSearch(db, settings.replace(backend="numpy"))
            brute = HierarchicalSearch(db, settings.replace(search="bruteforce"))
            wins, _, _ = execution_windows(demos, n_windows, window=w, seed=200)
            fast_ns, seqs = [], []
            for win in wins:
                fast.search(win)
                times = []
                for _ in range(20):
                    t0 = clock()
                    result = fast.search(win)
                    times.append(clock() - t0)
                fast_ns.append(np.median(times))
                seqs.append(_bruteforce_sequences(db, result, fast.first_level, w))
            spent, ns_per_seq = 0.0, 10.0
            measured, brute_ns, ref_ns, measured_seq = [], [], [], []
            # cheapest windows first, so the budget measures as many as it can; the
            # measured median is then biased low (cheap windows gain least)
            for k in np.argsort(seqs, kind="stable"):
                win = wins[k]
                predicted = seqs[k] * ns_per_seq * 1e-9
                if measured and predicted > budget_s - spent:
                    break
                t0 = clock()
                brute.search(win)
                dt = clock() - t0
                t0 = clock()
                reference.search(win)
                ref_ns.append(clock() - t0)
                spent += dt * 1e-9
                measured.append(int(k))
                brute_ns.append(dt)
                measured_seq.append(seqs[k])
                ns_per_seq = float(np.sum(brute_ns) / np.sum(measured_seq))
                if spent > budget_s:
                    break
            fast_ns = np.array(fast_ns)
            brute_ns = np.array(brute_ns, dtype=float)
            ratio = brute_ns / fast_ns[measured]
            modelled = np.array(seqs, dtype=float) * ns_per_seq / fast_ns
            modelled[measured] = ratio
            out[f"{key}_w{w}"] = {
                "speedup": float(np.median(ratio)),
                "numpy_maxmarginal_speedup": float(np.median(brute_ns / np.array(ref_ns, dtype=float))),
                "measured_windows": len(measured),
                "windows": len(wins),
                "bruteforce_ms": float(np.median(brute_ns) / 1e6),
                "fast_us": float(np.median(fast_ns[measured]) / 1e3),
                "sequences": float(np.median(seqs)),
                "ns_per_sequence": ns_per_seq,
                "estimated_speedup_all": float(np.median(modelled)),
                "backend": fast.backend,
            }
    return out


def pruning_survival(
    scales=(1, 10), n_windows=3000, allowances=(0.0, 0.25, 0.5, 1.0, 2.0), quick=False, demonstrations=None
):
    """How often the pruned hierarchical search keeps the right leaf.

    The reference is the unpruned search: every last-level node considered
    (``first_level`` = the last level), the exact best sequence over the leaves.
    For each allowance: ``best_leaf_kept`` (the reference's newest node is among
    the kept last-level nodes), ``same_sequence`` (the hierarchical leader
    sequence equals the reference's), ``nearest_leaf_kept`` (the last-level node
    whose mean is nearest the newest observation is kept), the search latency
    and the nodes kept over all levels.

    Returns
    -------
    dict
        ``"{scale}x"`` -> ``"allowance={a}"`` -> rates and latency.
    """
    from .database import database_from_demonstrations
    from .geometry import pose_distance
    from .recognition import HierarchicalSearch, RecognitionSettings

    if quick:
        scales, n_windows, allowances = (1,), 200, (0.0, 1.0)
    out = {}
    clock = time.perf_counter_ns
    for key, demos in _configurations(scales, demonstrations):
        db = database_from_demonstrations(demos)
        windows, _, _ = execution_windows(demos, n_windows, seed=300)
        flat = HierarchicalSearch(db, RecognitionSettings(first_level=db.n_levels, cutoff=0.0))
        reference = np.array([flat.search(w).sequence for w in windows])
        last = np.arange(db.level_offsets[-2], db.level_offsets[-1])
        nearest = np.array(
            [last[np.argmin(pose_distance(w[-1], db.node_mean[last], db.position_weight, db.orientation_weight))]
             for w in windows]
        )  # fmt: skip
        rows = {}
        for allowance in allowances:
            search = HierarchicalSearch(db, RecognitionSettings(allowance=allowance))
            kept_best = same = kept_near = 0
            ns, kept = np.empty(n_windows), np.empty(n_windows)
            for k, w in enumerate(windows):
                t0 = clock()
                result = search.search(w)
                ns[k] = clock() - t0
                kept[k] = result._counts.sum()
                in_kept = np.isin([reference[k, -1], nearest[k]], result.kept)
                kept_best += bool(in_kept[0])
                kept_near += bool(in_kept[1])
                same += bool(np.array_equal(result.sequence, reference[k]))
            rows[f"allowance={allowance:g}"] = {
                "best_leaf_kept": kept_best / n_windows,
                "same_sequence": same / n_windows,
                "nearest_leaf_kept": kept_near / n_windows,
                "recognition_us": _percentiles_us(ns),
                "kept_nodes": float(np.median(kept)),
            }
        out[key] = rows
    return out


def hdb_benchmarks(quick=False, demonstrations=None):
    """Every database and recognition benchmark of this module, as one dict for ``coarm bench``.

    Parameters
    ----------
    quick : bool
        A few seconds in all (paper scale only, few windows).
    demonstrations : DemonstrationSet or str, optional
        See :func:`database_build_benchmark`.
    """
    from .database import database_from_demonstrations

    shapes = {}
    for key, demos in _configurations((1,) if quick else (1, 10), demonstrations):
        shape = tree_shape(database_from_demonstrations(demos))
        shape.pop("per_level")
        shapes[key] = shape
    return {
        "tree_shape": shapes,
        "database_build": database_build_benchmark(quick=quick, demonstrations=demonstrations),
        "recognition": recognition_benchmark(quick=quick, demonstrations=demonstrations),
        "speedup_vs_bruteforce": speedup_vs_bruteforce(quick=quick, demonstrations=demonstrations),
        "pruning_survival": pruning_survival(quick=quick, demonstrations=demonstrations),
    }


# -- follower DMPs -------------------------------------------------------------------------------


def _dmp_bench_demos(duration=20.0, rate=125.0):
    """One smooth follower demonstration (10 cm reaches, tens of degrees, a grasper) and a leader."""
    from .demonstrations import ArmTrajectory, Demonstration, DemonstrationSet
    from .geometry import quaternion_exp, quaternion_product

    t = np.arange(int(round(duration * rate)) + 1) / rate
    u = t / duration
    position = 0.05 * np.stack([np.sin(2 * np.pi * u), np.sin(4 * np.pi * u), 1.0 - np.cos(2 * np.pi * u)], axis=1)
    angle = np.radians(30.0) * np.sin(2 * np.pi * u)
    q = quaternion_product(
        quaternion_exp(0.5 * angle[:, None] * np.array([0.0, 0.6, 0.8])), np.array([0.9, 0.1, -0.3, 0.2]) / 0.995
    )
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    grasper = 0.45 * (1.0 - np.cos(6 * np.pi * u))
    follower = ArmTrajectory(pose=np.concatenate([position, q], axis=1), scalars={"grasper": grasper})
    leader = ArmTrajectory(pose=np.concatenate([position[::-1], q], axis=1))
    return DemonstrationSet([Demonstration("bench", t, {"leader": leader, "follower": follower})])


def _stats_us(ns):
    ns = np.asarray(ns, dtype=float)
    return {"median": float(np.median(ns) / 1e3), "p99": float(np.percentile(ns, 99) / 1e3)}


def bench_dmp_step(n_ticks=20000, dt=0.008, block=500, quick=False):
    """Per-tick latency of the follower DMPs, and the speed-up over movement-primitives.

    One follower arm (3 position DMPs, a quaternion DMP, a grasper DMP), 20 s
    demonstration, stepped at ``dt`` with ``nu = 1``; each timed call is one
    :meth:`~coarm.dmp.DMPIntegrator.step` plus reading the pose and velocity
    into preallocated arrays. The reference is ``CartesianDMP.step`` of
    movement-primitives (position and orientation only, no grasper) with the
    same number of basis functions and ``int_dt = dt``, i.e. one Euler substep
    of its quaternion DMP per tick like ours (its default ``int_dt = 0.001``
    would take 8 substeps at 125 Hz and look 4x slower still). Both run in
    alternating blocks of ``block`` ticks in the same process.

    Parameters
    ----------
    n_ticks : int
        Timed ticks per implementation.
    dt : float
        Tick, seconds.
    block : int
        Ticks per block in the interleaving.
    quick : bool
        A few thousand ticks only (tests, CI).

    Returns
    -------
    dict
        ``dmp_step_us`` {median, p99} and ``dmp_speedup_vs_movement_primitives``
        (its median / ours) for the default backend, ``dmp_backend``; the same
        for every backend under ``dmp_step_us_by_backend`` and
        ``dmp_speedup_by_backend``; ``movement_primitives_step_us``; and
        ``dmp_settings`` (n_basis, dt).
    """
    from .compiled import HAVE_NUMBA, resolve_backend
    from .dmp import DMPIntegrator, DMPSettings, fit_follower_dmps

    if quick:
        n_ticks, block = min(n_ticks, 3000), min(block, 300)
    demos = _dmp_bench_demos()
    dmps = fit_follower_dmps(demos)
    n_basis = int(dmps.n_basis[0])
    n_demo_ticks = int(dmps.duration[0] / dt)
    backends = ["numba", "numpy"] if HAVE_NUMBA else ["numpy"]

    runners = {}
    for backend in backends:
        integ = DMPIntegrator(dmps, DMPSettings(backend=backend))
        pose = np.empty((1, 7))
        velocity = np.empty((1, 6))
        runners[backend] = _ours(integ, dt, pose, velocity, n_demo_ticks)

    reference = _movement_primitives_runner(demos, n_basis, dt, n_demo_ticks)
    if reference is not None:
        runners["movement_primitives"] = reference

    samples = {name: [] for name in runners}
    done = 0
    while done < n_ticks:
        count = min(block, n_ticks - done)
        for name, run in runners.items():
            samples[name].extend(run(count))
        done += count

    by_backend = {b: _stats_us(samples[b]) for b in backends}
    mp_stats = _stats_us(samples["movement_primitives"]) if reference is not None else None
    speedups = {b: (None if mp_stats is None else mp_stats["median"] / by_backend[b]["median"]) for b in backends}
    default = resolve_backend("auto")
    return {
        "dmp_step_us": by_backend[default],
        "dmp_speedup_vs_movement_primitives": speedups[default],
        "dmp_backend": default,
        "dmp_step_us_by_backend": by_backend,
        "dmp_speedup_by_backend": speedups,
        "movement_primitives_step_us": mp_stats,
        "dmp_settings": {"n_basis": n_basis, "dt": dt, "ticks": n_ticks},
    }


def _ours(integ, dt, pose, velocity, n_demo_ticks):
    clock = time.perf_counter_ns
    state = {"tick": 0}

    def run(count):
        out = []
        for _ in range(count):
            if state["tick"] >= n_demo_ticks:
                integ.reset(0)
                state["tick"] = 0
            t0 = clock()
            integ.step(dt, 1.0)
            integ.read_pose(pose)
            integ.read_velocity(velocity)
            out.append(clock() - t0)
            state["tick"] += 1
        return out

    return run


def _movement_primitives_runner(demos, n_basis, dt, n_demo_ticks):
    try:
        from movement_primitives.dmp import CartesianDMP
    except ImportError:  # test-only dependency (with pytransform3d)
        return None
    demo = demos[0]
    t = demo.t.copy()
    pose = demo.arms["follower"].pose.copy()
    dmp = CartesianDMP(execution_time=float(t[-1]), dt=dt, n_weights_per_dim=n_basis, int_dt=dt)
    dmp.imitate(t, pose.copy())
    dmp.configure(start_y=pose[0].copy(), goal_y=pose[-1].copy())
    clock = time.perf_counter_ns
    state = {"tick": math.inf}

    def run(count):
        out = []
        for _ in range(count):
            if state["tick"] >= n_demo_ticks:
                dmp.reset()
                state["y"], state["yd"] = pose[0].copy(), np.zeros(6)
                state["tick"] = 0
            t0 = clock()
            state["y"], state["yd"] = dmp.step(state["y"], state["yd"])
            out.append(clock() - t0)
            state["tick"] += 1
        return out

    return run
