"""tools/report.py: Table 1, Fig. 2, Fig. 3 and the cost table on fabricated run folders, the
committed reports regenerated from their runs, its statistics, `tools/report.py curves`, and its
command line (also as `tools/sweep.py report`). The report of real tiny sweeps is in
test_sweep.py."""

import importlib.util
import json
import os
import subprocess
import sys

import numpy as np
import pytest

import common
from tools import report, sweep

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
HAS_MATPLOTLIB = importlib.util.find_spec("matplotlib") is not None


# ---------------------------------------------------------------- the report on fabricated runs
def fabricate(root, algo, env, dataset, seed, final=None, step=None, evals=(), failed=False,
              ups=(), wall=None, **flags):  # fmt: skip
    """A run folder as the scripts write it: args.json and metrics.jsonl (the final line at
    total_steps when `final` is given; the logged updates/s `ups` in rows of their own), plus
    checkpoint.pt when unfinished; and the sweep's status.json with the wall time `wall`."""
    key = f"{algo}-{env}-{dataset}-s{seed}" + "".join(f"-{k}={v}" for k, v in flags.items())
    folder = os.path.join(root, key, f"{algo}-{env}-{dataset}-s{seed}-20260101-000000")
    os.makedirs(folder)
    args = {"env": env, "dataset": dataset, "expert_dataset": "expert", "seed": seed,
            "total_steps": 1000, "final_eval_episodes": 30, **flags}  # fmt: skip
    json.dump(args, open(os.path.join(folder, "args.json"), "w"))
    with open(os.path.join(folder, "metrics.jsonl"), "w") as f:
        for s, score in evals:
            f.write(
                json.dumps({"step": s, sweep.SCORE: score, "eval/normalized_score": score}) + "\n"
            )
        for i, speed in enumerate(ups):
            f.write(json.dumps({"step": 10 * (i + 1), "charts/updates_per_second": speed}) + "\n")
        if final is not None:
            f.write(
                json.dumps({"step": 1000, sweep.SCORE: final, "eval/normalized_score": final + 1})
                + "\n"
            )
    if final is None:
        open(os.path.join(folder, "checkpoint.pt"), "w").close()
    if failed:
        json.dump({"status": "failed", "rc": 1}, open(os.path.join(root, key, "status.json"), "w"))
    if wall is not None:
        json.dump(
            {"status": "finished", "seconds_total": wall},
            open(os.path.join(root, key, "status.json"), "w"),
        )


@pytest.fixture
def fabricated(tmp_path):
    root = str(tmp_path / "runs")
    for env in ("hopper", "walker2d"):
        for ds in ("medium-expert", "medium-replay"):
            for seed, final in zip((1, 2, 3), (90.0, 95.0, 100.0)):
                fabricate(
                    root,
                    "irmirl",
                    env,
                    ds,
                    seed,
                    final + (ds == "medium-replay"),
                    evals=[(500, final / 2)],
                )
                unfinished = (env, ds, seed) == ("hopper", "medium-replay", 3)
                fabricate(
                    root,
                    "recoil",
                    env,
                    ds,
                    seed,
                    None if unfinished else final - 10,
                    evals=[(500, 10.0)],
                )
        for seed in (1, 2, 3):
            fabricate(root, "bc", env, "expert", seed, 80.0 + seed, evals=[(500, 40.0)])
    # a fourth seed that failed
    fabricate(root, "recoil", "walker2d", "medium-replay", 4, failed=True)
    for td in (0.5, 1.0, 2.0):
        for ratio in (0.0, 0.5, 1.0):
            if (td, ratio) != (0.5, 0.5):  # that cell is Table 1's run
                for seed in (1, 2, 3):
                    done = not (td == 2.0 and ratio == 0.0 and seed == 3)
                    fabricate(root, "irmirl", "hopper", "medium-expert", seed,
                              50.0 * ratio + 10 / td if done else None, td_weight=td,
                              expert_ratio=ratio)  # fmt: skip
    return root


def fabricate_swept(root, algo, env, dataset, seed, final, argv=(), saved=None, drop=()):
    """A finished run of a sweep (sweep.json: its flags `argv`) whose args.json is what its
    script writes, every flag at today's default but `argv`, then `saved` on top (values that
    differ from today's defaults without the sweep naming them: a default changed since) and
    without the flags in `drop` (added to the script after the run started)."""
    fabricate(root, algo, env, dataset, seed, final)
    key = f"{algo}-{env}-{dataset}-s{seed}"
    argv = ["--env", env, "--dataset", dataset, "--seed", str(seed), *argv]
    values = vars(sweep.parse_script_args(algo, argv)) | {"total_steps": 1000} | (saved or {})
    (folder,) = (root / key).iterdir()
    with open(folder / "args.json", "w") as f:
        json.dump({k: v for k, v in values.items() if k not in drop}, f)
    manifest = root / "sweep.json"
    runs = json.loads(manifest.read_text())["runs"] if manifest.exists() else {}
    runs[key] = {"algo": algo, "argv": argv}
    manifest.write_text(json.dumps({"runs": runs, "commands": []}))


FLAGS_LINE = (
    "Non-default flags (each run's args.json against today's defaults, run control such as "
    "--total-steps and --eval-every aside): "
)


def test_the_flags_line_lists_every_args_json_value_off_todays_defaults(tmp_path):
    # two i-RMIRL seeds of one cell (the sweep gave both --critic-lr-anneal-epochs 15): seed 1's
    # args.json also holds values the sweep did not set (a float, an int, a string, a switch and
    # a store_false switch), run control and the --release preset, none of which is a setting
    # of its own; BC, RMIRL and seed 2 lack flags added since (run control and the preset aside)
    root = tmp_path / "runs"
    anneal = ["--critic-lr-anneal-epochs", "15"]
    saved = {"dynamics_pretrain_lr": 0.003, "bc_weight": 1.0, "adv_steps": 100,
             "expert_ratio_mode": "release", "adv_entropy": True, "adv_dim_scale": False,
             "eval_every": 123, "threads": 2, "release": True}  # fmt: skip
    fabricate_swept(root, "irmirl", "hopper", "medium-replay", 1, 90.0, anneal, saved)
    fabricate_swept(root, "irmirl", "hopper", "medium-replay", 2, 95.0, anneal,
                    drop=("actor_grad_clip", "release", "no_progress"))  # fmt: skip
    fabricate_swept(root, "bc", "hopper", "expert", 1, 99.0, drop=("grad_clip",))
    fabricate_swept(root, "rmirl", "hopper", "medium-replay", 1, 80.0,
                    drop=("dynamics_epoch_steps",))  # fmt: skip
    result = report.build_report(str(root), reps=50, curve_reps=10)
    (row,) = result["table1"]
    cell = row["cells"]["irmirl"]
    assert (cell["finished"], cell["config"]) == (2, {"critic_lr_anneal_epochs": 15})
    lines = result["markdown"].splitlines()
    assert [line for line in lines if line.startswith("Non-default flags")] == [
        FLAGS_LINE + "i-RMIRL: --adv-entropy --adv-steps 100 --bc-weight 1 "
        "--critic-lr-anneal-epochs 15 --dynamics-pretrain-lr 0.003 --expert-ratio-mode release "
        "--no-adv-dim-scale; i-RMIRL: --critic-lr-anneal-epochs 15"
    ]
    assert [line for line in lines if line.startswith("Flags newer")] == [
        "Flags newer than these runs (not in their args.json): BC: --grad-clip; RMIRL: "
        "--dynamics-epoch-steps; i-RMIRL: --actor-grad-clip"
    ]
    assert result["flags"] == {"irmirl": [
        "--adv-entropy --adv-steps 100 --bc-weight 1 --critic-lr-anneal-epochs 15 "
        "--dynamics-pretrain-lr 0.003 --expert-ratio-mode release --no-adv-dim-scale",
        "--critic-lr-anneal-epochs 15",
    ]}  # fmt: skip


def test_the_flags_line_says_none_and_names_no_newer_flags_where_runs_are_at_the_defaults(
    tmp_path,
):
    root = tmp_path / "runs"
    fabricate_swept(root, "recoil", "hopper", "medium-replay", 1, 90.0)
    # a cell at today's defaults beside one that differs: each is named, "none" included
    fabricate_swept(root, "irmirl", "hopper", "medium-replay", 1, 90.0)
    md = report.build_report(str(root), reps=50, curve_reps=10)["markdown"]
    assert FLAGS_LINE + "none\n" in md and "Flags newer" not in md
    fabricate_swept(root, "irmirl", "hopper", "medium-replay", 2, 90.0,
                    saved={"dynamics_pretrain_lr": 0.003})  # fmt: skip
    md = report.build_report(str(root), reps=50, curve_reps=10)["markdown"]
    assert FLAGS_LINE + "i-RMIRL: none; i-RMIRL: --dynamics-pretrain-lr 0.003\n" in md


def test_flags_are_written_as_typed():
    assert report.flag_text("irmirl", "adv_entropy", True) == "--adv-entropy"
    assert report.flag_text("irmirl", "adv_dim_scale", False) == "--no-adv-dim-scale"
    assert report.flag_text("irmirl", "td_weight", 2.0) == "--td-weight 2"
    assert (
        report.flag_text("irmirl", "dynamics_pretrain_lr", 3e-4) == "--dynamics-pretrain-lr 0.0003"
    )
    # an int as it is: :g would write 1e+06, which an int flag rejects
    assert report.flag_text("irmirl", "adv_steps", 1000000) == "--adv-steps 1000000"
    assert report.flags_text("irmirl", {"td_weight": 1.0, "adv_entropy": True}) == (
        "--adv-entropy --td-weight 1"
    )


def test_a_run_whose_attempt_was_interrupted_is_reported_so_not_as_in_progress(tmp_path):
    # e.g. a session's end that took the run's checkpoint: its status.json says "interrupted"
    fabricate(tmp_path, "recoil", "hopper", "medium-replay", 1, evals=[(500, 10.0)])
    key = "recoil-hopper-medium-replay-s1"
    json.dump({"status": "interrupted"}, open(tmp_path / key / "status.json", "w"))
    result = report.build_report(str(tmp_path), reps=50, curve_reps=10)
    assert [r["status"] for r in result["runs"]] == ["interrupted"]
    assert f"`{key}`: interrupted (step 500)" in result["markdown"]


def test_the_aggregate_waits_for_equal_seeds_per_task_and_says_so(tmp_path):
    for env, seeds in (("hopper", (1, 2)), ("walker2d", (1,))):
        for seed in seeds:
            fabricate(tmp_path, "recoil", env, "medium-replay", seed, 80.0 + seed)
    result = report.build_report(str(tmp_path), reps=50, curve_reps=10)
    assert "iqm" not in result["aggregate"]["recoil"]
    assert "| **aggregate IQM** | 95% CI | — (unequal seeds per task: 1, 2) |" in result["markdown"]
    fabricate(tmp_path, "recoil", "walker2d", "medium-replay", 2, 82.0)
    result = report.build_report(str(tmp_path), reps=50, curve_reps=10)
    assert result["aggregate"]["recoil"]["iqm"] == pytest.approx(81.5)


def test_report_table_marks_unfinished_runs_and_quotes_the_paper(fabricated):
    result = report.build_report(fabricated, reps=500, curve_reps=50)
    rows = {(r["env"], r["dataset"]): r["cells"] for r in result["table1"]}
    assert list(rows) == [("hopper", "medium-expert"), ("hopper", "medium-replay"),
                          ("walker2d", "medium-expert"), ("walker2d", "medium-replay")]  # fmt: skip
    cell = rows[("hopper", "medium-expert")]["irmirl"]
    # Table 1's cell uses the default setting (td 0.5, ratio 0.5), not the Fig. 2 runs
    assert cell["finished"] == cell["runs"] == 3
    assert cell["mean"] == pytest.approx(95.0) and cell["std"] == pytest.approx(
        np.std([90, 95, 100])
    )
    assert cell["paper"] == {"mean": 96.74, "std": 4.02}
    # BC fills every dataset row
    assert rows[("walker2d", "medium-replay")]["bc"]["mean"] == pytest.approx(82.0)
    unfinished = rows[("hopper", "medium-replay")]["recoil"]
    assert (unfinished["finished"], unfinished["runs"]) == (2, 3) and unfinished[
        "mean"
    ] == pytest.approx(82.5)
    assert unfinished["seeds"][3]["status"] == "in progress"
    assert rows[("walker2d", "medium-replay")]["recoil"]["seeds"][4]["status"] == "failed"
    md = result["markdown"]
    assert "| hopper | medium-expert | 82.0 ± 0.8 (89.76 ± 10.85) |" in md
    assert "95.0 ± 4.1 (96.74 ± 4.02)" in md
    assert "82.5 ± 2.5 †2/3 (81.28 ± 15.77)" in md
    assert (
        "`recoil-hopper-medium-replay-s3`: in progress" in md
        and "`recoil-walker2d-medium-replay-s4`: failed" in md
    )
    # the aggregate waits for every run of an algorithm
    assert "iqm" not in result["aggregate"]["recoil"] and "— (11/13)" in md
    agg = result["aggregate"]["irmirl"]
    per_env = [90, 95, 100, 91, 96, 101]  # medium-expert, medium-replay
    scores = per_env * 2
    assert (
        agg["iqm"] == pytest.approx(common.iqm(scores))
        and agg["ci95"][0] <= agg["iqm"] <= agg["ci95"][1]
    )
    assert result["aggregate"]["bc"]["tasks"] == 2  # one per env


def test_report_fig2_grid_and_fig3_curves(fabricated, tmp_path):
    result = report.build_report(fabricated, reps=200, curve_reps=50)
    (grid,) = result["fig2"]
    assert (grid["env"], grid["dataset"]) == ("hopper", "medium-expert")
    assert grid["td_weight"] == [0.5, 1.0, 2.0] and grid["expert_ratio"] == [0.0, 0.5, 1.0]
    cells = {(c["td_weight"], c["expert_ratio"]): c for c in grid["cells"]}
    assert cells[(0.5, 0.5)]["iqm"] == pytest.approx(95.0)  # Table 1's runs
    assert cells[(1.0, 1.0)]["iqm"] == pytest.approx(60.0)
    assert (cells[(2.0, 0.0)]["finished"], cells[(2.0, 0.0)]["iqm"]) == (2, pytest.approx(5.0))
    curve = next(
        c
        for c in result["fig3"]
        if (c["algo"], c["env"], c["dataset"]) == ("irmirl", "hopper", "medium-expert")
    )
    assert curve["steps"] == [500, 1000] and curve["iqm"] == pytest.approx([47.5, 95.0])
    assert curve["low"][1] <= 95.0 <= curve["high"][1]
    partial = next(
        c
        for c in result["fig3"]
        if (c["algo"], c["env"], c["dataset"]) == ("recoil", "hopper", "medium-replay")
    )
    # cut where the unfinished run is
    assert partial["steps"] == [500] and partial["in_progress"] == 1
    if importlib.util.find_spec("matplotlib"):
        report.main(report.parse_args([fabricated, "--out", str(tmp_path), "--reps", "100"]))
        for name in ("fig2.png", "fig3.png", "table1.md", "report.json"):
            assert os.path.getsize(tmp_path / name) > 0


def test_at_a_reduced_budget_table1_takes_fig2s_cell_at_the_defaults(tmp_path):
    # a sweep at --budget 0.05 gives every i-RMIRL run the shrunk anneal (15 epochs): the cell
    # whose only other difference is that is Table 1's, not an ambiguous pick among the grid's
    root = str(tmp_path / "runs")
    for ratio, final in ((0.0, 15.0), (0.5, 100.0), (1.0, 90.0)):
        fabricate(root, "irmirl", "hopper", "medium-expert", 1, final, critic_lr_anneal_epochs=15,
                  expert_ratio=ratio)  # fmt: skip
    result = report.build_report(root, reps=50, curve_reps=10)
    (row,) = result["table1"]
    assert row["cells"]["irmirl"]["mean"] == 100.0
    assert row["cells"]["irmirl"]["config"] == {"critic_lr_anneal_epochs": 15}
    assert len(result["fig2"][0]["cells"]) == 3


def test_fig2_also_reads_each_run_by_its_second_half_mean(tmp_path):
    # ratio 0 dips at its final evaluation (10) after 100 at the evaluations before it; the
    # second half of its 1000 steps is the evaluation at 750 and the final: (100 + 10) / 2
    root = str(tmp_path / "runs")
    fabricate(root, "irmirl", "hopper", "medium-expert", 1, 10.0, evals=[(500, 0.0), (750, 100.0)],
              expert_ratio=0.0)  # fmt: skip
    fabricate(root, "irmirl", "hopper", "medium-expert", 1, 90.0, evals=[(500, 0.0), (750, 80.0)])
    result = report.build_report(root, reps=50, curve_reps=10)
    cells = {c["expert_ratio"]: c for c in result["fig2"][0]["cells"]}
    assert (cells[0.0]["iqm"], cells[0.0]["late"]) == (10.0, 55.0)
    assert (cells[0.5]["iqm"], cells[0.5]["late"]) == (90.0, 85.0)
    final, late = result["markdown"].split("over the second half of training")
    assert "| 0.5 | 10.0 | 90.0 |" in final and "(0.5: 10.0 → 90.0)" in final
    assert "| 0.5 | 55.0 | 85.0 |" in late and "(0.5: 55.0 → 85.0)" in late


def test_a_fig2_grid_still_filling_in_says_which_cells_hold_more_runs(tmp_path):
    # seed 2 has run at the defaults only: that cell's IQM is over two seeds, the others' one
    root = str(tmp_path / "runs")
    for ratio in (0.0, 1.0):
        fabricate(root, "irmirl", "hopper", "medium-expert", 1, 50.0, expert_ratio=ratio)
    for seed in (1, 2):
        fabricate(root, "irmirl", "hopper", "medium-expert", seed, 90.0)
    md = report.build_report(root, reps=50, curve_reps=10)["markdown"]
    assert "Runs per cell (TD weight, expert ratio): 2 at (0.5, 0.5); 1 in the other 2." in md
    fabricate(root, "irmirl", "hopper", "medium-expert", 2, 50.0, expert_ratio=0.0)
    fabricate(root, "irmirl", "hopper", "medium-expert", 2, 50.0, expert_ratio=1.0)
    assert "Runs per cell" not in report.build_report(root, reps=50, curve_reps=10)["markdown"]


def test_fig2_lists_every_finished_run_with_its_falls_and_first_evaluation_near_the_expert(
    tmp_path,
):
    # the defaults' two seeds: one near the expert from 500 on; one that falls at 750 and comes
    # near the expert only at its final evaluation, on our normalisation alone (the final is
    # logged at D4RL's 89 and our 90)
    root = str(tmp_path / "runs")
    fabricate(root, "irmirl", "hopper", "medium-expert", 1, 99.0,
              evals=[(250, 10.0), (500, 95.0), (750, 97.0)], wall=120.0)  # fmt: skip
    fabricate(root, "irmirl", "hopper", "medium-expert", 2, 89.0,
              evals=[(250, 40.0), (500, 89.0), (750, 49.0)])  # fmt: skip
    fabricate(root, "irmirl", "hopper", "medium-expert", 1, 30.0, expert_ratio=0.0, wall=60.0)
    fabricate(root, "irmirl", "hopper", "medium-expert", 2, expert_ratio=0.0)  # unfinished
    md = report.build_report(root, reps=50, curve_reps=10)["markdown"]
    per_run = md[md.index("Fig. 2's runs on hopper medium-expert") :]
    # the second half of 1000 steps: the evaluation at 750 and the final one
    assert "| 0.5 | 0 | 1 | 30.0 | 30.0 | 1 of 1 | — | 1.0 |" in per_run
    assert "| 0.5 | 0.5 | 1 | 99.0 | 98.0 | 1 of 4 | 500 | 2.0 |" in per_run
    assert "| 0.5 | 0.5 | 2 | 89.0 | 69.0 | 2 of 4 | 1k | — |" in per_run
    assert "| 0.5 | 0 | 2 |" not in per_run  # not finished
    # after the grids and their claims, which docs/results.md quotes from the caption to the
    # flags line (this table comes after that line)
    assert md.index("Fig. 2's runs") > md.rindex("The paper's claims on this grid")


def test_runs_md_lists_every_finished_run_with_its_lowest_highest_and_second_half(tmp_path):
    # three i-RMIRL seeds sharing one non-default flag (not repeated per row), one of them with
    # another (shown, its row after the others); BC on the expert data; an unfinished run (not
    # listed)
    root = str(tmp_path / "runs")
    fabricate(root, "irmirl", "hopper", "medium-expert", 1, 99.0, evals=[(250, 10.0),
              (500, 95.0), (750, 97.0)], ups=(20.0, 30.0), wall=120.0, actor_lr=1e-4)  # fmt: skip
    fabricate(root, "irmirl", "hopper", "medium-expert", 2, 49.6, evals=[(250, 80.0),
              (500, 20.0), (750, 40.0)], actor_lr=1e-4, td_weight=2.0)  # fmt: skip
    fabricate(
        root, "irmirl", "hopper", "medium-expert", 3, 90.0, evals=[(750, 90.0)], actor_lr=1e-4
    )
    fabricate(root, "bc", "hopper", "expert", 1, 89.5, evals=[(500, 85.0)], ups=(500.0,), wall=30.0)
    fabricate(root, "irmirl", "hopper", "medium-replay", 1, step=500, evals=[(500, 50.0)])
    md = report.build_report(root, reps=50, curve_reps=10)["runs_markdown"]
    rows = [line for line in md.splitlines() if line.startswith("| ") and "---" not in line]
    assert rows[0].startswith("| Algorithm | Environment | Dataset | seed | flags | steps |")
    # the second half of 1000 steps: the evaluations at 750 and 1000. Our score is D4RL's + 1 at
    # the final evaluation only (fabricate): seed 1's evaluations on ours are 10 95 97 100; seed
    # 2 falls below 50 twice on ours (three times on D4RL's); BC reaches 90 on ours alone
    assert rows[1:] == [
        "| i-RMIRL | hopper | medium-expert | 1 | — | 1k | 99.0 | 98.0 | 10.0 | 99.0 | 1 of 4 "
        "| 500 | 25.0 | 2.0 |",
        "| i-RMIRL | hopper | medium-expert | 3 | — | 1k | 90.0 | 90.0 | 90.0 | 90.0 | 0 of 2 "
        "| 750 | — | — |",
        "| i-RMIRL | hopper | medium-expert | 2 | td-weight=2 | 1k | 49.6 | 44.8 | 20.0 | 80.0 "
        "| 2 of 4 | — | — | — |",
        "| BC | hopper | — | 1 | — | 1k | 89.5 | 89.5 | 85.0 | 89.5 | 0 of 2 | 1k | 500.0 | 0.5 |",
    ]
    # written beside table1.md by tools/report.py
    report.main(report.parse_args([root, "--no-figures", "--reps", "50", "--curve-reps", "10"]))
    with open(os.path.join(root, "report", "runs.md")) as f:
        assert f.read() == md
    empty = str(tmp_path / "empty")
    fabricate(empty, "irmirl", "hopper", "medium-expert", 1, step=500)
    assert report.build_report(empty, reps=50, curve_reps=10)["runs_markdown"] == (
        "No finished run yet.\n"
    )


def test_report_tables_fig2_and_says_which_of_the_papers_claims_hold(fabricated):
    md = report.build_report(fabricated, reps=50, curve_reps=10)["markdown"]
    # 50 x ratio + 10 / TD weight; (2, 0) has 2 of 3 seeds; (0.5, 0.5) is Table 1's 95.0
    assert "| TD weight ↓, expert ratio → | 0 | 0.5 | 1 |" in md
    assert "| 0.5 | 20.0 | 95.0 | 70.0 |" in md and "| 2 | 5.0 †2/3 | 30.0 | 55.0 |" in md
    assert (
        "The paper's claims on this grid, each with the rule that decides it (**holds**: at every "
        "expert ratio or TD weight it is read at; **holds at k of n**; **does not hold**: at "
        "none):" in md
    )
    assert (
        "- higher TD weight hurts: at each expert ratio, the cell at TD weight 0.5 scores above "
        "the cell at TD weight 2; **holds** (0: 20.0 → 5.0, 0.5: 95.0 → 30.0, 1: 70.0 → 55.0)" in md
    )
    assert (
        "- higher expert ratio helps: at each TD weight, the cell at expert ratio 1 scores above "
        "the cell at expert ratio 0; **holds** (0.5: 20.0 → 70.0, 1: 10.0 → 60.0, 2: 5.0 → 55.0)"
        in md
    )
    # both ends drop by 15: the lowest ratio does not suffer more
    assert (
        "- the lowest expert ratio suffers most from a high TD weight: the drop from TD weight 0.5 "
        "to 2 (the cell at 0.5 minus the cell at 2) at expert ratio 0 is above zero and above the "
        "same drop at expert ratio 1 (the ratios between are not read); **does not hold** (drops: "
        "15.0 at ratio 0, 15.0 at ratio 1; a negative drop is a gain)" in md
    )
    # (2, 0) holds 2 seeds, every other cell 3: the caption says so, and that with fewer than
    # 4 seeds a cell's IQM is their mean; the second reading says the final evaluation is in it
    assert (
        "Fig. 2, i-RMIRL on hopper medium-expert: D4RL-normalised IQM across seeds (2-3 per cell; "
        "with fewer than 4 the IQM is their mean) of each run's final score (the IQM of its 30 "
        "final evaluation episodes); † seeds finished / runs." in md
    )
    assert "over the second half of training (the final one included; IQM across seeds)" in md


def grid(scores):
    """A Fig. 2 grid of TD weight {0.5, 1, 2} x expert ratio {0, 0.5, 1}; `scores` by rows."""
    tds, ratios = [0.5, 1.0, 2.0], [0.0, 0.5, 1.0]
    cells = [
        {"td_weight": t, "expert_ratio": e, "iqm": v, "finished": 2, "runs": 2}
        for t, row in zip(tds, scores)
        for e, v in zip(ratios, row)
    ]
    return {"td_weight": tds, "expert_ratio": ratios, "cells": cells}


def test_fig2_trends_count_each_claim_where_it_holds_and_skip_missing_cells():
    # the paper's shape: TD weight hurts, most at ratio 0; the ratio helps
    hurts, helps, most = report.fig2_trends(grid([[60, 80, 95], [30, 70, 92], [5, 60, 90]]))
    assert (hurts["holds"], hurts["of"], helps["holds"], helps["of"]) == (3, 3, 3, 3)
    assert most["drops"] == {0.0: 55, 1.0: 5} and most["holds"] == 1
    # the opposite grid: every claim fails
    hurts, helps, most = report.fig2_trends(grid([[5, 60, 90], [30, 70, 92], [60, 80, 95]]))
    assert (hurts["holds"], helps["holds"], most["holds"]) == (0, 3, 0)
    # a high TD weight helps at both ends, less at ratio 0 (a gain of 5 against 55): ratio 0
    # does not suffer at all, so it does not suffer most
    hurts, helps, most = report.fig2_trends(grid([[90, 60, 5], [92, 70, 30], [95, 80, 60]]))
    assert (hurts["holds"], helps["holds"], most["holds"]) == (0, 0, 0)
    assert most["drops"] == {0.0: -5, 1.0: -55}
    # ratio 0 drops, ratio 1 gains: it suffers most
    most = report.fig2_trends(grid([[90, 60, 5], [92, 70, 30], [85, 80, 60]]))[2]
    assert most["drops"] == {0.0: 5, 1.0: -55} and most["holds"] == 1
    # both drop, ratio 1 by more
    most = report.fig2_trends(grid([[60, 80, 95], [30, 70, 92], [50, 60, 40]]))[2]
    assert most["drops"] == {0.0: 10, 1.0: 55} and most["holds"] == 0
    # both drop by as much: not more
    most = report.fig2_trends(grid([[60, 80, 95], [30, 70, 92], [40, 60, 75]]))[2]
    assert most["drops"] == {0.0: 20, 1.0: 20} and most["holds"] == 0
    # the rule reads the lowest and highest TD weight at the lowest and highest ratio alone: the
    # middle ratio's larger drop (80) and the middle TD weight's peak at ratio 0 change nothing
    most = report.fig2_trends(grid([[60, 80, 95], [100, 70, 92], [50, 0, 90]]))[2]
    assert most["drops"] == {0.0: 10, 1.0: 5} and most["holds"] == 1
    # a mixed grid, and a missing corner: the claims count only the pairs they can read
    hurts, helps = report.fig2_trends(grid([[None, 80, 95], [30, 70, 92], [5, 85, 99]]))
    assert (hurts["holds"], hurts["of"]) == (0, 2) and hurts["pairs"] == [
        (0.5, 80, 85), (1.0, 95, 99)
    ]  # fmt: skip
    assert (helps["holds"], helps["of"]) == (2, 2)


def test_aggregate_ci_rliable_matches_the_fallback(monkeypatch):
    pytest.importorskip("rliable", reason='rliable is not installed (pip install -e ".[report]")')
    scores = np.random.default_rng(0).normal(80, 10, size=(3, 6))
    point, low, high, method = report.aggregate_iqm(scores, reps=4000)
    assert method == "rliable stratified bootstrap" and point == pytest.approx(common.iqm(scores))
    monkeypatch.setitem(sys.modules, "rliable", None)
    p2, low2, high2, method2 = report.aggregate_iqm(scores, reps=4000)
    assert method2.startswith("bootstrap_iqm_ci") and p2 == pytest.approx(point)
    # same statistic
    assert low2 == pytest.approx(low, abs=1.5) and high2 == pytest.approx(high, abs=1.5)


def test_report_cis_are_the_same_every_time_and_leave_numpys_rng_alone():
    """A regenerated report must match the committed one: same scores, same CIs."""
    pytest.importorskip("rliable", reason='rliable is not installed (pip install -e ".[report]")')
    scores = np.random.default_rng(0).normal(80, 10, size=(3, 6))
    curves = np.random.default_rng(1).normal(50, 20, size=(3, 8))
    np.random.seed(123)
    before = np.random.get_state()[1].copy()
    first = report.aggregate_iqm(scores, reps=500), report.iqm_curve(curves, reps=200)
    assert np.array_equal(np.random.get_state()[1], before)
    np.random.rand()  # whatever else the process draws in between
    again = report.aggregate_iqm(scores, reps=500), report.iqm_curve(curves, reps=200)
    assert first[0] == again[0]
    for a, b in zip(first[1], again[1]):
        np.testing.assert_array_equal(a, b)
    assert report.aggregate_iqm(scores, reps=500, seed=1)[1:3] != first[0][1:3]  # the seed is used


COMMITTED_SWEEPS = sorted(
    name
    for name in os.listdir(os.path.join(ROOT, "results"))
    if os.path.isfile(os.path.join(ROOT, "results", name, "report", "table1.md"))
)
# the reproductions, quoted whole; a one-off check (walker2d-anneal300-b0.05) only its table
FULLY_QUOTED = {"fig2-hopper-b0.05", "hopper-b0.05", "table1-b0.01", "table1-b0.05", "table1-b0.1"}
# docs/results.md quotes its runs.md (one row per finished run) as well
RUNS_QUOTED = {"table1-b0.1"}


def test_the_reproductions_are_committed_with_their_reports():
    assert FULLY_QUOTED | RUNS_QUOTED <= set(COMMITTED_SWEEPS)


@pytest.mark.parametrize("sweep_name", COMMITTED_SWEEPS)
def test_committed_reports_regenerate_and_are_the_readmes(sweep_name):
    """The run folders committed under results/ give the committed table again, and
    docs/results.md quotes that table verbatim (a one-off check: its score table; for the
    hopper sweep, the README its headline table and its flags): no number there drifts from
    the code or the runs."""
    pytest.importorskip("rliable", reason='rliable is not installed (pip install -e ".[result]")')
    folder = os.path.join(ROOT, "results", sweep_name)
    with open(os.path.join(folder, "report", "table1.md")) as f:
        committed = f.read().strip()
    result = report.build_report(folder, curve_reps=10)  # the curves' bootstrap is not in the table
    assert result["markdown"].strip() == committed
    with open(os.path.join(folder, "report", "runs.md")) as f:
        runs = f.read()
    assert result["runs_markdown"] == runs
    with open(os.path.join(ROOT, "docs", "results.md")) as f:
        docs = f.read()
    quoted = committed if sweep_name in FULLY_QUOTED else committed.split("\n\nAggregate:")[0]
    assert quoted.count("|\n") >= 3 and quoted in docs
    if sweep_name in RUNS_QUOTED:
        assert runs.count("|\n") >= 3 and runs.strip() in docs
    if "\nFig. 2, i-RMIRL on " in committed:  # a Fig. 2 sweep: its grids and claims
        fig2 = committed[committed.index("Fig. 2, i-RMIRL") : committed.index("\n\nNon-default")]
        assert fig2.count("|\n") >= 4 and fig2 in docs
    if sweep_name == "hopper-b0.05":  # the README quotes the headline table and its flags
        with open(os.path.join(ROOT, "README.md")) as f:
            readme = f.read()
        headline = committed.split("\n\nThe same runs on our normalisation")[0]
        assert headline.count("|\n") > 3 and headline in readme
        flags = [line for line in committed.splitlines()
                 if line.startswith(("Non-default flags", "Flags newer"))]  # fmt: skip
        assert len(flags) == 2 and all(line in readme for line in flags)


def test_report_cost_scales_measured_speed_to_the_papers_steps(tmp_path):
    """The cost table: per algorithm the median over finished runs of each run's median
    updates/s, times the paper's steps and its number of Table 1 runs; the time on N workers
    packs those runs longest first; recorded wall times scale by paper steps / run steps."""
    root = str(tmp_path / "runs")
    fabricate(
        root, "irmirl", "hopper", "medium-expert", 1, 90.0, ups=(10.0, 20.0, 1000.0), wall=100.0
    )  # median 20
    fabricate(root, "irmirl", "hopper", "medium-expert", 2, 90.0, ups=(40.0,), wall=300.0)
    # no wall time recorded
    fabricate(root, "irmirl", "hopper", "medium-expert", 3, 90.0, ups=(50.0,))
    # unfinished: not counted
    fabricate(root, "irmirl", "hopper", "medium-replay", 1, None, ups=(1.0,))
    fabricate(root, "bc", "hopper", "expert", 1, 80.0, ups=(500.0,), wall=20.0)
    cost = report.build_report(root, reps=50, curve_reps=20, workers=(1, 2, 36))["cost"]
    irmirl, bc = cost["algos"]["irmirl"], cost["algos"]["bc"]
    assert irmirl["updates_per_second"] == pytest.approx(40.0) and irmirl["finished_runs"] == 3
    paper = {a: sweep.script_parser(a).get_default("total_steps") for a in ("irmirl", "bc")}
    assert paper == {"irmirl": 1_000_000, "bc": 200_000}
    assert irmirl["hours_per_run"] == pytest.approx(1e6 / 40 / 3600) and irmirl["table1_runs"] == 18
    assert bc["table1_runs"] == 9 and bc["core_hours"] == pytest.approx(9 * 2e5 / 500 / 3600)
    assert irmirl["wall_runs"] == 2 and irmirl["wall_hours_per_run"] == pytest.approx(
        200 * 1000 / 3600
    )
    assert cost["not_measured"] == ["ibc", "recoil", "rmirl"]
    total = 18 * irmirl["hours_per_run"] + 9 * bc["hours_per_run"]
    assert cost["core_hours"] == pytest.approx(total) and cost["hours_on_workers"][
        1
    ] == pytest.approx(total)
    # 27 runs pack almost evenly
    assert cost["hours_on_workers"][2] == pytest.approx(total / 2, rel=0.01)
    # never below the longest run
    assert cost["hours_on_workers"][36] == pytest.approx(irmirl["hours_per_run"])
    md = report.table_markdown(report.build_report(root, reps=50, curve_reps=20), ["bc", "irmirl"])
    assert "| i-RMIRL | 3 (hopper) | 40.0 | 1000 → 1000000 | 6.9 | 18 | 125 | 55.6 (2) |" in md
    assert "without IBC, RECOIL, RMIRL: not measured" in md


def test_bootstrap_ci_brackets_the_point():
    rng = np.random.default_rng(0)
    seeds = [rng.normal(50, 10, 30) for _ in range(3)]
    point, lo, hi = report.bootstrap_iqm_ci(seeds, reps=500)
    assert lo <= point <= hi and hi - lo < 20
    assert point == pytest.approx(common.iqm(np.concatenate(seeds)))


# ---------------------------------------------------------------- the command line
def test_report_py_and_sweep_py_report_write_the_same_files(fabricated, tmp_path):
    """`python tools/report.py DIR` is the report's program; `python tools/sweep.py report DIR`,
    its old name, runs the same program and writes the same files."""
    written = {}
    for name, program in (("report", ["tools/report.py"]), ("alias", ["tools/sweep.py", "report"])):
        out = tmp_path / name
        flags = [
            fabricated,
            "--out",
            str(out),
            "--reps",
            "50",
            "--curve-reps",
            "10",
            "--no-figures",
        ]
        r = subprocess.run(
            [sys.executable, *program, *flags],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert r.returncode == 0, r.stderr
        assert "| hopper | medium-expert |" in r.stdout and "wrote " in r.stdout
        written[name] = {f: (out / f).read_bytes() for f in ("table1.md", "report.json")}
    assert written["report"] == written["alias"]
    r = subprocess.run([sys.executable, "tools/sweep.py", "report", str(tmp_path / "none")],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)  # fmt: skip
    assert (
        r.returncode == 2
        and r.stderr.strip().startswith("error: ")
        and "no such folder" in r.stderr
    )


def curve_run(root, name, points):
    folder = os.path.join(root, name)
    os.makedirs(folder)
    with open(os.path.join(folder, "metrics.jsonl"), "w") as f:
        for step, value in points:
            f.write(
                json.dumps({"step": step, "eval/normalized_score": value, "losses/x": 1.0}) + "\n"
            )
    return folder


def test_curves_average_runs_that_share_a_label(tmp_path, capsys):
    """`tools/report.py curves` (plot.py's curves before): one metric of given run folders, runs
    that share a label averaged over the steps all of them logged; one-line errors otherwise."""
    a = curve_run(tmp_path, "a", [(10, 1.0), (20, 2.0), (30, 3.0)])
    b = curve_run(tmp_path, "b", [(10, 3.0), (20, 4.0)])
    out = tmp_path / "curves.png"
    bad = [
        (["curves", a, b, "--label", "x"], "1 --label for 2 runs"),
        (["curves", a, str(tmp_path)], "metrics.jsonl does not exist"),
        (["curves", a, "--metric", "eval/return"], "no common steps with eval/return"),
    ]
    if not HAS_MATPLOTLIB:
        bad = [(["curves", a, "--out", str(out)], "the figures need matplotlib")]
    for argv, message in bad:
        with pytest.raises(SystemExit) as exit_:
            common.run_cli(report.main, report.parse_args, argv)
        err = capsys.readouterr().err.strip()
        assert exit_.value.code == 2 and len(err.splitlines()) == 1 and message in err, err
    if not HAS_MATPLOTLIB:
        return
    import matplotlib.axes

    plotted = []
    real_plot = matplotlib.axes.Axes.plot

    def spy(self, x, y, *args, **kwargs):
        plotted.append((list(x), list(y), kwargs.get("label")))
        return real_plot(self, x, y, *args, **kwargs)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(matplotlib.axes.Axes, "plot", spy)
        report.main(
            report.parse_args(["curves", a, b, "--label", "x", "--label", "x", "--out", str(out)])
        )
    assert plotted == [([0.01, 0.02], [2.0, 3.0], "x (n=2)")]
    assert out.read_bytes()[:4] == b"\x89PNG"


def test_runs_md_names_the_data_of_each_run_and_warns_when_a_cells_seeds_trained_on_other_bytes(
    tmp_path,
):
    root = str(tmp_path / "runs")
    one, other = (
        {"expert": "a" * 16, "suboptimal": "b" * 16},
        {"expert": "a" * 16, "suboptimal": "c" * 16},
    )
    fabricate(root, "irmirl", "walker2d", "medium-expert", 1, 60.0, evals=[(500, 50.0)],
              data_sha256=one)  # fmt: skip
    fabricate(root, "irmirl", "walker2d", "medium-expert", 2, 62.0, evals=[(500, 50.0)],
              data_sha256=other)  # fmt: skip
    for seed in (1, 2):
        fabricate(root, "recoil", "walker2d", "medium-expert", seed, 80.0, evals=[(500, 70.0)],
                  data_sha256=one)  # fmt: skip
    md = report.build_report(root, reps=50, curve_reps=10)["runs_markdown"]
    assert "data sha256 (expert / suboptimal)" in md
    rows = [line for line in md.splitlines() if line.startswith("| ") and "---" not in line]
    assert sum("| aaaaaaaaaaaa / bbbbbbbbbbbb |" in r for r in rows) == 3
    assert sum("| aaaaaaaaaaaa / cccccccccccc |" in r for r in rows) == 1
    warnings = [line for line in md.splitlines() if line.startswith("**Warning:**")]
    assert len(warnings) == 1 and "i-RMIRL runs of walker2d medium-expert" in warnings[0]
