"""How we know it works (DESIGN §7): metrics of follower runs against ground truth, ablations, baselines.

* :func:`score_run` scores one :class:`~coarm.follower.FollowRun` against the
  :class:`~coarm.scenarios.Execution` it ran on: recognition accuracy where
  demonstrations can be told apart, leader phase error, follower pose error
  against the demonstrated follower at the leader's true phase, overtaking,
  follower speed during operator pauses, the largest per-tick step, latency.
* :func:`evaluate_suite` runs the standard executions through coarm and its
  ablations (``VARIANTS``): the paper's speed law alone, no speed adaptation
  (demo speed: it overtakes), the pose set at the leader's phase instead of a
  DMP (it jumps).
* :func:`recognition_baselines` compares the recognizer with what a user might
  pick instead: a flat nearest-neighbour lookup over all samples, an HMM over
  the last level's nodes (hmmlearn), the paper's memoryless hierarchical search
  (with its brute-force enumeration as well).
* :func:`evaluate_offsets` replays every demonstration with the leader shifted
  by a constant offset (a calibration error) and scores what the follower did.

Where the leader's pose cannot tell the phase (a demonstrated dwell: the leader
holds still while the follower works) the leader phase error is reported
separately: no recognizer can observe it there.
"""

from __future__ import annotations

import math
import time

import numpy as np

from .errors import InputError
from .geometry import quaternion_angle

#: Follower variants scored by :func:`evaluate_suite`: name -> settings changes.
VARIANTS = {
    "coarm": {},
    "paper-speed-law": {"feedforward": False, "catch_up_time": 0.0},
    "no-speed-adaptation": {"speed_adaptation": False},
    "pose-at-phase": {"synthesis": "pose-at-phase"},
}

#: The demonstrated leader moves at least this fast where its pose tells the phase (m/s).
OBSERVABLE_SPEED = 0.005
#: Demonstrations closer than this are not told apart in the recognition accuracy (m).
DISTINCT_DISTANCE = 0.008


def _stats(values, scale=1.0):
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if len(v) == 0:
        return {"median": None, "p95": None, "max": None, "n": 0}
    return {
        "median": float(np.median(v) * scale),
        "p95": float(np.percentile(v, 95) * scale),
        "max": float(np.max(v) * scale),
        "n": int(len(v)),
    }


def distinct_mask(demos, execution, threshold=DISTINCT_DISTANCE):
    """Ticks where the true leader is farther than ``threshold`` from every other demo's leader path.

    Position distance (metres; several leader arms count as one vector). These
    are the ticks where recognition can and must name the right demonstration.

    Returns
    -------
    ndarray of bool, shape (k,)
    """
    from scipy.spatial import cKDTree

    leaders = demos.task.leaders
    cols = np.concatenate([np.arange(7 * a, 7 * a + 3) for a in range(len(leaders))])
    clean = execution.clean_states[:, cols]
    nearest_other = np.full(len(clean), np.inf)
    for j, d in enumerate(demos):
        others = execution.demo != j
        if others.any():
            tree = cKDTree(np.concatenate([d.arms[a].position for a in leaders], axis=1))
            dist, _ = tree.query(clean[others])
            nearest_other[others] = np.minimum(nearest_other[others], dist)
    return nearest_other > threshold


def observable_mask(demos, execution, speed=OBSERVABLE_SPEED):
    """Ticks where the demonstrated leader moves at the true phase (its pose tells the phase).

    Returns
    -------
    ndarray of bool, shape (k,)
    """
    from .scenarios import leader_speed

    out = np.zeros(execution.n_ticks, bool)
    for j in np.unique(execution.demo):
        d = demos[int(j)]
        sel = execution.demo == j
        v = np.interp(execution.phase[sel] * d.duration, d.elapsed, leader_speed(d, demos.task.leaders))
        out[sel] = v >= speed
    return out & ~execution.paused


def _pose_errors(poses, truth):
    """Worst position (m) and orientation (rad) error over follower arms, per tick."""
    n_arms = truth.shape[1] // 7
    pos = np.zeros(len(truth))
    ang = np.zeros(len(truth))
    for a in range(n_arms):
        o = 7 * a
        pos = np.maximum(pos, np.linalg.norm(poses[:, o : o + 3] - truth[:, o : o + 3], axis=1))
        ang = np.maximum(ang, quaternion_angle(poses[:, o + 3 : o + 7], truth[:, o + 3 : o + 7]))
    return pos, ang


def _steps(poses):
    """Largest per-tick position (m) and orientation (rad) step over follower arms, per tick (0 at tick 0)."""
    n_arms = poses.shape[1] // 7
    pos = np.zeros(len(poses))
    ang = np.zeros(len(poses))
    for a in range(n_arms):
        o = 7 * a
        pos[1:] = np.maximum(pos[1:], np.linalg.norm(np.diff(poses[:, o : o + 3], axis=0), axis=1))
        ang[1:] = np.maximum(ang[1:], quaternion_angle(poses[1:, o + 3 : o + 7], poses[:-1, o + 3 : o + 7]))
    return pos, ang


def _check_run_matches(demos, execution, run):
    """Refuse a run of another execution, or an execution of other demonstrations, before any arithmetic."""
    name = getattr(execution, "name", None)
    if tuple(execution.labels) != tuple(demos.labels):
        raise InputError(
            f"execution {name!r} replays demonstrations {', '.join(execution.labels)}, the set holds"
            f" {', '.join(demos.labels)}: score it against the set it was simulated from"
        )
    k, n = len(run.t), execution.n_ticks
    if k != n or not np.array_equal(run.t, execution.t):
        said = f"{k} ticks, execution {name!r} has {n}" if k != n else f"other tick times than execution {name!r}"
        raise InputError(
            f"the run has {said}: score the run of this execution (follower.run(execution.t, execution.states))"
        )
    arms = run.poses.shape[1]
    if arms != len(execution.followers):
        raise InputError(f"the run commands {arms} follower arms, execution {name!r} has {len(execution.followers)}")


def score_run(demos, execution, run, start_exclusion=0.5, switch_exclusion=2.5, pause_settle=0.5):
    """Metrics of one follower run against its execution's ground truth (DESIGN §7).

    Parameters
    ----------
    demos : DemonstrationSet
    execution : coarm.scenarios.Execution
    run : coarm.follower.FollowRun
    start_exclusion : float
        Seconds at the start left out of the error metrics (the window fills).
    switch_exclusion : float
        Seconds from the start of an intent change left out of the error metrics.
    pause_settle : float
        Seconds into a pause after which the follower must be still.

    Returns
    -------
    dict
        ``recognition_accuracy`` (ticks farther than 8 mm from every other demo's
        leader path), ``leader_phase_error`` (where the phase is observable) and
        ``leader_phase_error_all``, ``position_error_mm``, ``orientation_error_deg``,
        ``overtake_max`` (largest ``delta~ - delta_true``), ``pause_speed_mm_s``,
        ``step_max_mm`` / ``step_max_deg``, ``switch`` (after an intent change:
        steps and the final distance to the new demo's follower path),
        ``holding_fraction``, ``tick_us`` (``{median, p99}``, microseconds). Other
        statistics are ``{median, p95, max, n}``.

    Raises
    ------
    InputError
        ``run`` is not a run of ``execution`` (other ticks or other followers),
        or ``execution`` is not one of ``demos``.
    """
    _check_run_matches(demos, execution, run)
    t = execution.t
    truth = execution.follower_state()
    poses = run.states
    pos_err, ang_err = _pose_errors(poses, truth)
    valid = t - t[0] >= start_exclusion
    t_switch = None
    if execution.switching.any():
        t_switch = float(t[np.argmax(execution.switching)])
        valid &= ~((t >= t_switch) & (t < t_switch + switch_exclusion))
    distinct = distinct_mask(demos, execution) & valid
    observable = observable_mask(demos, execution) & valid
    correct = run.recognized_demo == execution.demo
    phase_err = np.abs(run.leader_phase - execution.phase)
    step_pos, step_ang = _steps(poses)
    speed = np.zeros(len(t))
    speed[1:] = step_pos[1:] / np.maximum(np.diff(t), 1e-12)
    settled = np.zeros(len(t), bool)
    if execution.paused.any():
        edges = np.flatnonzero(np.diff(np.concatenate([[0], execution.paused.astype(int), [0]])))
        for a, b in zip(edges[::2], edges[1::2]):
            settled[a:b] = t[a:b] - t[a] >= pause_settle
    overtake = run.phase - execution.phase
    out = {
        "ticks": int(len(t)),
        "duration_s": float(t[-1] - t[0]),
        "recognition_accuracy": float(np.mean(correct[distinct])) if distinct.any() else None,
        "recognition_ticks_scored": int(distinct.sum()),
        "recognition_accuracy_all": float(np.mean(correct[valid])) if valid.any() else None,
        "leader_phase_error": _stats(phase_err[observable & correct]),
        "leader_phase_error_all": _stats(phase_err[valid & correct]),
        "position_error_mm": _stats(pos_err[valid], 1000.0),
        "orientation_error_deg": _stats(ang_err[valid], 180.0 / math.pi),
        "overtake_max": float(np.max(overtake[valid])) if valid.any() else None,
        "pause_speed_mm_s": _stats(speed[settled], 1000.0),
        "step_max_mm": float(np.max(step_pos) * 1000.0),
        "step_max_deg": float(np.degrees(np.max(step_ang))),
        "holding_fraction": float(np.mean(run.status >= 2)),
        "tick_us": {
            "median": float(np.median(run.tick_seconds) * 1e6),
            "p99": float(np.percentile(run.tick_seconds, 99) * 1e6),
        },
    }
    if t_switch is not None:
        window = (t >= t_switch) & (t < t_switch + switch_exclusion)
        after = np.flatnonzero(t >= t_switch + switch_exclusion)
        end = after[0] if len(after) else len(t) - 1
        out["switch"] = {
            "step_max_mm": float(np.max(step_pos[window]) * 1000.0),
            "step_max_deg": float(np.degrees(np.max(step_ang[window]))),
            "position_error_mm_at_end": float(pos_err[end] * 1000.0),
        }
    return out


def evaluate_suite(model, demos, executions=None, variants=None, progress=None):
    """Run executions through coarm and its ablations and score every run.

    Parameters
    ----------
    model : Model
    demos : DemonstrationSet
        The demonstrations the model was fitted to (the ground truth).
    executions : dict of str to Execution, optional
        Default: :func:`coarm.scenarios.standard_executions`.
    variants : dict of str to dict, optional
        Follower settings changes per variant; default :data:`VARIANTS`.
    progress : callable, optional
        ``progress(text)`` after every run.

    Returns
    -------
    results : dict
        ``{variant: {execution: metrics}}``.
    runs : dict
        ``{variant: {execution: FollowRun}}``.
    """
    from .scenarios import standard_executions

    executions = standard_executions(demos) if executions is None else executions
    variants = VARIANTS if variants is None else variants
    results, runs = {}, {}
    for variant, changes in variants.items():
        follower = model.follower(**changes)
        results[variant], runs[variant] = {}, {}
        for name, execution in executions.items():
            run = follower.run(execution.t, execution.states)
            runs[variant][name] = run
            results[variant][name] = score_run(demos, execution, run)
            if progress is not None:
                pos = results[variant][name]["position_error_mm"]  # None where nothing is scored (under 0.5 s)
                progress(
                    f"{variant:>20} {name:<14} position error median {_fmt(pos['median'])} mm, "
                    f"p95 {_fmt(pos['p95'])} mm"
                )
    return results, runs


# -- recognition baselines ------------------------------------------------------------------------


def _windows(model, execution):
    """The recognizer's resampled windows along an execution, with the tick each completes."""
    from .recognition import ObservationWindow

    s = model.settings.recognition
    win = ObservationWindow(s.window, model.sample_period, execution.states.shape[1], s.max_gap)
    windows, ticks = [], []
    for i in range(execution.n_ticks):
        if win.push(execution.t[i], execution.states[i]) and win.ready:
            windows.append(win.window().copy())
            ticks.append(i)
    return np.array(windows), np.array(ticks, dtype=np.int64)


def _score_recognition(demos, execution, ticks, demo, phase, seconds, switch_exclusion=2.5):
    t = execution.t[ticks]
    valid = t - execution.t[0] >= 0.5
    if execution.switching.any():
        t_switch = float(execution.t[np.argmax(execution.switching)])
        valid &= ~((t >= t_switch) & (t < t_switch + switch_exclusion))
    distinct = distinct_mask(demos, execution)[ticks] & valid
    observable = observable_mask(demos, execution)[ticks] & valid
    correct = demo == execution.demo[ticks]
    err = np.abs(phase - execution.phase[ticks])
    return {
        "accuracy": float(np.mean(correct[distinct])) if distinct.any() else None,
        # every tick, where only memory can tell demonstrations that share a path or a rest pose apart
        "accuracy_all": float(np.mean(correct[valid])) if valid.any() else None,
        "phase_error": _stats(err[observable & correct]),
        "latency_us": {"median": float(np.median(seconds) * 1e6), "p99": float(np.percentile(seconds, 99) * 1e6)},
    }


class FlatNearestNeighbour:
    """Baseline: the nearest demonstrated leader sample to the newest observation (no memory, no tree).

    Positions and orientations in one Euclidean space (quaternions scaled by
    the orientation weight, each sample in both hemispheres), searched with a
    scipy cKDTree.
    """

    def __init__(self, model):
        from scipy.spatial import cKDTree

        db = model.database
        self.database = db
        n_arms = db.n_arms
        w_q = db.orientation_weight
        s = db.sample_state.reshape(db.n_samples, n_arms, 7)
        # chord distance |q1 - q2| ~ half the angle for small angles: scale so 1 rad ~ w_q metres
        scaled = np.concatenate([s[:, :, :3], 2.0 * w_q * s[:, :, 3:]], axis=2).reshape(db.n_samples, -1)
        flipped = s.copy()
        flipped[:, :, 3:] *= -1
        flipped = np.concatenate([flipped[:, :, :3], 2.0 * w_q * flipped[:, :, 3:]], axis=2).reshape(db.n_samples, -1)
        self._scale = np.tile(np.r_[1.0, 1.0, 1.0, 2.0 * w_q, 2.0 * w_q, 2.0 * w_q, 2.0 * w_q], n_arms)
        self._tree = cKDTree(np.concatenate([scaled, flipped], axis=0)) if n_arms == 1 else cKDTree(scaled)
        self._m = db.n_samples

    def recognize(self, window):
        """``(demo, time)`` of the nearest sample to ``window[-1]``."""
        _, i = self._tree.query(window[-1] * self._scale)
        i %= self._m
        return int(self.database.sample_demo[i]), float(self.database.sample_elapsed[i])


class PaperRecognizer:
    """Baseline: the paper's memoryless recognition (Section II-B/C).

    The hierarchical search (max-marginals, or the brute-force enumeration of
    the matrix G) gives the leader sequence; the recognized demonstration holds
    most samples of the sequence's nodes; ``t~`` is the sample of that
    demonstration in the last node nearest the newest observation.
    """

    def __init__(self, model, bruteforce=False):
        from .recognition import HierarchicalSearch

        s = model.settings.recognition.replace(search="bruteforce" if bruteforce else "hierarchical")
        self.database = model.database
        self.search = HierarchicalSearch(model.database, s)

    def recognize(self, window):
        db = self.database
        res = self.search.search(window, copy=False)
        votes = np.zeros(db.n_demos)
        for v in res.sequence:
            votes += np.bincount(db.sample_demo[db.node_start[v] : db.node_stop[v]], minlength=db.n_demos)
        j = int(np.argmax(votes))
        last = int(res.sequence[-1])
        idx = np.arange(db.node_start[last], db.node_stop[last])
        idx = idx[db.sample_demo[idx] == j]
        if len(idx) == 0:
            return j, 0.0
        from .geometry import pose_distance

        d = pose_distance(db.sample_state[idx], window[-1], db.position_weight, db.orientation_weight)
        return j, float(db.sample_elapsed[idx[np.argmin(d)]])


class NodeHMM:
    """Baseline: an HMM over the last level's nodes (hmmlearn), decoded over a sliding history.

    States are the last-level nodes, transitions the level's transition graph
    (with the recognizer's floor), emissions isotropic Gaussians at the node
    means (positions and scaled quaternions, as :class:`FlatNearestNeighbour`)
    with a variance from the nodes' spread. Each recognition Viterbi-decodes
    the last ``history`` resampled observations and reads the last state.
    """

    def __init__(self, model, history=25):
        from hmmlearn.hmm import GaussianHMM

        db = model.database
        self.database = db
        lo, hi = int(db.level_offsets[-2]), int(db.level_offsets[-1])
        n = hi - lo
        counts = np.zeros((n, n))
        rows = np.repeat(np.arange(db.n_nodes), np.diff(db.transition_indptr))
        sel = (rows >= lo) & (rows < hi)
        np.add.at(counts, (rows[sel] - lo, db.transition_indices[sel] - lo), db.transition_counts[sel])
        counts += model.settings.recognition.transition_floor * np.maximum(counts.sum(axis=1, keepdims=True), 1.0)
        trans = counts / counts.sum(axis=1, keepdims=True)
        w_q = db.orientation_weight
        self._scale = np.tile(np.r_[1.0, 1.0, 1.0, 2.0 * w_q, 2.0 * w_q, 2.0 * w_q, 2.0 * w_q], db.n_arms)
        means = db.node_mean[lo:hi] * self._scale
        var = max(float(np.median(db.node_spread[lo:hi])) ** 2, 1e-6)
        hmm = GaussianHMM(n_components=n, covariance_type="spherical", init_params="", params="")
        hmm.startprob_ = np.full(n, 1.0 / n)
        hmm.transmat_ = trans
        hmm.means_ = means
        hmm.covars_ = np.full(n, var)
        self._hmm = hmm
        self._lo = lo
        self.history = int(history)

    def recognize(self, observations):
        """``(demo, time)`` from the last ``history`` resampled observations, shape (h, 7 L), oldest first."""
        db = self.database
        y = np.array(observations[-self.history :], dtype=float)
        # the node means have w >= 0: put the observations in their hemisphere
        for a in range(db.n_arms):
            q = slice(7 * a + 3, 7 * a + 7)
            y[:, q] *= np.where(y[:, 7 * a + 3 : 7 * a + 4] < 0, -1.0, 1.0)
        _, states = self._hmm.decode(y * self._scale, algorithm="viterbi")
        v = self._lo + int(states[-1])
        idx = np.arange(db.node_start[v], db.node_stop[v])
        j = int(np.bincount(db.sample_demo[idx], minlength=db.n_demos).argmax())
        from .geometry import pose_distance

        idx = idx[db.sample_demo[idx] == j]
        d = pose_distance(db.sample_state[idx], observations[-1], db.position_weight, db.orientation_weight)
        return j, float(db.sample_elapsed[idx[np.argmin(d)]])


def recognition_baselines(model, demos, executions, include_hmm=True, max_windows=None):
    """Recognition accuracy, phase error and latency of coarm's recognizer and the baselines.

    Parameters
    ----------
    model : Model
    demos : DemonstrationSet
    executions : dict of str to Execution
    include_hmm : bool
        The HMM baseline needs hmmlearn (a test dependency) and is slow.
    max_windows : int, optional
        Recognize at most this many windows per execution (evenly spaced) for the
        slow baselines (brute force, HMM).

    Returns
    -------
    dict
        ``{method: {execution: {accuracy, phase_error, latency_us}}}``.
    """
    from .recognition import Recognizer

    methods = {"flat-nearest-neighbour": FlatNearestNeighbour(model), "paper-hierarchical": PaperRecognizer(model),
               "paper-bruteforce": PaperRecognizer(model, bruteforce=True)}  # fmt: skip
    if include_hmm:
        try:
            methods["hmm-last-level"] = NodeHMM(model)
        except ImportError:
            pass
    out = {"coarm": {}}
    clock = time.perf_counter
    for name, execution in executions.items():
        # coarm's own recognizer, with its memory, tick by tick
        rec = Recognizer(model.database, model.sample_period, model.settings.recognition)
        ticks, demo, phase, seconds = [], [], [], []
        for i in range(execution.n_ticks):
            a = clock()
            r = rec.observe(execution.t[i], execution.states[i])
            b = clock()
            if r.updated:
                ticks.append(i)
                demo.append(r.demo)
                phase.append(r.phase)
                seconds.append(b - a)
        out["coarm"][name] = _score_recognition(
            demos, execution, np.array(ticks), np.array(demo), np.array(phase), np.array(seconds)
        )
        windows, wticks = _windows(model, execution)
        for method, recognizer in methods.items():
            sel = np.arange(len(windows))
            slow = method in ("paper-bruteforce", "hmm-last-level")
            if slow and max_windows and len(sel) > max_windows:
                sel = np.linspace(0, len(windows) - 1, max_windows).astype(int)
            demo = np.empty(len(sel), np.int64)
            phase = np.empty(len(sel))
            seconds = np.empty(len(sel))
            history = isinstance(recognizer, NodeHMM)
            for k, i in enumerate(sel):
                # the HMM decodes the newest samples of the preceding windows: its own history
                given = windows[max(0, i - recognizer.history + 1) : i + 1, -1] if history else windows[i]
                a = clock()
                j, t_demo = recognizer.recognize(given)
                seconds[k] = clock() - a
                demo[k] = j
                phase[k] = t_demo / model.durations[j]
            out.setdefault(method, {})[name] = _score_recognition(demos, execution, wticks[sel], demo, phase, seconds)
    return out


# -- the built-in evaluation (coarm evaluate) -----------------------------------------------------


def _fmt(value, digits=2):
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def suite_table(results):
    """The follower metrics of :func:`evaluate_suite` as a Markdown table (one row per execution and variant)."""
    lines = [
        "| execution | variant | demo correct | phase err med / p95 | position err med / p95 (mm) | "
        "orientation err med (deg) | ahead max | pause speed max (mm/s) | largest step (mm / deg) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    executions = next(iter(results.values())).keys()
    for name in executions:
        for variant, per in results.items():
            if name not in per:
                continue
            m = per[name]
            pe, pos = m["leader_phase_error"], m["position_error_mm"]
            lines.append(
                f"| {name} | {variant} | {_fmt(m['recognition_accuracy'], 3)} | "
                f"{_fmt(pe['median'], 4)} / {_fmt(pe['p95'], 4)} | {_fmt(pos['median'])} / {_fmt(pos['p95'])} | "
                f"{_fmt(m['orientation_error_deg']['median'])} | {_fmt(m['overtake_max'], 4)} | "
                f"{_fmt(m['pause_speed_mm_s']['max'])} | {_fmt(m['step_max_mm'])} / {_fmt(m['step_max_deg'])} |"
            )
    return "\n".join(lines)


def baselines_table(baselines):
    """:func:`recognition_baselines` as a Markdown table (one row per method, over all executions)."""
    lines = [
        "| recognizer | demo correct (distinct) | demo correct (all ticks) | phase err med / p95 "
        "| latency med / p99 (us) |",
        "|---|---|---|---|---|",
    ]
    for method, per in baselines.items():
        acc = [m["accuracy"] for m in per.values() if m["accuracy"] is not None]
        acc_all = [m["accuracy_all"] for m in per.values() if m["accuracy_all"] is not None]
        med = [m["phase_error"]["median"] for m in per.values() if m["phase_error"]["median"] is not None]
        p95 = [m["phase_error"]["p95"] for m in per.values() if m["phase_error"]["p95"] is not None]
        lat = [m["latency_us"]["median"] for m in per.values()]
        lat99 = [m["latency_us"]["p99"] for m in per.values()]
        lines.append(
            f"| {method} | {_fmt(float(np.mean(acc)) if acc else None, 3)} | "
            f"{_fmt(float(np.mean(acc_all)) if acc_all else None, 3)} | "
            f"{_fmt(float(np.median(med)) if med else None, 4)} / {_fmt(float(np.max(p95)) if p95 else None, 4)} | "
            f"{_fmt(float(np.median(lat)), 1)} / {_fmt(float(np.max(lat99)), 1)} |"
        )
    return "\n".join(lines)


def evaluate_builtin(seed=0, quick=False, include_hmm=True, progress=None):
    """``coarm evaluate`` on the built-in peg transfer: the suite, its ablations and the recognition baselines.

    Parameters
    ----------
    seed : int
        Seed of the demonstrations and the simulated operators.
    quick : bool
        Three executions and no HMM, for tests and CI.
    include_hmm : bool
    progress : callable, optional
        ``progress(text)``.

    Returns
    -------
    report : dict
        ``{"task", "seed", "suite": {variant: {execution: metrics}}, "baselines": {...}}``.
    runs : dict
        ``{variant: {execution: FollowRun}}``, and ``executions``, ``demos``, ``model`` for plotting.
    """
    from .model import fit
    from .scenarios import peg_transfer, standard_executions

    demos = peg_transfer(seed=seed)
    model = fit(demos)
    executions = standard_executions(demos, seed=seed)
    if quick:
        executions = {k: executions[k] for k in ("steady", "slow-pauses", "intent-change")}
    results, runs = evaluate_suite(model, demos, executions, progress=progress)
    if progress is not None:
        progress("recognition baselines")
    baselines = recognition_baselines(
        model, demos, executions, include_hmm=include_hmm and not quick, max_windows=100 if quick else 400
    )
    report = {"task": "peg-transfer", "seed": int(seed), "quick": bool(quick), "suite": results,
              "baselines": baselines}  # fmt: skip
    return report, {"runs": runs, "executions": executions, "demos": demos, "model": model}


# -- real recordings: held-out demonstrations against what the other arm actually did ------------
#
# The ground truth of a real recording is the follower arm's own recorded motion. A held-out
# demonstration's leader stream goes through the follower fitted on the other demonstrations, and
# every tick's follower pose is compared with where the recorded follower arm was at that tick. Two
# baselines a user could write in ten lines frame the numbers: the training demonstrations' mean
# follower pose at the same normalized time (told the true duration of the held-out one), and the
# follower pose of the training sample whose leader pose is nearest the current leader pose.

#: Settings changes for real recordings, chosen by physical meaning (not per data set or user).
#: The paper's Discussion notes that cable-driven tools report their orientation poorly and
#: proposes weighting orientation less in the pose distance. On JIGSAWS the held-out surgeon's
#: right tool is within about 1 mm of some training sample's position almost always (median
#: 1.1-1.5 mm per user), but the orientations of those samples differ by 20-28 degrees (median):
#: wrists are held differently by different hands. With the default 0.03 m/rad that costs
#: 10-15 mm of pose distance, and the leader is "unknown" (farther than 2 cm) on 16 % of the ticks;
#: with 0.01 m/rad (1 rad on par with 1 cm, 25 degrees with 4.4 mm) on 1 %.
REAL_DATA_SETTINGS = {"orientation_weight": 0.01}

#: Follower variants of :func:`evaluate_held_out`: name -> settings changes on top of the base
#: settings (fit-time changes, e.g. ``orientation_weight``, fit another model): coarm as it is
#: (one recognized demonstration replayed), with the statistical generalization of
#: :mod:`coarm.generalization`, and with the default settings (orientation weighted 0.03 m/rad).
REAL_VARIANTS = {
    "coarm": {},
    "coarm-blend": {"generalization": "blend"},
    "coarm-default-settings": {"orientation_weight": 0.03},
}

#: Peeling variants: those of :data:`REAL_VARIANTS` and a position-only reading. The two sequences
#: were recorded in different sessions: the active arm's tool frame differs between them by about
#: 174 degrees (about the tool's y axis, consistently: median over the samples within 1 cm of the
#: other sequence's path, spread 9 degrees), and the workspace by about 9 cm (the passive arm's mean
#: positions differ by 87 mm). Orientation is then not comparable across the sessions (weight 0),
#: and a leader within 10 cm of the other session's path is taken as known.
PEELING_VARIANTS = {
    **REAL_VARIANTS,
    "coarm-position-only": {"orientation_weight": 0.0, "unknown_distance": 0.1},
    "coarm-blend-position-only": {"orientation_weight": 0.0, "unknown_distance": 0.1, "generalization": "blend"},
}

#: Names of the two baselines in the results.
BASELINES = ("baseline-mean-pose", "baseline-nearest-sample")


def demonstrated_states(demo, arms, elapsed):
    """Recorded poses of some arms of a demonstration at given times, interpolated.

    Positions are interpolated linearly, orientations by slerp between the
    neighbouring samples; times outside the demonstration are clamped to its ends.

    Parameters
    ----------
    demo : Demonstration
    arms : sequence of str
    elapsed : ndarray, shape (k,)
        Seconds since the demonstration's first sample.

    Returns
    -------
    ndarray, shape (k, 7 len(arms))
    """
    from .geometry import slerp

    te = demo.elapsed
    e = np.clip(np.asarray(elapsed, dtype=float), te[0], te[-1])
    i = np.clip(np.searchsorted(te, e, side="right") - 1, 0, len(te) - 2)
    f = (e - te[i]) / (te[i + 1] - te[i])
    out = []
    for a in arms:
        p = demo.arms[a].pose
        pos = p[i, :3] + f[:, None] * (p[i + 1, :3] - p[i, :3])
        out.append(np.concatenate([pos, slerp(p[i, 3:], p[i + 1, 3:], f)], axis=1))
    return np.concatenate(out, axis=1)


def mean_pose_baseline(train, duration, t):
    """Baseline (a): the training demonstrations' mean follower pose at the same normalized time.

    At tick time ``t`` (normalized ``u = (t - t_0) / duration``, told the true
    duration of the execution) every training demonstration ``j`` gives its
    recorded follower pose at ``u tau_j``; the baseline is their mean: mean
    positions, and per tick the normalized mean of the quaternions flipped into
    the hemisphere of the first demonstration's.

    Parameters
    ----------
    train : DemonstrationSet
    duration : float
        Seconds the execution lasts (its true duration).
    t : ndarray, shape (k,)
        Tick times, seconds.

    Returns
    -------
    ndarray, shape (k, 7 A)
        Follower states, arms in ``train.task.followers`` order.
    """
    arms = train.task.followers
    t = np.asarray(t, dtype=float)
    u = (t - t[0]) / float(duration)
    states = np.stack([demonstrated_states(d, arms, u * d.duration) for d in train])  # (J, k, 7A)
    out = np.empty(states.shape[1:])
    for a in range(len(arms)):
        o = 7 * a
        out[:, o : o + 3] = states[:, :, o : o + 3].mean(axis=0)
        q = states[:, :, o + 3 : o + 7]
        sign = np.where(np.sum(q * q[:1], axis=2) < 0.0, -1.0, 1.0)
        qm = np.sum(q * sign[..., None], axis=0)
        norm = np.linalg.norm(qm, axis=1, keepdims=True)
        # antipodal inputs can cancel: fall back to the first demonstration's orientation
        out[:, o + 3 : o + 7] = np.where(norm > 1e-12, qm / np.maximum(norm, 1e-12), q[0])
    return out


def nearest_sample_baseline(train, leader_states, position_weight=1.0, orientation_weight=0.03, candidates=32):
    """Baseline (b): the follower pose of the training sample whose leader pose is nearest.

    A flat nearest-neighbour lookup over every training sample under the pose
    distance of DESIGN §4.1 (``w_p |dp| + w_q angle``, summed over leader arms),
    no memory. The ``candidates`` nearest in a Euclidean embedding (positions,
    and quaternions of both signs scaled by ``2 w_q``) are re-ranked by the exact
    distance.

    Parameters
    ----------
    train : DemonstrationSet
    leader_states : ndarray, shape (k, 7 L)
        The execution's leader states (finite).
    position_weight : float
        Per metre.
    orientation_weight : float
        Metres per radian.
    candidates : int

    Returns
    -------
    ndarray, shape (k, 7 A)
    """
    from scipy.spatial import cKDTree

    from .geometry import pose_distance

    leaders, followers = train.task.leaders, train.task.followers
    x = np.concatenate([d.state(leaders) for d in train])
    y = np.concatenate([d.state(followers) for d in train])
    n = len(leaders)
    scale = np.tile(np.r_[[position_weight] * 3, [2.0 * orientation_weight] * 4], n)
    # every combination of quaternion signs, so the embedding distance ignores them
    signs = np.array(np.meshgrid(*[[1.0, -1.0]] * n, indexing="ij")).reshape(n, -1).T
    emb = [x * scale * np.concatenate([np.r_[1.0, 1.0, 1.0, [sa] * 4] for sa in s]) for s in signs]
    tree = cKDTree(np.concatenate(emb))
    leader_states = np.asarray(leader_states, dtype=float)
    k = min(int(candidates), len(x))
    _, idx = tree.query(leader_states * scale, k=k)
    idx = np.asarray(idx).reshape(len(leader_states), k) % len(x)
    dist = pose_distance(x[idx], leader_states[:, None, :], position_weight, orientation_weight)
    return y[idx[np.arange(len(idx)), np.argmin(dist, axis=1)]]


def _execution_ticks(demo, rate, max_seconds):
    """Tick times of a held-out demonstration: its own samples, or a uniform grid at ``rate`` Hz."""
    te = demo.elapsed
    end = te[-1] if max_seconds is None else min(te[-1], float(max_seconds))
    if rate is None:
        return te[te <= end + 1e-9]
    return np.arange(0.0, end + 1e-9, 1.0 / float(rate))


def _split_changes(base, changes):
    """Full settings of a variant, and the key of the model it needs (its fit-time sections)."""
    s = base.replace(**changes) if changes else base
    return s, (s.database.to_json(), s.dmp.to_json())


def evaluate_held_out(train, tests, settings=None, variants=None, rate=None, max_seconds=None, progress=None,
                      keep_runs=False):  # fmt: skip
    """Fit on some demonstrations, run others' leader streams through the follower, score every tick.

    Each held-out demonstration's leader stream is fed to the follower at its own
    time stamps (or, with ``rate``, interpolated onto a uniform control-rate
    grid); the follower's poses are compared at every tick with the held-out
    demonstration's recorded follower poses there, next to the two baselines
    (:func:`mean_pose_baseline`, :func:`nearest_sample_baseline` with the
    model's pose distance weights).

    Parameters
    ----------
    train : DemonstrationSet
    tests : sequence of Demonstration
        Same task.
    settings : Settings, optional
        Base settings; default ``Settings().replace(**REAL_DATA_SETTINGS)``.
    variants : dict of str to dict, optional
        Follower variants: settings changes on top of ``settings``; default :data:`REAL_VARIANTS`.
        Fit-time changes fit another model.
    rate : float, optional
        Control rate, Hz (default: the held-out demonstration's own samples).
    max_seconds : float, optional
        Run only the first seconds of each held-out demonstration (the baselines
        are still told its true duration).
    progress : callable, optional
        ``progress(text)`` after every held-out demonstration.
    keep_runs : bool
        Keep every run and the baseline poses in the records (for plots).

    Returns
    -------
    list of dict
        One record per held-out demonstration: ``label``, ``t`` (k,), and
        ``methods`` ``{name: {"position": (k,) m, "orientation": (k,) rad,
        "status": (k,) int8 or None, "tick_seconds": (k,) or None}}``; with
        ``keep_runs`` also ``truth`` (k, 7A), ``runs`` ``{variant: FollowRun}``
        and ``baselines`` ``{name: (k, 7A)}``. The first record also holds
        ``fit_seconds`` ``{variant: seconds}`` (each distinct model once).
    """
    from .model import Settings, fit

    base = Settings().replace(**REAL_DATA_SETTINGS) if settings is None else settings
    variants = REAL_VARIANTS if variants is None else variants
    leaders, followers = train.task.leaders, train.task.followers
    models, fit_seconds, followers_by_variant = {}, {}, {}
    clock = time.perf_counter
    for name, changes in variants.items():
        s, key = _split_changes(base, changes)
        if key not in models:
            a = clock()
            models[key] = fit(train, s)
            fit_seconds[name] = clock() - a
        followers_by_variant[name] = models[key].follower(settings=s.follower, recognition=s.recognition)
    weights = (base.database.position_weight, base.database.orientation_weight)
    records = []
    for demo in tests:
        ticks = _execution_ticks(demo, rate, max_seconds)
        t = demo.t[0] + ticks
        leader = demonstrated_states(demo, leaders, ticks)
        truth = demonstrated_states(demo, followers, ticks)
        rec = {"label": demo.label, "t": t, "methods": {}}
        if keep_runs:
            rec.update(truth=truth, runs={}, baselines={})
        for name, follower in followers_by_variant.items():
            run = follower.run(t, leader)
            pos, ang = _pose_errors(run.states, truth)
            rec["methods"][name] = {"position": pos, "orientation": ang, "status": run.status,
                                    "tick_seconds": run.tick_seconds}  # fmt: skip
            if keep_runs:
                rec["runs"][name] = run
        for name, poses in (
            (BASELINES[0], mean_pose_baseline(train, demo.duration, t)),
            (BASELINES[1], nearest_sample_baseline(train, leader, *weights)),
        ):
            pos, ang = _pose_errors(poses, truth)
            rec["methods"][name] = {"position": pos, "orientation": ang, "status": None, "tick_seconds": None}
            if keep_runs:
                rec["baselines"][name] = poses
        records.append(rec)
        if progress is not None:
            m = rec["methods"]
            progress(f"  {demo.label}: " + ", ".join(
                f"{n} {np.median(v['position']) * 1000:.1f} mm" for n, v in m.items()))  # fmt: skip
    if records:
        records[0]["fit_seconds"] = fit_seconds
    return records


def _error_stats(records, method):
    pos = np.concatenate([r["methods"][method]["position"] for r in records])
    ang = np.concatenate([r["methods"][method]["orientation"] for r in records])
    out = {
        "position_error_mm": {k: v for k, v in _stats(pos, 1000.0).items() if k in ("median", "p95")},
        "orientation_error_deg": {k: v for k, v in _stats(ang, 180.0 / math.pi).items() if k in ("median", "p95")},
        "ticks": int(len(pos)),
    }
    status = [r["methods"][method]["status"] for r in records]
    if status[0] is not None:
        st = np.concatenate(status)
        out["holding_fraction"] = float(np.mean(st >= 2))
        out["status_fraction"] = {
            name: float(np.mean(st == i)) for i, name in enumerate(
                ("starting", "following", "holding-unknown", "holding-missing", "holding-ambiguous"))
        }  # fmt: skip
    return out


def summarize_held_out(records, groups=None):
    """Error statistics per method, per group and overall (ticks pooled).

    Parameters
    ----------
    records : list of dict
        From :func:`evaluate_held_out` (any number of calls, concatenated).
    groups : callable, optional
        ``groups(label) -> str``: the group (e.g. the user) of a held-out
        demonstration; default: each demonstration its own group.

    Returns
    -------
    dict
        ``{"overall": {method: stats}, "groups": {group: {method: stats}}}``,
        stats ``position_error_mm`` and ``orientation_error_deg`` (``median``,
        ``p95``), ``ticks``, and for coarm's variants ``holding_fraction``
        (ticks holding, for any reason) and ``status_fraction``.
    """
    groups = (lambda label: label) if groups is None else groups
    methods = list(records[0]["methods"])
    by_group = {}
    for r in records:
        by_group.setdefault(groups(r["label"]), []).append(r)
    return {
        "overall": {m: _error_stats(records, m) for m in methods},
        "groups": {g: {m: _error_stats(rs, m) for m in methods} for g, rs in sorted(by_group.items())},
    }


def _latency(records, method):
    sec = [r["methods"][method]["tick_seconds"] for r in records if r["methods"][method]["tick_seconds"] is not None]
    if not sec:
        return None
    s = np.concatenate(sec)
    return {"median_us": float(np.median(s) * 1e6), "p99_us": float(np.percentile(s, 99) * 1e6), "ticks": len(s)}


def format_held_out(summary, title=""):
    """The tables of :func:`summarize_held_out` as text: one row per group and method."""
    lines = [title] if title else []
    rows = list(summary["groups"].items()) + [("overall", summary["overall"])]
    gw = max(10, *(len(str(g)) for g, _ in rows))  # groups may be trial labels, e.g. Suturing_D001
    mw = max(26, *(len(m) for _, methods in rows for m in methods))
    head = f"{'group':<{gw}} {'method':<{mw}} {'pos med':>8} {'pos p95':>8} {'ang med':>8} {'ang p95':>8} {'held':>6}"
    lines += [head, "-" * len(head)]
    for g, methods in rows:
        for m, s in methods.items():
            held = f"{s['holding_fraction'] * 100:5.1f}%" if "holding_fraction" in s else "     -"
            p, a = s["position_error_mm"], s["orientation_error_deg"]
            lines.append(
                f"{g:<{gw}} {m:<{mw}} {p['median']:8.1f} {p['p95']:8.1f} {a['median']:8.1f} {a['p95']:8.1f} {held}"
            )
    lines.append("(position error mm, orientation error degrees; median and 95th percentile over ticks)")
    return "\n".join(lines)


def _json_records(records):
    """Per-demonstration medians (the JSON-able part of the records)."""
    out = {}
    for r in records:
        out[r["label"]] = {m: {"position_error_mm_median": float(np.median(v["position"]) * 1000.0),
                               "orientation_error_deg_median": float(np.degrees(np.median(v["orientation"]))),
                               **({"holding_fraction": float(np.mean(v["status"] >= 2))}
                                  if v["status"] is not None else {})}
                           for m, v in r["methods"].items()}  # fmt: skip
    return out


def scale_report(demos, settings, run_demo=0, rate=None):
    """Build time, model size and tick latency of a model fitted to a whole demonstration set.

    Parameters
    ----------
    demos : DemonstrationSet
    settings : Settings
    run_demo : int
        The demonstration whose leader stream is run for the latency (in-sample).
    rate : float, optional
        Control rate of that run, Hz (default: its own samples).

    Returns
    -------
    dict
        ``samples``, ``build_seconds`` (database and DMPs), ``levels``, ``nodes``,
        ``last_level_nodes``, ``model_bytes`` (:meth:`Model.save`), ``tick_us``
        (``median``, ``p99``) and ``ticks``.
    """
    import os
    import tempfile

    from .model import fit

    a = time.perf_counter()
    model = fit(demos, settings)
    build = time.perf_counter() - a
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "model.npz")
        model.save(path)
        size = os.path.getsize(path)
    demo = demos[run_demo]
    ticks = _execution_ticks(demo, rate, None)
    run = model.follower().run(demo.t[0] + ticks, demonstrated_states(demo, demos.task.leaders, ticks))
    info = model.database.describe()
    return {
        "samples": int(demos.n_samples),
        "demos": len(demos),
        "build_seconds": float(build),
        "levels": int(info["levels"]),
        "nodes": int(info["nodes"]),
        "last_level_nodes": int(info["last_level_nodes"]),
        "model_bytes": int(size),
        "tick_us": {
            "median": float(np.median(run.tick_seconds) * 1e6),
            "p99": float(np.percentile(run.tick_seconds, 99) * 1e6),
        },  # fmt: skip
        "ticks": int(len(run.t)),
    }


def read_jigsaws_task(path):
    """A JIGSAWS task folder as the held-out evaluations read it: ``psm_right`` leads, ``psm_left`` follows.

    Parameters
    ----------
    path : str or os.PathLike

    Returns
    -------
    DemonstrationSet
        One demonstration per trial, validated; :class:`InputError` on bad
        input or fewer than two trials (nothing to hold out).
    """
    from .demonstrations import Task
    from .io import read_demonstrations

    demos = read_demonstrations(path, format="jigsaws", task=Task(("psm_right",), ("psm_left",)))
    _need_two_trials(path, len(demos))
    return demos


def _need_two_trials(path, n):
    if n < 2:
        from .errors import InputError

        raise InputError(f"{path}: a held-out evaluation needs at least two trials, found {n}")


def evaluate_jigsaws(path, users=None, max_trials=None, max_seconds=None, settings=None, variants=None, rate=None,
                     scale=True, progress=None, return_runs=False, demos=None):  # fmt: skip
    """Leave-one-user-out on a JIGSAWS task: the right tool leads, the left tool follows.

    For each user, the model is fitted to the other users' trials and every
    trial of the held-out user is run as an execution. Where the folder holds
    one user only (the JIGSAWS Suturing copy here: one expert, five trials) no
    user can be held out, and each trial is held out in turn instead
    (leave-one-trial-out, said in ``protocol``). A held-out trial's ``psm_right`` stream
    (30 Hz, at its own time stamps, or interpolated to ``rate``) leads, and the
    follower's ``psm_left`` poses are compared at every tick with what the
    surgeon's left tool did, next to the baselines (:data:`BASELINES`).

    Parameters
    ----------
    path : str or os.PathLike
        A JIGSAWS task folder, e.g. ``../shared/data/jigsaws/Knot_Tying``.
    users : sequence of str, optional
        Users taking part (default: all present); each is held out in turn.
    max_trials : int, optional
        At most this many trials per user (the first ones), for quick runs.
    max_seconds : float, optional
        Run only the first seconds of each held-out trial.
    settings : Settings, optional
        Default ``Settings().replace(**REAL_DATA_SETTINGS)``.
    variants : dict of str to dict, optional
        Default :data:`REAL_VARIANTS`.
    rate : float, optional
        Control rate, Hz.
    scale : bool
        Also fit the whole set once: build time, model size, tick latency (:func:`scale_report`).
    progress : callable, optional
        ``progress(text)``.
    return_runs : bool
        Also return the per-trial records with runs and baseline poses (for plots).
    demos : DemonstrationSet, optional
        The folder already read (:func:`read_jigsaws_task`; a caller that
        validates its inputs before a long run); default: read ``path``.

    Returns
    -------
    result : dict
        JSON-able: ``data``, ``protocol``, ``settings``, ``variants``,
        ``summary`` (:func:`summarize_held_out`, grouped by user), ``trials``
        (per-trial medians), ``fit_seconds`` (per held-out user or trial), ``latency``
        (per variant, all ticks), ``scale``.
    records : list of dict
        Only with ``return_runs``.
    """
    from .demonstrations import DemonstrationSet
    from .io.jigsaws import jigsaws_user
    from .model import Settings

    base = Settings().replace(**REAL_DATA_SETTINGS) if settings is None else settings
    variants = REAL_VARIANTS if variants is None else variants
    if demos is None:
        demos = read_jigsaws_task(path)
    by_user = {}
    for d in demos:
        by_user.setdefault(jigsaws_user(d.label), []).append(d)
    if users is not None:
        missing = sorted(set(users) - set(by_user))
        if missing:
            from .errors import InputError

            raise InputError(
                f"{path}: no trials of user(s) {', '.join(missing)} (present: {', '.join(sorted(by_user))})"
            )
        by_user = {u: by_user[u] for u in sorted(set(users))}
    if max_trials is not None:
        by_user = {u: ds[: int(max_trials)] for u, ds in by_user.items()}
    selected = DemonstrationSet([d for ds in by_user.values() for d in ds], demos.task)
    _need_two_trials(path, len(selected))
    if len(by_user) >= 2:
        protocol, folds, group_of = "leave-one-user-out", by_user, jigsaws_user
    else:
        # One surgeon only: hold out each trial in turn (the folds are then trials).
        protocol, group_of = "leave-one-trial-out (one user only)", None
        folds = {d.label: [d] for d in selected}
    records, fit_seconds = [], {}
    for held in folds:
        if progress is not None:
            n = sum(len(v) for k, v in folds.items() if k != held)
            progress(f"{'user' if group_of else 'trial'} {held} held out: fitting on {n} trials")
        train = DemonstrationSet([d for k, ds in folds.items() if k != held for d in ds], demos.task)
        recs = evaluate_held_out(train, folds[held], base, variants, rate, max_seconds, progress, return_runs)
        fit_seconds[held] = recs[0].pop("fit_seconds")
        records += recs
    summary = summarize_held_out(records, groups=group_of)
    result = {
        "data": {
            "path": str(path),
            "leaders": ["psm_right"],
            "followers": ["psm_left"],
            "trials": len(selected),
            "users": list(by_user),
            "samples": int(selected.n_samples),
        },  # fmt: skip
        "protocol": f"{protocol}; every tick of every held-out trial; errors against the recorded "
        "psm_left pose at that tick (position mm, full rotation angle degrees), ticks pooled per "
        f"{'user' if group_of else 'trial'} and overall",
        "settings": base.to_dict(),
        "variants": variants,
        "summary": summary,
        "trials": _json_records(records),
        "fit_seconds": fit_seconds,
        "latency": {m: _latency(records, m) for m in variants},
    }
    if scale:
        if progress is not None:
            progress(f"fitting all {len(selected)} trials ({selected.n_samples} samples) for build time and size")
        result["scale"] = scale_report(selected, base, rate=rate)
    return (result, records) if return_runs else result


#: Follower variants of :func:`evaluate_demonstrations`, on coarm's default settings (a user's own
#: recordings: what ``coarm fit`` would make of them, and the blend).
OWN_VARIANTS = {
    "coarm": {},
    "coarm-blend": {"generalization": "blend"},
}


def _describe_set(demos, source):
    """The ``data`` entry of a result: where the demonstrations came from, their arms and size."""
    return {
        "path": source,
        "leaders": list(demos.task.leaders),
        "followers": list(demos.task.followers),
        "demonstrations": len(demos),
        "samples": int(demos.n_samples),
    }


def evaluate_demonstrations(demos, settings=None, variants=None, rate=None, max_seconds=None, progress=None,
                            source=None):  # fmt: skip
    """Leave-one-demonstration-out on any demonstration set: how coarm would follow a new execution.

    Each demonstration is held out in turn: a model is fitted to the others,
    the held-out leader stream (at its own time stamps, or interpolated to
    ``rate``) leads, and the follower's poses are compared at every tick with
    what the held-out demonstration's follower did, next to the baselines
    (:data:`BASELINES`). This is the question a user with recordings of their
    own asks: a new execution by an operator the demonstrations cover.

    Parameters
    ----------
    demos : DemonstrationSet
        At least two demonstrations, each long enough to fit
        (:func:`coarm.model.fit_min_samples`) once the others are the training set.
    settings : Settings, optional
        Default ``Settings()`` (what ``coarm fit`` uses).
    variants : dict of str to dict, optional
        Default :data:`OWN_VARIANTS`.
    rate : float, optional
        Control rate, Hz (default: each held-out demonstration's own samples).
    max_seconds : float, optional
        Run only the first seconds of each held-out demonstration.
    progress : callable, optional
        ``progress(text)``.
    source : str, optional
        Where the demonstrations came from (for the result's ``data``).

    Returns
    -------
    dict
        JSON-able: ``data``, ``protocol``, ``settings``, ``variants``,
        ``summary`` (:func:`summarize_held_out`, one group per demonstration),
        ``trials`` (per-demonstration medians), ``fit_seconds`` (per held-out
        demonstration) and ``latency`` (per variant).

    Raises
    ------
    InputError
        Fewer than two demonstrations (nothing to hold out).
    """
    from .demonstrations import DemonstrationSet
    from .model import Settings

    base = Settings() if settings is None else settings
    variants = OWN_VARIANTS if variants is None else variants
    _need_two_trials(source or "demonstrations", len(demos))
    records, fit_seconds = [], {}
    for held in demos:
        if progress is not None:
            progress(f"{held.label} held out: fitting on {len(demos) - 1} demonstrations")
        train = DemonstrationSet([d for d in demos if d is not held], demos.task)
        recs = evaluate_held_out(train, [held], base, variants, rate, max_seconds, progress)
        fit_seconds[held.label] = recs[0].pop("fit_seconds")
        records += recs
    return {
        "data": _describe_set(demos, source),
        "protocol": "leave-one-demonstration-out; every tick of every held-out demonstration; errors against its "
        f"recorded {', '.join(demos.task.followers)} pose at that tick (position mm, full rotation angle degrees), "
        "ticks pooled per demonstration and overall",
        "settings": base.to_dict(),
        "variants": variants,
        "summary": summarize_held_out(records),
        "trials": _json_records(records),
        "fit_seconds": fit_seconds,
        "latency": {m: _latency(records, m) for m in variants},
    }


def evaluate_replays(demos, settings=None, seed=0, rate=500.0, variants=None, progress=None, source=None):
    """The built-in suite's simulated operators replayed on any demonstrations: how coarm follows real motion.

    One model is fitted to all the demonstrations, and the operators of
    :func:`coarm.scenarios.standard_profiles` (steady; slow with pauses; fast;
    a wandering tempo; sensor noise; a change of intent; all at once) perform
    them, cycling through the set: each leader stream is a recorded leader
    motion time-warped by the operator (interpolated to ``rate``), and the
    ground truth is the same recording's follower at the operator's true phase.
    Unlike :func:`evaluate_demonstrations` (a new execution, held out) this
    asks whether coarm keeps pace with motion it was shown, at other speeds,
    with pauses and noise: on real recordings, where motion is slower, jerkier
    and less repeatable than the built-in task's.

    Parameters
    ----------
    demos : DemonstrationSet
    settings : Settings, optional
        Default ``Settings()`` (what ``coarm fit`` uses).
    seed : int
        Seed of the simulated operators.
    rate : float
        Control rate of the leader streams, Hz.
    variants : dict of str to dict, optional
        Follower settings changes per variant; default :data:`VARIANTS` (coarm and its ablations).
    progress : callable, optional
        ``progress(text)``.
    source : str, optional
        Where the demonstrations came from (for the result's ``data``).

    Returns
    -------
    dict
        JSON-able: ``data``, ``protocol``, ``settings``, ``seed``, ``rate``,
        ``executions`` (per execution: the demonstration replayed, seconds),
        ``skipped`` (operators the recordings cannot host, and why: e.g. a pause
        needs 0.2 s of motion either side) and ``suite``
        (``{variant: {execution: metrics}}``, :func:`score_run`).

    Raises
    ------
    InputError
        No operator can perform the demonstrations.
    """
    from .model import fit
    from .scenarios import standard_executions

    if progress is not None:
        progress(f"fitting on all {len(demos)} demonstrations")
    model = fit(demos, settings)
    skipped = {}
    executions = standard_executions(demos, seed=seed, rate=rate, skipped=skipped)
    if progress is not None:
        for name, why in skipped.items():
            progress(f"{name} left out: {why}")
    if not executions:
        raise InputError(f"{source or 'demonstrations'}: no simulated operator can perform these demonstrations "
                         f"({'; '.join(f'{k}: {v}' for k, v in skipped.items())})")  # fmt: skip
    results, _ = evaluate_suite(model, demos, executions, variants, progress)
    return {
        "data": _describe_set(demos, source),
        "protocol": "in-sample replays: one model fitted to every demonstration; simulated operators (coarm.scenarios."
        "standard_profiles) perform them; errors against the replayed demonstration's follower at the operator's "
        "true phase, leaving out the first 0.5 s and the 2.5 s after an intent change",
        "settings": model.settings.to_dict(),
        "seed": int(seed),
        "rate": float(rate),
        "executions": {
            name: {"demo": demos[int(e.demo[0])].label, "duration_s": float(e.t[-1] - e.t[0])}
            for name, e in executions.items()
        },
        "skipped": skipped,
        "suite": results,
    }


#: Leader offsets of :func:`evaluate_offsets` by default, millimetres (a calibration error of a few mm to 1.5 cm).
OFFSETS_MM = (2.0, 5.0, 10.0, 15.0)


def _check_offsets(offsets_mm):
    """The offsets as a tuple of floats (mm), or :class:`InputError`: finite, positive, below 1 m."""
    try:
        values = tuple(float(v) for v in offsets_mm)
    except (TypeError, ValueError):
        raise InputError(f"offsets: {offsets_mm!r} is not a list of millimetres") from None
    if not values:
        raise InputError("offsets: give at least one offset, in millimetres")
    for v in values:
        if not (math.isfinite(v) and 0.0 < v < 1000.0):
            raise InputError(f"offsets: {v:g} mm is not an offset: each must be above 0 and below 1000 mm")
    return values


def evaluate_offsets(demos, offsets_mm=OFFSETS_MM, settings=None, rate=500.0, seed=0, progress=None, source=None):
    """Every demonstration replayed at 1x with its leader shifted by a constant offset: a calibration error.

    One model is fitted to all the demonstrations; each one is performed by a
    steady 1x operator (:class:`coarm.scenarios.OperatorProfile` defaults) and
    replayed once as it is and once per offset along +x, -x, +y, -y, +z and -z
    of the leader frame (every leader arm shifted alike, orientation as
    recorded), against the demonstrated follower at the operator's true phase
    (:func:`score_run`). The follower's target does not move with the offset:
    a leader off by a few millimetres should still get the follower's task done.

    Parameters
    ----------
    demos : DemonstrationSet
    offsets_mm : sequence of float
        Offsets, millimetres (each above 0 and below 1000); default :data:`OFFSETS_MM`.
    settings : Settings, optional
        Default ``Settings()`` (what ``coarm fit`` uses).
    rate : float
        Control rate of the leader streams, Hz.
    seed : int
        Seed of the simulated operator.
    progress : callable, optional
        ``progress(text)``.
    source : str, optional
        Where the demonstrations came from (for the result's ``data``).

    Returns
    -------
    dict
        JSON-able: ``data``, ``protocol``, ``settings``, ``rate``, ``runs``
        (one per demonstration, offset and direction: ``demo``, ``offset_mm``,
        ``direction``, ``position_error_mm`` ``{median, p95, max, n}``,
        ``overtake_max``, ``holding_fraction``, ``final_phase``: the follower's
        phase at the last tick, where the operator's is 1: how much of the task
        it did) and ``summary`` (per offset, 0 for the unshifted replays:
        ``runs``, ``p95_median_mm``, ``p95_max_mm``, ``overtake_max``,
        ``holding_fraction`` (mean), ``final_phase_median``, ``final_phase_min``).

    Raises
    ------
    InputError
        Offsets that are not positive millimetres below 1 m.
    """
    from .geometry import POSE_SIZE
    from .model import fit
    from .scenarios import OperatorProfile, simulate_operator

    offsets = _check_offsets(offsets_mm)
    if progress is not None:
        progress(f"fitting on all {len(demos)} demonstrations")
    model = fit(demos, settings)
    directions = [(axis, sign, f"{sign_name}{axis_name}") for axis, axis_name in enumerate("xyz")
                  for sign, sign_name in ((1.0, "+"), (-1.0, "-"))]  # fmt: skip
    runs = []
    for j, demo in enumerate(demos):
        e = simulate_operator(demos, j, OperatorProfile(), rate=rate, seed=seed, name=demo.label)
        n_leaders = len(e.leaders)
        cases = [(0.0, None, "none")] + [(mm, (axis, sign), name) for mm in offsets for axis, sign, name in directions]
        if progress is not None:
            progress(f"{demo.label}: {len(cases)} replays ({e.duration:.0f} s each)")
        for mm, shift, name in cases:
            states = e.states.copy()
            if shift is not None:
                axis, sign = shift
                states[:, [POSE_SIZE * a + axis for a in range(n_leaders)]] += sign * mm * 1e-3
            run = model.follower().run(e.t, states)
            m = score_run(demos, e, run)
            runs.append({
                "demo": demo.label, "offset_mm": float(mm), "direction": name,
                "position_error_mm": m["position_error_mm"], "overtake_max": m["overtake_max"],
                "holding_fraction": m["holding_fraction"], "final_phase": float(run.phase[-1]),
            })  # fmt: skip
    summary = {}
    for mm in (0.0, *offsets):
        these = [r for r in runs if r["offset_mm"] == mm]
        p95 = np.array([r["position_error_mm"]["p95"] for r in these])
        summary[f"{mm:g}"] = {
            "runs": len(these),
            "p95_median_mm": float(np.median(p95)),
            "p95_max_mm": float(np.max(p95)),
            "overtake_max": float(max(r["overtake_max"] for r in these)),
            "holding_fraction": float(np.mean([r["holding_fraction"] for r in these])),
            "final_phase_median": float(np.median([r["final_phase"] for r in these])),
            "final_phase_min": float(min(r["final_phase"] for r in these)),
        }
    return {
        "data": _describe_set(demos, source),
        "protocol": "in-sample replays at 1x, the leader shifted by a constant offset along each axis of its frame "
        "(both signs); errors against the demonstrated follower at the operator's true phase, leaving out the "
        "first 0.5 s",
        "settings": model.settings.to_dict(),
        "rate": float(rate),
        "runs": runs,
        "summary": summary,
    }


#: Most new trials :func:`evaluate_new_trials` makes per demonstration (each a fresh seed).
MAX_NEW_TRIALS = 50
#: :func:`evaluate_new_trials`'s reference: the same ring's training follower at the trial's normalized time.
SAME_RING = "reference-same-ring-normalized-time"


def evaluate_new_trials(seed=0, n_trials=3, settings=None, variants=None, rate=500.0, progress=None):
    """The built-in peg transfer performed by new operators: each ring demonstrated again, never seen in training.

    A model is fitted to the four demonstrations of
    :func:`coarm.scenarios.peg_transfer` with ``seed``; the trials to follow
    are the same task demonstrated anew with the seeds ``seed + 1`` ..
    ``seed + n_trials``: the same rings, pegs and shared rest and handover
    poses, but other grasp points and handover point (jitter 0.6-0.8 mm per
    axis), another smooth wander (0.6 mm, 0.6 degrees) and other segment
    timing (within 10 %): what a second operator of the same procedure does.
    Each trial's leader leads at ``rate`` and the follower is scored on every
    tick against that trial's own demonstrated follower, next to the baselines
    (:func:`evaluate_held_out`). Unlike the scenario suite, whose operators
    retrace a demonstrated leader path exactly, this asks how coarm does where
    the leader is a millimetre or two off every demonstration all along.

    Parameters
    ----------
    seed : int
        Seed of the training demonstrations.
    n_trials : int
        New trials per ring, 1 .. :data:`MAX_NEW_TRIALS`.
    settings : Settings, optional
        Default ``Settings()`` (what ``coarm fit`` uses).
    variants : dict of str to dict, optional
        Default :data:`OWN_VARIANTS`.
    rate : float
        Control rate, Hz.
    progress : callable, optional
        ``progress(text)``.

    Returns
    -------
    dict
        JSON-able: ``data``, ``protocol``, ``settings``, ``variants``,
        ``summary`` (:func:`summarize_held_out`, one group per ring, the
        trials pooled), ``trials`` (per trial and ring, medians) and
        ``latency`` (per variant).

    Raises
    ------
    InputError
        ``n_trials`` not a whole number in 1 .. :data:`MAX_NEW_TRIALS`.
    """
    from .model import Settings
    from .scenarios import peg_transfer

    if (
        isinstance(n_trials, bool)
        or not isinstance(n_trials, (int, np.integer))
        or not (1 <= n_trials <= MAX_NEW_TRIALS)
    ):
        raise InputError(f"new trials: {n_trials!r} is not a whole number from 1 to {MAX_NEW_TRIALS}")
    base = Settings() if settings is None else settings
    variants = OWN_VARIANTS if variants is None else variants
    train = peg_transfer(seed=seed)
    records = []
    for k in range(1, int(n_trials) + 1):
        if progress is not None:
            progress(f"trial {k} of {n_trials}: the four rings demonstrated anew (seed {seed + k})")
        trials = peg_transfer(seed=seed + k)
        recs = evaluate_held_out(train, list(trials), base, variants, rate)
        for j, (r, trial) in enumerate(zip(recs, trials)):
            r.pop("fit_seconds", None)
            # a reference no online method has: the training demonstration of the same ring, its time
            # stretched to the trial's duration (told which ring and how long)
            ticks = r["t"] - trial.t[0]
            same = demonstrated_states(train[j], train.task.followers, ticks * train[j].duration / trial.duration)
            pos, ang = _pose_errors(same, demonstrated_states(trial, train.task.followers, ticks))
            r["methods"][SAME_RING] = {"position": pos, "orientation": ang, "status": None, "tick_seconds": None}
            r["label"] = f"{r['label']}/trial-{k}"
        records += recs
    return {
        "data": {
            **_describe_set(train, f"built-in peg transfer, seed {seed}"),
            "trials": int(n_trials),
            "trial_seeds": [seed + k for k in range(1, int(n_trials) + 1)],
        },
        "protocol": f"fit on the built-in peg transfer (seed {seed}); follow the same task demonstrated anew "
        f"({_seeds_text(seed, n_trials)}), each trial's leader at {rate:g} Hz; errors against that trial's "
        "demonstrated follower pose at every tick (position mm, full rotation angle degrees), ticks pooled per "
        "ring and overall",
        "settings": base.to_dict(),
        "variants": variants,
        "rate": float(rate),
        "summary": summarize_held_out(records, groups=lambda label: label.split("/")[0]),
        "trials": _json_records(records),
        "latency": {m: _latency(records, m) for m in variants},
    }


def _seeds_text(seed, n_trials):
    """The new trials' seeds, for the protocol: ``seed 3`` or ``seeds 1..3``."""
    return f"seed {seed + 1}" if n_trials == 1 else f"seeds {seed + 1}..{seed + n_trials}"


def offsets_table(summary):
    """The ``summary`` of :func:`evaluate_offsets` as a Markdown table (one row per offset)."""
    lines = [
        "| leader offset (mm) | runs | position err p95, median / max over runs (mm) | ahead max "
        "| held (mean) | follower phase at the end, median / min |",
        "|---|---|---|---|---|---|",
    ]
    for mm, m in summary.items():
        lines.append(
            f"| {mm} | {m['runs']} | {_fmt(m['p95_median_mm'])} / {_fmt(m['p95_max_mm'])} | "
            f"{_fmt(m['overtake_max'], 4)} | {_fmt(100.0 * m['holding_fraction'], 1)} % | "
            f"{_fmt(m['final_phase_median'], 3)} / {_fmt(m['final_phase_min'], 3)} |"
        )
    return "\n".join(lines)


def read_peeling_sequences(path):
    """The peeling recordings as the held-out evaluation reads them (two sequences at least).

    Parameters
    ----------
    path : str or os.PathLike
        ``proc-data-noObj.mat``.

    Returns
    -------
    DemonstrationSet
        :class:`InputError` on bad input or fewer than two sequences.
    """
    from .io import read_demonstrations

    demos = read_demonstrations(path, format="peeling")
    if len(demos) < 2:
        from .errors import InputError

        raise InputError(f"{path}: the peeling evaluation needs two sequences, the file holds {len(demos)}")
    return demos


def evaluate_peeling(path, settings=None, variants=None, rate=None, max_seconds=None, progress=None,
                     return_runs=False, demos=None):  # fmt: skip
    """Both ways on the peeling recordings: fit on one sequence, run the other; the active arm leads.

    With one training sequence, baseline (a) is that sequence's passive-arm pose
    at the same normalized time.

    Parameters
    ----------
    path : str or os.PathLike
        ``proc-data-noObj.mat``.
    variants : dict of str to dict, optional
        Default :data:`PEELING_VARIANTS`.
    settings, rate, max_seconds, progress, return_runs
        As for :func:`evaluate_jigsaws`.
    demos : DemonstrationSet, optional
        The file already read (:func:`read_peeling_sequences`); default: read ``path``.

    Returns
    -------
    result : dict
        JSON-able: ``data``, ``protocol``, ``settings``, ``variants``, ``summary``
        (grouped by the held-out sequence), ``fit_seconds``, ``latency``.
    records : list of dict
        Only with ``return_runs``.
    """
    from .demonstrations import DemonstrationSet
    from .model import Settings

    base = Settings().replace(**REAL_DATA_SETTINGS) if settings is None else settings
    variants = PEELING_VARIANTS if variants is None else variants
    demos = read_peeling_sequences(path) if demos is None else demos
    records, fit_seconds = [], {}
    for k, held_out in enumerate(demos):
        train = DemonstrationSet([d for j, d in enumerate(demos) if j != k], demos.task)
        if progress is not None:
            progress(f"fit on {', '.join(train.labels)}, run {held_out.label}")
        recs = evaluate_held_out(train, [held_out], base, variants, rate, max_seconds, progress, return_runs)
        fit_seconds[held_out.label] = recs[0].pop("fit_seconds")
        records += recs
    result = {
        "data": {
            "path": str(path),
            "leaders": list(demos.task.leaders),
            "followers": list(demos.task.followers),
            "sequences": demos.labels,
            "durations_s": [float(x) for x in demos.durations],
            "samples": int(demos.n_samples),
        },
        "protocol": "fit on one sequence, run the other (both ways); every tick; errors against the recorded "
        "passive-arm pose at that tick (position mm, full rotation angle degrees); groups are held-out sequences",
        "settings": base.to_dict(),
        "variants": variants,
        "summary": summarize_held_out(records),
        "fit_seconds": fit_seconds,
        "latency": {m: _latency(records, m) for m in variants},
    }
    return (result, records) if return_runs else result
