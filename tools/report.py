"""The report of a sweep, or of any folder of run folders: Table 1, Fig. 2, Fig. 3, the cost table.

    python tools/report.py runs/sweep-table1-b0.01   # table1.md, report.json, fig2.png,
                                                     # fig3.png in .../report
    python tools/report.py results/hopper-b0.05 --no-figures   # the tables alone (no matplotlib)
    python tools/report.py curves runs/irmirl-hopper-* --out curves.png  # a metric of run folders
    python tools/report.py curves runs/a runs/b --metric eval/d4rl_normalized_score \\
        --label i-RMIRL --label BC
    python tools/report.py transfer results/transfer-hopper   # tools/transfer.py's runs

It reads what the runs wrote: a sweep's sweep.json (its runs, started or not), each run
folder's args.json (what it was started with) and metrics.jsonl (common.read_metrics), and the
sweep's status.json (wall times). Table 1: per cell the mean and population std over seeds of
each run's final IQM, the paper's numbers beside them, and every flag of its runs' args.json that
differs from today's defaults; the aggregate IQM with a stratified bootstrap CI (rliable, else
bootstrap_iqm_ci); Fig. 2, i-RMIRL's TD weight x expert ratio grid and the rule deciding each of
the paper's claims on it; Fig. 3, the learning curves of Table 1's settings; the cost of the
full-length Table 1 at the logged speeds. `curves` plots one metric of given run folders against
the step, runs sharing a label averaged (e.g. seeds), the band their min-max; `transfer` tables
tools/transfer.py's runs (transfer.md, transfer.png: what SAC maximised and the IRL run its
learned reward came from, its true-reward scores in the shifted env, the zero-shot policies and
their runs). `python tools/sweep.py report ...` is the same program.
Figures need matplotlib (pip install -e ".[report]"). Docs: docs/sweep.md.
"""

import contextlib
import json
import os
import sys
import warnings
from collections import defaultdict

import numpy as np

# a tool of the repository: the scripts and common.py are one folder up
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import common  # noqa: E402
from common import UserError, dataset_tag, read_metrics  # noqa: E402
from tools.sweep import (  # noqa: E402
    ALGOS,
    IGNORES_DATASET,
    PRESETS,
    SCALED_EPOCH_FLAGS,
    SCORE,
    csv,
    logged_speeds,
    parse_script_args,
    read_manifest,
    run_folder,
    script_parser,
)

# The paper's Table 1 (mean +- std over 3 seeds of each run's 30-episode IQM, D4RL-normalised).
PAPER_ALGOS = ("bc", "ibc", "recoil", "rmirl", "irmirl")
OURS = "eval/normalized_score"  # 100 = our expert's deterministic return (SCORE is D4RL's)
ALGO_NAMES = {"bc": "BC", "ibc": "IBC", "recoil": "RECOIL", "rmirl": "RMIRL", "irmirl": "i-RMIRL"}
PAPER_TABLE1 = {
    ("halfcheetah", "medium-expert"): (
        (40.02, 16.98),
        (29.31, 9.26),
        (104.14, 0.93),
        (106.67, 1.05),
        (103.07, 0.80),
    ),
    ("halfcheetah", "medium-replay"): (
        (40.02, 16.98),
        (29.31, 9.26),
        (77.80, 9.22),
        (100.04, 1.49),
        (94.50, 3.05),
    ),
    ("hopper", "medium-expert"): (
        (89.76, 10.85),
        (56.78, 6.31),
        (98.92, 3.21),
        (96.82, 5.30),
        (96.74, 4.02),
    ),
    ("hopper", "medium-replay"): (
        (89.76, 10.85),
        (56.78, 6.31),
        (81.28, 15.77),
        (99.12, 0.30),
        (100.18, 0.28),
    ),
    ("walker2d", "medium-expert"): (
        (99.46, 0.22),
        (78.35, 18.42),
        (100.27, 0.20),
        (99.14, 0.33),
        (99.98, 0.32),
    ),
    ("walker2d", "medium-replay"): (
        (99.46, 0.22),
        (78.35, 18.42),
        (99.95, 0.34),
        (95.56, 8.15),
        (99.23, 0.58),
    ),
}
ENV_ORDER = ("halfcheetah", "hopper", "walker2d")  # the paper's row order
DATASET_ORDER = ("medium-expert", "medium-replay")


# ================================================================ the runs
RUN_CONTROL = {
    "env", "dataset", "expert_dataset", "seed", "total_steps", "eval_every", "eval_episodes",
    "final_eval_episodes", "log_every", "checkpoint_every", "threads", "device", "data_dir", "out",
    "resume", "save_model", "benchmark", "track", "no_progress",
}  # fmt: skip


_defaults = {}


def script_defaults(algo, env):
    """Today's value of each flag of `algo`.py for `env` (some defaults depend on the env)."""
    if (algo, env) not in _defaults:
        _defaults[(algo, env)] = vars(parse_script_args(algo, ["--env", env]))
    return _defaults[(algo, env)]


def presets(algo):
    # a preset (irmirl.py --release) is recorded as the flags it set, each on its own: naming it
    # beside them would claim flags that a run overrode back to their defaults
    return set(script_parser(algo).presets)


def run_config(algo, values, named=None):
    """The flags of a run that differ from its script's defaults (for its env), run control aside;
    with `named`, only those (the flags its sweep gave it: its cell), else all but presets."""
    defaults = script_defaults(algo, values["env"])
    return {
        k: v
        for k, v in sorted(values.items())
        if k not in RUN_CONTROL
        and (named is not None or k not in presets(algo))
        and k in defaults
        and v != defaults[k]
        and (named is None or k in named)
    }


def newer_flags(algo, values):
    """The flags of `algo`.py today that a run's args.json lacks (added since it started): what
    it ran is their behaviour before they existed, which their default need not be."""
    defaults = script_defaults(algo, values["env"])
    return sorted(k for k in defaults if k not in values and k not in RUN_CONTROL | presets(algo))


def option(algo, dest, value=None):
    """The command-line flag of `dest`: the switch that sets `value` where one does (a
    store_false switch is --no-...), else the flag that takes it."""
    actions = [a for a in script_parser(algo).actions if a.dest == dest and a.option_strings]
    switch = [a for a in actions if a.nargs == 0 and type(value) is bool and a.const is value]
    chosen = (switch or [a for a in actions if a.nargs != 0] or actions or [None])[0]
    if chosen is None:
        return "--" + dest.replace("_", "-")
    return next((o for o in chosen.option_strings if o.startswith("--")), chosen.option_strings[0])


def flag_text(algo, dest, value):
    """One flag as it is typed: a switch bare, a float with :g, an int as it is (:g would write
    1000000 as 1e+06, which an int flag rejects), a list's items after the flag."""
    flag = option(algo, dest, value)
    actions = [a for a in script_parser(algo).actions if a.dest == dest]
    if type(value) is bool and any(a.nargs == 0 and a.const is value for a in actions):
        return flag
    items = value if isinstance(value, (list, tuple)) else [value]
    return " ".join([flag] + [f"{v:g}" if type(v) is float else str(v) for v in items])


def flags_text(algo, config):
    """{dest: value} as a command line of `algo`.py, flags sorted by name."""
    ordered = sorted(config.items(), key=lambda kv: option(algo, kv[0], kv[1]))
    return " ".join(flag_text(algo, k, v) for k, v in ordered)


def saved_args(folder):
    """The arguments a run was started with (args.json in its run folder), or None."""
    path = os.path.join(folder or "", "args.json")
    if not os.path.isfile(path):
        return None
    with open(path) as f:
        return json.load(f)


def named_flags(algo, argv):
    """The dests of the flags in `argv`."""
    options = [script_parser(algo).option(a) for a in argv if a.startswith("--")]
    return {a.dest for a in options if a is not None}


def collect_runs(sweep_dir):
    """Every run under `sweep_dir`: the sweep's own (sweep.json, started or not) and any other
    run folder found there. Status: finished, in progress, interrupted, failed or not started."""
    expected = read_manifest(sweep_dir)["runs"]
    runs, seen = [], set()

    def add(key, algo, folder, values, out=None, named=None, saved=True):
        rows = read_metrics(folder)
        final = rows.get(values["total_steps"], {})
        status = (
            "finished"
            if "eval/normalized_score" in final
            else ("in progress" if folder else "not started")
        )
        status_file, recorded = os.path.join(out or "", "status.json"), None
        if out and os.path.isfile(status_file):
            with contextlib.suppress(OSError, ValueError), open(status_file) as f:
                recorded = json.load(f)
        if status != "finished" and recorded is not None:
            # a run whose attempt ended without finishing (SIGTERM, a lost worker, a session's
            # end that took its checkpoint) says so rather than "in progress"
            said = recorded.get("status", "failed")
            status = said if said in ("failed", "interrupted") else "in progress"
        evals = {s: r[SCORE] for s, r in sorted(rows.items()) if SCORE in r}
        ours = {s: r[OURS] for s, r in sorted(rows.items()) if OURS in r}
        speed = logged_speeds(rows.values())
        wall = recorded.get("seconds_total") if status == "finished" and recorded else None
        runs.append({
            "key": key, "algo": algo, "env": values["env"], "seed": values["seed"],
            "dataset": None if algo in IGNORES_DATASET else dataset_tag(values["dataset"]),
            "config": run_config(algo, values, named), "flags": run_config(algo, values),
            "newer_flags": newer_flags(algo, values) if saved else [],
            "total_steps": values["total_steps"],
            "final_eval_episodes": values["final_eval_episodes"],
            "status": status, "folder": folder,
            "final": final.get(SCORE) if status == "finished" else None,
            "final_ours": final.get(OURS) if status == "finished" else None,
            "curve": evals, "curve_ours": ours, "last_step": max(rows, default=0),
            "updates_per_second": float(np.median(speed)) if speed else None, "wall_seconds": wall,
            "data_sha256": values.get("data_sha256"),
        })  # fmt: skip
        if folder:
            seen.add(os.path.abspath(folder))

    for key, spec in expected.items():
        folder = run_folder(os.path.join(sweep_dir, key))
        # what the run was started with; a run not started yet, what it will be. Its setting: the
        # flags its sweep gave it (a default may have changed since, which its args.json shows)
        saved = saved_args(folder)
        values = saved or vars(parse_script_args(spec["algo"], spec["argv"]))
        named = named_flags(spec["algo"], spec["argv"])
        add(
            key,
            spec["algo"],
            folder,
            values,
            os.path.join(sweep_dir, key),
            named,
            saved is not None,
        )
    for parent, dirs, files in os.walk(sweep_dir):
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        name = os.path.basename(parent)
        algo = name.split("-")[0]
        if "args.json" in files and algo in ALGOS and os.path.abspath(parent) not in seen:
            values = saved_args(parent)
            # a run in a folder of its own (<sweep>/<key>/<run folder>) is named by that folder
            holder = os.path.dirname(parent)
            key = os.path.relpath(
                holder if os.path.abspath(holder) != os.path.abspath(sweep_dir) else parent,
                sweep_dir,
            )
            add(key, algo, parent, values, holder)
    if not runs:
        raise UserError(
            f"{sweep_dir}: no runs found (no sweep.json, no run folders with args.json)"
        )
    return runs


def group_runs(runs):
    """{(algo, env, dataset, config, total steps): runs}, the seeds of one setting."""
    groups = defaultdict(list)
    for r in runs:
        groups[
            (
                r["algo"],
                r["env"],
                r["dataset"],
                json.dumps(r["config"], default=str),
                r["total_steps"],
            )
        ].append(r)
    return groups


# ================================================================ statistics
def bootstrap_iqm_ci(scores_per_seed, reps=2000, alpha=0.05, seed=0):
    """IQM across seeds (all episodes pooled) with a stratified bootstrap CI: aggregate_iqm's
    and iqm_curve's statistic where rliable is not installed."""
    rng = np.random.default_rng(seed)
    runs = [np.asarray(s, np.float64) for s in scores_per_seed]
    point = common.iqm(np.concatenate(runs))
    stats = [
        common.iqm(np.concatenate([r[rng.integers(0, len(r), len(r))] for r in runs]))
        for _ in range(reps)
    ]
    return point, float(np.quantile(stats, alpha / 2)), float(np.quantile(stats, 1 - alpha / 2))


@contextlib.contextmanager
def numpy_global_seed(seed):
    """rliable 1.2 draws its bootstrap indices from numpy's global RNG and ignores the
    `random_state` it is given (StratifiedBootstrap.update_indices), so a report's CIs
    changed from one run to the next. Seed the global RNG for the call, then put it back."""
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def aggregate_iqm(matrix, reps, seed=0):
    """IQM over runs x tasks with a stratified bootstrap 95% CI (runs resampled within each
    task), by rliable (Agarwal et al. 2021) when installed, else by bootstrap_iqm_ci
    (the same statistic). Returns (point, low, high, method)."""
    matrix = np.asarray(matrix, np.float64)
    try:
        from rliable import library as rly
        from rliable import metrics
    except ImportError:
        point, low, high = bootstrap_iqm_ci(list(matrix.T), reps=reps, seed=seed)
        return point, low, high, "bootstrap_iqm_ci (rliable not installed)"
    # arch: it will stop taking a RandomState
    with warnings.catch_warnings(), numpy_global_seed(seed):
        warnings.simplefilter("ignore", FutureWarning)
        point, ci = rly.get_interval_estimates(
            {"x": matrix}, lambda s: np.array([metrics.aggregate_iqm(s)]), reps=reps,
            random_state=np.random.RandomState(seed),
        )  # fmt: skip
    return (
        float(point["x"][0]),
        float(ci["x"][0, 0]),
        float(ci["x"][1, 0]),
        "rliable stratified bootstrap",
    )


def iqm_curve(values, reps, seed=0):
    """Per column (evaluation step) of `values` [runs, steps]: IQM across runs
    and a bootstrap 95% CI."""
    values = np.asarray(values, np.float64)
    try:
        from rliable import library as rly
        from rliable import metrics
    except ImportError:
        cis = [bootstrap_iqm_ci([col], reps=reps, seed=seed) for col in values.T]
        return tuple(np.array(c) for c in zip(*cis))

    def per_step(s):
        return np.array([metrics.aggregate_iqm(s[..., j]) for j in range(s.shape[-1])])

    with warnings.catch_warnings(), numpy_global_seed(seed):
        warnings.simplefilter("ignore", FutureWarning)
        point, ci = rly.get_interval_estimates(
            {"x": values[:, None, :]}, per_step, reps=reps, random_state=np.random.RandomState(seed)
        )
    return point["x"], ci["x"][0], ci["x"][1]


# ========================================================== Table 1, the cost table, Fig. 2, Fig. 3
# flags a reduced --budget shrinks with the steps: a run at the defaults of its budget differs
# from the scripts' defaults in these alone
BUDGET_SCALED = {f.replace("-", "_") for f in SCALED_EPOCH_FLAGS}


def pick_group(groups, algo, env, dataset):
    """The runs of one Table 1 cell: the setting with the scripts' defaults (the paper's; at a
    reduced budget, with its shrunk schedules), or the only setting there is; several other
    settings are ambiguous and give none."""
    cands = [
        (k, g)
        for k, g in groups.items()
        if k[:2] == (algo, env) and k[2] == (None if algo in IGNORES_DATASET else dataset)
    ]
    default = [c for c in cands if set(json.loads(c[0][3])) <= BUDGET_SCALED] or (
        cands if len(cands) == 1 else []
    )
    return max(
        default,
        key=lambda c: (sum(r["status"] == "finished" for r in c[1]), c[0][4]),
        default=(None, []),
    )


def cell(scores, expected):
    if not scores:
        return f"— (0/{expected})"
    text = f"{np.mean(scores):.1f} ± {np.std(scores):.1f}"
    return text if len(scores) == expected else f"{text} †{len(scores)}/{expected}"


def build_report(sweep_dir, reps=2000, curve_reps=500, workers=(1, 8, 24, 72)):
    runs = collect_runs(sweep_dir)
    groups = group_runs(runs)
    algos = [a for a in PAPER_ALGOS if any(r["algo"] == a for r in runs)]
    rows = sorted(
        {(r["env"], r["dataset"]) for r in runs if r["dataset"] is not None}
        or {(r["env"], d) for r in runs for d in DATASET_ORDER},
        key=lambda ed: (_index(ENV_ORDER, ed[0]), _index(DATASET_ORDER, ed[1]), ed[1]),
    )
    table, used = [], {}
    for env, dataset in rows:
        row = {"env": env, "dataset": dataset, "cells": {}}
        for algo in algos:
            key, group = pick_group(groups, algo, env, dataset)
            scores = [r["final"] for r in group if r["status"] == "finished"]
            paper = PAPER_TABLE1.get((env, dataset))
            row["cells"][algo] = {
                "mean": float(np.mean(scores)) if scores else None,
                "std": float(np.std(scores)) if scores else None,
                "finished": len(scores), "runs": len(group),
                "seeds": {r["seed"]: {"status": r["status"], "final": r["final"],
                                      "final_ours": r["final_ours"], "last_step": r["last_step"],
                                      "key": r["key"]} for r in group},
                "config": json.loads(key[3]) if key else None,
                "total_steps": key[4] if key else None,
                "paper": (dict(zip(("mean", "std"), paper[PAPER_ALGOS.index(algo)]))
                          if paper else None),
            }  # fmt: skip
            if key:
                used[key] = group
        table.append(row)
    # the aggregate over every task of an algorithm, once all of its runs have finished
    aggregate = {}
    for algo in algos:
        cells = {}
        for key, group in used.items():
            if key[0] == algo:
                cells[key] = [r for r in group if r["status"] == "finished"]
        per_task = [sorted(g, key=lambda r: r["seed"]) for g in cells.values()]
        total = sum(len(used[k]) for k in cells)
        finished = sum(len(t) for t in per_task)
        entry = {"tasks": len(per_task), "runs": total, "finished": finished,
                 "seeds_per_task": sorted({len(t) for t in per_task})}  # fmt: skip
        # the stratified bootstrap resamples a runs x tasks matrix: equal seeds per task
        if per_task and finished == total and len(entry["seeds_per_task"]) == 1:
            matrix = np.array([[r["final"] for r in t] for t in per_task]).T
            point, low, high, method = aggregate_iqm(matrix, reps)
            entry |= {"iqm": point, "ci95": [low, high], "method": method}
        aggregate[algo] = entry
    report = {
        "metric": SCORE,
        "statistic": "per run: IQM of its final-evaluation episodes; per cell: mean and std "
        "(numpy, ddof=0) over seeds; aggregate: IQM over runs x tasks, stratified bootstrap 95% CI",
        "table1": table, "aggregate": aggregate, "fig2": fig2_data(groups),
        "fig3": fig3_data(used, curve_reps),
        "runs": [{k: v for k, v in r.items() if k != "curve"} for r in runs],
    }  # fmt: skip
    report |= run_flags(used, algos)
    report["cost"] = cost_data(runs, workers)
    report["markdown"] = table_markdown(report, algos)
    report["runs_markdown"] = runs_markdown(runs)
    return report


def run_flags(used, algos):
    """Per algorithm of the table, what its runs' args.json hold beyond today's defaults (each
    distinct set once, in flag syntax; "" for runs at the defaults) and the flags newer than any
    of its runs. A cell is grouped on the flags its sweep gave it, so a default that changed
    since the runs shows here alone."""
    flags, newer = {}, {}
    for algo in algos:
        runs = [r for key, group in used.items() if key[0] == algo for r in group]
        texts = sorted({flags_text(algo, r["flags"]) for r in runs})
        if any(texts):
            flags[algo] = texts
        dests = {d for r in runs for d in r["newer_flags"]}
        if dests:
            newer[algo] = sorted(option(algo, d) for d in dests)
    return {"flags": flags, "newer_flags": newer}


def flags_markdown(report, algos):
    listed = "; ".join(
        f"{ALGO_NAMES[a]}: {text or 'none'}" for a in algos for text in report["flags"].get(a, [])
    )
    lines = [
        "",
        "Non-default flags (each run's args.json against today's defaults, run control such as "
        f"--total-steps and --eval-every aside): {listed or 'none'}",
    ]
    if report["newer_flags"]:
        newer = "; ".join(
            f"{ALGO_NAMES[a]}: {' '.join(report['newer_flags'][a])}"
            for a in algos
            if a in report["newer_flags"]
        )
        lines += ["", f"Flags newer than these runs (not in their args.json): {newer}"]
    return lines


def seeds_per_cell(counts):
    """'3', or '1-2' where cells differ: how many finished seeds each mean is over."""
    counts = sorted(counts) or [0]
    return str(counts[0]) if counts[0] == counts[-1] else f"{counts[0]}-{counts[-1]}"


def cost_data(runs, workers):
    """What the full-length Table 1 would take at the speeds this sweep's finished runs logged.
    Per algorithm: the median over its finished runs of each run's median updates/s (one
    thread each), the paper's steps (the script's default --total-steps) and its number of
    Table 1 runs, so training hours = steps / updates/s. Wall times the sweep recorded (start-up,
    data, pretraining and evaluations included) are scaled by paper steps / run steps too: a
    budget shrinks the pretraining and the anneal with the steps, so that is the same shape."""
    preset, algos = PRESETS["table1"], {}
    for algo in PAPER_ALGOS:
        done = [
            r
            for r in runs
            if r["algo"] == algo and r["status"] == "finished" and r["updates_per_second"]
        ]
        if not done:
            continue
        steps = script_parser(algo).get_default("total_steps")
        count = (
            len(preset["envs"])
            * len(preset["seeds"])
            * (1 if algo in IGNORES_DATASET else len(preset["datasets"]))
        )
        ups = float(np.median([r["updates_per_second"] for r in done]))
        walls = [
            r["wall_seconds"] * steps / r["total_steps"] / 3600 for r in done if r["wall_seconds"]
        ]
        algos[algo] = {
            "finished_runs": len(done), "envs": sorted({r["env"] for r in done}),
            "updates_per_second": ups, "run_steps": sorted({r["total_steps"] for r in done}),
            "paper_steps": steps, "table1_runs": count,
            "hours_per_run": steps / ups / 3600, "core_hours": count * steps / ups / 3600,
            "wall_runs": len(walls),
            "wall_hours_per_run": float(np.median(walls)) if walls else None,
        }  # fmt: skip
    missing = [a for a in PAPER_ALGOS if a not in algos]

    def makespan(hours, n):  # longest runs first, each to the worker free first
        loads = [0.0] * n
        for h in sorted(hours, reverse=True):
            loads[loads.index(min(loads))] += h
        return max(loads)

    training = [a["hours_per_run"] for a in algos.values() for _ in range(a["table1_runs"])]
    walled = [a["wall_hours_per_run"] for a in algos.values() for _ in range(a["table1_runs"])]
    return {
        "algos": algos, "not_measured": missing, "core_hours": sum(training),
        "hours_on_workers": {n: makespan(training, n) for n in workers},
        "wall_core_hours": sum(walled) if None not in walled else None,
        "wall_hours_on_workers": ({n: makespan(walled, n) for n in workers}
                                  if None not in walled else None),
    }  # fmt: skip


def cost_markdown(cost):
    if not cost["algos"]:
        return ["", "Cost: no finished run has logged its updates/s yet."]
    lines = [
        "", "Cost of the full-length Table 1 at the speeds these runs logged (one thread per "
        "run): training hours = the paper's steps / the median over finished runs of each run's "
        "median updates/s; wall hours = the sweep's recorded wall time per run (start-up, data, "
        "pretraining, evaluations), scaled by paper steps / run steps.", "",
        "| Algorithm | finished runs (envs) | updates/s | run steps → paper steps | training h "
        "per run | Table 1 runs | training core-hours | wall h per run (runs timed) |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]  # fmt: skip
    for algo, a in cost["algos"].items():
        wall = f"{a['wall_hours_per_run']:.1f} ({a['wall_runs']})" if a["wall_runs"] else "—"
        lines.append(
            f"| {ALGO_NAMES[algo]} | {a['finished_runs']} ({', '.join(a['envs'])}) | "
            f"{a['updates_per_second']:.1f} | {'/'.join(map(str, a['run_steps']))} → "
            f"{a['paper_steps']} | {a['hours_per_run']:.1f} | {a['table1_runs']} | "
            f"{a['core_hours']:.0f} | {wall} |"
        )
    missing = ", ".join(ALGO_NAMES[a] for a in cost["not_measured"])
    partial = f" (without {missing}: not measured)" if missing else ""
    on = ", ".join(f"{n}: {h:.1f} h" for n, h in cost["hours_on_workers"].items())
    lines += ["", f"Training alone{partial}: {cost['core_hours']:.0f} core-hours; on N workers "
              f"(longest runs first, one run per worker at a time) N = {on}."]  # fmt: skip
    if cost["wall_hours_on_workers"]:
        on = ", ".join(f"{n}: {h:.1f} h" for n, h in cost["wall_hours_on_workers"].items())
        lines.append(
            f"By the scaled wall times: {cost['wall_core_hours']:.0f} core-hours; N = {on}."
        )
    return lines


def _index(order, item):
    return order.index(item) if item in order else len(order)


def table_markdown(report, algos):
    steps = sorted(
        {
            c["total_steps"]
            for row in report["table1"]
            for c in row["cells"].values()
            if c["total_steps"]
        }
    )
    episodes = sorted({r["final_eval_episodes"] for r in report["runs"]})
    seeds = seeds_per_cell(
        c["finished"] for row in report["table1"] for c in row["cells"].values() if c["runs"]
    )
    lines = [
        f"D4RL-normalised score: mean ± population std (ddof 0) over seeds ({seeds} per cell) of "
        f"each run's IQM over its {'/'.join(map(str, episodes))} final evaluation episodes; in "
        "parentheses the paper's Table 1 (mean ± std over 3 seeds). Training steps: "
        f"{', '.join(map(str, steps))}.",
        "",
        "| Environment | Dataset | " + " | ".join(ALGO_NAMES[a] for a in algos) + " |",
        "|---|---|" + "---:|" * len(algos),
    ]
    for row in report["table1"]:
        cells = []
        for algo in algos:
            c = row["cells"][algo]
            scores = [s["final"] for s in c["seeds"].values() if s["status"] == "finished"]
            paper = f" ({c['paper']['mean']:.2f} ± {c['paper']['std']:.2f})" if c["paper"] else ""
            cells.append(cell(scores, c["runs"]) + paper)
        lines.append(f"| {row['env']} | {row['dataset']} | " + " | ".join(cells) + " |")
    agg = []
    for algo in algos:
        a = report["aggregate"][algo]
        if "iqm" in a:
            agg.append(f"{a['iqm']:.1f} [{a['ci95'][0]:.1f}, {a['ci95'][1]:.1f}]")
        elif a["finished"] == a["runs"] and a["runs"]:
            seeds = ", ".join(map(str, a["seeds_per_task"]))
            agg.append(f"— (unequal seeds per task: {seeds})")
        else:
            agg.append(f"— ({a['finished']}/{a['runs']})")
    lines.append("| **aggregate IQM** | 95% CI | " + " | ".join(agg) + " |")
    methods = sorted({a["method"] for a in report["aggregate"].values() if "method" in a})
    lines += ["",
              "Aggregate: IQM over all runs x tasks of an algorithm, "
              f"{', '.join(methods) or 'not computed yet'}; BC and IBC count each env once (they "
              "use no suboptimal data)."]  # fmt: skip
    lines += ours_markdown(report, algos)
    lines += fig2_markdown(report)
    pending = [r for r in report["runs"] if r["status"] != "finished"]
    if pending:
        lines += ["", f"† seeds finished / runs. Not averaged in ({len(pending)}):"]
        for r in sorted(pending, key=lambda r: r["key"]):
            lines.append(
                f"- `{r['key']}`: {r['status']}"
                + (f" (step {r['last_step']})" if r["last_step"] else "")
            )
    lines += flags_markdown(report, algos)
    lines += fig2_per_run_markdown(report)
    lines += cost_markdown(report["cost"])
    return "\n".join(lines) + "\n"


def ours_markdown(report, algos):
    """The same cells on our normalisation (0 = random actions, 100 = our expert acting
    deterministically), and where our expert sits on D4RL's scale: our halfcheetah expert is
    below D4RL's, so a D4RL-normalised halfcheetah cell reads against the paper only beside it."""
    names = " | ".join(ALGO_NAMES[a] for a in algos)
    lines = ["",
             "The same runs on our normalisation (100 = our expert's deterministic return, 0 = "
             "random actions; mean ± population std over seeds as above), and our expert on "
             "D4RL's scale:", "",
             f"| Environment | Dataset | our expert, D4RL-normalised | {names} |",
             "|---|---|---:|" + "---:|" * len(algos)]  # fmt: skip
    for row in report["table1"]:
        expert = common.normalized_score(
            row["env"], common.reference_returns(row["env"])[1], common.D4RL_REF[row["env"]]
        )
        cells = []
        for algo in algos:
            c = row["cells"][algo]
            cells.append(
                cell(
                    [s["final_ours"] for s in c["seeds"].values() if s["status"] == "finished"],
                    c["runs"],
                )
            )
        lines.append(
            f"| {row['env']} | {row['dataset']} | {float(expert):.1f} | " + " | ".join(cells) + " |"
        )
    return lines


def late_mean(run):
    """A run's mean score over its evaluations in the second half of training (the final one
    included): a reading that one dip at the end does not decide, as it can the final score."""
    return float(np.mean([v for s, v in run["curve"].items() if s > run["total_steps"] / 2]))


def run_summary(run):
    """What one finished run did along the way, which its final score and a mean across seeds
    hide: its lowest and highest evaluation, how often it fell (evaluations below half of our
    expert's score), when it first came near the expert (90% of it), its second-half mean, its
    speed and wall time."""
    ours = run["curve_ours"]
    near = [s for s, v in ours.items() if v >= 90]
    return {
        "seed": run["seed"], "final": run["final"], "late": late_mean(run),
        "lowest": min(run["curve"].values()), "highest": max(run["curve"].values()),
        "evaluations": len(ours), "below_half": sum(v < 50 for v in ours.values()),
        "first_near_expert": near[0] if near else None,
        "updates_per_second": run["updates_per_second"],
        "wall_minutes": run["wall_seconds"] / 60 if run["wall_seconds"] is not None else None,
    }  # fmt: skip


def runs_markdown(runs):
    """runs.md: every finished run of the folder, one row, in Table 1's order (env, dataset,
    algorithm, then seed): with two seeds a cell's mean can be one run at the expert and one
    fallen, and a final score one evaluation that caught a dip. Flags are shown where they are
    not the same for every finished run of that algorithm (those are in table1.md)."""
    finished = [r for r in runs if r["status"] == "finished"]
    if not finished:
        return "No finished run yet.\n"
    shared = {}
    for algo in {r["algo"] for r in finished}:
        configs = [r["config"] for r in finished if r["algo"] == algo]
        shared[algo] = {k: v for k, v in configs[0].items() if all(c.get(k) == v for c in configs)}

    def flags(r):
        own = {k: v for k, v in r["config"].items() if shared[r["algo"]].get(k) != v}
        return ", ".join(f"{k.replace('_', '-')}={v:g}" if isinstance(v, float) else
                         f"{k.replace('_', '-')}={v}" for k, v in sorted(own.items()))  # fmt: skip

    def place(r):  # Table 1's row order, then the algorithm's column, then the run
        return (_index(ENV_ORDER, r["env"]), _index(DATASET_ORDER, r["dataset"]),
                r["dataset"] or "", _index(PAPER_ALGOS, r["algo"]),
                [(k, 0, v) if isinstance(v, (int, float)) else (k, 1, str(v))
                 for k, v in sorted(r["config"].items())], r["seed"])  # fmt: skip

    order = sorted(finished, key=place)
    with_flags = any(flags(r) for r in order)
    with_data = any(r.get("data_sha256") for r in order)
    lines = [
        "Every finished run, one row: its final score, the mean of its evaluations over the "
        "second half of training (the final one included) and the lowest and highest of all its "
        "evaluations, D4RL-normalised as in Table 1; how many evaluations fell below 50 and the "
        "first that reached 90 on our normalisation (100 = our expert); its median updates/s "
        "and recorded wall time (start-up, data, pretraining and evaluations included).",
        "",
        "| Algorithm | Environment | Dataset | seed |"
        + (" flags |" if with_flags else "")
        + " steps | final | second-half mean | lowest | highest | evaluations below 50 "
        "| first evaluation ≥ 90 (step) | updates/s | wall (min) |"
        + (" data sha256 (expert / suboptimal) |" if with_data else ""),
        "|---|---|---|---:|"
        + ("---|" if with_flags else "")
        + "---:|" * 9
        + ("---|" if with_data else ""),
    ]
    for r in order:
        s = run_summary(r)
        near = _steps(s["first_near_expert"]) if s["first_near_expert"] is not None else "—"
        ups = f"{s['updates_per_second']:.1f}" if s["updates_per_second"] is not None else "—"
        wall = f"{s['wall_minutes']:.1f}" if s["wall_minutes"] is not None else "—"
        lines.append(
            f"| {ALGO_NAMES[r['algo']]} | {r['env']} | {r['dataset'] or '—'} | {r['seed']} |"
            + (f" {flags(r) or '—'} |" if with_flags else "")
            + f" {_steps(r['total_steps'])} | {s['final']:.1f} | {s['late']:.1f} | "
            f"{s['lowest']:.1f} | {s['highest']:.1f} | {s['below_half']} of {s['evaluations']} | "
            f"{near} | {ups} | {wall} |" + (f" {data_fingerprint(r)} |" if with_data else "")
        )
    return "\n".join(lines + data_warnings(order)) + "\n"


def data_fingerprint(r):
    """The first 12 hex digits of each dataset's sha256 a run recorded (args.json), or —."""
    sha = r.get("data_sha256") or {}
    return " / ".join(sha[k][:12] for k in ("expert", "suboptimal") if k in sha) or "—"


def data_warnings(runs):
    """A line per cell (algorithm, env, dataset, flags) whose runs trained on different bytes:
    their scores are not seeds of one experiment (a dataset rebuilt elsewhere can differ)."""
    cells = defaultdict(list)
    for r in runs:
        if r.get("data_sha256"):
            key = (r["algo"], r["env"], r["dataset"], json.dumps(r["config"], default=str))
            cells[key].append(r)
    lines = []
    for (algo, env, dataset, _), group in cells.items():
        if len({json.dumps(r["data_sha256"], sort_keys=True) for r in group}) > 1:
            seen = ", ".join(f"seed {r['seed']} {data_fingerprint(r)}" for r in group)
            lines.append(
                f"\n**Warning:** the {ALGO_NAMES[algo]} runs of {env} {dataset or ''} trained on "
                f"different data bytes ({seen}); they are not seeds of one experiment."
            )
    return lines


def fig2_data(groups):
    """i-RMIRL's TD weight x expert ratio grids: per env and dataset, the runs that differ only
    in those two flags (medium-expert first, as in the paper)."""
    grids = defaultdict(dict)  # (env, dataset, other flags) -> {(td, ratio): cell}
    for (algo, env, dataset, config, _steps), group in groups.items():
        if algo != "irmirl":
            continue
        config = json.loads(config)
        defaults = script_parser("irmirl").get_default
        td, ratio = (
            config.pop("td_weight", defaults("td_weight")),
            config.pop("expert_ratio", defaults("expert_ratio")),
        )
        finished = sorted((r for r in group if r["status"] == "finished"), key=lambda r: r["seed"])
        per_run = [run_summary(r) for r in finished]
        scores, late = [p["final"] for p in per_run], [p["late"] for p in per_run]
        grids[(env, dataset, json.dumps(config))][(td, ratio)] = {
            "iqm": common.iqm(scores) if scores else None,
            "late": common.iqm(late) if late else None,
            "finished": len(scores), "runs": len(group), "per_run": per_run,
            "final_eval_episodes": sorted({r["final_eval_episodes"] for r in group}),
        }  # fmt: skip
    best = {}
    for (env, dataset, base), grid in grids.items():
        if len(grid) > 1 and len(grid) > len(best.get((env, dataset), (None, {}))[1]):
            best[(env, dataset)] = (base, grid)
    out = []
    for (env, dataset), (base, grid) in sorted(
        best.items(), key=lambda kv: (kv[0][1] != "medium-expert", kv[0])
    ):
        tds, ratios = sorted({k[0] for k in grid}), sorted({k[1] for k in grid})
        cells = [
            {"td_weight": t, "expert_ratio": e, **grid[(t, e)]}
            for t in tds
            for e in ratios
            if (t, e) in grid
        ]
        out.append({
            "env": env, "dataset": dataset, "td_weight": tds, "expert_ratio": ratios,
            "cells": cells, "other_flags": json.loads(base),
        })  # fmt: skip
    return out


def fig2_trends(grid):
    """The paper's three Fig. 2 claims, read off one grid's IQMs (None where a cell the claim
    needs has no finished run): higher TD weight hurts (at each expert ratio, the lowest TD
    weight scores above the highest), a higher expert ratio helps (at each TD weight, the highest
    ratio above the lowest), and the lowest ratio suffers most from a high TD weight (it drops
    from the lowest to the highest TD weight, and by more than the highest ratio does)."""
    iqm = {(c["td_weight"], c["expert_ratio"]): c["iqm"] for c in grid["cells"]}
    tds, ratios = grid["td_weight"], grid["expert_ratio"]
    lo_td, hi_td, lo_ratio, hi_ratio = tds[0], tds[-1], ratios[0], ratios[-1]

    def pairs(fixed, moved, key):  # (fixed value, score at the low end, at the high end)
        out = [(f, iqm.get(key(f, moved[0])), iqm.get(key(f, moved[-1]))) for f in fixed]
        return [(f, a, b) for f, a, b in out if a is not None and b is not None]

    td_pairs = pairs(ratios, tds, lambda e, t: (t, e))
    ratio_pairs = pairs(tds, ratios, lambda t, e: (t, e))
    drops = {e: a - b for e, a, b in td_pairs}
    trends = []
    if len(tds) > 1 and td_pairs:
        trends.append({
            "claim": "higher TD weight hurts", "moved": "td_weight", "from": lo_td, "to": hi_td,
            "per": "expert_ratio", "pairs": td_pairs,
            "holds": sum(a > b for _, a, b in td_pairs), "of": len(td_pairs),
        })  # fmt: skip
    if len(ratios) > 1 and ratio_pairs:
        trends.append({
            "claim": "higher expert ratio helps", "moved": "expert_ratio", "from": lo_ratio,
            "to": hi_ratio, "per": "td_weight", "pairs": ratio_pairs,
            "holds": sum(b > a for _, a, b in ratio_pairs), "of": len(ratio_pairs),
        })  # fmt: skip
    if len(tds) > 1 and len(ratios) > 1 and lo_ratio in drops and hi_ratio in drops:
        trends.append({
            "claim": "the lowest expert ratio suffers most from a high TD weight",
            "drops": {lo_ratio: drops[lo_ratio], hi_ratio: drops[hi_ratio]},
            # it suffers (a drop, not a gain) and more than the highest ratio: where a high TD
            # weight helps at both ends, a smaller gain at ratio 0 is not "suffering most"
            "holds": int(drops[lo_ratio] > max(drops[hi_ratio], 0)), "of": 1,
        })  # fmt: skip
    return trends


def fig2_markdown(report):
    """Each Fig. 2 grid as a table (rows TD weight, columns expert ratio) and the paper's three
    claims on it: which hold, with the numbers they rest on."""
    lines = []
    for g in report["fig2"]:
        other = flags_text("irmirl", g["other_flags"])
        flags = f" (other non-default flags: {other})" if other else ""
        finished = [c["finished"] for c in g["cells"]]
        # common.iqm trims int(n / 4) seeds from each end: none of fewer than 4
        mean = "; with fewer than 4 the IQM is their mean" if min(finished) < 4 else ""
        episodes = sorted({e for c in g["cells"] for e in c["final_eval_episodes"]})
        lines += [
            "",
            f"Fig. 2, i-RMIRL on {g['env']} {g['dataset']}{flags}: D4RL-normalised IQM across "
            f"seeds ({seeds_per_cell(finished)} per cell{mean}) of each run's final score (the "
            f"IQM of its {'/'.join(map(str, episodes))} final evaluation episodes); † seeds "
            "finished / runs.",
        ]
        lines += fig2_runs_per_cell(g)
        lines += fig2_grid_markdown(g, "iqm")
        lines += [
            "",
            "The same grid by each run's mean evaluation score over the second half of training "
            "(the final one included; IQM across seeds), which one dip at the final evaluation "
            "does not decide:",
        ]
        lines += fig2_grid_markdown(g, "late")
    return lines


def fig2_runs_per_cell(g):
    """A grid that is still filling in (seed 2 in some cells only) says which cells hold more or
    fewer runs than most: an IQM over two seeds beside one over a single seed is a different
    reading, and the † mark only counts a cell's unfinished runs."""
    by_runs = defaultdict(list)
    for c in g["cells"]:
        by_runs[c["runs"]].append(f"({c['td_weight']:g}, {c['expert_ratio']:g})")
    if len(by_runs) < 2:
        return []
    usual = max(sorted(by_runs), key=lambda n: len(by_runs[n]))
    odd = [f"{n} at {', '.join(cells)}" for n, cells in sorted(by_runs.items()) if n != usual]
    return [
        "",
        f"Runs per cell (TD weight, expert ratio): {'; '.join(odd)}; {usual} in the other "
        f"{len(by_runs[usual])}.",
    ]


def fig2_per_run_markdown(report):
    """Every finished run of each Fig. 2 grid, one row per seed: with two or three seeds a
    cell's IQM is their mean, and a cell at 60 may be one seed at the expert and one fallen."""
    lines = []
    for g in report["fig2"]:
        rows = [(c, r) for c in g["cells"] for r in c["per_run"]]
        if not rows:
            continue
        lines += [
            "",
            f"Fig. 2's runs on {g['env']} {g['dataset']}, one row per seed: final and "
            "second-half mean D4RL-normalised as in the grids; the evaluations (every periodic "
            "one and the final) on our normalisation, 100 = our expert:",
            "",
            "| TD weight | expert ratio | seed | final | second-half mean | evaluations below 50 "
            "| first evaluation ≥ 90 (step) | wall (min) |",
            "|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for c, r in rows:
            near = _steps(r["first_near_expert"]) if r["first_near_expert"] is not None else "—"
            wall = f"{r['wall_minutes']:.1f}" if r["wall_minutes"] is not None else "—"
            lines.append(
                f"| {c['td_weight']:g} | {c['expert_ratio']:g} | {r['seed']} | {r['final']:.1f} | "
                f"{r['late']:.1f} | {r['below_half']} of {r['evaluations']} | {near} | {wall} |"
            )
    return lines


def fig2_grid_markdown(g, value):
    """One Fig. 2 grid's table of the cells' `value` and the paper's claims on it."""
    cells = {(c["td_weight"], c["expert_ratio"]): c for c in g["cells"]}
    g = g | {"cells": [c | {"iqm": c[value]} for c in g["cells"]]}
    lines = [
        "",
        "| TD weight ↓, expert ratio → | " + " | ".join(f"{e:g}" for e in g["expert_ratio"]) + " |",
        "|---|" + "---:|" * len(g["expert_ratio"]),
    ]
    for t in g["td_weight"]:
        row = []
        for e in g["expert_ratio"]:
            c = cells.get((t, e))
            if c is None or c[value] is None:
                row.append("—" if c is None else f"— (0/{c['runs']})")
            else:
                mark = "" if c["finished"] == c["runs"] else f" †{c['finished']}/{c['runs']}"
                row.append(f"{c[value]:.1f}{mark}")
        lines.append(f"| {t:g} | " + " | ".join(row) + " |")
    lines += [
        "",
        "The paper's claims on this grid, each with the rule that decides it (**holds**: at every "
        "expert ratio or TD weight it is read at; **holds at k of n**; **does not hold**: at "
        "none):",
    ]
    lo_td, hi_td = g["td_weight"][0], g["td_weight"][-1]
    for tr in fig2_trends(g):
        verdict = (
            "holds"
            if tr["holds"] == tr["of"]
            else ("does not hold" if tr["holds"] == 0 else f"holds at {tr['holds']} of {tr['of']}")
        )
        if "drops" in tr:
            (lo, d_lo), (hi, d_hi) = tr["drops"].items()
            lines.append(
                f"- {tr['claim']}: the drop from TD weight {lo_td:g} to {hi_td:g} (the cell at "
                f"{lo_td:g} minus the cell at {hi_td:g}) at expert ratio {lo:g} is above zero and "
                f"above the same drop at expert ratio {hi:g} (the ratios between are not read); "
                f"**{verdict}** (drops: {d_lo:.1f} at ratio {lo:g}, {d_hi:.1f} at ratio {hi:g}; "
                "a negative drop is a gain)"
            )
        else:
            names = {"td_weight": "TD weight", "expert_ratio": "expert ratio"}
            moved, per = names[tr["moved"]], names[tr["per"]]
            # the rule names the end of the moved flag the claim expects to score higher first
            better, worse = (
                (tr["from"], tr["to"]) if tr["moved"] == "td_weight" else (tr["to"], tr["from"])
            )
            numbers = ", ".join(f"{f:g}: {a:.1f} → {b:.1f}" for f, a, b in tr["pairs"])
            lines.append(
                f"- {tr['claim']}: at each {per}, the cell at {moved} {better:g} scores above the "
                f"cell at {moved} {worse:g}; **{verdict}** ({numbers})"
            )
    return lines


def fig3_data(used, reps):
    """Learning curves of the Table 1 settings: IQM across seeds with a 95% CI per evaluation
    step, over the steps all of a setting's runs have reached (an unfinished run shortens it)."""
    out = []
    for (algo, env, dataset, _config, _steps), group in used.items():
        started = [r for r in group if r["curve"]]
        if not started:
            continue
        steps = sorted(set.intersection(*[set(r["curve"]) for r in started]))
        if not steps:
            continue
        values = np.array([[r["curve"][s] for s in steps] for r in started])
        point, low, high = iqm_curve(values, reps)
        out.append({
            "algo": algo, "env": env, "dataset": dataset, "steps": steps, "iqm": point.tolist(),
            "low": np.asarray(low).tolist(), "high": np.asarray(high).tolist(), "runs": len(group),
            "plotted": len(started), "in_progress": sum(r["status"] != "finished" for r in started),
        })  # fmt: skip
    return out


def fig2_panel(ax, g, value, reading):
    """One Fig. 2 grid as a heat map of its cells' `value`, each cell's number written on it."""
    values = np.full((len(g["td_weight"]), len(g["expert_ratio"])), np.nan)
    for c in g["cells"]:
        i, j = g["td_weight"].index(c["td_weight"]), g["expert_ratio"].index(c["expert_ratio"])
        values[i, j] = np.nan if c[value] is None else c[value]
        mark = "" if c["finished"] == c["runs"] else f"\n{c['finished']}/{c['runs']} seeds"
        text = "—" if c[value] is None else f"{c[value]:.1f}"
        dark = c[value] is None or c[value] < 60  # white on the dark end of viridis
        ax.text(j, i, text + mark, ha="center", va="center", fontsize=8,
                color="white" if dark else "black")  # fmt: skip
    ax.imshow(values, cmap="viridis", vmin=0, vmax=110, origin="lower")
    ax.set_xticks(range(len(g["expert_ratio"])), [f"{v:g}" for v in g["expert_ratio"]])
    ax.set_yticks(range(len(g["td_weight"])), [f"{v:g}" for v in g["td_weight"]])
    ax.set_xlabel("expert rollout ratio")
    ax.set_ylabel("TD weight")
    ax.set_title(f"{g['env']} {g['dataset']}\n{reading}", fontsize=10)


def plot_figures(report, out_dir):
    plt = pyplot()
    written = []
    if report["fig2"]:
        grids = report["fig2"]
        # top: the final scores (the paper's reading); below: the second-half means
        readings = (("iqm", "final score"), ("late", "mean of the second half's evaluations"))
        fig, axes = plt.subplots(
            2,
            len(grids),
            figsize=(4.2 * len(grids), 7.0),
            dpi=120,
            squeeze=False,
            layout="constrained",
        )
        for row, (value, reading) in enumerate(readings):
            for ax, g in zip(axes[row], grids):
                fig2_panel(ax, g, value, reading)
                image = ax.images[0]
        fig.colorbar(image, ax=axes.ravel().tolist(), label="D4RL-normalised IQM across seeds")
        written.append(_save(fig, os.path.join(out_dir, "fig2.png"), plt))
    if report["fig3"]:
        panels = sorted(
            {(c["env"], c["dataset"]) for c in report["fig3"] if c["dataset"]}
        ) or sorted({(c["env"], None) for c in report["fig3"]})
        envs = sorted({e for e, _ in panels}, key=lambda e: _index(ENV_ORDER, e))
        datasets = sorted({d for _, d in panels}, key=lambda d: (_index(DATASET_ORDER, d), d))
        size = (4.5 * len(datasets), 3.2 * len(envs))
        fig, axes = plt.subplots(
            len(envs), len(datasets), figsize=size, dpi=120, squeeze=False, layout="constrained"
        )
        for i, env in enumerate(envs):
            for j, dataset in enumerate(datasets):
                ax = axes[i][j]
                for c in report["fig3"]:
                    if c["env"] != env or c["dataset"] not in (dataset, None):
                        continue
                    x = np.array(c["steps"]) / 1000
                    label = f"{ALGO_NAMES[c['algo']]} (n={c['plotted']}"
                    label += f", {c['in_progress']} unfinished)" if c["in_progress"] else ")"
                    ax.plot(x, c["iqm"], marker="o", markersize=2.5, label=label)
                    ax.fill_between(x, c["low"], c["high"], alpha=0.2)
                ax.set_title(f"{env} {dataset or ''}")
                ax.set_xlabel("policy updates (K)")
                ax.set_ylabel("D4RL-normalised IQM")
                ax.grid(alpha=0.3)
                ax.legend(fontsize=7)
        written.append(_save(fig, os.path.join(out_dir, "fig3.png"), plt))
    return written


def _save(fig, path, plt):
    with common.atomic_write(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return path


def report_main(args):
    """Table 1 (table1.md), everything behind it (report.json) and Fig. 2, Fig. 3
    (PNG) of a folder of runs."""
    if not os.path.isdir(args.sweep_dir):
        raise UserError(
            f"{args.sweep_dir}: no such folder; give the --sweep-dir of a sweep or a folder of runs"
        )
    if not args.no_figures:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            raise UserError(
                'the figures need matplotlib: pip install -e ".[report]" (or pass --no-figures)'
            )
    out = args.out or os.path.join(args.sweep_dir, "report")
    if problem := common.folder_problem(out):
        raise UserError(f"{out}: {problem}; give the report an --out folder you can write")
    report = build_report(args.sweep_dir, args.reps, args.curve_reps, args.workers)
    os.makedirs(out, exist_ok=True)
    written = []
    with common.atomic_write(os.path.join(out, "table1.md")) as tmp, open(tmp, "w") as f:
        f.write(report["markdown"])
    written.append(os.path.join(out, "table1.md"))
    with common.atomic_write(os.path.join(out, "report.json")) as tmp, open(tmp, "w") as f:
        json.dump(report, f, indent=1, default=str)
    written.append(os.path.join(out, "report.json"))
    with common.atomic_write(os.path.join(out, "runs.md")) as tmp, open(tmp, "w") as f:
        f.write(report["runs_markdown"])
    written.append(os.path.join(out, "runs.md"))
    if not args.no_figures:
        written += plot_figures(report, out)
    print(report["markdown"])
    print("wrote " + ", ".join(written))
    return report


# ================================================================ curves of given run folders
def curves_main(args):
    """One metric of each run folder against the step, to a PNG: runs that share a label are
    averaged per step (the steps all of them logged), the band is their min-max."""
    if args.label is not None and len(args.label) != len(args.runs):
        raise UserError(
            f"{len(args.label)} --label for {len(args.runs)} runs; give one per run or none"
        )
    plt = pyplot()
    groups = defaultdict(list)
    for i, run in enumerate(args.runs):
        if not os.path.isfile(os.path.join(run, "metrics.jsonl")):
            raise UserError(
                f"{run}/metrics.jsonl does not exist; give run folders written by the scripts"
            )
        points = {
            s: r[args.metric] for s, r in sorted(read_metrics(run).items()) if args.metric in r
        }
        groups[args.label[i] if args.label else os.path.basename(os.path.normpath(run))].append(
            points
        )
    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    for label, runs in groups.items():
        steps = sorted(set.intersection(*[set(points) for points in runs]))
        if not steps:
            raise UserError(f"no common steps with {args.metric} for {label}")
        values = np.array([[points[s] for s in steps] for points in runs])
        ax.plot(np.array(steps) / 1000, values.mean(0), label=f"{label} (n={len(runs)})")
        if len(runs) > 1:
            ax.fill_between(np.array(steps) / 1000, values.min(0), values.max(0), alpha=0.2)
    ax.set_xlabel("policy updates (thousands)")
    ax.set_ylabel(args.metric)
    ax.grid(alpha=0.3)
    ax.legend()
    if args.title:
        ax.set_title(args.title)
    fig.tight_layout()
    _save(fig, args.out, plt)
    print(f"wrote {args.out}")
    return args.out


# ========================================================= reward transfer (tools/transfer.py)
TRANSFER_REWARDS = {
    "true": "the true reward (the ceiling)",
    "alive": "a constant alive bonus (the floor)",
    "irmirl": "i-RMIRL's implicit reward",
    "rmirl": "RMIRL's reward r(s,a)",
    "recoil": "RECOIL's implicit reward",
}
ZERO_SHOT_POLICIES = {"expert": "the shipped expert", "bc": "BC", "irmirl": "i-RMIRL",
                      "rmirl": "RMIRL", "recoil": "RECOIL"}  # fmt: skip
IRL_POLICIES = ("irmirl", "rmirl", "recoil")


def run_name(path):
    """A run folder's name (the last part of its path), or None."""
    return os.path.basename(os.path.normpath(path)) if path else None


def transfer_runs(folder):
    """tools/transfer.py's run folders under `folder` (those with shift.json), in TRANSFER_REWARDS'
    order: what SAC maximised, its shift and seed, its metrics."""
    runs = []
    for name in sorted(os.listdir(folder)):
        path = os.path.join(folder, name)
        if not os.path.isfile(os.path.join(path, "shift.json")):
            continue
        with open(os.path.join(path, "shift.json")) as f:
            shift = json.load(f)
        args, rows = saved_args(path), read_metrics(path)
        zero = {k.split("/")[1] for r in rows.values() for k in r if k.startswith("zero_shot/")}
        # a learned reward is named by the script of its run (its zero-shot policy)
        label = shift["reward"]
        if label == "learned":
            label = next(iter(zero & set(IRL_POLICIES)), "learned")
        irl_run, bc_run = (run_name(args.get(k)) for k in ("run", "bc_run"))
        # each zero-shot policy's run: the shipped snapshot, --bc-run's, the IRL run's own
        policy_runs = {p: irl_run for p in zero & set(IRL_POLICIES)} | {
            "expert": f"data/{shift['env']}"
        }
        if bc_run:
            policy_runs["bc"] = bc_run
        runs.append(
            dict(name=name, label=label, env=shift["env"], shift=shift["shift"], seed=args["seed"],
                 total_steps=args["total_steps"], rows=rows, policy_runs=policy_runs,
                 # a --reward true or alive run given --run evaluates that run's policy zero-shot
                 # but maximises no reward of it
                 reward_run=irl_run if shift["reward"] == "learned" else None)
        )  # fmt: skip
    order = list(TRANSFER_REWARDS) + ["none", "learned"]
    return sorted(runs, key=lambda r: (r["env"], str(r["shift"]), _index(order, r["label"])))


def shift_text(run):
    return ", ".join(f"{k}={v:g}" for k, v in run["shift"].items()) or "none"


def transfer_curve_label(run, runs):
    """What SAC maximised, plus the env, shift or seed where the runs of one figure differ in
    it (a control run without the shift beside the shifted ones must not share their label)."""
    label = TRANSFER_REWARDS.get(run["label"], run["label"])
    parts = {"env": lambda r: r["env"], "shift": shift_text, "seed": lambda r: f"seed {r['seed']}"}
    extra = [part(run) for part in parts.values() if len({part(r) for r in runs}) > 1]
    return label + (f" ({', '.join(extra)})" if extra else "")


def transfer_markdown(runs):
    """Two tables: SAC's true-reward scores in the shifted env per reward, and the zero-shot
    scores of every policy the runs evaluated there."""
    shift = shift_text
    lines = [
        "| env | shift | SAC maximises | the reward's IRL run | seed | env steps | true return "
        "| normalised | D4RL | best periodic normalised (step) | return under its reward "
        "| updates/s |",
        "|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    zero_shot = {}
    for run in runs:
        rows = run["rows"]
        for k, v in rows.get(0, {}).items():
            if k.startswith("zero_shot/"):
                _, policy, metric = k.split("/")
                # the policy's run in the key: two IRL runs' policies are two rows, not one
                where = run["policy_runs"].get(policy, "-")
                row_key = (run["env"], shift(run), run["seed"], policy, where)
                zero_shot.setdefault(row_key, {})[metric] = v
        if run["label"] == "none":
            continue
        last = max(rows) if rows else 0
        final = rows.get(run["total_steps"], {}) if last == run["total_steps"] else {}
        periodic = [(r["eval/normalized_score"], s) for s, r in rows.items()
                    if "eval/normalized_score" in r and s != run["total_steps"]]  # fmt: skip
        best = max(periodic, default=None)
        speeds = [r["charts/updates_per_second"] for r in rows.values()
                  if "charts/updates_per_second" in r]  # fmt: skip
        steps = _steps(run["total_steps"]) + ("" if final else f" (at {_steps(last)})")
        lines.append(
            f"| {run['env']} | {shift(run)} | {TRANSFER_REWARDS.get(run['label'], run['label'])} "
            f"| {run['reward_run'] or '-'} | {run['seed']} | {steps} "
            f"| {_one(final, 'eval/return')} "
            f"| {_one(final, 'eval/normalized_score')} "
            f"| {_one(final, 'eval/d4rl_normalized_score')} "
            f"| {f'{best[0]:.1f} ({_steps(best[1])})' if best else '-'} "
            f"| {_one(final, 'eval/reward_return')} "
            f"| {f'{np.mean(speeds):.1f}' if speeds else '-'} |"
        )
    lines += [
        "",
        "| env | shift | zero-shot policy | the policy's run | seed | true return | normalised "
        "| D4RL |",
        "|---|---|---|---|---:|---:|---:|---:|",
    ]
    for (env, shifted, seed, policy, where), m in sorted(
        zero_shot.items(),
        key=lambda kv: (kv[0][:3], _index(list(ZERO_SHOT_POLICIES), kv[0][3]), kv[0][4]),
    ):
        lines.append(
            f"| {env} | {shifted} | {ZERO_SHOT_POLICIES.get(policy, policy)} | {where} | {seed} "
            f"| {m['return']:.1f} "
            f"| {m['normalized_score']:.1f} | {m['d4rl_normalized_score']:.1f} |"
        )
    return "\n".join(lines) + "\n"


def _steps(n):
    return f"{n // 1000}k" if n and n % 1000 == 0 else str(n)


def _one(metrics, key):
    return f"{metrics[key]:.1f}" if key in metrics else "-"


def transfer_main(args):
    """transfer.md (and with matplotlib transfer.png, SAC's true-reward curves) of a folder of
    tools/transfer.py runs."""
    if not os.path.isdir(args.folder):
        raise UserError(
            f"{args.folder}: no such folder; give the --out folder of tools/transfer.py runs"
        )
    runs = transfer_runs(args.folder)
    if not runs:
        raise UserError(f"{args.folder}: no tools/transfer.py run folders (with shift.json) in it")
    out = args.out or os.path.join(args.folder, "report")
    if problem := common.folder_problem(out):
        raise UserError(f"{out}: {problem}; give the report an --out folder you can write")
    os.makedirs(out, exist_ok=True)
    markdown = transfer_markdown(runs)
    written = [os.path.join(out, "transfer.md")]
    with common.atomic_write(written[0]) as tmp, open(tmp, "w") as f:
        f.write(markdown)
    if not args.no_figures:
        plt = pyplot()
        fig, ax = plt.subplots(figsize=(9, 4), dpi=120)
        for run in runs:
            points = sorted((s, r["eval/normalized_score"]) for s, r in run["rows"].items()
                            if "eval/normalized_score" in r)  # fmt: skip
            if points:
                steps, values = np.array(points).T
                ax.plot(steps / 1000, values, label=transfer_curve_label(run, runs))
        ax.set_xlabel("SAC env steps (thousands)")
        ax.set_ylabel("true return, normalised (100 = expert, unshifted)")
        ax.grid(alpha=0.3)
        if ax.lines:
            ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1))  # off the curves
        fig.tight_layout()
        written.append(_save(fig, os.path.join(out, "transfer.png"), plt))
    print(markdown)
    print("wrote " + ", ".join(written))
    return markdown


def pyplot():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise UserError('the figures need matplotlib: pip install -e ".[report]"')
    return plt


# ================================================================ command line
def parse_args(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["transfer"]:
        p = common.ArgumentParser(
            prog="tools/report.py transfer",
            description="The table (and curves) of a folder of tools/transfer.py runs.",
        )
        p.add_argument("folder", help="the --out folder of tools/transfer.py runs")
        p.add_argument("--out", default=None, help="where to write (default FOLDER/report)")
        p.add_argument("--no-figures", action="store_true", help="the table alone")
        args = p.parse_args(argv[1:])
        args.command = "transfer"
        return args
    if argv[:1] == ["curves"]:
        p = common.ArgumentParser(
            prog="tools/report.py curves",
            description="Curves of one metric of run folders, to a PNG.",
        )
        p.add_argument("runs", nargs="+", help="run folders (each with metrics.jsonl)")
        p.add_argument(
            "--metric", default="eval/normalized_score", help="metric to plot against step"
        )
        p.add_argument(
            "--label", action="append", default=None, help="one per run; equal labels are averaged"
        )
        p.add_argument("--title", default=None)
        p.add_argument("--out", default="curves.png", help="PNG to write")
        args = p.parse_args(argv[1:])
        args.command = "curves"
        return args
    p = common.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        epilog="`tools/report.py curves RUN...` plots a metric of given run folders; "
        "`tools/report.py transfer FOLDER` tables tools/transfer.py's runs.",
    )
    p.add_argument("sweep_dir", help="a sweep's --sweep-dir, or any folder of run folders")
    p.add_argument("--out", default=None, help="where to write (default SWEEP_DIR/report)")
    p.add_argument(
        "--reps",
        type=common.POSITIVE_INT,
        default=2000,
        help="bootstrap resamples of the aggregate",
    )
    p.add_argument(
        "--curve-reps", type=common.POSITIVE_INT, default=500, help="bootstrap resamples per curve"
    )
    p.add_argument("--no-figures", action="store_true", help="tables only (no matplotlib needed)")
    p.add_argument("--workers", type=csv(common.POSITIVE_INT), default=[1, 8, 24, 72],
                   help="worker counts of the cost table's time for the full Table 1")  # fmt: skip
    args = p.parse_args(argv)
    args.command = "report"
    return args


def main(args):
    return {"curves": curves_main, "transfer": transfer_main}.get(args.command, report_main)(args)


if __name__ == "__main__":
    common.run_cli(main, parse_args)
