"""Benchmarks behind ``coarm bench``: self-contained functions returning plain dicts.

The machine is shared and noisy: every timing is a median and a 99th
percentile over many single calls (:func:`time.perf_counter_ns`), and speed
comparisons are ratios measured in the same run, interleaved block by block.

Follower DMPs:

* :func:`bench_dmp_step` -- the per-tick cost of one follower's DMPs (position,
  orientation, grasper) for every available backend, against the
  ``movement-primitives`` CartesianDMP step (a test-only dependency; reported
  as ``None`` where it is not installed).
"""

from __future__ import annotations

import math
import time

import numpy as np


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
