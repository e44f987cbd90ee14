"""Figures of demonstrations, recognition, speed adaptation, intent change, metrics and latency.

Each function takes the objects coarm already has (a fitted
:class:`~coarm.model.Model`, a :class:`~coarm.demonstrations.DemonstrationSet`,
a simulated :class:`~coarm.scenarios.Execution`, a
:class:`~coarm.follower.FollowRun`, the metrics of
:func:`~coarm.evaluation.evaluate_suite`) and writes one PNG, atomically
(:func:`coarm.io.atomic_path`: never a partial file), returning its path.

* :func:`plot_database`: the paper's Fig. 6, demonstrated leader and follower
  paths with the last level's node means.
* :func:`plot_recognition`: Fig. 7, the leader along an execution and the
  recognized leader sequences' last nodes.
* :func:`plot_speed_adaptation`: Fig. 8, phases, their difference, the speed
  factor and a follower coordinate, with the ablations overlaid.
* :func:`plot_intent_change`: Fig. 9, a change of the recognized demonstration.
* :func:`plot_metrics`: the evaluation suite's variants side by side.
* :func:`plot_latency`: per-tick latency distributions.

The figures are drawn on :class:`matplotlib.figure.Figure` objects with an Agg
canvas of their own: nothing here touches pyplot's global state, so a user's
interactive session (and its backend) is left alone. Positions are shown in
millimetres. A demonstration has the same colour in every figure
(:func:`demonstration_colors`), a follower variant likewise (:data:`VARIANT_COLORS`).
Import this module only where figures are made: it loads matplotlib.
"""

from __future__ import annotations

import math
import os

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import LinearSegmentedColormap
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from .errors import InputError, SettingsError
from .evaluation import DISTINCT_DISTANCE, distinct_mask
from .io import atomic_path

#: Demonstration colours, in demonstration order (then cycling through lighter shades).
#: Red, black and yellow are kept free: they mark node means, the true
#: demonstration, the leader's phase and the in-sync follower target.
DEMO_PALETTE = (
    "#1f77b4",  # blue
    "#ff7f0e",  # orange
    "#2ca02c",  # green
    "#9467bd",  # purple
    "#8c564b",  # brown
    "#e377c2",  # pink
    "#17becf",  # cyan
    "#7f7f7f",  # grey
    "#aec7e8",
    "#ffbb78",
    "#98df8a",
    "#c5b0d5",
    "#c49c94",
    "#f7b6d2",
    "#9edae5",
)

#: Colours of the follower variants of :data:`coarm.evaluation.VARIANTS` (others get DEMO_PALETTE's).
VARIANT_COLORS = {
    "coarm": "#1f4e9c",
    "paper-speed-law": "#6aa3d8",
    "no-speed-adaptation": "#f28e2b",
    "pose-at-phase": "#d62728",
}

#: Targets of the cooperative follower (issue 6), drawn as reference lines by :func:`plot_metrics`.
DEFAULT_TARGETS = {
    "position_error_median_mm": 3.0,
    "position_error_p95_mm": 12.0,
    "step_max_mm": 0.6,
    "overtake_max": 0.02,
    "pause_speed_mm_s": 2.0,
}

#: Colour of the leader's phase and of pose-at-phase values ("from the observation").
OBSERVED_COLOR = "#d62728"
#: Colour of the synthesized follower and its progress.
FOLLOWER_COLOR = "#1f4e9c"
#: Colour of the follower without speed adaptation.
NO_ADAPTATION_COLOR = "#f28e2b"
#: Colour of the demonstrated follower at the true phase (the in-sync target).
DEMONSTRATED_COLOR = "#e6b800"
#: Node means in the database figure.
NODE_COLOR = "#d62728"
#: Recognized nodes no single demonstration holds the majority of.
SHARED_COLOR = "#b0b0b0"
#: Shading of operator pauses and of switching intervals.
PAUSE_SHADE = "#9e9e9e"
SWITCH_SHADE = "#b39ddb"

#: Time colour map of the recognition figure: dark blue at the start, red at the end.
TIME_CMAP = LinearSegmentedColormap.from_list("coarm_time", ["#08306b", "#2171b5", "#9e9ac8", "#fb6a4a", "#a50f15"])

#: Width of every figure, inches at :data:`DPI` (1200 px).
WIDTH = 12.0
DPI = 100

_AXES = {"x": 0, "y": 1, "z": 2}
_VIEW_NAMES = {
    "xy": "top view",
    "yx": "top view",
    "xz": "side view",
    "zx": "side view",
    "yz": "front view",
    "zy": "front view",
}


# ---------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------


def demonstration_colors(n):
    """Colours of ``n`` demonstrations, the same in every figure.

    Parameters
    ----------
    n : int

    Returns
    -------
    list of str
        Hex colours, ``colors[j]`` for demonstration ``j``.
    """
    return [DEMO_PALETTE[j % len(DEMO_PALETTE)] for j in range(int(n))]


def variant_color(name, index=0):
    """Colour of a follower variant (:data:`VARIANT_COLORS`, else the palette at ``index``)."""
    return VARIANT_COLORS.get(name, DEMO_PALETTE[index % len(DEMO_PALETTE)])


def _figure(height):
    fig = Figure(figsize=(WIDTH, height), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path):
    """Write ``fig`` as a PNG at ``path`` atomically; return ``path`` as a str."""
    path = os.fspath(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=DPI)
    return path


def _intervals(mask):
    """``[(start, stop), ...]`` index ranges where a boolean array is True (stop exclusive)."""
    m = np.asarray(mask, dtype=bool)
    if not m.any():
        return []
    edges = np.flatnonzero(np.diff(np.concatenate([[0], m.view(np.int8), [0]])))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist()))


def _shade(ax, t, mask, color, label=None, alpha=0.18):
    """Shade the time spans where ``mask`` holds; return a legend handle (or None)."""
    spans = _intervals(mask)
    for a, b in spans:
        ax.axvspan(t[a], t[min(b, len(t) - 1)], color=color, alpha=alpha, lw=0, zorder=0)
    if spans and label:
        return Patch(color=color, alpha=alpha + 0.1, label=label)
    return None


def _parse_view(view):
    if not (isinstance(view, str) and len(view) == 2 and all(c in _AXES for c in view) and view[0] != view[1]):
        raise SettingsError(f"a view is two different axes out of x, y, z such as 'xy', got {view!r}")
    return _AXES[view[0]], _AXES[view[1]]


def _parse_views(views):
    if isinstance(views, str):
        views = (views,)
    views = tuple(views)
    if not views:
        raise SettingsError("views needs at least one view such as 'xy'")
    return views, [_parse_view(v) for v in views]


def _coordinate(coordinate):
    if coordinate not in _AXES:
        raise SettingsError(f"coordinate must be one of x, y, z, got {coordinate!r}")
    return _AXES[coordinate]


def _arm_index(names, arm, what):
    """Index of ``arm`` (name or int; None = the first) among ``names``."""
    if arm is None:
        return 0
    if isinstance(arm, str):
        if arm not in names:
            raise SettingsError(f"no {what} arm {arm!r} (have {', '.join(names)})")
        return list(names).index(arm)
    if isinstance(arm, (int, np.integer)) and 0 <= arm < len(names):
        return int(arm)
    raise SettingsError(f"{what} arm must be a name or an index below {len(names)}, got {arm!r}")


def _check_run(execution, run, what="run"):
    if len(run.t) != len(execution.t):
        raise InputError(f"the {what} has {len(run.t)} ticks but the execution {len(execution.t)}")


def _last_level_nodes(db):
    """Global ids of the database's last-level nodes, ndarray of int64, shape (n,)."""
    return np.arange(db.level_offsets[-2], db.level_offsets[-1], dtype=np.int64)


def _majority_demo(db, nodes):
    """The demonstration more than half of each node's samples come from, or -1 (a node shared by several).

    Returns
    -------
    ndarray of int64, shape (len(nodes),)
    """
    nodes = np.asarray(nodes, dtype=np.int64)
    unique, inverse = np.unique(nodes, return_inverse=True)
    major = np.empty(len(unique), dtype=np.int64)
    for i, n in enumerate(unique):
        counts = np.bincount(db.sample_demo[db.node_start[n] : db.node_stop[n]], minlength=db.n_demos)
        best = int(np.argmax(counts))
        major[i] = best if 2 * counts[best] > counts.sum() else -1
    return major[inverse]


def _mm(positions):
    return np.asarray(positions, dtype=float) * 1000.0


def _recognized_ticks(run):
    """Ticks with a new recognition whose leader-sequence node differs from the previous one."""
    idx = np.flatnonzero(np.asarray(run.recognized, bool) & (np.asarray(run.node) >= 0))
    if len(idx) > 1:
        keep = np.concatenate([[True], run.node[idx[1:]] != run.node[idx[:-1]]])
        idx = idx[keep]
    return idx


def _legend_right(ax, handles=None, **kwargs):
    """A legend outside the axes, to the right, so it never covers data."""
    kw = dict(loc="upper left", bbox_to_anchor=(1.005, 1.0), borderaxespad=0.0, fontsize=9, frameon=False)
    kw.update(kwargs)
    if handles is None:
        return ax.legend(**kw)
    return ax.legend(handles=handles, **kw)


def _demo_axis(ax, labels, colors):
    """A categorical y axis of demonstrations."""
    ax.set_yticks(range(len(labels)))
    ax.set_yticklabels(labels)
    for tick, c in zip(ax.get_yticklabels(), colors):
        tick.set_color(c)
    ax.set_ylim(-0.6, len(labels) - 0.4)
    ax.grid(axis="y", color="#dddddd", lw=0.6)


# ---------------------------------------------------------------------------------------
# Fig. 6: the demonstrations and the database
# ---------------------------------------------------------------------------------------


def plot_database(model, demos, path, views=("xy", "xz")):
    """Demonstrated leader and follower paths with the last level's node means (the paper's Fig. 6).

    One column of panels per arm (leaders first, then followers), one row per
    2-D view of the positions; one colour per demonstration; the positional
    part of every last-level node mean of the database drawn as red circles over
    each leader's paths.

    Parameters
    ----------
    model : Model
        Fitted to ``demos`` (its database supplies the node means).
    demos : DemonstrationSet
    path : str or os.PathLike
        PNG to write.
    views : sequence of str
        Position planes, each two of ``x, y, z`` as (horizontal, vertical), e.g.
        ``("xy", "xz")``: a top and a side view.

    Returns
    -------
    str
        ``path``.
    """
    views, axes_ij = _parse_views(views)
    task = demos.task
    arms = [(a, "leader") for a in task.leaders] + [(a, "follower") for a in task.followers]
    colors = demonstration_colors(len(demos))
    db = model.database
    if db.n_arms != len(task.leaders):
        raise InputError(f"the model has {db.n_arms} leader arms, the demonstrations {len(task.leaders)}")
    nodes = _last_level_nodes(db)
    # a column per arm, a row per view: equal-aspect panels come out roughly square
    fig = _figure(min(1.2 + len(views) * 0.85 * WIDTH / len(arms), 16.0))
    grid = fig.subplots(len(views), len(arms), squeeze=False)
    for r, (arm, role) in enumerate(arms):
        for c, (view, (i, j)) in enumerate(zip(views, axes_ij)):
            ax = grid[c, r]
            for k, d in enumerate(demos):
                p = _mm(d.arms[arm].position)
                ax.plot(p[:, i], p[:, j], color=colors[k], lw=1.6, label=d.label)
            starts = _mm(np.array([d.arms[arm].position[0] for d in demos]))
            ax.scatter(starts[:, i], starts[:, j], marker="^", s=55, c=colors, edgecolors="k", lw=0.8, zorder=5)
            if role == "leader":
                a = task.leaders.index(arm)
                means = _mm(db.node_mean[nodes, 7 * a : 7 * a + 3])
                ax.scatter(
                    means[:, i],
                    means[:, j],
                    s=13,
                    facecolors="none",
                    edgecolors=NODE_COLOR,
                    lw=0.7,
                    zorder=4,
                    label=f"last-level node mean ({len(nodes)})",
                )
            ax.set_xlabel(f"{view[0]} (mm)")
            ax.set_ylabel(f"{view[1]} (mm)")
            ax.set_title(f"{role} {arm!r}: {_VIEW_NAMES.get(view, view)} ({view[0]}–{view[1]})", fontsize=11)
            ax.set_aspect("equal", adjustable="box")
            ax.grid(color="#eeeeee", lw=0.6)
    handles = [Line2D([], [], color=colors[k], lw=2, label=d.label) for k, d in enumerate(demos)]
    handles += [
        Line2D([], [], ls="none", marker="o", mfc="none", mec=NODE_COLOR, label=f"last-level node mean ({len(nodes)})"),
        Line2D([], [], ls="none", marker="^", mfc="#dddddd", mec="k", label="start"),
    ]
    fig.legend(handles=handles, loc="outside lower center", ncol=min(len(handles), 8), frameon=False, fontsize=10)
    fig.suptitle(
        f"Demonstrated paths ({len(demos)} demonstrations) and the database's last level "
        f"(level {db.n_levels}, {len(nodes)} nodes over {db.n_samples} leader samples)",
        fontsize=12,
    )
    return _save(fig, path)


# ---------------------------------------------------------------------------------------
# Fig. 7: recognition along an execution
# ---------------------------------------------------------------------------------------


def plot_recognition(model, demos, execution, run, path, views=("xy", "xz")):
    """The leader along an execution and what the recognizer matched it to (the paper's Fig. 7).

    For each leader arm and 2-D view: the observed leader positions (grey),
    every demonstrated leader path dashed in its demonstration's colour, the
    true demonstration(s) solid black, and over them the positional part of the
    mean of the last node of each recognized leader sequence (``run.node`` on
    ticks with a new recognition), coloured dark blue to red with execution
    time. A panel below shows the recognized and the true demonstration over time.

    Parameters
    ----------
    model : Model
    demos : DemonstrationSet
    execution : coarm.scenarios.Execution
    run : coarm.follower.FollowRun
        ``model``'s follower run on ``execution``.
    path : str or os.PathLike
    views : sequence of str
        As in :func:`plot_database`.

    Returns
    -------
    str
    """
    views, axes_ij = _parse_views(views)
    _check_run(execution, run)
    task = demos.task
    db = model.database
    colors = demonstration_colors(len(demos))
    true_demos = np.unique(execution.demo)
    ticks = _recognized_ticks(run)
    t = execution.t
    n_leaders = len(task.leaders)
    row = 5.4 if n_leaders == 1 else 4.4
    fig = _figure(row * n_leaders + 2.3)
    sub = fig.subfigures(2, 1, height_ratios=[row * n_leaders, 2.3])
    grid = sub[0].subplots(n_leaders, len(views), squeeze=False)
    scatter = None
    for a, arm in enumerate(task.leaders):
        observed = _mm(execution.states[:, 7 * a : 7 * a + 3])
        means = _mm(db.node_mean[run.node[ticks], 7 * a : 7 * a + 3])
        for c, (view, (i, j)) in enumerate(zip(views, axes_ij)):
            ax = grid[a, c]
            ax.plot(
                observed[:, i],
                observed[:, j],
                color="#9e9e9e",
                lw=6,
                alpha=0.45,
                solid_capstyle="round",
                zorder=1,
                label="leader, observed",
            )
            for k, d in enumerate(demos):
                p = _mm(d.arms[arm].position)
                if k in true_demos:
                    ax.plot(p[:, i], p[:, j], color="k", lw=1.4, zorder=2)
                else:
                    ax.plot(p[:, i], p[:, j], color=colors[k], lw=1.0, ls=(0, (4, 3)), alpha=0.9, zorder=2)
            scatter = ax.scatter(
                means[:, i],
                means[:, j],
                c=t[ticks],
                cmap=TIME_CMAP,
                vmin=t[0],
                vmax=t[-1],
                s=16,
                edgecolors="none",
                alpha=0.85,
                zorder=3,
            )
            ax.set_xlabel(f"{view[0]} (mm)")
            ax.set_ylabel(f"{view[1]} (mm)")
            ax.set_title(f"leader {arm!r}: {_VIEW_NAMES.get(view, view)} ({view[0]}–{view[1]})", fontsize=11)
            ax.set_aspect("equal", adjustable="box")
            ax.grid(color="#eeeeee", lw=0.6)
    if scatter is not None and len(ticks):
        cb = sub[0].colorbar(scatter, ax=grid.ravel().tolist(), shrink=0.8, pad=0.01)
        cb.set_label("execution time (s) of the recognized node")
    true_names = " then ".join(demos.labels[int(j)] for j in _ordered_unique(execution.demo))
    handles = [Line2D([], [], color="#9e9e9e", lw=6, alpha=0.6, label="leader, observed")]
    handles.append(Line2D([], [], color="k", lw=1.4, label=f"true demonstration ({true_names})"))
    handles += [
        Line2D([], [], color=colors[k], lw=1.2, ls=(0, (4, 3)), label=d.label)
        for k, d in enumerate(demos)
        if k not in true_demos
    ]
    handles.append(
        Line2D([], [], ls="none", marker="o", color=TIME_CMAP(0.15), label="mean of the recognized last node")
    )
    sub[0].legend(handles=handles, loc="outside lower center", ncol=min(len(handles), 4), frameon=False, fontsize=10)
    sub[0].suptitle(
        f"Recognition along the execution {execution.name!r}: leader positions and recognized nodes", fontsize=12
    )

    ax = sub[1].subplots()
    _recognized_timeline(ax, demos, execution, run, colors, distinct=distinct_mask(demos, execution))
    return _save(fig, path)


def _ordered_unique(values):
    values = np.asarray(values)
    _, first = np.unique(values, return_index=True)
    return values[np.sort(first)]


def _recognized_timeline(ax, demos, execution, run, colors, distinct=None, title="Recognized vs true demonstration"):
    """Recognized (coloured) and true (black) demonstration over time on a categorical axis.

    ``distinct`` (bool per tick): where the true leader is far from every other
    demonstration; elsewhere is hatched (no recognizer can tell the demos apart).
    """
    t = execution.t
    active = np.asarray(run.status) != 0  # "starting": nothing recognized yet
    rec = np.where(active, run.recognized_demo, -1)
    correct = rec == execution.demo
    handles = []
    for mask, color, label, alpha in (
        (execution.paused, PAUSE_SHADE, "operator pause", 0.18),
        (execution.switching, SWITCH_SHADE, "leader switching", 0.35),
    ):
        h = _shade(ax, t, mask, color, label, alpha=alpha)
        if h:
            handles.append(h)
    if distinct is not None and not distinct.all():
        for a, b in _intervals(~distinct):
            ax.axvspan(t[a], t[min(b, len(t) - 1)], facecolor="none", edgecolor="#bbbbbb", hatch="///", lw=0, zorder=0)
        handles.append(
            Patch(
                facecolor="none",
                edgecolor="#999999",
                hatch="///",
                label=f"demos indistinguishable (< {1000 * DISTINCT_DISTANCE:g} mm apart)",
            )
        )
    ax.step(t, execution.demo, where="post", color="k", lw=1.2, zorder=3)
    handles.append(Line2D([], [], color="k", lw=1.2, label="true"))
    for k in range(len(demos)):
        y = np.where(rec == k, k, np.nan)
        ax.plot(t, y, color=colors[k], lw=6, solid_capstyle="butt", alpha=0.8, zorder=2)
    handles.append(Line2D([], [], color="#777777", lw=6, alpha=0.8, label="recognized (colour of the demo)"))
    _demo_axis(ax, demos.labels, colors)
    ax.set_xlim(t[0], t[-1])
    ax.set_xlabel("time (s)")
    ax.set_ylabel("demonstration")
    title += ": the same on "
    title += f"{100 * correct[active].mean():.0f} % of the ticks" if active.any() else "no tick"
    if distinct is not None and (active & distinct).any():
        title += f", {100 * correct[active & distinct].mean():.0f} % where the demos are distinguishable"
        if execution.switching.any():
            # the metrics leave out the 2.5 s after a change of intent (score_run): say both, so the
            # figure and the report agree
            t_switch = float(t[np.argmax(execution.switching)])
            scored = active & distinct & ~((t >= t_switch) & (t < t_switch + 2.5))
            if scored.any():
                title += (
                    f"\n({100 * correct[scored].mean():.0f} % outside the 2.5 s after the change, as the metrics count)"
                )
    ax.set_title(title, fontsize=11, loc="left")
    _legend_right(ax, handles)


# ---------------------------------------------------------------------------------------
# Fig. 8: speed adaptation
# ---------------------------------------------------------------------------------------


def plot_speed_adaptation(
    execution,
    run,
    path,
    no_adaptation=None,
    pose_at_phase=None,
    demos=None,
    coordinate="x",
    arm=None,
    nu_limits=(0.05, 100.0),
    zoom_seconds=0.4,
):
    """Phases, their difference, the speed factor and a follower coordinate over time (the paper's Fig. 8).

    Panels sharing time: (a) the leader's phase delta (red), the follower's
    progress delta~ (blue) and the true phase (thin black), with the progress
    of ``no_adaptation`` (orange, dashed) when given; (b) delta~ - delta with a
    dashed zero line; (c) the speed factor nu (``tau = tau_j nu``, log scale,
    clipped to ``nu_limits``; halted ticks marked along the top) with a dashed
    line at 1; (d) one follower coordinate: the synthesized follower (blue),
    the ablations when given and the demonstrated follower of the true
    demonstration at the true phase (yellow). Operator pauses are shaded.
    With ``pose_at_phase``, a panel (e) zooms on the time of its largest step.

    Parameters
    ----------
    execution : coarm.scenarios.Execution
    run : coarm.follower.FollowRun
        The follower under test.
    path : str or os.PathLike
    no_adaptation : FollowRun, optional
        The same execution with ``speed_adaptation=False``.
    pose_at_phase : FollowRun, optional
        The same execution with ``synthesis="pose-at-phase"``.
    demos : DemonstrationSet, optional
        For the demonstration labels in the title.
    coordinate : {"x", "y", "z"}
        Follower position coordinate of panel (d).
    arm : str or int, optional
        Follower arm of panel (d); default the first.
    nu_limits : (float, float)
        Range of the nu axis; values beyond are drawn at its edge.
    zoom_seconds : float
        Width of the zoom panel (e), seconds.

    Returns
    -------
    str
    """
    _check_run(execution, run)
    for name, other in (("no-adaptation run", no_adaptation), ("pose-at-phase run", pose_at_phase)):
        if other is not None:
            _check_run(execution, other, name)
    c = _coordinate(coordinate)
    a = _arm_index(execution.followers, arm, "follower")
    arm_name = execution.followers[a]
    lo, hi = (float(v) for v in nu_limits)
    if not (0 < lo < 1 < hi and math.isfinite(hi)):
        raise SettingsError(f"nu_limits must be (lo, hi) with 0 < lo < 1 < hi, got {nu_limits!r}")
    if not (isinstance(zoom_seconds, (int, float)) and 0 < zoom_seconds < math.inf):
        raise SettingsError(f"zoom_seconds must be a positive number of seconds, got {zoom_seconds!r}")
    t = execution.t
    zoom = pose_at_phase is not None
    heights = [1.3, 0.9, 0.9, 1.6] + ([1.5] if zoom else [])
    fig = _figure(0.8 + 1.9 * sum(heights))
    grid = fig.add_gridspec(len(heights), 1, height_ratios=heights)
    axes = [fig.add_subplot(grid[0])]
    axes += [fig.add_subplot(grid[i], sharex=axes[0]) for i in range(1, 4)]
    for ax in axes:
        pause = _shade(ax, t, execution.paused, PAUSE_SHADE, "operator pause")
        ax.grid(color="#eeeeee", lw=0.6)
    extra = [pause] if pause else []

    ax = axes[0]
    ax.plot(t, execution.phase, color="k", lw=0.8, label="true phase")
    # δ̃ follows δ within a fraction of a percent: δ is drawn wider, underneath, so both show
    ax.plot(t, run.leader_phase, color=OBSERVED_COLOR, lw=3.2, alpha=0.6, label="leader phase δ (recognized)")
    ax.plot(t, run.phase, color=FOLLOWER_COLOR, lw=1.2, label="follower progress δ̃")
    if no_adaptation is not None:
        ax.plot(t, no_adaptation.phase, color=NO_ADAPTATION_COLOR, lw=1.3, ls="--", label="δ̃ without speed adaptation")
    ax.set_ylabel("phase")
    ax.set_ylim(-0.03, 1.03)
    ax.set_title("(a) path travelled: leader phase δ, follower progress δ̃ and the true phase", fontsize=11, loc="left")
    _legend_right(ax, ax.get_legend_handles_labels()[0] + extra)

    ax = axes[1]
    dd = run.phase - run.leader_phase
    ax.axhline(0.0, color="k", lw=0.9, ls="--")
    ax.plot(t, dd, color=FOLLOWER_COLOR, lw=1.1, label="Δδ = δ̃ − δ")
    settled = t - t[0] >= 0.5
    span = np.nanpercentile(np.abs(dd[settled]), 99.5) if settled.any() else np.nanmax(np.abs(dd))
    span = max(float(span) * 1.3, 1e-3)
    ax.set_ylim(-span, span)
    ax.set_ylabel("Δδ")
    ax.set_title("(b) phase difference (axis clipped to 99.5 % of ticks after 0.5 s)", fontsize=11, loc="left")
    _legend_right(ax)

    ax = axes[2]
    nu = np.asarray(run.nu, dtype=float)
    halted = ~np.isfinite(nu) | (nu >= hi)
    ax.axhline(1.0, color="k", lw=0.9, ls="--", label="ν = 1 (demonstrated speed)")
    ax.plot(
        t,
        np.where(halted, np.nan, np.clip(nu, lo, hi)),
        color=FOLLOWER_COLOR,
        lw=1.1,
        label="ν (τ = τⱼ ν: above 1 slower)",
    )
    bar = ax.get_xaxis_transform()
    for s, e in _intervals(halted):
        ax.plot(
            [t[s], t[min(e, len(t) - 1)]],
            [0.97, 0.97],
            transform=bar,
            color=OBSERVED_COLOR,
            lw=5,
            solid_capstyle="butt",
        )
    ax.set_yscale("log")
    ax.set_ylim(lo, hi)
    ax.set_ylabel("ν")
    handles = ax.get_legend_handles_labels()[0]
    if halted.any():
        handles.append(Line2D([], [], color=OBSERVED_COLOR, lw=5, label=f"halted (ν ≥ {hi:g})"))
    ax.set_title(
        f"(c) speed factor (log scale, clipped to [{lo:g}, {hi:g}]): the follower halts "
        f"{100 * halted[settled].mean() if settled.any() else 0:.0f} % of the time",
        fontsize=11,
        loc="left",
    )
    _legend_right(ax, handles)

    ax = axes[3]
    _follower_coordinate(ax, t, execution, run, no_adaptation, pose_at_phase, a, c)
    ax.set_ylabel(f"follower {coordinate} (mm)")
    ax.set_title(
        f"(d) follower {arm_name!r} {coordinate}: synthesized, the ablations and the in-sync target",
        fontsize=11,
        loc="left",
    )
    _legend_right(ax, ax.get_legend_handles_labels()[0] + extra)
    axes[3].set_xlabel("time (s)")
    axes[0].set_xlim(t[0], t[-1])
    for ax in axes[:3]:
        ax.tick_params(labelbottom=False)

    if zoom:
        ax = fig.add_subplot(grid[4])
        # centred on the largest jump of the coordinate shown (after the window has filled)
        step = np.zeros(len(t))
        step[1:] = np.abs(np.diff(pose_at_phase.poses[:, a, c]))
        step[t - t[0] < 0.5] = 0.0
        centre = t[int(np.argmax(step))]
        w0, w1 = max(t[0], centre - zoom_seconds / 2), min(t[-1], centre + zoom_seconds / 2)
        sel = (t >= w0) & (t <= w1)
        # without the no-adaptation run: it is far away by then and would set the scale
        _follower_coordinate(ax, t, execution, run, None, pose_at_phase, a, c, sel=sel, markers=True)
        _shade(ax, t[sel], execution.paused[sel], PAUSE_SHADE)
        ax.set_xlim(w0, w1)
        ax.grid(color="#eeeeee", lw=0.6)
        ax.set_xlabel("time (s)")
        ax.set_ylabel(f"follower {coordinate} (mm)")
        biggest = 1000.0 * float(step.max())
        ours = 1000.0 * float(np.max(np.abs(np.diff(run.poses[sel, a, c])), initial=0.0))
        ax.set_title(
            f"(e) zoom on {1000 * (w1 - w0):.0f} ms around the largest pose-at-δ jump in {coordinate} "
            f"({biggest:.2f} mm in one tick; coarm's largest step here {ours:.3f} mm)",
            fontsize=11,
            loc="left",
        )
        _legend_right(ax)
        axes[3].axvspan(w0, w1, fill=False, ec="k", lw=0.9, ls=":", zorder=5)
        axes[3].annotate(
            "(e)",
            xy=(w1, 1.0),
            xycoords=("data", "axes fraction"),
            xytext=(2, -2),
            textcoords="offset points",
            ha="left",
            va="top",
            fontsize=9,
        )

    which = ""
    if demos is not None:
        which = " on " + " then ".join(demos.labels[int(j)] for j in _ordered_unique(execution.demo))
    fig.suptitle(
        f"Speed adaptation along the execution {execution.name!r}{which} "
        f"({execution.duration:.1f} s at {execution.rate:g} Hz)",
        fontsize=12,
    )
    return _save(fig, path)


def _follower_coordinate(ax, t, execution, run, no_adaptation, pose_at_phase, a, c, sel=None, markers=False):
    sel = slice(None) if sel is None else sel
    tt = t[sel]
    arm = execution.followers[a]
    ax.plot(
        tt,
        _mm(execution.follower_poses[arm][sel, c]),
        color=DEMONSTRATED_COLOR,
        lw=3.5,
        alpha=0.9,
        label="demonstrated, at the true phase",
    )
    if no_adaptation is not None:
        ax.plot(
            tt,
            _mm(no_adaptation.poses[sel, a, c]),
            color=NO_ADAPTATION_COLOR,
            lw=1.3,
            ls="--",
            label="no speed adaptation (overtakes)",
        )
    if pose_at_phase is not None:
        ax.plot(
            tt,
            _mm(pose_at_phase.poses[sel, a, c]),
            color=OBSERVED_COLOR,
            lw=1.0,
            drawstyle="steps-post",
            marker="." if markers else None,
            ms=3,
            label="pose at δ, no DMP (jumps)",
        )
    ax.plot(
        tt,
        _mm(run.poses[sel, a, c]),
        color=FOLLOWER_COLOR,
        lw=1.5,
        marker="." if markers else None,
        ms=2,
        label="synthesized follower (coarm)",
    )


# ---------------------------------------------------------------------------------------
# Fig. 9: intent change
# ---------------------------------------------------------------------------------------


def plot_intent_change(demos, execution, run, path, model=None, coordinate="y", time_range=None):
    """A change of the operator's intent: leader, recognized demonstration and follower (the paper's Fig. 9).

    Top (one panel per leader arm): the leader's ``coordinate`` over time as
    observed (black), every demonstration's leader re-timed to the execution by
    the true phase (dashed, in its colour) and circles at the recognized nodes
    coloured by the demonstration they belong to. Middle: the recognized and
    the true demonstration over time. Bottom (one panel per follower arm): the
    synthesized follower (black) and the demonstrations' followers at the true
    phase (dashed). The leader's switching interval is shaded.

    Parameters
    ----------
    demos : DemonstrationSet
    execution : coarm.scenarios.Execution
    run : coarm.follower.FollowRun
    path : str or os.PathLike
    model : Model, optional
        With it, the circles are the recognized leader sequences' last nodes
        (``run.node``: node means, coloured by the demonstration more than
        half of the node's samples come from; grey for a node several share). Without it, the recognized demonstration's
        leader at the recognized time (``run.leader_time``), coloured by the
        recognized demonstration.
    coordinate : {"x", "y", "z"}
    time_range : (float, float), optional
        Seconds of the execution to show; default all of it.

    Returns
    -------
    str
    """
    from .scenarios import pose_at_phase

    _check_run(execution, run)
    c = _coordinate(coordinate)
    task = demos.task
    colors = demonstration_colors(len(demos))
    t = execution.t
    if time_range is None:
        sel = np.ones(len(t), bool)
    else:
        w0, w1 = (float(v) for v in time_range)
        sel = (t >= w0) & (t <= w1)
        if not sel.any():
            raise SettingsError(f"time_range {time_range!r} holds no tick of the execution ({t[0]:g}..{t[-1]:g} s)")
    ts = t[sel]
    ticks = _recognized_ticks(run)
    ticks = ticks[sel[ticks]]
    if model is not None:
        if model.database.n_arms != len(task.leaders):
            raise InputError(
                f"the model has {model.database.n_arms} leader arms, the demonstrations {len(task.leaders)}"
            )
        circle_demo = _majority_demo(model.database, run.node[ticks])
    else:
        circle_demo = np.asarray(run.recognized_demo)[ticks]
    rows = [("leader", k) for k in range(len(task.leaders))] + [("recognized", 0)]
    rows += [("follower", k) for k in range(len(task.followers))]
    heights = [2.0 if r[0] != "recognized" else 1.1 for r in rows]
    fig = _figure(0.8 + 2.0 * sum(heights))
    grid = fig.add_gridspec(len(rows), 1, height_ratios=heights)
    axes = []
    for i in range(len(rows)):
        axes.append(fig.add_subplot(grid[i], sharex=axes[0] if axes else None))
    phase = execution.phase[sel]
    distinct = distinct_mask(demos, execution)
    for ax, (role, k) in zip(axes, rows):
        ax.grid(color="#eeeeee", lw=0.6)
        if role == "recognized":
            _recognized_timeline(
                ax,
                demos,
                _Sliced(execution, sel),
                _Sliced(run, sel),
                colors,
                distinct[sel],
                title="recognized (colour) and true (black) demonstration",
            )
            ax.set_xlabel("")
            continue
        sw = _shade(ax, ts, execution.switching[sel], SWITCH_SHADE, "leader switching", alpha=0.35)
        ps = _shade(ax, ts, execution.paused[sel], PAUSE_SHADE, "operator pause")
        extra = [h for h in (sw, ps) if h]
        arm = (task.leaders if role == "leader" else task.followers)[k]
        for j, d in enumerate(demos):
            ax.plot(
                ts,
                _mm(pose_at_phase(d, arm, phase)[:, c]),
                color=colors[j],
                lw=1.2,
                ls=(0, (5, 3)),
                label=f"{d.label} (demonstrated)",
            )
        if role == "leader":
            ax.plot(ts, _mm(execution.states[sel, 7 * k + c]), color="k", lw=1.6, label="leader, observed")
            if model is not None:
                values = _mm(model.database.node_mean[run.node[ticks], 7 * k + c])
                what = "recognized node mean"
            else:
                values = np.full(len(ticks), np.nan)
                for j, d in enumerate(demos):
                    m = circle_demo == j
                    values[m] = _mm(pose_at_phase(d, arm, run.leader_time[ticks[m]] / d.duration)[:, c])
                what = "recognized sample"
            for j in range(-1, len(demos)):
                m = circle_demo == j
                if m.any():
                    ax.scatter(
                        t[ticks[m]],
                        values[m],
                        s=26,
                        facecolors="none",
                        edgecolors=colors[j] if j >= 0 else SHARED_COLOR,
                        lw=1.1,
                        zorder=4,
                    )
            handles = ax.get_legend_handles_labels()[0]
            handles.append(
                Line2D([], [], ls="none", marker="o", mfc="none", mec="#555555", label=f"{what} (colour of its demo)")
            )
            if (circle_demo < 0).any():
                handles.append(
                    Line2D(
                        [],
                        [],
                        ls="none",
                        marker="o",
                        mfc="none",
                        mec=SHARED_COLOR,
                        label="node shared (no demo has half its samples)",
                    )
                )
            ax.set_ylabel(f"leader {coordinate} (mm)")
            ax.set_title(
                f"leader {arm!r} {coordinate}: observed (black), {what}s (circles), demonstrations "
                "re-timed to the execution by the true phase (dashed)",
                fontsize=11,
                loc="left",
            )
        else:
            ax.plot(ts, _mm(run.poses[sel, k, c]), color="k", lw=1.8, label="follower, synthesized")
            handles = ax.get_legend_handles_labels()[0]
            ax.set_ylabel(f"follower {coordinate} (mm)")
            ax.set_title(
                f"follower {arm!r} {coordinate}: synthesized (black), demonstrations re-timed by the true phase "
                "(dashed)",
                fontsize=11,
                loc="left",
            )
        _legend_right(ax, handles + extra)
    for ax in axes[:-1]:
        ax.tick_params(labelbottom=False)
    axes[-1].set_xlabel("time (s)")
    axes[0].set_xlim(ts[0], ts[-1])
    order = " → ".join(demos.labels[int(j)] for j in _ordered_unique(execution.demo))
    when = ""
    if execution.switching.any():
        s = t[execution.switching]
        when = f", leader switching {s[0]:.1f}–{s[-1]:.1f} s"
    fig.suptitle(f"Change of intent along the execution {execution.name!r} ({order}{when})", fontsize=12)
    return _save(fig, path)


class _Sliced:
    """The per-tick arrays of an execution or run restricted to some ticks (read-only view for plotting)."""

    _FIELDS = ("t", "demo", "paused", "switching", "status", "recognized_demo")

    def __init__(self, obj, sel):
        for name in self._FIELDS:
            if hasattr(obj, name):
                setattr(self, name, np.asarray(getattr(obj, name))[sel])


# ---------------------------------------------------------------------------------------
# evaluation and latency
# ---------------------------------------------------------------------------------------


def _metric(m, key, stat=None):
    v = m.get(key)
    if stat is not None:
        v = v.get(stat) if isinstance(v, dict) else None
    return float(v) if isinstance(v, (int, float)) and math.isfinite(v) else np.nan


def _grouped_bars(ax, results, executions, value, floor):
    """Bars per execution (groups) and variant (colours); values below ``floor`` drawn at it.

    Returns
    -------
    dict of str to ndarray, shape (len(executions),)
        Bar centres per variant.
    """
    variants = list(results)
    width = 0.8 / len(variants)
    x = np.arange(len(executions))
    centres = {}
    for v, variant in enumerate(variants):
        vals = np.array([value(results[variant][e]) if e in results[variant] else np.nan for e in executions])
        shown = np.where(np.isnan(vals), np.nan, np.maximum(vals, floor))
        centres[variant] = x + (v - (len(variants) - 1) / 2) * width
        ax.bar(centres[variant], shown, width * 0.92, color=variant_color(variant, v), label=variant, zorder=2)
    ax.set_xticks(x)
    ax.set_xticklabels(executions, fontsize=9)
    ax.grid(axis="y", color="#e6e6e6", lw=0.6, zorder=0)
    return centres


def plot_metrics(results, path, targets=None):
    """The evaluation suite's follower variants side by side on every execution.

    Four panels, bars grouped by execution, one colour per variant: (a) the
    follower position error p95 (bars) and median (black dots), log scale;
    (b) the largest per-tick step; (c) the largest overtaking of the true phase
    (``delta~ - delta_true``); (d) the follower's largest speed while the
    operator pauses (executions with pauses only). Targets are dotted lines.

    Parameters
    ----------
    results : dict
        ``{variant: {execution: metrics}}`` as returned by
        :func:`coarm.evaluation.evaluate_suite` (``position_error_mm``
        ``{median, p95}``, ``step_max_mm``, ``overtake_max``,
        ``pause_speed_mm_s`` ``{max}``). Missing or None values are left out.
    path : str or os.PathLike
    targets : dict, optional
        Reference lines; default :data:`DEFAULT_TARGETS` (None values are left out).

    Returns
    -------
    str
    """
    if not isinstance(results, dict) or not results or not all(isinstance(r, dict) and r for r in results.values()):
        raise InputError("metrics must be {variant: {execution: metrics}} with at least one run")
    targets = dict(DEFAULT_TARGETS if targets is None else targets)
    executions = []
    for r in results.values():
        executions += [e for e in r if e not in executions]
    fig = _figure(9.5)
    (ax_err, ax_step), (ax_over, ax_pause) = fig.subplots(2, 2)

    floor = 1e-3
    centres = _grouped_bars(ax_err, results, executions, lambda m: _metric(m, "position_error_mm", "p95"), floor)
    for variant, x in centres.items():
        med = np.array([_metric(results[variant].get(e, {}), "position_error_mm", "median") for e in executions])
        ax_err.plot(x, np.maximum(med, floor), "o", color="k", ms=3.5, zorder=3)
    ax_err.set_yscale("log")
    top = _finite_max(results, executions, lambda m: _metric(m, "position_error_mm", "p95"))
    ax_err.set_ylim(floor, max(top, targets.get("position_error_p95_mm") or 0, 1.0) * 3)
    ax_err.set_ylabel("position error (mm)")
    ax_err.set_title(
        f"(a) follower position error vs in-sync truth: p95 (bars), median (dots);\n"
        f"    log scale, values below {floor:g} mm drawn at it",
        fontsize=11,
        loc="left",
    )
    _target_line(ax_err, targets.get("position_error_p95_mm"), "target p95 {:g} mm", ":")
    _target_line(ax_err, targets.get("position_error_median_mm"), "target median {:g} mm", "-.")

    _grouped_bars(ax_step, results, executions, lambda m: _metric(m, "step_max_mm"), 0.0)
    top = _finite_max(results, executions, lambda m: _metric(m, "step_max_mm"))
    ax_step.set_ylim(0, max(top, targets.get("step_max_mm") or 0) * 1.12)
    ax_step.set_ylabel("largest step in one tick (mm)")
    ax_step.set_title("(b) smoothness: largest per-tick follower step", fontsize=11, loc="left")
    _target_line(ax_step, targets.get("step_max_mm"), "target {:g} mm")

    lin = 1e-3
    _grouped_bars(ax_over, results, executions, lambda m: _metric(m, "overtake_max"), -np.inf)
    ax_over.set_yscale("symlog", linthresh=lin)
    top = _finite_max(results, executions, lambda m: _metric(m, "overtake_max"))
    ax_over.set_ylim(0, max(top, targets.get("overtake_max") or 0, 10 * lin) * 2)
    ax_over.set_ylabel("max δ̃ − δ_true (phase)")
    ax_over.set_title(
        f"(c) overtaking: largest lead of the follower over the true phase\n"
        f"    (symlog, linear below {lin:g}; 0 = never ahead)",
        fontsize=11,
        loc="left",
    )
    _target_line(ax_over, targets.get("overtake_max"), "target {:g}")

    def pause_speed(m):
        return _metric(m, "pause_speed_mm_s", "max")

    paused = [e for e in executions if any(np.isfinite(pause_speed(results[v].get(e, {}))) for v in results)]
    if paused:
        centres = _grouped_bars(ax_pause, results, paused, pause_speed, 0.0)
        for variant, x in centres.items():
            for xi, e in zip(x, paused):
                v = pause_speed(results[variant].get(e, {}))
                if np.isfinite(v):
                    ax_pause.text(xi, max(v, 0.0), f"{v:.2g}", ha="center", va="bottom", fontsize=8)
        ax_pause.set_yscale("symlog", linthresh=0.1)
        top = _finite_max(results, paused, pause_speed)
        ax_pause.set_ylim(0, max(top, targets.get("pause_speed_mm_s") or 0, 1.0) * 3)
        _target_line(ax_pause, targets.get("pause_speed_mm_s"), "target {:g} mm/s")
    else:
        ax_pause.text(
            0.5, 0.5, "no execution with operator pauses", ha="center", va="center", transform=ax_pause.transAxes
        )
    ax_pause.set_ylabel("follower speed (mm/s)")
    ax_pause.set_title(
        "(d) largest follower speed while the operator pauses\n    (from 0.5 s into each pause; symlog)",
        fontsize=11,
        loc="left",
    )

    handles = [Patch(color=variant_color(v, i), label=v) for i, v in enumerate(results)]
    handles.append(Line2D([], [], ls="none", marker="o", color="k", ms=4, label="median (a)"))
    fig.legend(handles=handles, loc="outside lower center", ncol=len(handles), frameon=False, fontsize=10)
    fig.suptitle(f"Follower variants on {len(executions)} executions (bars: one per variant)", fontsize=12)
    return _save(fig, path)


def _finite_max(results, executions, value):
    vals = [value(results[v][e]) for v in results for e in executions if e in results[v]]
    vals = [v for v in vals if np.isfinite(v)]
    return max(vals) if vals else 1.0


def _target_line(ax, value, label, style=":"):
    """A horizontal reference line labelled at its right end (no legend box over the bars)."""
    if value is None:
        return
    ax.axhline(value, color="k", lw=0.9, ls=style, zorder=4)
    ax.annotate(
        label.format(value),
        xy=(1.0, value),
        xycoords=("axes fraction", "data"),
        xytext=(-3, 2),
        textcoords="offset points",
        ha="right",
        va="bottom",
        fontsize=8,
        bbox=dict(boxstyle="square,pad=0.1", fc="white", ec="none", alpha=0.8),
        zorder=5,
    )


def plot_latency(samples, path, limit_us=None, title="Per-tick latency"):
    """Histogram and cumulative distribution of per-tick latencies, median and p99 marked.

    Parameters
    ----------
    samples : dict of str to array-like, or array-like
        Latencies in seconds, shape (n,) each, by name (an array alone is named
        ``"tick"``). Non-finite values are left out.
    path : str or os.PathLike
    limit_us : float, optional
        A budget to draw as a vertical line, µs.
    title : str

    Returns
    -------
    str
    """
    if not isinstance(samples, dict):
        samples = {"tick": samples}
    if not samples:
        raise InputError("no latency samples to plot")
    series = {}
    for name, values in samples.items():
        us = np.asarray(values, dtype=float).ravel() * 1e6
        us = us[np.isfinite(us) & (us > 0)]
        if len(us) == 0:
            raise InputError(f"latency samples {name!r} hold no positive finite value")
        series[str(name)] = us
    lo = min(float(v.min()) for v in series.values())
    hi = max(float(v.max()) for v in series.values())
    if limit_us is not None:
        hi = max(hi, float(limit_us))
    bins = np.geomspace(lo / 1.05, hi * 1.05, 80)
    fig = _figure(4.8)
    ax_h, ax_c = fig.subplots(1, 2)
    for i, (name, us) in enumerate(series.items()):
        col = variant_color(name, i)
        med, p99 = np.median(us), np.percentile(us, 99)
        label = f"{name}: median {med:.1f} µs, p99 {p99:.1f} µs (n={len(us)})"
        ax_h.hist(us, bins=bins, color=col, alpha=0.55, label=label, histtype="stepfilled", edgecolor=col)
        srt = np.sort(us)
        ax_c.plot(srt, np.arange(1, len(srt) + 1) / len(srt), color=col, lw=1.6, label=label)
        for ax in (ax_h, ax_c):
            ax.axvline(med, color=col, lw=1.0, ls="--")
            ax.axvline(p99, color=col, lw=1.0, ls=":")
    for ax in (ax_h, ax_c):
        ax.set_xscale("log")
        ax.set_xlabel("latency per tick (µs)")
        ax.grid(color="#eeeeee", lw=0.6)
        if limit_us is not None:
            ax.axvline(float(limit_us), color=OBSERVED_COLOR, lw=1.2)
    ax_h.set_ylabel("ticks")
    ax_h.set_title("histogram (dashed: median, dotted: p99)", fontsize=11, loc="left")
    ax_c.set_ylabel("fraction of ticks at or below")
    ax_c.set_ylim(0, 1.01)
    ax_c.set_title("cumulative distribution", fontsize=11, loc="left")
    handles = ax_c.get_legend_handles_labels()[0]
    if limit_us is not None:
        handles.append(Line2D([], [], color=OBSERVED_COLOR, lw=1.2, label=f"budget {float(limit_us):g} µs"))
    fig.legend(handles=handles, loc="outside lower center", ncol=min(len(handles), 2), frameon=False, fontsize=10)
    fig.suptitle(title, fontsize=12)
    return _save(fig, path)
