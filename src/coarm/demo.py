"""``coarm demo``: the whole story on built-in data, from demonstrations to figures and a report.

1. The built-in bimanual peg transfer: four demonstrations (written as ``demos.csv``).
2. A model fitted to them (``model.npz``; its tree shape in the report).
3. Simulated operators replaying the task as new executions at 500 Hz: steady,
   slow with pauses, fast, wandering speed, sensor noise with quaternion sign
   flips, a change of intent; each run through coarm and its ablations.
4. Figures in the spirit of the paper's Figs. 6-9 and a metrics figure, every
   number in ``metrics.json``, and ``report.md`` with the targets checked.
"""

from __future__ import annotations

import json
import os
import time

#: Targets of the follower on the built-in executions at 0.5-1.6x (issue 6), checked in the report.
TARGETS = {
    "position_error_median_mm": 3.0,
    "position_error_p95_mm": 12.0,
    "orientation_error_median_deg": 2.0,
    "ahead_max": 0.02,
    "pause_speed_mm_s": 2.0,
    "step_mm": 0.6,
    "step_deg": 0.5,
}
#: Executions whose operator stays within 0.5-1.6x demonstration speed (the wander one reaches 2x;
#: the hard one wanders over 0.6-1.6x, so it counts).
IN_RANGE = ("steady", "slow-pauses", "fast", "noisy", "intent-change", "hard")


def check_targets(results):
    """Each issue-6 target against coarm's runs: ``{target: {"value", "limit", "met", "worst"}}``."""
    coarm = results["coarm"]
    rows = {}

    def worst(key, pick, names):
        values = {n: pick(coarm[n]) for n in names if n in coarm and pick(coarm[n]) is not None}
        if not values:
            return None, None
        name = max(values, key=values.get)
        return values[name], name

    checks = {
        "position_error_median_mm": (lambda m: m["position_error_mm"]["median"], IN_RANGE),
        "position_error_p95_mm": (lambda m: m["position_error_mm"]["p95"], IN_RANGE),
        "orientation_error_median_deg": (lambda m: m["orientation_error_deg"]["median"], IN_RANGE),
        "ahead_max": (lambda m: m["overtake_max"], tuple(coarm)),
        "pause_speed_mm_s": (lambda m: m["pause_speed_mm_s"]["max"], tuple(coarm)),
        "step_mm": (lambda m: m["step_max_mm"], tuple(coarm)),
        "step_deg": (lambda m: m["step_max_deg"], tuple(coarm)),
    }
    for key, (pick, names) in checks.items():
        value, where = worst(key, pick, names)
        rows[key] = {
            "value": value,
            "limit": TARGETS[key],
            "met": None if value is None else bool(value <= TARGETS[key]),
            "worst": where,
        }
    return rows


def _report(path, demos, model, results, targets, figures, seconds):
    from .evaluation import suite_table

    db = model.database
    lines = [
        "# coarm demo: bimanual peg transfer",
        "",
        f"Four demonstrations ({', '.join(demos.labels)}; {demos.n_samples} leader samples at "
        f"{1 / demos.sample_period:.0f} Hz, {demos.durations.min():.1f}-{demos.durations.max():.1f} s each). "
        "The leader picks a ring from a left peg and brings it to the middle; the follower takes it over and "
        "places it on the matching right peg while the leader waits at rest.",
        "",
        f"Model: {db.n_levels} levels, {len(db.level_nodes(-1))} nodes on the last level "
        f"(the paper: 14 levels, 482 nodes for 11 135 samples).",
        "",
        "## Targets (executions at 0.5-1.6x; every execution for the last four)",
        "",
        "| target | limit | coarm (worst execution) | met |",
        "|---|---|---|---|",
    ]
    for key, row in targets.items():
        value = "-" if row["value"] is None else f"{row['value']:.4g}"
        met = "-" if row["met"] is None else ("yes" if row["met"] else "**no**")
        lines.append(f"| {key} | {row['limit']} | {value} ({row['worst']}) | {met} |")
    lines += ["", "## Every execution and ablation", "", suite_table(results), "", "## Figures", ""]
    for title, name in figures:
        lines += [f"### {title}", "", f"![{title}]({name})", ""]
    lines.append(f"_Made by `coarm demo` in {seconds:.0f} s._")
    from .io import atomic_open

    with atomic_open(path, "w") as f:
        f.write("\n".join(lines) + "\n")


def run_demo(directory, seed=0, progress=None):
    """Run the demo and write everything to ``directory``.

    Parameters
    ----------
    directory : str or os.PathLike
        Created if missing.
    seed : int
    progress : callable, optional
        ``progress(text)`` for each step.

    Returns
    -------
    dict
        The content of ``metrics.json``.
    """
    from . import plots
    from .evaluation import VARIANTS, evaluate_suite
    from .io import (
        atomic_open,
        output_folder,
        write_demonstrations,
        write_follower_output_csv,
        write_leader_stream_csv,
    )
    from .model import fit
    from .scenarios import peg_transfer, standard_executions

    say = progress or (lambda text: None)
    start = time.perf_counter()
    from .compiled import resolve_backend

    fast = resolve_backend("auto") == "numba"
    if not fast:
        say("numba is not installed: the NumPy kernels are several times slower (pip install 'coarm[fast]'); "
            "the ablations run on one execution only")  # fmt: skip
    out = output_folder(directory)

    demos = peg_transfer(seed=seed)
    write_demonstrations(os.path.join(out, "demos.csv"), demos)
    say(f"{len(demos)} peg-transfer demonstrations, {demos.n_samples} samples -> {out}/demos.csv")
    model = fit(demos)
    model.save(os.path.join(out, "model.npz"))
    db = model.database
    say(f"fitted: {db.n_levels} levels, {len(db.level_nodes(-1))} last-level nodes -> {out}/model.npz")

    executions = standard_executions(demos, seed=seed)
    results, runs = evaluate_suite(model, demos, executions, variants={"coarm": {}}, progress=say)
    # the ablations on every execution with the compiled kernels; without them (several times slower)
    # on the one execution the speed-adaptation figure shows
    ablated = executions if fast else {"slow-pauses": executions["slow-pauses"]}
    for variant, changes in VARIANTS.items():
        if variant != "coarm":
            more, more_runs = evaluate_suite(model, demos, ablated, variants={variant: changes}, progress=say)
            results.update(more)
            runs.update(more_runs)

    steady = executions["steady"]
    write_leader_stream_csv(os.path.join(out, "steady.leader.csv"), steady.t, steady.states, steady.leaders)
    run = runs["coarm"]["steady"]
    write_follower_output_csv(os.path.join(out, "steady.follower.csv"), *model.output_table(run))

    say("figures")
    figures = [
        ("Fig. 6: demonstrations and the last level's nodes", "fig6_database.png"),
        ("Fig. 7: recognition along the steady execution", "fig7_recognition.png"),
        ("Fig. 8: speed adaptation (slow operator with pauses) and the two ablations", "fig8_speed_adaptation.png"),
        ("Fig. 9: change of intent", "fig9_intent_change.png"),
        ("Metrics of every execution and variant", "metrics.png"),
    ]
    plots.plot_database(model, demos, os.path.join(out, figures[0][1]))
    plots.plot_recognition(model, demos, steady, runs["coarm"]["steady"], os.path.join(out, figures[1][1]))
    slow = executions["slow-pauses"]
    plots.plot_speed_adaptation(
        slow, runs["coarm"]["slow-pauses"], os.path.join(out, figures[2][1]),
        no_adaptation=runs["no-speed-adaptation"]["slow-pauses"], pose_at_phase=runs["pose-at-phase"]["slow-pauses"],
        demos=demos,
    )  # fmt: skip
    plots.plot_intent_change(demos, executions["intent-change"], runs["coarm"]["intent-change"],
                             os.path.join(out, figures[3][1]), model=model)  # fmt: skip
    plots.plot_metrics(results, os.path.join(out, figures[4][1]))

    targets = check_targets(results)
    seconds = time.perf_counter() - start
    document = {"seed": int(seed), "task": "peg-transfer", "targets": targets, "suite": results,
                "tree": db.describe(), "seconds": seconds}  # fmt: skip
    with atomic_open(os.path.join(out, "metrics.json"), "w") as f:
        json.dump(document, f, indent=2, sort_keys=True, default=float)
        f.write("\n")
    _report(os.path.join(out, "report.md"), demos, model, results, targets, figures, seconds)
    met = sum(1 for r in targets.values() if r["met"])
    say(f"{met} of {len(targets)} targets met; report in {out}/report.md ({seconds:.0f} s)")
    return document
