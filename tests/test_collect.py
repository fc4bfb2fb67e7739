"""tools/collect.py's SAC training + resume, snapshots and shipping, and tools/datasets.py,
the built-in dataset builder (snapshot loading, vectorised rollouts, recipes, cache).

Everything runs on a tiny SAC run trained here (600 steps), shipped into a temporary
data root, so the tests do not depend on what data/ currently ships."""

import contextlib
import io
import json
import os

import h5py
import numpy as np
import pytest
import torch

import common
from tools import collect, datasets

TRAIN_FLAGS = [
    "--env",
    "hopper",
    "--learning-starts",
    "200",
    "--batch-size",
    "32",
    "--snapshot-every",
    "200",
    "--checkpoint-every",
    "200",
    "--snapshot-eval-episodes",
    "1",
    "--no-progress",
]


def run_main(argv):
    """collect.main in-process -> (exit code, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = collect.main(argv)
    return rc, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def sac_run(tmp_path_factory):
    """400 SAC steps, then a resumed run to 600 in the same folder."""
    run_dir = str(tmp_path_factory.mktemp("sac") / "hopper-s1")
    rc, first_out, _ = run_main(
        ["train", *TRAIN_FLAGS, "--total-steps", "400", "--run-dir", run_dir]
    )
    assert rc == 0
    first_ckpt = torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=False)
    with open(os.path.join(run_dir, "snapshots", "step0000400.pt"), "rb") as f:
        snapshot_400 = f.read()
    rc, resumed_out, _ = run_main(
        ["train", *TRAIN_FLAGS, "--total-steps", "600", "--run-dir", run_dir]
    )
    assert rc == 0
    return {
        "dir": run_dir,
        "first_ckpt": first_ckpt,
        "snapshot_400": snapshot_400,
        "resumed_out": resumed_out,
    }


@pytest.fixture(scope="module")
def shipped_root(sac_run, tmp_path_factory):
    root = str(tmp_path_factory.mktemp("data_root"))
    rc, out, err = run_main(
        [
            "ship",
            "--env",
            "hopper",
            "--run-dir",
            sac_run["dir"],
            "--data-root",
            root,
            "--expert-candidates",
            "2",
            "--select-episodes",
            "2",
            "--reference-episodes",
            "5",
            "--no-progress",
        ]
    )
    assert rc == 0, err
    return root


@pytest.fixture
def shipped(shipped_root, monkeypatch):
    """The builder reads its snapshots from the tiny shipped run."""
    monkeypatch.setattr(common, "DATA_ROOT", shipped_root)
    return shipped_root


def build(tmp_path, dataset, seed=0, size=2000, name=None, **kw):
    path = str(tmp_path / (name or f"hopper-{dataset}-s{seed}.hdf5"))
    datasets.build_dataset("hopper", dataset, path, seed=seed, size=size, progress=False, **kw)
    return path


def read_all(path):
    with h5py.File(path, "r") as f:
        return {k: f[k][()] for k in (*common.D4RL_KEYS, "infos/qpos", "infos/qvel")}


def read_meta(path, key):
    with h5py.File(path, "r") as f:
        v = f[f"metadata/{key}"][()]
    return v.decode() if isinstance(v, bytes) else v


# ---------------------------------------------------------------- training, snapshots
def test_train_writes_snapshots_and_resumes_from_checkpoint(sac_run):
    run_dir = sac_run["dir"]
    assert "resumed" in sac_run["resumed_out"] and "at step 400" in sac_run["resumed_out"]
    with open(os.path.join(run_dir, "snapshots.json")) as f:
        manifest = json.load(f)
    assert [s["step"] for s in manifest["snapshots"]] == [200, 400, 600]
    assert manifest["learning_starts"] == 200
    ckpt = torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=False)
    assert ckpt["step"] == 600 and ckpt["size"] == 600
    # the resumed run continued the first run's replay buffer instead of starting over
    for k, v in sac_run["first_ckpt"]["buffer"].items():
        assert torch.equal(ckpt["buffer"][k][:400], v)
    # and left the first run's snapshots untouched
    with open(os.path.join(run_dir, "snapshots", "step0000400.pt"), "rb") as f:
        assert f.read() == sac_run["snapshot_400"]
    # training changed the actor after the resume
    first_w = sac_run["first_ckpt"]["actor"]["net.0.weight"]
    assert not torch.equal(ckpt["actor"]["net.0.weight"], first_w)


def test_snapshot_loads_the_actor_that_was_trained(sac_run):
    actor, meta = datasets.load_snapshot(
        os.path.join(sac_run["dir"], "snapshots", "step0000600.pt")
    )
    assert meta["step"] == 600 and meta["env_id"] == "Hopper-v5" and len(meta["eval_returns"]) == 1
    ckpt = torch.load(os.path.join(sac_run["dir"], "checkpoint.pt"), weights_only=False)
    reference = datasets.Actor(11, 3, -np.ones(3), np.ones(3))
    reference.load_state_dict(ckpt["actor"])
    obs = torch.randn(7, 11, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        for a, b in zip(actor(obs), reference(obs)):
            assert torch.equal(a, b)


def test_load_snapshot_rejects_missing_and_foreign_files(tmp_path):
    with pytest.raises(common.UserError, match="does not exist"):
        datasets.load_snapshot(str(tmp_path / "nope.pt"))
    torch.save({"weights": torch.zeros(3)}, tmp_path / "other.pt")
    with pytest.raises(common.UserError, match="not an actor snapshot"):
        datasets.load_snapshot(str(tmp_path / "other.pt"))
    (tmp_path / "cut.pt").write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(common.UserError, match="unreadable"):
        datasets.load_snapshot(str(tmp_path / "cut.pt"))


@pytest.mark.parametrize("kind", ["garbage", "empty", "truncated", "foreign"])
def test_train_with_an_unreadable_checkpoint_is_a_one_line_error(kind, sac_run, tmp_path):
    run_dir = tmp_path / "hopper-s1"
    run_dir.mkdir()
    ckpt = run_dir / "checkpoint.pt"
    if kind == "garbage":
        ckpt.write_bytes(b"not a checkpoint at all")
    elif kind == "empty":
        ckpt.write_bytes(b"")
    elif kind == "truncated":  # a real checkpoint cut in half, as by a full disk
        real = open(os.path.join(sac_run["dir"], "checkpoint.pt"), "rb").read()
        ckpt.write_bytes(real[: len(real) // 2])
    else:  # a readable torch file that is not a training checkpoint
        torch.save({"weights": torch.zeros(3)}, ckpt)
    rc, out, err = run_main(
        ["train", *TRAIN_FLAGS, "--total-steps", "400", "--run-dir", str(run_dir)]
    )
    assert rc == 2 and err.startswith(f"error: {ckpt}: ") and err.count("\n") == 1, err
    assert "delete it" in err and "resumed" not in out
    assert not (run_dir / "snapshots.json").exists()


def test_train_cli_with_a_corrupt_checkpoint_prints_no_traceback(tmp_path):
    import subprocess
    import sys

    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    (tmp_path / "checkpoint.pt").write_bytes(b"garbage")
    out = subprocess.run(
        [
            sys.executable,
            os.path.join(repo, "tools/collect.py"),
            "train",
            *TRAIN_FLAGS,
            "--run-dir",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    assert out.returncode == 2, out.stderr
    assert (
        out.stderr.startswith("error: ")
        and out.stderr.count("\n") == 1
        and "cannot read checkpoint" in out.stderr
    )


# ---------------------------------------------------------------- ship
def test_ship_picks_expert_and_medium_and_stores_references(shipped):
    with open(os.path.join(shipped, "hopper", "manifest.json")) as f:
        m = json.load(f)
    sel = m["selection"]
    best = max(sel["expert_candidates"], key=lambda c: c["return_mean"])
    assert m["expert"]["step"] == best["step"]
    assert [c["step"] for c in sel["expert_candidates"]] == [400, 600]  # the last two snapshots
    ref = m["reference"]
    assert (
        ref["random_episodes"] == ref["expert_episodes"] == 5
        and ref["expert_actions"] == "deterministic"
    )
    # the default 100 is the expert acting deterministically; the sampled return is kept beside it
    assert ref["expert_return_mean"] == ref["expert_deterministic_return_mean"]
    assert "expert_stochastic_return_mean" in ref
    target = ref["random_return_mean"] + (ref["expert_return_mean"] - ref["random_return_mean"]) / 3
    assert sel["medium_target_return"] == pytest.approx(target)
    # the scan stops at the first snapshot to reach the target (or at the expert itself);
    # medium is that one or the one before it, whichever is closer to the target
    scan = sel["medium_scan"]
    assert scan[-1]["step"] <= m["expert"]["step"]
    assert all(s["return_mean"] < target for s in scan[:-1])
    assert scan[-1]["return_mean"] >= target or scan[-1]["step"] == m["expert"]["step"]
    closest = min(scan[-2:], key=lambda s: abs(s["return_mean"] - target))
    assert m["medium"]["step"] == closest["step"]
    # replay: uniform actions for learning_starts steps, then snapshots in
    # training order up to medium
    sched = m["replay_schedule"]
    assert sched[0] == {"until_step": 200, "file": None, "step": 0}
    assert [e["until_step"] for e in sched] == sorted({e["until_step"] for e in sched})
    assert sched[-1]["until_step"] == m["medium"]["step"]
    for s in m["snapshots"]:
        path = os.path.join(shipped, "hopper", s["file"])
        assert datasets.file_sha256(path) == s["sha256"]
    shipped_files = sorted(
        f for f in os.listdir(os.path.join(shipped, "hopper")) if f.endswith(".pt")
    )
    needed = {m["expert"]["file"], m["medium"]["file"], *(e["file"] for e in sched if e["file"])}
    assert shipped_files == sorted(needed)
    assert common.shipped_reference_returns("hopper") == (
        ref["random_return_mean"],
        ref["expert_return_mean"],
    )
    assert common.reference_returns("hopper") == (
        ref["random_return_mean"],
        ref["expert_return_mean"],
    )


def test_ship_expert_step_pins_the_expert_and_reference_actions_choose_the_100(sac_run, tmp_path):
    rc, _, err = run_main(
        [
            "ship",
            "--env",
            "hopper",
            "--run-dir",
            sac_run["dir"],
            "--data-root",
            str(tmp_path),
            "--expert-step",
            "400",
            "--reference-actions",
            "stochastic",
            "--select-episodes",
            "1",
            "--reference-episodes",
            "2",
            "--no-progress",
        ]
    )
    assert rc == 0, err
    with open(tmp_path / "hopper" / "manifest.json") as f:
        m = json.load(f)
    assert m["expert"]["step"] == 400 and [
        c["step"] for c in m["selection"]["expert_candidates"]
    ] == [400]
    # --select-episodes by default
    assert [c["episodes"] for c in m["selection"]["expert_candidates"]] == [1]
    ref = m["reference"]
    assert (
        ref["expert_actions"] == "stochastic"
        and ref["expert_return_mean"] == ref["expert_stochastic_return_mean"]
    )
    assert "--expert-step 400" in m["command"]


def test_reshipped_snapshots_make_the_cached_dataset_stale(shipped, tmp_path, monkeypatch):
    import shutil

    monkeypatch.setattr(datasets, "DEFAULT_SIZE", 600)
    cache = str(tmp_path / "cache")
    common.load_dataset("hopper", "expert", data_dir=cache)
    path = common.builtin_path("hopper", "expert", cache)
    old_expert = read_meta(path, "policy_files")
    assert datasets.built_is_current("hopper", "expert", path)
    # re-ship: the expert is now another snapshot of the same run
    root = tmp_path / "root"
    shutil.copytree(shipped, root)
    with open(root / "hopper" / "manifest.json") as f:
        m = json.load(f)
    other = next(s for s in m["snapshots"] if s["file"] != old_expert)
    m["expert"] = {"file": other["file"], "step": other["step"]}
    with open(root / "hopper" / "manifest.json", "w") as f:
        json.dump(m, f)
    monkeypatch.setattr(common, "DATA_ROOT", str(root))
    assert not datasets.built_is_current("hopper", "expert", path)
    common.load_dataset("hopper", "expert", data_dir=cache)
    assert read_meta(path, "policy_files") == other["file"]
    assert datasets.built_is_current("hopper", "expert", path)
    # another seed under the cache name is that seed's dataset, not a stale one
    datasets.build_dataset("hopper", "expert", path, seed=5, progress=False)
    monkeypatch.setattr(
        datasets, "build_dataset", lambda *a, **kw: pytest.fail("rebuilt a current file")
    )
    common.load_dataset("hopper", "expert", data_dir=cache)
    assert read_meta(path, "seed") == 5


def test_a_cache_built_under_another_mujoco_is_rebuilt(shipped, tmp_path, monkeypatch, capsys):
    import mujoco

    monkeypatch.setattr(datasets, "DEFAULT_SIZE", 600)
    cache = str(tmp_path / "cache")
    common.load_dataset("hopper", "medium-expert", data_dir=cache)
    path = common.builtin_path("hopper", "medium-expert", cache)
    assert read_meta(path, "simulator") == f"mujoco {mujoco.__version__}"
    assert datasets.built_is_current("hopper", "medium-expert", path)
    monkeypatch.setattr(datasets, "simulator", lambda: "mujoco 0.0.1")
    assert not datasets.built_is_current("hopper", "medium-expert", path)
    common.load_dataset("hopper", "medium-expert", data_dir=cache)
    assert "another simulator than mujoco 0.0.1; rebuilding" in capsys.readouterr().err
    assert read_meta(path, "simulator") == "mujoco 0.0.1"
    assert datasets.built_is_current("hopper", "medium-expert", path)


def test_ship_replay_stride_keeps_at_most_the_requested_snapshots(sac_run, tmp_path):
    rc, _, err = run_main(
        [
            "ship",
            "--env",
            "hopper",
            "--run-dir",
            sac_run["dir"],
            "--data-root",
            str(tmp_path),
            "--expert-candidates",
            "1",
            "--select-episodes",
            "1",
            "--reference-episodes",
            "2",
            "--medium-fraction",
            "1",
            "--max-replay-snapshots",
            "1",
            "--no-progress",
        ]
    )
    assert rc == 0, err
    with open(tmp_path / "hopper" / "manifest.json") as f:
        m = json.load(f)
    medium_after_random_phase = [m["medium"]["file"]] if m["medium"]["step"] > 200 else []
    assert [e["file"] for e in m["replay_schedule"]] == [None, *medium_after_random_phase]


def test_update_every_makes_one_sac_update_per_n_env_steps(sac_run, tmp_path):
    """--update-every 2: the same 600 env steps with half the updates (the slower learner whose
    buffer becomes a D4RL-sized medium-replay), recorded for ship and refused on a resume with
    another N."""
    run_dir = str(tmp_path / "slow")
    rc, _, err = run_main(
        ["train", *TRAIN_FLAGS, "--total-steps", "600", "--run-dir", run_dir, "--update-every", "2"]
    )
    assert rc == 0, err
    slow = torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=False)
    fast = torch.load(os.path.join(sac_run["dir"], "checkpoint.pt"), weights_only=False)

    def updates(ckpt):
        return int(next(iter(ckpt["q_opt"]["state"].values()))["step"])

    assert (updates(fast), updates(slow)) == (400, 200)  # 600 steps after 200 random ones
    assert slow["size"] == fast["size"] == 600  # every env step still lands in the buffer
    with open(os.path.join(run_dir, "snapshots.json")) as f:
        assert json.load(f)["update_every"] == 2
    rc, _, err = run_main(["train", *TRAIN_FLAGS, "--total-steps", "800", "--run-dir", run_dir])
    assert rc == 2 and "was trained with --update-every 2, not 1" in err and err.count("\n") == 1


def test_ship_replay_run_dir_takes_medium_and_its_replay_from_that_run(
    sac_run, shipped_root, tmp_path
):
    """With --replay-run-dir the medium policy and the medium-replay schedule come from the
    other run, under `replay-` names; given the expert's own run it must choose exactly what a
    plain ship chose, so its medium-replay is bit-identical to the plain one."""
    ship_flags = [
        "--expert-candidates",
        "2",
        "--select-episodes",
        "2",
        "--reference-episodes",
        "5",
        "--no-progress",
    ]
    argv = [
        "ship",
        "--env",
        "hopper",
        "--run-dir",
        sac_run["dir"],
        "--data-root",
        str(tmp_path),
        *ship_flags,
    ]
    rc, _, err = run_main([*argv, "--replay-run-dir", sac_run["dir"]])
    assert rc == 0, err
    with open(tmp_path / "hopper" / "manifest.json") as f:
        with_replay = json.load(f)
    with open(os.path.join(shipped_root, "hopper", "manifest.json")) as f:
        plain = json.load(f)
    assert with_replay["medium"] == {**plain["medium"], "file": "replay-" + plain["medium"]["file"]}
    assert with_replay["expert"] == plain["expert"]  # the expert keeps its own run's name
    assert [
        (e["until_step"], e["file"] and "replay-" + e["file"]) for e in plain["replay_schedule"]
    ] == [(e["until_step"], e["file"]) for e in with_replay["replay_schedule"]]
    assert with_replay["source"]["replay_update_every"] == 1
    for entry in with_replay["snapshots"]:  # every named file shipped, with its hash
        assert datasets.file_sha256(str(tmp_path / "hopper" / entry["file"])) == entry["sha256"]
    built = {}
    for root in (shipped_root, str(tmp_path)):
        old = common.DATA_ROOT
        common.DATA_ROOT = root
        try:
            built[root] = read_all(
                build(tmp_path, "medium-replay", name=f"mr-{len(built)}.hdf5", size=600)
            )
        finally:
            common.DATA_ROOT = old
    a, b = built.values()
    assert all(np.array_equal(a[k], b[k]) for k in a)


# ---------------------------------------------------------------- builder
def episode_bounds(data):
    return [(s, e) for s, e, _ in common.split_trajectories(data)]


def test_built_dataset_has_d4rl_layout_and_episode_boundaries(shipped, tmp_path):
    path = build(tmp_path, "medium")
    data = common.read_d4rl_hdf5(path)
    raw = read_all(path)
    assert len(raw["observations"]) == 2000
    assert raw["observations"].dtype == np.float32 and raw["terminals"].dtype == bool
    assert raw["infos/qpos"].shape == (2000, 6) and raw["infos/qvel"].shape == (2000, 6)
    assert not (raw["terminals"] & raw["timeouts"]).any()
    episodes = common.split_trajectories(data)
    assert len(episodes) > 3 and all(ok for _, _, ok in episodes[:-1])
    # the budget-cut last episode carries no flag: it does not count as complete
    assert not episodes[-1][2] and not (data["terminals"][-1] or data["timeouts"][-1])
    obs, nxt = data["observations"], data["next_observations"]
    for s, e in episode_bounds(data):
        # inside an episode: the successor is the next row
        assert np.array_equal(nxt[s : e - 1], obs[s + 1 : e])
        if e < len(obs):
            # across an episode end: a fresh reset state
            assert not np.array_equal(nxt[e - 1], obs[e])
    assert read_meta(path, "env_id") == "Hopper-v5" and read_meta(path, "seed") == 0
    assert read_meta(path, "dataset") == "medium" and read_meta(path, "size") == 2000


def test_built_transitions_replay_in_the_real_env(shipped, tmp_path):
    """Restoring infos/qpos, infos/qvel and stepping the recorded action reproduces
    next_observations, the reward and the terminal flag: the flags are the env's."""
    data = read_all(build(tmp_path, "expert", size=1500))
    env = common.make_env("hopper")
    env.reset(seed=0)
    sim = env.unwrapped
    rows = np.concatenate([np.flatnonzero(data["terminals"]), np.arange(0, 1500, 97)])
    assert data["terminals"].any()
    for i in rows:
        sim.set_state(
            data["infos/qpos"][i].astype(np.float64), data["infos/qvel"][i].astype(np.float64)
        )
        assert np.allclose(sim._get_obs(), data["observations"][i], atol=1e-5)
        nxt, reward, term, _, _ = sim.step(data["actions"][i])
        assert np.allclose(nxt, data["next_observations"][i], atol=1e-3)
        assert reward == pytest.approx(data["rewards"][i], abs=1e-3)
        assert term == data["terminals"][i]
    env.close()


def test_time_limit_becomes_timeouts_not_terminals(shipped, tmp_path, monkeypatch):
    import gymnasium as gym

    monkeypatch.setattr(
        datasets,
        "make_env",
        lambda env: gym.make(common.ENV_IDS[env], max_episode_steps=40),
    )
    path = build(tmp_path, "expert", size=1000)
    data = common.read_d4rl_hdf5(path)
    assert data["timeouts"].any()
    lengths = []
    for s, e, ok in common.split_trajectories(data):
        if ok:
            assert data["timeouts"][e - 1] == (e - s == 40 and not data["terminals"][e - 1])
            lengths.append((e - s, bool(data["terminals"][e - 1])))
        assert not (data["terminals"][s : e - 1] | data["timeouts"][s : e - 1]).any()
    # the table's "full length" share: complete episodes that reached the time limit
    full = sum(n == 40 and not fell for n, fell in lengths)
    assert full > 0
    assert datasets.dataset_summary("hopper", path)["full_length_share"] == pytest.approx(
        full / len(lengths)
    )


def test_builder_is_deterministic_in_the_seed(shipped, tmp_path):
    a = read_all(build(tmp_path, "medium-replay", seed=3, size=1500, name="a.hdf5"))
    b = read_all(build(tmp_path, "medium-replay", seed=3, size=1500, name="b.hdf5"))
    c = read_all(build(tmp_path, "medium-replay", seed=4, size=1500, name="c.hdf5"))
    for k in a:
        assert np.array_equal(a[k], b[k]), k
    assert not np.array_equal(a["observations"], c["observations"])
    assert not np.array_equal(a["actions"], c["actions"])


class ConstantPolicy:
    """Stands in for an Actor: always the same action, to see which policy acted where."""

    def __init__(self, value):
        self.value = value

    def _actions(self, obs):
        return torch.full((obs.shape[0], 3), self.value)

    def sample(self, obs, generator=None):
        return self._actions(obs), None

    def act(self, obs, deterministic):
        return self._actions(obs)


def test_rollout_switches_policy_at_the_schedules_env_step():
    # one env: rows are in step order, so the switch must land exactly at step 150
    eps = datasets.rollout(
        "hopper",
        [(150, ConstantPolicy(0.5)), (10**9, ConstantPolicy(-0.5))],
        seed=np.random.SeedSequence(0),
        rows=400,
        num_envs=1,
    )
    actions = datasets._concat(eps, 400)["actions"]
    assert (actions[:150] == 0.5).all() and (actions[150:] == -0.5).all()


def test_a_snapshots_returns_are_common_evaluates_episodes_the_same_twice(monkeypatch):
    """The builder measures a snapshot's returns with the scripts' evaluation engine
    (common.evaluate, on raw observations): exactly `episodes` of them, the same for the same
    seed, other ones for another."""
    calls = []
    real = common.evaluate
    monkeypatch.setattr(common, "evaluate", lambda *a: calls.append(a) or real(*a))
    returns = datasets.evaluate_returns("hopper", None, episodes=5, seed=np.random.SeedSequence(1))
    again = datasets.evaluate_returns("hopper", None, episodes=5, seed=np.random.SeedSequence(1))
    other = datasets.evaluate_returns("hopper", None, episodes=5, seed=np.random.SeedSequence(2))
    assert returns.shape == (5,) and np.array_equal(returns, again)
    assert not np.array_equal(returns, other)
    assert len(calls) == 3 and calls[0][4] is None and calls[0][5] is None


def test_medium_replay_follows_the_shipped_schedule(shipped, tmp_path):
    with open(os.path.join(shipped, "hopper", "manifest.json")) as f:
        m = json.load(f)
    path = build(tmp_path, "medium-replay", size=None)
    data = common.read_d4rl_hdf5(path)
    # without --size it is as long as the training run up to the medium snapshot
    assert len(data["observations"]) == m["medium"]["step"]
    assert list(read_meta(path, "policy_steps")) == [
        e["step"] for e in m["replay_schedule"] if e["file"]
    ]


def test_medium_expert_is_medium_then_expert(shipped, tmp_path, monkeypatch):
    (tmp_path / "alone").mkdir()
    # nothing cached: rolls out both halves
    both = read_all(build(tmp_path / "alone", "medium-expert", size=800))
    medium = read_all(build(tmp_path, "medium", name="hopper-medium-v1.hdf5", size=800))
    expert = read_all(build(tmp_path, "expert", name="hopper-expert-v1.hdf5", size=800))
    # the medium half's cut last episode is closed by a timeout so it cannot merge
    # with the first expert one
    medium["timeouts"][-1] |= not medium["terminals"][-1]
    for k in both:
        assert np.array_equal(both[k], np.concatenate([medium[k], expert[k]])), k
    # with the two halves cached next to it, medium-expert reads them instead of rolling out
    monkeypatch.setattr(
        datasets, "rollout", lambda *a, **kw: pytest.fail("rolled out although cached")
    )
    again = read_all(
        build(tmp_path, "medium-expert", name="hopper-medium-expert-v1.hdf5", size=800)
    )
    for k in both:
        assert np.array_equal(both[k], again[k]), k


def test_medium_expert_at_the_default_size_caches_its_two_halves_first(
    shipped, tmp_path, monkeypatch
):
    """A fresh cache asked for medium-expert builds medium and expert into it first (they are
    the same arrays) so a later medium or expert run costs nothing; a test-sized build, as
    above, never writes under their default names."""
    monkeypatch.setattr(datasets, "DEFAULT_SIZE", 600)  # "the default size", at test scale
    both = read_all(
        build(tmp_path, "medium-expert", size=None, name="hopper-medium-expert-v1.hdf5")
    )
    # (and the locks two runs building them at once would take turns on)
    assert sorted(p.name for p in tmp_path.iterdir() if p.suffix != ".lock") == [
        "hopper-expert-v1.hdf5",
        "hopper-medium-expert-v1.hdf5",
        "hopper-medium-v1.hdf5",
    ]
    medium, expert = (read_all(str(tmp_path / f"hopper-{d}-v1.hdf5")) for d in ("medium", "expert"))
    medium["timeouts"][-1] |= not medium["terminals"][-1]
    for k in both:
        assert np.array_equal(both[k], np.concatenate([medium[k], expert[k]])), k
    assert datasets.built_is_current("hopper", "medium", str(tmp_path / "hopper-medium-v1.hdf5"))


def test_random_dataset_needs_no_snapshots(tmp_path, monkeypatch):
    monkeypatch.setattr(common, "DATA_ROOT", str(tmp_path / "empty"))
    monkeypatch.setattr(datasets, "DEFAULT_SIZE", 500)
    data = common.load_dataset("walker2d", "random", data_dir=str(tmp_path))
    assert np.abs(data["actions"]).max() <= 1 and len(data["actions"]) == 500


def test_interrupted_write_leaves_no_file(shipped, tmp_path, monkeypatch):
    path = tmp_path / "hopper-expert-v1.hdf5"
    real = h5py.Group.create_dataset
    calls = []

    def dies_on_the_third_array(self, *a, **kw):
        calls.append(a[0])
        if len(calls) == 3:
            raise KeyboardInterrupt  # as if the user hit Ctrl-C mid-write
        return real(self, *a, **kw)

    monkeypatch.setattr(h5py.Group, "create_dataset", dies_on_the_third_array)
    with pytest.raises(KeyboardInterrupt):
        datasets.build_dataset("hopper", "expert", str(path), size=300, progress=False)
    assert len(calls) == 3
    assert os.listdir(tmp_path) == []  # neither the target nor a temp file


def test_interrupted_rollout_leaves_no_file_and_exits_130(shipped, tmp_path, monkeypatch):
    def interrupt(*a, **kw):
        raise KeyboardInterrupt

    monkeypatch.setattr(datasets, "_concat", interrupt)
    rc, _, err = run_main(
        [
            "build",
            "--env",
            "hopper",
            "--dataset",
            "expert",
            "--size",
            "300",
            "--data-dir",
            str(tmp_path),
            "--no-progress",
        ]
    )
    assert rc == 130 and "interrupted" in err
    assert os.listdir(tmp_path) == []


def test_load_dataset_builds_on_first_use_then_reads_the_cache(shipped, tmp_path, monkeypatch):
    monkeypatch.setattr(datasets, "DEFAULT_SIZE", 1200)
    first = common.load_dataset("hopper", "expert", data_dir=str(tmp_path))
    path = common.builtin_path("hopper", "expert", str(tmp_path))
    assert os.path.isfile(path)
    # the file carries its normalisation (Minari's key names)
    assert (
        read_meta(path, "ref_min_score"),
        read_meta(path, "ref_max_score"),
    ) == common.shipped_reference_returns("hopper")
    assert len(first["observations"]) == 1200
    monkeypatch.setattr(
        datasets, "build_dataset", lambda *a, **kw: pytest.fail("rebuilt although cached")
    )
    second = common.load_dataset("hopper", "expert", data_dir=str(tmp_path))
    for k in first:
        assert np.array_equal(first[k], second[k])


def test_build_command_prints_a_summary_and_reuses_the_cache(shipped, tmp_path):
    argv = [
        "build",
        "--env",
        "hopper",
        "--dataset",
        "random",
        "--size",
        "600",
        "--data-dir",
        str(tmp_path),
        "--no-progress",
    ]
    rc, out, err = run_main(argv)
    assert rc == 0, err
    path = common.builtin_path("hopper", "random", str(tmp_path))
    s = datasets.dataset_summary("hopper", path)
    data = common.read_d4rl_hdf5(path)
    complete = int((data["terminals"] | data["timeouts"]).sum())
    assert s["episodes"] == complete and 0 < complete
    # random actions make hopper fall long before the 1000-step limit: no full-length episode
    assert s["full_length_share"] == data["timeouts"].sum() / complete == 0.0
    assert f"hopper-random: 600 transitions, {s['episodes']} episodes (0% full length)" in out
    assert path in out and "built in" in out
    assert f"normalized {s['normalized']:.1f}" in out
    rc, out, _ = run_main(argv + ["--table"])
    assert rc == 0 and "[cached]" in out
    low, high = common.shipped_reference_returns("hopper")
    assert (
        f"| hopper | random | 600 | {s['episodes']} | 0% | {s['return_mean']:.1f} | "
        f"{s['normalized']:.1f} " in out
    )
    assert out.rstrip().endswith(f"| {low:.1f} / {high:.1f} |")
    # another seed is another dataset: rebuilt, not read from the cache
    rc, out, _ = run_main(argv + ["--seed", "5"])
    assert rc == 0 and "built in" in out and read_meta(path, "seed") == 5


@pytest.mark.parametrize(
    "argv, message",
    [
        (
            ["build", "--env", "nope"],
            "unknown env 'nope'; choose one of: hopper, halfcheetah, walker2d",
        ),
        (["build", "--env", "hopper", "--dataset", "huge"], "unknown dataset 'huge'"),
        (["build", "--env", "walker2d", "--dataset", "medium"], "no policy snapshots for walker2d"),
        (["build", "--env", "hopper", "--size", "10"], "need an explicit --data-dir"),
        (["build"], "give either --env NAME"),
        (
            ["ship", "--env", "hopper", "--run-dir", "/no/such/run"],
            "does not exist; --run-dir must be",
        ),
        (
            ["ship", "--env", "hopper", "--run-dir", ".", "--medium-fraction", "0"],
            "--medium-fraction must be in (0, 1]",
        ),
        (
            ["ship", "--env", "hopper", "--run-dir", "SAC_RUN", "--expert-step", "450"],
            "--expert-step 450: ",
        ),
        (
            ["ship", "--env", "hopper", "--run-dir", "SAC_RUN", "--expert-select-episodes", "0"],
            "--expert-select-episodes must be > 0, got 0",
        ),
        (["train", "--env", "cartpole"], "invalid choice: 'cartpole'"),
        (["train", "--env", "hopper", "--update-every", "0"], "--update-every must be > 0"),
        (
            ["ship", "--env", "hopper", "--run-dir", "SAC_RUN", "--replay-run-dir", "/no/run"],
            "--replay-run-dir must be a `tools/collect.py train` run folder",
        ),
    ],
)
def test_bad_input_is_one_line_error(argv, message, shipped, sac_run, capsys):
    argv = [sac_run["dir"] if a == "SAC_RUN" else a for a in argv]
    try:
        rc = collect.main(argv)
    except SystemExit as e:  # argparse's own errors exit directly
        rc = e.code
    err = capsys.readouterr().err
    assert rc == 2 and message in err and err.count("\n") == 1, err


def test_load_dataset_without_snapshots_says_what_to_do(tmp_path, monkeypatch):
    monkeypatch.setattr(common, "DATA_ROOT", str(tmp_path / "empty"))
    with pytest.raises(common.UserError, match="no policy snapshots for walker2d ship"):
        common.load_dataset("walker2d", "expert", data_dir=str(tmp_path))
    assert not os.listdir(tmp_path)


def test_missing_shipped_snapshot_is_a_clear_error(shipped, tmp_path, monkeypatch):
    import shutil

    root = tmp_path / "root"
    shutil.copytree(shipped, root)
    manifest = common.read_manifest("hopper")
    os.remove(root / "hopper" / manifest["expert"]["file"])
    monkeypatch.setattr(common, "DATA_ROOT", str(root))
    with pytest.raises(
        common.UserError,
        match="does not exist; re-run `tools/collect.py ship` or restore data/ from git",
    ):
        build(tmp_path, "expert", size=100)
    assert not (tmp_path / "hopper-expert-s0.hdf5").exists()


# ---------------------------------------------------------------- the repository's own snapshots
@pytest.mark.slow
@pytest.mark.parametrize("env", list(common.ENV_IDS))
def test_shipped_expert_still_reaches_its_recorded_return(env):
    manifest = common.read_manifest(env)
    if manifest is None:
        pytest.skip(f"no snapshots ship for {env} yet")
    ref = manifest["reference"]
    actor = datasets._shipped_snapshot(env, manifest["expert"]["file"])
    returns = datasets.evaluate_returns(
        env,
        actor,
        episodes=5,
        seed=np.random.SeedSequence([12345]),
        deterministic=ref["expert_actions"] == "deterministic",
    )
    # 5 episodes: allow 4 standard errors of the recorded spread, plus 5% for env/library drift.
    # The median, because a rare fall is not a regression: the halfcheetah expert flipped
    # in 1 of 32 deterministic episodes (4115 against ~9300-10200), which moves a 5-episode
    # mean by ~1100 while the 100-episode reference is 9681.7 +- 173.7.
    tolerance = 4 * ref["expert_return_std"] / np.sqrt(5) + 0.05 * abs(ref["expert_return_mean"])
    assert abs(np.median(returns) - ref["expert_return_mean"]) <= tolerance, returns


def test_ship_expert_select_episodes_measures_only_the_candidates_longer(sac_run, tmp_path):
    flags = [
        "--expert-candidates",
        "2",
        "--select-episodes",
        "2",
        "--reference-episodes",
        "2",
        "--no-progress",
    ]
    rc, _, err = run_main(
        [
            "ship",
            "--env",
            "hopper",
            "--run-dir",
            sac_run["dir"],
            "--data-root",
            str(tmp_path),
            *flags,
        ]
        + ["--expert-select-episodes", "3"]
    )
    assert rc == 0, err
    with open(tmp_path / "hopper" / "manifest.json") as f:
        sel = json.load(f)["selection"]
    assert sel["expert_select_episodes"] == 3 and sel["select_episodes"] == 2
    assert [c["episodes"] for c in sel["expert_candidates"]] == [3, 3]
    # the medium scan keeps --select-episodes, also where it re-visits an expert candidate
    assert {s["episodes"] for s in sel["medium_scan"]} == {2}


def test_a_built_file_records_its_arrays_sha256_and_the_machine_that_built_it(tmp_path):
    rc, out, _ = run_main(["build", "--env", "hopper", "--dataset", "random", "--size", "400",
                           "--data-dir", str(tmp_path), "--no-progress"])  # fmt: skip
    assert rc == 0
    path = common.builtin_path("hopper", "random", str(tmp_path))
    data = common.read_d4rl_hdf5(path)
    assert read_meta(path, "array_sha256") == common.array_fingerprint(data)
    built_with = json.loads(read_meta(path, "built_with"))
    assert built_with["versions"]["torch"] == torch.__version__
    assert built_with["versions"]["mujoco"] and built_with["cpu"]["machine"]
    # the record is not the file's identity: the cache still matches its recipe
    assert datasets.built_is_current("hopper", "random", path)


def test_verify_rebuilds_here_and_names_the_arrays_that_came_out_other_bytes(tmp_path):
    """tools/collect.py verify: 0 when this machine rebuilds the cached file's recipe to the same
    bytes; 1, naming the array, its first differing row and both machines, when not."""
    build = ["--env", "hopper", "--dataset", "random", "--data-dir", str(tmp_path),
             "--no-progress"]  # fmt: skip
    assert run_main(["build", "--size", "400", *build])[0] == 0
    rc, out, _ = run_main(["verify", *build])
    assert rc == 0 and "same bytes" in out
    path = common.builtin_path("hopper", "random", str(tmp_path))
    with h5py.File(path, "r+") as f:  # one float off by one ulp-ish, as another CPU could give
        a = f["actions"][()]
        a[7, 1] = np.nextafter(a[7, 1], np.float32(2))
        f["actions"][...] = a
    rc, out, _ = run_main(["verify", *build])
    assert rc == 1 and "different bytes" in out
    assert "actions: 1 rows differ from row 7" in out and "built with" in out
    assert "observations" not in out.split("different bytes")[1].split("the cached")[0]
    rc, _, err = run_main(["verify", "--env", "hopper", "--dataset", "random", "--data-dir",
                           str(tmp_path / "none")])  # fmt: skip
    assert rc == 2 and "no cached" in err and len(err.strip().splitlines()) == 1
