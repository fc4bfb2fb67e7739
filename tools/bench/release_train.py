"""The authors' release (ran-weii/cleanil) trained end to end on this project's data: arm R.

Issue 46 asks whether i-RMIRL's failure on walker2d and halfcheetah medium-replay is ours. This
tool answers the release's half: it runs the release's own scripts, imported unchanged from its
checkout, never copied: `scripts/dynamics/train_ensemble.py` (dynamics pretraining, its ensemble
trainer with the env's released YAML) and `scripts/il/train_rmirl_implicit.py` (its i-RMIRL
`Trainer` with the env's released YAML), or with `--algo rmirl` `scripts/il/train_rmirl.py` (its
RMIRL `Trainer`; the release ships that YAML for medium-replay only, so other datasets name one
with `--config-dataset`). What it changes is only what a run on another machine
must: where the data come from (the D4RL-layout files our builder writes, read by the release's
own torchrl loader, which believes it downloaded them), where files go (the run folder), the
logger (ours, under our metric names), the run length (`--total-steps`), and the evaluation (every
`--eval-every` steps, `--eval-episodes` deterministic episodes of our env with our normaliser;
the release's own one-episode evaluation is turned off).

The release is never a dependency of this project. Install it in a virtual environment of its own
(it pins torch 2.6 and torchrl 0.7.1; checked here on torch 2.13 with torchrl 0.15, tensordict
0.15), with this project's runtime needs beside it:

    python -m venv /tmp/release-venv
    /tmp/release-venv/bin/pip install torch tensordict torchrl optree tqdm h5py pyyaml \
        "gymnasium[mujoco]"
    git clone https://github.com/ran-weii/cleanil /tmp/cleanil
    /tmp/release-venv/bin/pip install --no-deps -e /tmp/cleanil

then, from this checkout (the datasets are built into --data-dir first, as irmirl.py would):

    /tmp/release-venv/bin/python tools/bench/release_train.py --env walker2d --seed 1 \\
        --total-steps 50000 --out results/release-ab/release-irmirl-walker2d-medium-replay-s1

The run folder `<out>/release-<algo>-<env>-<dataset>-s<seed>-<time>/` holds args.json (with the
release's commit), metrics.jsonl (our names: eval/*, losses/td, values/q_expert, values/q_rollout,
dynamics/holdout_mse_elites, ...; for RMIRL also Q and the learned reward of its batches, as
rmirl.py logs them; every release scalar also as release/<its name>), the release's
pretrained dynamics model `dynamics/model.p` (tools/bench/release_model.py converts it for arm
B's --dynamics-path) and, for irmirl.py's arm B, `expert_episodes.hdf5`:
the 10 expert trajectories the release chose, in D4RL layout. `--dynamics-from` reuses a
pretrained model.p instead of pretraining; `--pretrain-only` stops after pretraining. status.json
sits beside the run folder in <out>, as tools/sweep.py writes it.
"""

import argparse
import contextlib
import importlib.util
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))  # the repository
INSTALL = (
    "the release is not importable: install it in its own venv (pip install torch tensordict "
    "torchrl optree tqdm h5py pyyaml 'gymnasium[mujoco]'; git clone "
    "https://github.com/ran-weii/cleanil; pip install --no-deps -e cleanil) and run this file "
    "with that venv's python (tools/bench/release_train.py's docstring)"
)
D4RL_NAMES = {"hopper": "hopper", "halfcheetah": "halfcheetah", "walker2d": "walker2d"}
# our script -> the release's trainer module and training script
ALGOS = {
    "irmirl": ("rmirl_implicit", "train_rmirl_implicit.py"),
    "rmirl": ("rmirl", "train_rmirl.py"),
}


def fail(message):
    print(f"error: {message}", file=sys.stderr)
    sys.exit(2)


class OneLineErrors(argparse.ArgumentParser):
    def error(self, message):
        fail(f"{message} (see --help)")


def parse_args(argv=None):
    p = OneLineErrors(description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="walker2d", choices=sorted(D4RL_NAMES))
    p.add_argument("--dataset", default="medium-replay", help="the suboptimal dataset")
    p.add_argument("--algo", default="irmirl", choices=sorted(ALGOS))
    p.add_argument(
        "--config-dataset",
        default=None,
        help="take the trainer's YAML released for this dataset (default: --dataset); the data "
        "are still --dataset's. The release ships RMIRL's only for medium-replay",
    )
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--total-steps", type=int, default=50_000, help="a multiple of 1000")
    p.add_argument("--eval-every", type=int, default=2000, help="a multiple of 1000")
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--final-eval-episodes", type=int, default=30)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--data-dir", default=None, help="cache of built-in datasets")
    p.add_argument("--out", default="runs", help="the run folder goes in here")
    p.add_argument(
        "--release-root",
        default=None,
        help="the release's checkout (default: where its installed `cleanil` package lives)",
    )
    p.add_argument("--dynamics-from", default=None, help="a release model.p to reuse")
    p.add_argument("--pretrain-only", action="store_true", help="stop after pretraining")
    p.add_argument(
        "--pretrain-epochs",
        type=int,
        default=None,
        help="cap on pretraining passes in place of the YAML's 500 (a session cannot hold 500)",
    )
    p.add_argument(
        "--write-dynamics-fixture",
        metavar="PATH",
        default=None,
        help="write tests/golden/release_dynamics.pt (the release's ensemble and its "
        "predictions, for tests/test_release_train.py) and exit",
    )
    args = p.parse_args(argv)
    for flag in ("total_steps", "eval_every"):
        if getattr(args, flag) <= 0 or getattr(args, flag) % 1000:
            p.error(
                f"--{flag.replace('_', '-')} must be a positive multiple of 1000 (the "
                "release's epoch)"
            )
    if args.dynamics_from and not os.path.isfile(args.dynamics_from):
        p.error(f"--dynamics-from {args.dynamics_from}: no such file")
    return args


def release_checkout(args):
    try:
        import cleanil
    except ImportError:
        fail(INSTALL)
    root = args.release_root or os.path.dirname(os.path.dirname(os.path.abspath(cleanil.__file__)))
    if not os.path.isdir(os.path.join(root, "scripts")) or not os.path.isdir(
        os.path.join(root, "configs")
    ):
        fail(
            f"{root} is not a checkout of the release (no scripts/ and configs/); give "
            "--release-root"
        )
    try:
        commit = subprocess.run(
            ["git", "-C", root, "rev-parse", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        commit = "unknown"
    return root, commit


def load_script(root, *parts):
    """Import one of the release's training scripts as a module (its imports run, main not)."""
    path = os.path.join(root, "scripts", *parts)
    spec = importlib.util.spec_from_file_location("release_" + parts[-1][:-3], path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def read_yaml(path):
    import yaml

    if not os.path.isfile(path):
        fail(f"the release has no config {path}: it was released for other datasets")
    with open(path) as f:
        return yaml.safe_load(f)


@contextlib.contextmanager
def our_files_behind_its_loader(env, dataset, data_dir, scratch):
    """The release reads D4RL through torchrl's D4RLExperienceReplay, which downloads the hdf5
    file and then processes it (its artefacts included: BASELINES.md section 4, item 3). Here the
    download returns our built file instead, and the loader's cache root is a scratch folder, so
    nothing of an earlier run (or of real D4RL) is read back."""
    import torchrl.data.datasets.d4rl as d4rl

    import common

    name = D4RL_NAMES[env]
    urls = {
        d4rl.D4RL_DATASETS[f"{name}-{d}-v2"]: common.builtin_path(env, d, data_dir)
        for d in ("expert", dataset)
    }
    original = d4rl._download_dataset_from_url, d4rl._get_root_dir

    def from_disk(url, _tmpdir):
        if url not in urls:
            raise RuntimeError(f"the release asked for {url}, which this run does not provide")
        return urls[url]

    d4rl._download_dataset_from_url = from_disk
    d4rl._get_root_dir = lambda _name: os.path.join(scratch, "torchrl-d4rl")
    try:
        yield
    finally:
        d4rl._download_dataset_from_url, d4rl._get_root_dir = original


MEASURED = "values/"  # the prefix of what watch_rmirl logs under our own names


class MetricsLog:
    """The release's `logger.log_scalar(name, value, step)` calls, averaged per row and written as
    our metrics.jsonl rows (our names where both sides log the same quantity)."""

    # release name -> (our name, scale): ours log the TD term with its weight (td_regulariser)
    OURS = {
        "critic/critic_td_loss": ("losses/td", "td_penalty"),
        "critic/critic_cd_loss": ("losses/contrastive", None),
        "critic/critic_ibc_loss": ("losses/implicit_bc", None),
        "critic/critic_loss": ("losses/critic_total", None),
        "critic/critic_expert_value": ("values/q_expert", None),
        "critic/critic_transition_value": ("values/q_rollout", None),
        "critic/critic_grad_norm": ("values/grad_inf_norm", None),
        "actor/actor_loss": ("losses/actor", None),
        "policy/actor_loss": ("losses/actor", None),  # RMIRL's trainer
        "policy/alpha": ("charts/alpha", None),
        "dynamics/model_buffer_size": ("rollout/buffer_size", None),
    }

    def __init__(self, path, scales):
        self.file = open(path, "a")
        self.scales = scales
        self.sums, self.counts = {}, {}

    def log_scalar(self, name, value, step=None):
        value = float(value)
        self.sums[name] = self.sums.get(name, 0.0) + value
        self.counts[name] = self.counts.get(name, 0) + 1

    def flush(self, step, extra=None):
        row = {}
        for name, total in self.sums.items():
            mean = total / self.counts[name]
            if name.startswith(MEASURED):  # ours, measured on the release's batches
                row[name] = mean
                continue
            row[f"release/{name}"] = mean
            if name in self.OURS:
                ours, scale = self.OURS[name]
                row[ours] = mean * (self.scales[scale] if scale else 1.0)
        row |= extra or {}
        self.write(step, row)
        self.sums, self.counts = {}, {}

    def write(self, step, row):
        self.file.write(json.dumps({"step": step, **row}) + "\n")
        self.file.flush()


def elites_heldout_mse(dynamics, captured, obs_dim):
    """Mean over the elites of the mean squared error of each member's mean prediction of the
    normalised-observation change, on the held-out rows the release's pretraining set aside
    (its reward head excluded: i-RMIRL drops it)."""
    import torch

    inputs, targets = captured["eval_inputs"], captured["eval_targets"][..., :obs_dim]
    with torch.no_grad():
        mu, _ = dynamics.compute_stats_separate(
            inputs.unsqueeze(-2).expand(-1, dynamics.ensemble_dim, -1)
        )
    mse = (mu[..., :obs_dim] - targets.unsqueeze(-2)).pow(2).mean((0, 2))
    elites = torch.where(dynamics.topk_dist > 0)[0]
    return float(mse[elites].mean()), [int(i) for i in elites], [float(m) for m in mse]


def pretrain(root, args, run_dir, scratch, logger):
    """The release's scripts/dynamics/train_ensemble.py main(), its config the env's YAML."""
    import cleanil.dynamics.ensemble_dynamics as ed

    script = load_script(root, "dynamics", "train_ensemble.py")
    config = read_yaml(
        os.path.join(
            root,
            "configs",
            "dynamics",
            "ensemble",
            f"{D4RL_NAMES[args.env]}-{args.dataset}-v2.yaml",
        )
    )
    config["seed"], config["device"] = args.seed, "cpu"
    config["algo"]["save_path"] = os.path.join(run_dir, "dynamics")
    if args.pretrain_epochs:
        config["algo"]["model_train_steps"] = args.pretrain_epochs
    captured = {}
    format_samples = ed.format_samples_for_training

    def capture(*a, **k):  # train_ensemble's split, kept to measure the held-out error after
        out = format_samples(*a, **k)
        captured.update(zip(("train_inputs", "train_targets", "eval_inputs", "eval_targets"), out))
        return out

    made = {}

    def make_dynamics(*a, **k):
        made["model"] = ed.EnsembleDynamics(*a, **k)
        return made["model"]

    script.load_yaml = lambda: config
    script.get_logger = lambda *_: logger
    script.EnsembleDynamics = make_dynamics
    ed.format_samples_for_training = capture
    start = time.time()
    try:
        script.main()
    finally:
        ed.format_samples_for_training = format_samples
    seconds = time.time() - start
    epochs = logger.counts.get("dynamics/mae", 0)
    logger.sums, logger.counts = {}, {}
    obs_dim = made["model"].obs_dim
    mse, elites, per_member = elites_heldout_mse(made["model"], captured, obs_dim)
    info = {
        "epochs": epochs,
        "seconds": round(seconds, 1),
        "holdout_mse": per_member,
        "elites": elites,
        "holdout_mse_elites": mse,
        "heldout_rows": len(captured["eval_inputs"]),
    }
    with open(os.path.join(run_dir, "dynamics", "pretraining.json"), "w") as f:
        json.dump(info, f, indent=1)
    print(
        f"release pretraining: {epochs} epochs in {seconds:.0f} s, elites {elites}, "
        f"held-out MSE of the elites {mse:.4f}",
        flush=True,
    )
    return info


def main(args):
    root, commit = release_checkout(args)
    sys.path.insert(0, ROOT)
    import torch

    import common

    torch.set_num_threads(args.threads)
    for d in ("expert", args.dataset):  # built here on first use, as irmirl.py would
        common.load_dataset(args.env, d, args.data_dir, progress=False)
    algo_name, script_name = ALGOS[args.algo]
    tag = f"release-{args.algo}-{args.env}-{args.dataset}-s{args.seed}"
    os.makedirs(args.out, exist_ok=True)
    run_dir = os.path.join(args.out, f"{tag}-{time.strftime('%Y%m%d-%H%M%S')}")
    os.mkdir(run_dir)
    os.makedirs(os.path.join(run_dir, "dynamics"))
    status_path = os.path.join(args.out, "status.json")
    started = time.time()

    def status(state, **extra):
        with open(status_path + ".tmp", "w") as f:
            json.dump(
                {
                    "key": tag,
                    "status": state,
                    "started": started,
                    "seconds": round(time.time() - started, 1),
                    "seconds_total": round(time.time() - started, 1),
                    "time": time.strftime("%Y-%m-%d %H:%M:%S"),
                    **extra,
                },
                f,
                indent=1,
            )
        os.replace(status_path + ".tmp", status_path)

    config = read_yaml(
        os.path.join(
            root,
            "configs",
            "il",
            algo_name,
            f"{D4RL_NAMES[args.env]}-{args.config_dataset or args.dataset}-v2.yaml",
        )
    )
    # the data are ours whichever YAML configures the trainer
    config["algo"]["expert_dataset"] = f"{D4RL_NAMES[args.env]}-expert-v2"
    config["algo"]["transition_dataset"] = f"{D4RL_NAMES[args.env]}-{args.dataset}-v2"
    import tensordict
    import torchrl

    with open(os.path.join(run_dir, "args.json"), "w") as f:
        json.dump(
            vars(args)
            | {
                "script": "release",
                "release_commit": commit,
                "release_root": root,
                "release_config": config,
                "torch": torch.__version__,
                "torchrl": torchrl.__version__,
                "tensordict": tensordict.__version__,
                "data": {
                    d: common.builtin_path(args.env, d, args.data_dir)
                    for d in ("expert", args.dataset)
                },
            },
            f,
            indent=1,
            default=str,
        )
    status("running")
    scratch = tempfile.mkdtemp(prefix="release-train-")
    log = MetricsLog(os.path.join(run_dir, "metrics.jsonl"), config["algo"])
    try:
        with our_files_behind_its_loader(args.env, args.dataset, args.data_dir, scratch):
            # the release's choice of expert trajectories (its first N full-length ones: the
            # loader's order, no randomness), written before anything trains, for arm B; the
            # script's own call below reads the same rows back from the loader's cache
            from cleanil.data import load_d4rl_expert_trajs

            trajs = load_d4rl_expert_trajs(
                f"{D4RL_NAMES[args.env]}-expert-v2", config["algo"]["num_expert_trajs"]
            )
            write_expert_episodes(trajs, os.path.join(run_dir, "expert_episodes.hdf5"), args)
            model_path = os.path.join(run_dir, "dynamics", "model.p")
            if args.dynamics_from:
                shutil.copyfile(args.dynamics_from, model_path)
                src = os.path.join(os.path.dirname(args.dynamics_from), "pretraining.json")
                info = json.load(open(src)) if os.path.isfile(src) else {}
                if info:
                    shutil.copyfile(src, os.path.join(run_dir, "dynamics", "pretraining.json"))
            else:
                info = pretrain(root, args, run_dir, scratch, log)
            if info:
                log.write(
                    0,
                    {
                        "dynamics/pretrain_epochs": info["epochs"],
                        "dynamics/holdout_mse_elites": info["holdout_mse_elites"],
                    },
                )
            if args.pretrain_only:
                status("finished", final=None)
                return
            final = train(root, args, config, run_dir, scratch, model_path, log)
        status("finished", final=final)
    except BaseException as e:
        status(
            "interrupted" if isinstance(e, KeyboardInterrupt) else "failed",
            error=f"{type(e).__name__}: {e}",
        )
        raise
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def train(root, args, config, run_dir, scratch, model_path, log):
    """The release's scripts/il/train_<algo>.py main(), its config the env's YAML."""
    import torch
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    import common

    algo_name, script_name = ALGOS[args.algo]
    module = importlib.import_module(f"cleanil.il.{algo_name}")
    script = load_script(root, "il", script_name)
    config["seed"], config["device"] = args.seed, "cpu"
    algo = config["algo"]
    algo["pretrained_model_path"] = model_path
    algo["save_path"] = os.path.join(scratch, "trainer")  # its per-epoch model.p: not kept
    os.makedirs(algo["save_path"], exist_ok=True)
    algo["epochs"] = args.total_steps // algo.get("steps_per_epoch", 1000)
    algo["num_eval_eps"] = 0  # ours below, on our env
    script.parse_configs = lambda *_: config
    script.get_logger = lambda *_: log

    Trainer = module.Trainer

    class Instrumented(Trainer):
        """The release's Trainer, unchanged; its per-epoch hook also logs our row and, every
        --eval-every steps, runs our evaluation."""

        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            self.clock = time.time()

        def eval_action_likelihood(self, global_step, *a, **k):
            super().eval_action_likelihood(global_step, *a, **k)
            step = global_step + 1
            extra = {
                # the release's seconds per epoch (its own hook included), our evaluation not
                "charts/updates_per_second": 1000 / max(time.time() - self.clock, 1e-9),
            }
            if "critic" in getattr(self, "schedulers", {}):  # i-RMIRL's cosine; RMIRL has none
                extra["charts/critic_lr"] = self.schedulers["critic"].get_last_lr()[0]
            if step == args.total_steps:
                extra |= evaluate(self, args.final_eval_episodes, step)
            elif step % args.eval_every == 0:
                extra |= evaluate(self, args.eval_episodes, step)
            log.flush(step, extra)
            self.clock = time.time()

    def evaluate(trainer, episodes, step):
        mean, std = trainer.obs_mean_std

        def policy(obs):
            with set_exploration_type(ExplorationType.DETERMINISTIC):
                return trainer.actor(TensorDict({"observation": obs}, batch_size=len(obs)))[
                    "action"
                ]

        result = common.evaluate(
            policy,
            args.env,
            episodes,
            args.seed * 1000 + step,
            mean.numpy(),
            std.numpy(),
            torch.device("cpu"),
        )
        return {
            "eval/return": float(result["returns"].mean()),
            "eval/normalized_score": common.iqm(result["normalized"]),
            "eval/d4rl_normalized_score": common.iqm(result["d4rl_normalized"]),
        }

    module.Trainer = Instrumented
    saved = torch.load(model_path, map_location="cpu")
    restore = watch_rmirl(module, log) if args.algo == "rmirl" else {}
    try:
        # the Trainer normalises with the model file's statistics (train_<algo>.py)
        Instrumented.obs_mean_std = (saved["obs_mean"].float(), saved["obs_std"].float())
        script.main()
    finally:
        module.Trainer = Trainer
        for name, original in restore.items():
            setattr(module, name, original)
    rows = common.read_metrics(run_dir)
    return rows.get(args.total_steps)


def watch_rmirl(module, log):
    """Log what rmirl.py logs of its critic and reward and the release's RMIRL does not, measured
    on the release's own batches by wrapping the functions its Trainer calls: Q of the policy batch
    (|Q| max; mean on its data rows and on its rollout rows, which come first) and the batch's
    learned reward before the critic step; the reward of the expert and rollout batches before the
    reward step. Forward passes without gradient and without random draws, so the run trains as
    released. Returns the wrapped functions, to restore."""
    import torch

    names = ("update_critic", "update_reward", "concat_tensordict_on_shared_keys")
    originals = {n: getattr(module, n) for n in names}
    rollout_rows = [0]

    def concat(fake_batch, batch):  # train_policy_epoch: the rollout rows, then the data rows
        rollout_rows[0] = len(fake_batch)
        return originals["concat_tensordict_on_shared_keys"](fake_batch, batch)

    def update_critic(batch, critic, *rest, **kwargs):
        with torch.no_grad():
            q = torch.stack(critic(batch["observation"], batch["action"])).squeeze(-1)
            n = rollout_rows[0]
            log.log_scalar("values/q_abs_max", q.abs().max())
            log.log_scalar("values/reward_policy_batch", batch["reward"].mean())
            if n < q.shape[1]:
                log.log_scalar("values/q_data", q[:, n:].mean())
            if n > 0:
                log.log_scalar("values/q_rollout", q[:, :n].mean())
        rollout_rows[0] = 0
        return originals["update_critic"](batch, critic, *rest, **kwargs)

    def update_reward(real_batch, fake_batch, reward, *rest, **kwargs):
        with torch.no_grad():
            for name, b in (("expert", real_batch), ("rollout", fake_batch)):
                r = reward(b["observation"], b["action"], b["terminated"].float())
                log.log_scalar(f"values/reward_{name}", r.mean())
                log.log_scalar(f"values/reward_{name}_min", r.min())
                log.log_scalar(f"values/reward_{name}_max", r.max())
        return originals["update_reward"](real_batch, fake_batch, reward, *rest, **kwargs)

    module.concat_tensordict_on_shared_keys = concat
    module.update_critic, module.update_reward = update_critic, update_reward
    return originals


def write_expert_episodes(trajs, path, args):
    """The release's expert trajectories in D4RL layout, located in our expert file: the loader
    zeroed each episode's last next observation, so the rows are looked up by observation and
    action and written from the file, with its own flags."""
    import numpy as np

    import common
    from tools import datasets

    full = common.load_dataset(args.env, "expert", args.data_dir, progress=False)
    obs = trajs["observation"].numpy()
    act = trajs["action"].numpy()
    key = {
        (o.tobytes(), a.tobytes()): i
        for i, (o, a) in enumerate(
            zip(
                np.asarray(full["observations"], np.float32),
                np.asarray(full["actions"], np.float32),
            )
        )
    }
    rows = np.array([key[(o.tobytes(), a.tobytes())] for o, a in zip(obs, act)])
    data = {
        k: np.asarray(full[k])[rows]
        for k in (
            "observations",
            "actions",
            "next_observations",
            "rewards",
            "terminals",
            "timeouts",
        )
    }
    datasets.write_d4rl_hdf5(
        path,
        data,
        {
            "source_rows": json.dumps(
                [int(rows[0])] + [int(r) for r, p in zip(rows[1:], rows[:-1]) if r != p + 1]
            )
        },
    )
    print(f"release expert trajectories: {len(rows)} rows, written to {path}", flush=True)


def write_dynamics_fixture(path):
    """A small random ensemble of the release's own class (3-dim observations, 2-dim actions,
    three hidden layers of 8, 7 members, 5 elites, a reward head), its file as
    train_ensemble.py saves it, and its predictions on fixed inputs, so that a test without the
    release can check tools/bench/release_model.load_release_dynamics against the release's
    forward pass."""
    import torch

    try:
        from cleanil.dynamics.ensemble_dynamics import EnsembleConfig, EnsembleDynamics
    except ImportError:
        fail(INSTALL)
    torch.manual_seed(0)
    obs_dim, act_dim = 3, 2
    model = EnsembleDynamics(obs_dim, act_dim, obs_dim + 1, EnsembleConfig(hidden_dims=[8, 8, 8]))
    with torch.no_grad():  # a trained model's scaler, bounds and selection, not the defaults
        model.input_scaler.mean.copy_(torch.randn(obs_dim + act_dim) * 0.3)
        model.input_scaler.variance.copy_(torch.rand(obs_dim + act_dim) + 0.5)
        model.min_lv.add_(torch.randn(obs_dim + 1) * 0.2)
        model.max_lv.add_(torch.randn(obs_dim + 1) * 0.2)
        model.topk_dist.copy_(torch.tensor([0.2, 0, 0.2, 0.2, 0, 0.2, 0.2]))
    obs_mean, obs_std = torch.tensor([1.0, -2.0, 0.5]), torch.tensor([2.0, 0.5, 3.0])
    raw_obs = obs_mean + obs_std * torch.randn(64, obs_dim) * 1.5
    act = torch.rand(64, act_dim) * 2 - 1
    with torch.no_grad():
        mu, lv = model.compute_stats(torch.cat([(raw_obs - obs_mean) / obs_std, act], -1))
    torch.save(
        {
            "release_file": {
                "dynamics": model.state_dict(),
                "obs_mean": obs_mean,
                "obs_std": obs_std,
            },
            "raw_obs": raw_obs,
            "act": act,
            # [batch, members, obs_dim]: the change of the release's normalised observation
            "mean": mu[..., :obs_dim].clone(),
            "logvar": lv[..., :obs_dim].clone(),
        },
        path,
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    args = parse_args()
    if args.write_dynamics_fixture:
        write_dynamics_fixture(args.write_dynamics_fixture)
    else:
        main(args)
