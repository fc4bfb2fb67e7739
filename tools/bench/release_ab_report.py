"""The report of issue 46's A/B: the authors' release (arm R) against our script (arms B, D, ...).

    python tools/bench/release_ab_report.py results/release-ab      # -> results/release-ab/report/
    python tools/bench/release_ab_report.py results/release-ab-rmirl    # item 4: RMIRL

Each arm is a folder of results/release-ab (R: tools/bench/release_train.py's runs; B: irmirl.py
with every release flag from R's pretrained model and expert trajectories; D: irmirl.py at its
defaults; any other folder: an arm of the bisection, named by its folder), holding run folders
(args.json + metrics.jsonl) at any depth, of i-RMIRL (irmirl.py, the release's rmirl_implicit) or
RMIRL (rmirl.py, the release's rmirl). Per task (algorithm, env, dataset): one figure of the arms'
curves (D4RL-normalised evaluation against the step, one line per seed), and a table per arm and
seed of the mean evaluation over the second half of the run (25k-50k at 50k steps, the 10-episode
evaluations, the final one excluded), the final 30-episode IQM (D4RL's normalisation and ours),
the elites' held-out MSE after pretraining, and at 10k / 30k / 50k steps, i-RMIRL: Q on expert /
rollout rows and the TD term; RMIRL: max |Q|, Q on data / rollout rows of the policy batch, and
the learned reward of the reward step's expert and rollout rows. Then the verdict by issue 46's
rule, fixed before the runs: on a task, arm B's late mean (over its seeds) within max(10 points,
the spread of the two seeds) of arm R's clears our loop there; the spread is the larger of R's
and B's max-min over their seeds. Then the rule's second part: D against B (on the seeds both
ran, the same tolerance) says what our defaults cost or gain; where they cost, arm F (the
release's flags on our own pretraining and expert split) tells the flags (D - F) from the model
(F - B).
"""

import json
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(os.path.dirname(HERE)))  # the repository

from common import ArgumentParser, UserError, dataset_tag, read_metrics, run_cli  # noqa: E402

SCORE, OURS = "eval/d4rl_normalized_score", "eval/normalized_score"
ARM_NAMES = {
    "R": "R: the release, end to end",
    "B": "B: {script}.py, release flags, R's model and expert trajectories",
    "D": "D: {script}.py defaults, its own pretraining",
    "F": "F: {script}.py release flags (--release), its own pretraining",
}
# what each algorithm's table reads at 10k / 30k / 50k: (metric, column)
PROBES = {
    "irmirl": (("values/q_expert", "Q expert"), ("values/q_rollout", "Q rollout"),
               ("losses/td", "TD")),
    "rmirl": (("values/q_abs_max", "max abs Q"), ("values/q_data", "Q data"),
              ("values/q_rollout", "Q rollout"), ("values/reward_expert", "r expert"),
              ("values/reward_rollout", "r rollout")),
}  # fmt: skip


def arm_name(arm, script):
    return ARM_NAMES.get(arm, arm).format(script=script)


def algorithm(folder, args):
    """irmirl or rmirl: the release's run says so (--algo), ours its folder's name (<script>-...)"""
    if args.get("script") == "release":
        return args.get("algo", "irmirl")
    return os.path.basename(folder).split("-")[0]


def find_runs(root):
    runs = []
    for arm in sorted(os.listdir(root)):
        if arm == "report" or not os.path.isdir(os.path.join(root, arm)):
            continue
        for parent, dirs, files in os.walk(os.path.join(root, arm)):
            dirs.sort()
            if "args.json" in files and "metrics.jsonl" in files:
                with open(os.path.join(parent, "args.json")) as f:
                    args = json.load(f)
                if not args.get("pretrain_only"):  # a release model for later runs, no arm
                    runs.append(summarise(arm, parent, args))
    if not runs:
        raise UserError(f"{root}: no run folders (args.json + metrics.jsonl) in its arm folders")
    return runs


def summarise(arm, folder, args):
    rows = read_metrics(folder)
    total = int(args["total_steps"])
    algo = algorithm(folder, args)
    curve = {s: r[SCORE] for s, r in sorted(rows.items()) if SCORE in r}
    late = [v for s, v in curve.items() if total / 2 <= s < total]
    final = rows.get(total, {})
    finished = SCORE in final
    speeds = [r["charts/updates_per_second"] for r in rows.values()
              if "charts/updates_per_second" in r]  # fmt: skip
    probes = {
        (k, s): rows[s][k] for k, _ in PROBES[algo] for s in (total // 5, 3 * total // 5, total)
        if s in rows and k in rows[s]
    }  # fmt: skip
    return {
        "arm": arm, "folder": folder, "algo": algo,
        "env": args["env"], "dataset": dataset_tag(args["dataset"]),
        "seed": args["seed"], "total_steps": total, "finished": finished, "curve": curve,
        "last_step": max(rows, default=0),
        "late_mean": float(np.mean(late)) if late and finished else None,
        "final": final.get(SCORE) if finished else None,
        "final_ours": final.get(OURS) if finished else None,
        "holdout_mse": rows.get(0, {}).get("dynamics/holdout_mse_elites"),
        "probes": probes,
        "updates_per_second": float(np.median(speeds)) if speeds else None,
    }  # fmt: skip


def fmt(v, digits=1):
    return "—" if v is None else f"{v:.{digits}f}"


def seeds_text(seeds):
    return ("seeds " if len(seeds) > 1 else "seed ") + ", ".join(map(str, sorted(seeds)))


def finished(runs, arm):
    return [r for r in runs if r["arm"] == arm and r["late_mean"] is not None]


def finished_seeds(runs, arm):
    return {r["seed"] for r in finished(runs, arm)}


def late_means(runs, arms, seeds=None):
    """Each arm's late mean over its finished runs (of `seeds`, if given) and the largest seed
    spread among the arms; (None, None) while an arm has no finished run."""
    means, spread = {}, 0.0
    for a in arms:
        rs = [r for r in finished(runs, a) if seeds is None or r["seed"] in seeds]
        if not rs:
            return None, None
        means[a] = float(np.mean([r["late_mean"] for r in rs]))
        spread = max(spread, max(r["late_mean"] for r in rs) - min(r["late_mean"] for r in rs))
    return means, spread


def verdict(runs):
    """Issue 46's rule on one task, or why it cannot be read yet."""
    means, spread = late_means(runs, ("R", "B"))
    if means is None:
        return "pending (arms R and B not both finished)"
    count = {a: len(finished(runs, a)) for a in ("R", "B")}
    tolerance = max(10.0, spread)
    gap = means["B"] - means["R"]
    cleared = abs(gap) <= tolerance
    unfinished = sum(r["arm"] in ("R", "B") and r["late_mean"] is None for r in runs)
    return (
        f"B {means['B']:.1f} vs R {means['R']:.1f} (late means over {count['B']} and "
        f"{count['R']} seeds"
        + (f"; {unfinished} unfinished left out" if unfinished else "")
        + f"): gap {gap:+.1f}, tolerance {tolerance:.1f} -> "
        + (
            "**cleared**: our loop does what the release's does here"
            if cleared
            else "**not cleared**: bisect"
        )  # fmt: skip
    )


def defaults_reading(runs):
    """The rule's second part on one task: what our defaults (D) cost or gain against the
    release's flags (B), on the seeds both ran; where they cost, F tells flags from model."""
    seeds = finished_seeds(runs, "B") & finished_seeds(runs, "D")
    means, spread = late_means(runs, ("B", "D"), seeds)
    if means is None:  # also when no seed is common: no run of an arm is left
        return "pending (arms B and D not both finished on a common seed)"
    gap, tolerance = means["D"] - means["B"], max(10.0, spread)
    reading = (
        "our defaults gain" if gap > tolerance
        else "our defaults cost" if gap < -tolerance
        else "no measurable cost"
    )  # fmt: skip
    text = (
        f"D {means['D']:.1f} vs B {means['B']:.1f} ({seeds_text(seeds)}): gap {gap:+.1f}, "
        f"tolerance {tolerance:.1f} -> {reading}"
    )
    f_seeds = seeds & finished_seeds(runs, "F")
    f_means, _ = late_means(runs, ("B", "D", "F"), f_seeds)
    if f_means is not None:
        text += (
            f"; F {f_means['F']:.1f} ({seeds_text(f_seeds)}): the flags account for "
            f"{f_means['D'] - f_means['F']:+.1f} (D - F), the model and expert split for "
            f"{f_means['F'] - f_means['B']:+.1f} (F - B)"
        )
    elif gap < -tolerance:
        text += "; run arm F (--release on our own pretraining) to tell the flags from the model"
    return text


def task_markdown(task, runs):
    algo, env, dataset = task
    total = runs[0]["total_steps"]
    marks = (total // 5, 3 * total // 5, total)
    head = " / ".join(f"{m // 1000}k" for m in marks)
    probes = PROBES[algo]
    title = f"{env} {dataset}" if algo == "irmirl" else f"{algo}: {env} {dataset}"
    lines = [
        f"### {title}",
        "",
        f"| arm | seed | steps | late mean ({total // 2000}k-{total // 1000}k) | final IQM "
        f"(D4RL / ours) | elites' held-out MSE | "
        + "".join(f"{label} {head} | " for _, label in probes)
        + "updates/s |",
        "|---|---:|---:|---:|---:|---:|" + "---:|" * len(probes) + "---:|",
    ]

    def probe(r, k):
        return " / ".join(fmt(r["probes"].get((k, m))) for m in marks)

    for r in sorted(runs, key=lambda r: (r["arm"], r["seed"])):
        lines.append(
            f"| {r['arm']} | {r['seed']} | {r['last_step']} | {fmt(r['late_mean'])} | "
            f"{fmt(r['final'])} / {fmt(r['final_ours'])} | {fmt(r['holdout_mse'], 4)} | "
            + " | ".join(probe(r, k) for k, _ in probes)
            + f" | {fmt(r['updates_per_second'])} |"
        )
    lines += [
        "",
        f"Verdict: {verdict(runs)}",
        "",
        f"Defaults: {defaults_reading(runs)}",
        "",
        f"![{title}]({figure_name(task)})",
        "",
    ]
    return lines


def figure_name(task):
    algo, env, dataset = task
    return f"{env}-{dataset}.png" if algo == "irmirl" else f"{algo}-{env}-{dataset}.png"


def plot(task, runs, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    colours = {}
    for r in sorted(runs, key=lambda r: (r["arm"], r["seed"])):
        colour = colours.setdefault(r["arm"], f"C{len(colours)}")
        steps = np.array(list(r["curve"])) / 1000
        style = "-" if r["seed"] == min(x["seed"] for x in runs) else "--"
        label = f"{arm_name(r['arm'], task[0])}, seed {r['seed']}"
        ax.plot(steps, list(r["curve"].values()), style, color=colour, label=label)
    ax.set_xlabel("policy updates (thousands)")
    ax.set_ylabel("D4RL-normalised score (10 episodes; last: 30)")
    ax.set_title(f"{task[1]} {task[2]}: the release (R) and {task[0]}.py")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def parse_args(argv=None):
    p = ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("root", help="the A/B folder, e.g. results/release-ab")
    p.add_argument("--no-figures", action="store_true", help="the tables alone")
    return p.parse_args(argv)


def main(args):
    if not os.path.isdir(args.root):
        raise UserError(f"{args.root} is not a folder; give the A/B folder (results/release-ab)")
    runs = find_runs(args.root)
    out = os.path.join(args.root, "report")
    os.makedirs(out, exist_ok=True)
    tasks = {}
    for r in runs:
        tasks.setdefault((r["algo"], r["env"], r["dataset"]), []).append(r)
    scripts = " and ".join(f"{a}.py" for a in sorted({r["algo"] for r in runs}))
    lines = [
        f"# The authors' release against {scripts} on our data (issue 46)",
        "",
        "Arms: "
        + "; ".join(
            arm_name(a, "/".join(sorted({r["algo"] for r in runs})))
            for a in sorted({r["arm"] for r in runs})
        )  # fmt: skip
        + ".",
        "Scores are D4RL-normalised; 'ours' is normalised by our expert. Late mean: the mean of "
        "the 10-episode evaluations over the second half of the run. Q and TD: the logged means "
        "of the 1000 steps before each mark (TD with its weight 0.5, as irmirl.py logs it).",
        "",
    ]
    for task in sorted(tasks):
        lines += task_markdown(task, tasks[task])
        if not args.no_figures:
            plot(task, tasks[task], os.path.join(out, figure_name(task)))
    with open(os.path.join(out, "ab.md"), "w") as f:
        f.write("\n".join(lines))
    print(f"wrote {os.path.join(out, 'ab.md')} ({len(runs)} runs, {len(tasks)} tasks)")


if __name__ == "__main__":
    run_cli(main, parse_args)
