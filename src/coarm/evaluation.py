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

Where the leader's pose cannot tell the phase (a demonstrated dwell: the leader
holds still while the follower works) the leader phase error is reported
separately: no recognizer can observe it there.
"""

from __future__ import annotations

import math
import time

import numpy as np

from .geometry import quaternion_angle

#: Follower variants scored by :func:`evaluate_suite`: name -> settings changes.
VARIANTS = {
    "coarm": {},
    "paper-speed-law": {"feedforward": False},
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
        ``holding_fraction``, ``tick_us``. Statistics are ``{median, p95, max, n}``.
    """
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
                m = results[variant][name]
                progress(
                    f"{variant:>20} {name:<14} position error median {m['position_error_mm']['median']:.2f} mm, "
                    f"p95 {m['position_error_mm']['p95']:.2f} mm"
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
