"""Reward transfer: re-optimise a recovered reward with online SAC under changed dynamics.

The one thing IRL promises over BC is a reward that still says what the expert wanted when
the world changes. ML-IRL (Zeng et al. 2023, section 6) measures it by training a policy
with the learned reward in a modified environment; this script does that for the rewards
of irmirl.py, rmirl.py and recoil.py. The question of "Implicit vs. Explicit Offline
Inverse Reinforcement Learning: A Credit Assignment Perspective" has a sharp form here: an
implicit reward R(s,a,s') = Q(s,a) - gamma V(s') (eq. 10/16) is tied to the dynamics it
was learned under; does it transfer as well as RMIRL's explicit r(s,a)?

SAC (tools/collect.py's, CleanRL-style) learns in the shifted env (MuJoCo model fields scaled,
`--shift NAME=FACTOR`) on one of four rewards, and is evaluated on the env's TRUE reward:
`learned` (the run's reward), `true` (the ceiling), `alive` (a constant bonus per step, the
floor an uninformative reward reaches on hopper); `none` trains nothing. Every run also
evaluates, zero-shot in the shifted env, the shipped expert, the IRL run's own policy and
(with --bc-run) BC's policy. Docs: docs/transfer.md.

    python irmirl.py --env hopper --total-steps 5000 --eval-episodes 2 \\
        --save-model  # a run to transfer
    python tools/transfer.py --run runs/irmirl-hopper-medium-replay-s1-DATE --shift torso-mass=1.5
    python tools/transfer.py --reward true --env hopper --shift torso-mass=1.5  # the ceiling
    python tools/transfer.py --reward alive --env hopper --shift torso-mass=1.5  # the floor
    python tools/transfer.py --reward none --env hopper --shift gravity=0.8  # zero-shot only
    python tools/transfer.py --reward true --env hopper --benchmark 2000  # SAC updates/s
"""

import argparse
import contextlib
import itertools
import json
import math
import os
import sys
import time
from types import SimpleNamespace

import mujoco
import numpy as np
import torch
import torch.nn.functional as F

# a tool of the repository: the scripts and common.py are one folder up
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import bc  # noqa: E402
import common  # noqa: E402
import irmirl  # noqa: E402
import recoil  # noqa: E402
import rmirl  # noqa: E402
from tools import collect, datasets  # noqa: E402

IRL_SCRIPTS = ("irmirl", "rmirl", "recoil")
# the networks each kind's reward reads from its model.pt (`--save-model`)
REWARD_NETS = {
    "irmirl": ("critic", "critic_target", "actor"),
    "rmirl": ("reward",),
    "recoil": ("critic", "critic_target", "actor"),
}


# ---------------------------------------------------------------- flags
def build_parser():
    """The command line, flags and checks; parse_args runs it (tools/sweep.py reads
    its flags and defaults)."""
    # fmt: off
    p = common.ArgumentParser(description=__doc__.split("\n\n")[0])
    g = p.add_argument_group("transfer")
    g.add_argument("--run", default=None,
                   help="run folder of irmirl.py, rmirl.py or recoil.py trained with "
                   "--save-model (its model.pt)")
    g.add_argument("--reward", default=None, choices=["learned", "true", "alive", "none"],
                   help="what SAC maximises: the run's reward (default with --run), the env's "
                   "(the ceiling), a constant --alive-bonus per step (the floor), or nothing "
                   "(zero-shot evaluations only)")
    g.add_argument("--shift", type=parse_shift, action="append", default=[], metavar="NAME=FACTOR",
                   help="scale a MuJoCo model field: <body>-mass, friction, gravity, "
                   "damping, gear (repeatable)")
    g.add_argument("--bc-run", default=None,
                   help="run folder of bc.py with --save-model: its policy, zero-shot")
    g.add_argument("--alive-bonus", type=common.POSITIVE_FLOAT, default=1.0,
                   help="the constant reward of --reward alive (hopper's healthy reward is 1)")
    # the shared flags that apply (common.add_common_args also has the data flags, which do not)
    g = p.add_argument_group("shared (same names and defaults as the other scripts)")
    g.add_argument("--env", type=common.env_name, default=None,
                   help=f"one of {', '.join(common.ENV_IDS)} (default: the run's env, else hopper)")
    g.add_argument("--seed", type=common.SEED, default=1,
                   help="seed of SAC, its env and the evaluations")
    g.add_argument("--total-steps", type=common.POSITIVE_INT, default=300_000,
                   help="env steps of SAC (one update per step after --learning-starts)")
    g.add_argument("--eval-every", type=common.POSITIVE_INT, default=10_000,
                   help="evaluate every N env steps")
    g.add_argument("--eval-episodes", type=common.POSITIVE_INT, default=10,
                   help="episodes per periodic evaluation")
    g.add_argument("--final-eval-episodes", type=common.POSITIVE_INT, default=30,
                   help="episodes of the final and the zero-shot evaluations (IQM "
                   "is reported over them)")
    g.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"],
                   help="auto = cuda when available")
    g.add_argument("--threads", type=common.POSITIVE_INT, default=2, help="torch CPU threads")
    g.add_argument("--out", default="runs",
                   help="runs are written to <out>/transfer-<env>-<reward>-<shift>-s<seed>-<time>")
    g.add_argument("--save-model", action="store_true",
                   help="save the final SAC actor (snapshot format) to the run folder")
    g.add_argument("--resume", type=common.checkpoint_file, default=None,
                   help="continue from a checkpoint.pt (or its run folder) of this script, with "
                   "the same flags (a new episode starts there)")
    g.add_argument("--checkpoint-every", type=common.POSITIVE_INT, default=None,
                   help="write checkpoint.pt every N env steps (default: every evaluation)")
    g.add_argument("--log-every", type=common.POSITIVE_INT, default=1000,
                   help="log losses every N steps")
    g.add_argument("--benchmark", type=common.NON_NEGATIVE_INT, default=0,
                   help="time N SAC iterations (env step, reward, update), print "
                   "updates/s, write nothing")
    g.add_argument("--track", action="store_true",
                   help="also log to Weights & Biases (needs `pip install wandb`)")
    g.add_argument("--no-progress", action="store_true", help="no progress bar (for log files)")
    g = p.add_argument_group("SAC (tools/collect.py train's, CleanRL's defaults)")
    g.add_argument("--learning-starts", type=common.NON_NEGATIVE_INT, default=5000,
                   help="uniform-random env steps before updates begin")
    g.add_argument("--buffer-size", type=common.POSITIVE_INT, default=1_000_000,
                   help="replay buffer capacity")
    g.add_argument("--batch-size", type=common.POSITIVE_INT, default=256, help="SAC minibatch size")
    g.add_argument("--gamma", type=common.OPEN_UNIT_FLOAT, default=0.99, help="discount factor")
    g.add_argument("--tau", type=common.OPEN_UNIT_FLOAT, default=0.005,
                   help="target network Polyak rate")
    g.add_argument("--policy-lr", type=common.POSITIVE_FLOAT, default=3e-4,
                   help="actor and temperature learning rate")
    g.add_argument("--q-lr", type=common.POSITIVE_FLOAT, default=1e-3, help="critic learning rate")
    g.add_argument("--policy-frequency", type=common.POSITIVE_INT, default=2,
                   help="actor update period (delayed, TD3-style; that many actor steps each time)")
    # fmt: on
    p.checks.append(check_args)
    return p


def parse_args(argv=None):
    return build_parser().parse_args(argv)


def check_args(parser, args):
    """After parsing, before any work: the default reward, and a folder the run can write."""
    if args.reward is None:
        args.reward = "learned" if args.run else "true"
    if args.reward == "learned" and not args.run:
        parser.error(
            "--reward learned needs --run RUN (a run folder of irmirl.py, rmirl.py or recoil.py)"
        )
    if args.resume and not args.benchmark:
        check_resume(args)
    where = os.path.dirname(os.path.abspath(args.resume)) if args.resume else args.out
    if not args.benchmark and (problem := common.folder_problem(where)):
        raise common.UserError(
            f"{'--resume' if args.resume else '--out'} {where}: {problem}; give a "
            "folder you can write"
        )


# ---------------------------------------------------------------- shifted dynamics
# Every shift multiplies MuJoCo model fields of the gymnasium v5 env by a factor; the
# names an env offers come from its model (hopper: torso-mass thigh-mass leg-mass foot-mass).
GLOBAL_SHIFTS = {
    "friction": "sliding friction of every geom (a contact's is the larger of its two geoms')",
    "gravity": "the gravity vector",
    "damping": "every joint's damping",
    "gear": "every actuator's gear (the strength of the motors)",
}


def body_names(model):
    return [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, i) for i in range(1, model.nbody)]


def shift_names(model):
    """The shift names an env offers: `<body>-mass` for each body, then the global fields."""
    return [f"{b}-mass" for b in body_names(model)] + list(GLOBAL_SHIFTS)


def parse_shift(text):
    """`NAME=FACTOR` -> (name, factor), as an argparse type: FACTOR a positive finite number.
    Whether NAME exists depends on the env; apply_shifts checks it."""
    name, sep, value = text.partition("=")
    try:
        factor = float(value)
    except ValueError:
        factor = math.nan
    if not sep or not name or not (math.isfinite(factor) and factor > 0):
        raise argparse.ArgumentTypeError(
            f"{text!r} is not NAME=FACTOR with a positive factor, e.g. torso-mass=1.5"
        )
    return name.lower(), factor


def apply_shifts(model, data, shifts):
    """Scale the model's fields in place; a body's mass scales with its inertia (the same
    shape, denser), and mj_setConst recomputes what MuJoCo derives from them (subtree masses)."""
    names = shift_names(model)
    seen = set()
    for name, factor in shifts:
        if name not in names:
            raise common.UserError(
                f"--shift {name}: unknown for this env; choose from: {', '.join(names)}"
            )
        if name in seen:
            raise common.UserError(f"--shift {name} is given twice")
        seen.add(name)
        if name.endswith("-mass"):
            body = body_names(model).index(name[: -len("-mass")]) + 1
            model.body_mass[body] *= factor
            model.body_inertia[body] *= factor
        elif name == "friction":
            model.geom_friction[:, 0] *= factor
        elif name == "gravity":
            model.opt.gravity[:] *= factor
        elif name == "damping":
            model.dof_damping[:] *= factor
        elif name == "gear":
            model.actuator_gear[:, 0] *= factor
    mujoco.mj_setConst(model, data)


def make_shifted_env(env, shifts, seed=None):
    """The gymnasium v5 env of `env` with its model's fields scaled by `shifts`."""
    e = common.make_env(env)
    apply_shifts(e.unwrapped.model, e.unwrapped.data, shifts)
    if seed is not None:
        e.reset(seed=seed)
        e.action_space.seed(seed)
    return e


def shift_tag(shifts):
    return "_".join(f"{n}{f:g}" for n, f in shifts) or "unshifted"


# ---------------------------------------------------------------- rewards (eq. 10/16; RMIRL's r)
# Inputs are the IRL run's normalised observations. Each is what that script's training
# computes on the same batch (tests/test_transfer.py): Q-head averaged where Q has heads.
@torch.no_grad()
def irmirl_reward(critic, critic_target, actor, obs, act, next_obs, terminals, run_args):
    """i-RMIRL's implicit reward R(s,a,s') = Q(s,a) - gamma V(s') (eq. 10), averaged over the Q
    heads, V(s') = Q_targ(s',a') - alpha log pi(a'|s') from one a' ~ pi (clip(min over the target's
    heads)), as in the TD term of irmirl.critic_loss_terms; cut at terminations only if the run
    used --use-terminals."""
    next_act, logp = actor.sample(next_obs)
    q_next = (
        critic_target(next_obs, next_act).clamp(-run_args.q_clip, run_args.q_clip).min(0).values
    )
    v_next = irmirl.soft_value(q_next, logp, run_args.alpha)
    if run_args.use_terminals:
        v_next = v_next * (1 - terminals)
    return irmirl.implicit_reward(critic(obs, act), v_next, run_args.gamma).mean(0)


@torch.no_grad()
def rmirl_reward(reward_net, obs, act, run_args):
    """RMIRL's explicit reward r_psi(s,a), clipped to +-reward_clip, as its
    critic's TD target reads it."""
    return rmirl.learned_reward(reward_net, obs, act, run_args.reward_clip)


@torch.no_grad()
def recoil_reward(critic, critic_target, actor, obs, act, next_obs, terminals, run_args):
    """RECOIL's implicit reward Q(s,a) - gamma V(s'), averaged over the Q heads, with RECOIL's
    critic input: a terminated s' is the absorbing state (unless the run used --no-absorbing),
    V(s') = min over the target's heads of Q_targ(s',a') - alpha log pi(a'|s'), one a' ~ pi."""
    real = torch.zeros_like(terminals)  # a state the env hands out is never the absorbing one
    next_act, logp = actor.sample(next_obs)
    q_next = critic_target(recoil.critic_obs(next_obs, terminals, run_args), next_act)
    if run_args.q_clip is not None:
        q_next = q_next.clamp(-run_args.q_clip, run_args.q_clip)
    v_next = recoil.soft_value(q_next.min(0).values, logp, run_args.alpha)
    q = critic(recoil.critic_obs(obs, real, run_args), act)
    return q.mean(0) - recoil.td_target(v_next, real, run_args.gamma)


# ---------------------------------------------------------------- loading runs
def load_model(run, flag, device):
    """A run folder's model.pt (or the file itself) -> dict, on `device`."""
    path = os.path.join(run, "model.pt") if os.path.isdir(run) else run
    if not os.path.isfile(path):
        raise common.UserError(f"{flag} {run}: no model.pt there; train the run with --save-model")
    try:
        return torch.load(path, map_location=device, weights_only=False)
    except Exception as e:  # a truncated zip raises RuntimeError, a foreign file UnpicklingError
        raise common.UserError(f"{flag} {path}: cannot read the model ({str(e).splitlines()[0]})")


def env_dims(env):
    e = common.make_env(env)
    return e.observation_space.shape[0], e.action_space.shape[0]


def load_irl_run(run, device):
    """The IRL run's reward networks, policy and observation statistics."""
    model = load_model(run, "--run", device)
    script = model.get("script") if isinstance(model, dict) else None
    if script not in IRL_SCRIPTS:
        raise common.UserError(
            f"--run {run}: model.pt is not from irmirl.py, rmirl.py or recoil.py "
            "--save-model (or from one older than its 'script' and 'critic_target' keys); "
            "re-run it with --save-model"
        )
    module = {"irmirl": irmirl, "rmirl": rmirl, "recoil": recoil}[script]
    run_args = SimpleNamespace(**model["args"])
    obs_dim, act_dim = env_dims(run_args.env)
    out = SimpleNamespace(
        script=script, args=run_args, obs_mean=model["obs_mean"], obs_std=model["obs_std"]
    )
    out.actor = module.Actor(obs_dim, act_dim).to(device)
    out.actor.load_state_dict(model["actor"])
    if script == "rmirl":
        out.reward = rmirl.Critic(obs_dim, act_dim, heads=1).to(device)
        out.reward.load_state_dict(model["reward"])
    else:
        # RECOIL's absorbing flag
        critic_in = obs_dim + int(script == "recoil" and run_args.absorbing)
        out.critic = module.Critic(critic_in, act_dim, run_args.num_q).to(device)
        out.critic_target = module.Critic(critic_in, act_dim, run_args.num_q).to(device)
        out.critic.load_state_dict(model["critic"])
        out.critic_target.load_state_dict(model["critic_target"])
    for name in ("actor", "reward", "critic", "critic_target"):
        if hasattr(out, name):
            getattr(out, name).requires_grad_(False)
    return out


def normaliser(obs_mean, obs_std, device):
    mean, std = (
        torch.as_tensor(x, dtype=torch.float32, device=device) for x in (obs_mean, obs_std)
    )
    return lambda obs: (torch.as_tensor(obs, dtype=torch.float32, device=device) - mean) / std


def learned_reward_fn(run, device):
    """(obs, act, next_obs, terminated) of raw env arrays [n, .] -> the run's reward, numpy [n]."""
    norm = normaliser(run.obs_mean, run.obs_std, device)

    def reward(obs, act, next_obs, terminated):
        o, o2 = norm(obs), norm(next_obs)
        a = torch.as_tensor(act, dtype=torch.float32, device=device)
        d = torch.as_tensor(terminated, dtype=torch.float32, device=device)
        if run.script == "rmirl":
            r = rmirl_reward(run.reward, o, a, run.args)
        elif run.script == "irmirl":
            r = irmirl_reward(run.critic, run.critic_target, run.actor, o, a, o2, d, run.args)
        else:
            r = recoil_reward(run.critic, run.critic_target, run.actor, o, a, o2, d, run.args)
        return r.cpu().numpy()

    return reward


def policy_fn(actor, obs_mean, obs_std, device):
    """A scripts' Actor on normalised observations -> a deterministic policy on raw ones."""
    norm = normaliser(obs_mean, obs_std, device)
    return lambda obs: actor.act(norm(obs)).cpu().numpy()


def snapshot_policy(actor, device):
    """A tools/collect.py actor (datasets.Actor, raw observations) -> its deterministic policy."""
    return lambda obs: (
        actor.act(torch.as_tensor(obs, dtype=torch.float32, device=device), True).cpu().numpy()
    )


def zero_shot_policies(args, irl_run, device):
    """name -> deterministic policy on raw observations: the shipped expert, the IRL run's
    policy and BC's (--bc-run), as far as they exist."""
    policies = {}
    manifest = common.read_manifest(args.env)
    if manifest is not None:
        expert = datasets.load_snapshot(
            os.path.join(common.snapshot_dir(args.env), manifest["expert"]["file"])
        )[0]
        policies["expert"] = snapshot_policy(expert.to(device), device)
    if irl_run is not None:
        policies[irl_run.script] = policy_fn(
            irl_run.actor, irl_run.obs_mean, irl_run.obs_std, device
        )
    if args.bc_run:
        model = load_model(args.bc_run, "--bc-run", device)
        if not isinstance(model, dict) or "actor" not in model or "obs_mean" not in model:
            raise common.UserError(
                f"--bc-run {args.bc_run}: model.pt holds no BC actor; train it "
                "with bc.py --save-model"
            )
        if model.get("args", {}).get("env") != args.env:
            raise common.UserError(
                f"--bc-run {args.bc_run}: BC learned "
                f"{model.get('args', {}).get('env')}, not {args.env}"
            )
        actor = bc.Actor(*env_dims(args.env)).to(device)
        actor.load_state_dict(model["actor"])
        policies["bc"] = policy_fn(actor, model["obs_mean"], model["obs_std"], device)
    return policies


# ---------------------------------------------------------------- evaluation in the shifted env
@torch.no_grad()
def evaluate(policy, env, shifts, episodes, seed, reward_fn=None):
    """`episodes` episodes at once in the shifted env (one batched policy call per step),
    `policy(raw obs [n, d]) -> actions [n, a]`, deterministic. Returns the true returns and,
    with `reward_fn`, the returns under that reward too."""
    envs = [make_shifted_env(env, shifts) for _ in range(episodes)]
    obs = np.stack([e.reset(seed=seed + i)[0] for i, e in enumerate(envs)])
    alive = np.ones(episodes, bool)
    returns, learned = np.zeros(episodes), np.zeros(episodes)
    while alive.any():
        idx = np.flatnonzero(alive)
        actions = policy(obs[idx])
        steps = [envs[i].step(actions[j]) for j, i in enumerate(idx)]
        next_obs = np.stack([s[0] for s in steps])
        if reward_fn is not None:
            learned[idx] += reward_fn(
                obs[idx], actions, next_obs, np.array([s[2] for s in steps], np.float32)
            )
        for j, i in enumerate(idx):
            _, r, term, trunc, _ = steps[j]
            obs[i], returns[i] = next_obs[j], returns[i] + r
            alive[i] = not (term or trunc)
    for e in envs:
        e.close()
    return returns, learned


def scores(env, returns, prefix):
    """The shared evaluation metrics: mean true return, IQM of both normalised scores (the
    references are the UNSHIFTED env's: 100 = the expert there)."""
    return {
        f"{prefix}/return": float(np.mean(returns)),
        f"{prefix}/normalized_score": common.iqm(common.normalized_score(env, returns)),
        f"{prefix}/d4rl_normalized_score": common.iqm(
            common.normalized_score(env, returns, common.D4RL_REF[env])
        ),
    }


# ---------------------------------------------------------------- SAC (tools/collect.py train's)
def make_sac(obs_dim, act_dim, low, high, args, device):
    """tools/collect.py's networks (datasets.Actor, collect.DoubleQ: 2x256 ReLU), optimisers,
    temperature and replay buffer, in tools/collect.py train's names."""
    actor = datasets.Actor(obs_dim, act_dim, low, high).to(device)
    qf, qf_target = (
        collect.DoubleQ(obs_dim, act_dim).to(device),
        collect.DoubleQ(obs_dim, act_dim).to(device),
    )
    qf_target.load_state_dict(qf.state_dict())
    adam = common.adam_kwargs(device)
    log_alpha = torch.zeros(1, requires_grad=True, device=device)
    sac = SimpleNamespace(
        actor=actor, qf=qf, qf_target=qf_target, log_alpha=log_alpha, target_entropy=-float(act_dim)
    )
    sac.q_opt = torch.optim.Adam(qf.parameters(), lr=args.q_lr, **adam)
    sac.actor_opt = torch.optim.Adam(actor.parameters(), lr=args.policy_lr, **adam)
    sac.alpha_opt = torch.optim.Adam([log_alpha], lr=args.policy_lr)
    sac.q_params, sac.q_target_params = list(qf.parameters()), list(qf_target.parameters())
    sac.cap = min(args.buffer_size, args.total_steps)
    sac.buf = {
        "obs": torch.zeros(sac.cap, obs_dim, device=device),
        "next_obs": torch.zeros(sac.cap, obs_dim, device=device),
        "actions": torch.zeros(sac.cap, act_dim, device=device),
        "rewards": torch.zeros(sac.cap, device=device),
        "terminals": torch.zeros(sac.cap, device=device),
    }
    sac.last = {
        "losses/actor": torch.zeros((), device=device),
        "losses/alpha": torch.zeros((), device=device),
    }
    return sac


def sac_update(sac, step, update, args):
    """One SAC update from the replay buffer: tools/collect.py train's lines, copied verbatim
    (tests/test_copies.py keeps them identical). Returns the losses as 0-dim tensors."""
    actor, qf, qf_target, log_alpha, buf, cap = (
        sac.actor,
        sac.qf,
        sac.qf_target,
        sac.log_alpha,
        sac.buf,
        sac.cap,
    )
    q_opt, actor_opt, alpha_opt, target_entropy = (
        sac.q_opt,
        sac.actor_opt,
        sac.alpha_opt,
        sac.target_entropy,
    )
    q_params, q_target_params = sac.q_params, sac.q_target_params
    # ---- copied from tools/collect.py train
    idx = torch.randint(0, min(step + 1, cap), (args.batch_size,))
    b_obs, b_next, b_act = buf["obs"][idx], buf["next_obs"][idx], buf["actions"][idx]
    b_rew, b_term = buf["rewards"][idx], buf["terminals"][idx]
    alpha = log_alpha.detach().exp()
    with torch.no_grad():
        next_a, next_logp = actor.sample(b_next)
        next_q = qf_target(b_next, next_a).min(0).values - alpha * next_logp
        target = b_rew + args.gamma * (1 - b_term) * next_q
    q_loss = (
        F.mse_loss(qf(b_obs, b_act), target.expand(2, -1), reduction="none").mean(1).sum()
    )  # fmt: skip
    q_opt.zero_grad(set_to_none=True)
    q_loss.backward()
    q_opt.step()

    if update % args.policy_frequency == 0:
        # The critic is a constant here: freezing its parameters skips their
        # weight gradients (~10% of the actor step measured on this CPU).
        for p_ in q_params:
            p_.requires_grad_(False)
        for _ in range(args.policy_frequency):
            a, logp = actor.sample(b_obs)
            actor_loss = (alpha * logp - qf(b_obs, a).min(0).values).mean()
            actor_opt.zero_grad(set_to_none=True)
            actor_loss.backward()
            actor_opt.step()
            # Temperature loss reuses this step's log-probs (CleanRL draws a
            # fresh sample; same expectation, one actor forward fewer).
            alpha_loss = -(log_alpha.exp() * (logp.detach() + target_entropy)).mean()
            alpha_opt.zero_grad(set_to_none=True)
            alpha_loss.backward()
            alpha_opt.step()
            alpha = log_alpha.detach().exp()
        for p_ in q_params:
            p_.requires_grad_(True)
    with torch.no_grad():
        torch._foreach_lerp_(q_target_params, q_params, args.tau)
    # ---- end of the copy
    if update % args.policy_frequency == 0:
        sac.last = {"losses/actor": actor_loss.detach(), "losses/alpha": alpha_loss.detach()}
    return {"losses/qf": q_loss.detach(), **sac.last, "charts/alpha": alpha.reshape(())}


def store(sac, step, obs, action, next_obs, reward, term):
    """tools/collect.py train's ring buffer, one transition."""
    i = step % sac.cap
    sac.buf["obs"][i] = torch.as_tensor(obs)
    sac.buf["next_obs"][i] = torch.as_tensor(next_obs)
    sac.buf["actions"][i] = torch.as_tensor(action)
    sac.buf["rewards"][i] = float(reward)
    sac.buf["terminals"][i] = float(term)


# ---------------------------------------------------------------- the run
def setup(args):
    """Device, seeds, the IRL run (when given), the shifted env, what SAC maximises, SAC."""
    torch.set_num_threads(args.threads)
    device = common.get_device(args.device)
    common.set_seed(args.seed)
    run = SimpleNamespace(device=device, irl=None)
    if args.run:
        run.irl = load_irl_run(args.run, device)
        if args.env is not None and args.env != run.irl.args.env:
            raise common.UserError(
                f"--env {args.env}: the run {args.run} learned on {run.irl.args.env}"
            )
        args.env = run.irl.args.env
    args.env = args.env or "hopper"
    run.env = make_shifted_env(args.env, args.shift, seed=args.seed)  # checks the shift names
    run.policies = zero_shot_policies(args, run.irl, device)
    if args.reward == "learned":
        if run.irl is None:
            raise common.UserError("--reward learned needs --run RUN")
        run.reward_fn = learned_reward_fn(run.irl, device)
    elif args.reward == "alive":
        run.reward_fn = lambda obs, act, next_obs, terminated: np.full(len(obs), args.alive_bonus)
    else:  # true: the env's own, passed through by train_step
        run.reward_fn = None
    space = run.env.action_space
    obs_dim = run.env.observation_space.shape[0]
    run.sac = make_sac(obs_dim, space.shape[0], space.low, space.high, args, device)
    run.obs, _ = run.env.reset(seed=args.seed)
    run.episodes = 0  # finished so far
    run.episode = {"return": 0.0, "reward_return": 0.0, "length": 0}
    # (true return, return under SAC's reward, length) of the episodes of this log period
    run.finished = []
    return run


def train_step(run, args, step):
    """One env step of SAC (uniform-random before --learning-starts) and, after, one update.
    The reward stored is the one SAC maximises. Returns the update's losses, or None."""
    sac, env = run.sac, run.env
    if step < args.learning_starts:
        action = env.action_space.sample()
    else:
        with torch.no_grad():
            obs_t = torch.as_tensor(run.obs, dtype=torch.float32, device=run.device)[None]
            action = sac.actor.act(obs_t, False)[0].cpu().numpy()
    next_obs, true_reward, term, trunc, _ = env.step(action)
    reward = true_reward
    if run.reward_fn is not None:
        reward = float(
            run.reward_fn(
                run.obs[None], action[None], next_obs[None], np.array([term], np.float32)
            )[0]
        )
    store(sac, step, run.obs, action, next_obs, reward, term)
    run.episode["return"] += true_reward
    run.episode["reward_return"] += reward
    run.episode["length"] += 1
    run.obs = next_obs
    if term or trunc:
        run.finished.append(tuple(run.episode.values()))
        run.episodes += 1
        run.episode = {"return": 0.0, "reward_return": 0.0, "length": 0}
        run.obs, _ = env.reset()
    if step >= args.learning_starts:
        return sac_update(sac, step, step, args)
    return None


def episode_metrics(run):
    """Means over the episodes that ended in the log period (none: nothing)."""
    if not run.finished:
        return {}
    true_return, reward_return, length = np.mean(run.finished, 0)
    run.finished = []
    return {
        "charts/episodic_return": true_return,
        "charts/episodic_reward_return": reward_return,
        "charts/episodic_length": length,
    }


def run_folder(args, run):
    """<out>/transfer-<env>-<reward>-<shift>-s<seed>-<time>, created here (a learned reward is named
    by its script); as common.run_dir_for, an atomic mkdir, and -2, -3... when the name is taken."""
    label = run.irl.script if args.reward == "learned" else args.reward
    name = (
        f"transfer-{args.env}-{label}-{shift_tag(args.shift)}-s{args.seed}-"
        f"{time.strftime('%Y%m%d-%H%M%S')}"
    )
    os.makedirs(args.out, exist_ok=True)
    for n in itertools.count(1):
        path = os.path.join(args.out, name if n == 1 else f"{name}-{n}")
        try:
            os.mkdir(path)
            return path
        except FileExistsError:
            continue


def zero_shot(run, args):
    """Each zero-shot policy's true-reward scores in the shifted env, over --final-eval-episodes."""
    metrics = {}
    for name, policy in run.policies.items():
        returns, _ = evaluate(
            policy, args.env, args.shift, args.final_eval_episodes, args.seed * 1000
        )
        metrics |= scores(args.env, returns, f"zero_shot/{name}")
    return metrics


def evaluate_sac(run, args, episodes, step):
    """SAC's deterministic policy in the shifted env: true-reward scores and, for a learned or
    alive reward, the return under that reward (`eval/reward_return`)."""
    policy = snapshot_policy(run.sac.actor, run.device)
    returns, learned = evaluate(
        policy, args.env, args.shift, episodes, args.seed * 1000 + step, run.reward_fn
    )
    metrics = scores(args.env, returns, "eval")
    if run.reward_fn is not None:
        metrics["eval/reward_return"] = float(learned.mean())
    return metrics


# what a resumed run must share with the run that wrote the checkpoint
RESUME_FLAGS = (
    "env",
    "run",
    "reward",
    "shift",
    "seed",
    "alive_bonus",
    "buffer_size",
    "batch_size",
    "gamma",
    "tau",
)
SAC_MODULES = ("actor", "qf", "qf_target", "q_opt", "actor_opt", "alpha_opt")


def check_resume(args):
    """Refuse, before any work, a --resume that would not continue the run of its checkpoint: a
    file that is not a tools/transfer.py checkpoint, other settings, a --total-steps it has
    passed."""
    # the arguments only: the tensors stay on disk
    ck = common.load_checkpoint(args.resume, mmap=True)
    if not isinstance(ck, dict) or not {"qf", "buffer", "args"} <= set(ck):
        raise common.UserError(
            f"--resume {args.resume} is not a tools/transfer.py checkpoint; give one of its run "
            "folders"
        )
    # the run's env
    given = vars(args) | ({"env": ck["args"]["env"]} if args.env is None and args.run else {})
    differ = [f for f in RESUME_FLAGS if ck["args"].get(f) != given[f]]
    if differ:
        diff = "; ".join(
            f"--{f.replace('_', '-')} {ck['args'].get(f)!r}, now {given[f]!r}" for f in differ[:4]
        )
        raise common.UserError(
            f"--resume {args.resume}: the run was trained with other settings ({diff}); resume it "
            "with its own flags (args.json in its folder)"
        )
    if ck["step"] > args.total_steps:
        raise common.UserError(
            f"--resume {args.resume} is at step {ck['step']}, past --total-steps "
            f"{args.total_steps}; give --total-steps {ck['step']} or more"
        )


def save_state(path, run, args, step, zero_shot_metrics):
    """SAC's networks, optimisers, temperature, the filled part of the replay buffer, the random
    states and the zero-shot metrics, atomically. The env's own state is not saved: a resumed
    run starts a new episode (as tools/collect.py train does)."""
    sac = run.sac
    state = {name: getattr(sac, name).state_dict() for name in SAC_MODULES}
    state |= {
        "step": step, "episodes": run.episodes, "log_alpha": sac.log_alpha.detach().clone(),
        "last": sac.last,
        "buffer": {k: v[: min(step, sac.cap)].clone() for k, v in sac.buf.items()},
        "rng": common.rng_state(), "action_rng": run.env.action_space.np_random.bit_generator.state,
        "zero_shot": zero_shot_metrics, "args": vars(args),
    }  # fmt: skip
    common.save_checkpoint(path, state)


def load_state(path, run, args):
    """Restore what save_state wrote -> (step, zero-shot metrics); check_resume vetted the file."""
    ck = common.load_checkpoint(path)
    sac = run.sac
    for name in SAC_MODULES:
        getattr(sac, name).load_state_dict(ck[name])
    with torch.no_grad():
        sac.log_alpha.copy_(ck["log_alpha"])
    for k, v in ck["buffer"].items():
        sac.buf[k][: len(v)] = v.to(sac.buf[k].device)
    sac.last = ck["last"]
    common.set_rng_state(ck["rng"])
    run.env.action_space.np_random.bit_generator.state = ck["action_rng"]
    run.episodes = ck["episodes"]
    run.obs, _ = run.env.reset(seed=args.seed + 1000 * run.episodes)
    return ck["step"], ck["zero_shot"]


def main(args):
    """Zero-shot evaluations in the shifted env, then SAC on --reward for --total-steps env
    steps with periodic true-reward evaluations; returns the final metrics (IQM over
    --final-eval-episodes) with the zero-shot ones."""
    if args.benchmark:
        return benchmark(args)
    run = setup(args)
    start, zero = load_state(args.resume, run, args) if args.resume else (0, None)
    run_dir = (
        os.path.dirname(os.path.abspath(args.resume)) if args.resume else run_folder(args, run)
    )
    logger = common.Logger(run_dir, args, args.track, start)
    if zero is None:
        with open(os.path.join(run_dir, "shift.json"), "w") as f:
            json.dump(
                {
                    "env": args.env,
                    "shift": dict(args.shift),
                    "reward": args.reward,
                    "run": args.run,
                },
                f,
                indent=1,
            )
        zero = zero_shot(run, args)
        logger.log(zero, 0)
    final, checkpoint_every = zero, args.checkpoint_every or args.eval_every
    if args.reward != "none":
        bar = common.progress(
            args.total_steps, start, f"transfer {args.env} {args.reward}", args.no_progress
        )
        means, logged = None, {}
        for step in range(start, args.total_steps):
            losses = train_step(run, args, step)
            if losses is not None:
                means = means or common.RunningMeans(step)
                means.add(losses)
            done = step + 1
            if done % args.log_every == 0 or done == args.total_steps:
                logged = (means.flush(done) if means and means.count else {}) | episode_metrics(run)
                logger.log(logged, done)
            # evaluation and checkpoints stay out of updates/s
            if done % args.eval_every == 0 and done != args.total_steps:
                with means.paused() if means else contextlib.nullcontext():
                    result = evaluate_sac(run, args, args.eval_episodes, done)
                logger.log(result, done)
                bar.set_postfix(score=f"{result['eval/normalized_score']:.1f}", refresh=False)
            if done % checkpoint_every == 0 or done == args.total_steps:
                with means.paused() if means else contextlib.nullcontext():
                    save_state(os.path.join(run_dir, "checkpoint.pt"), run, args, done, zero)
            bar.update(1)
        bar.close()
        final = logged | evaluate_sac(run, args, args.final_eval_episodes, args.total_steps) | zero
        logger.log(final, args.total_steps)
    logger.close()
    if args.save_model and args.reward != "none":
        payload = collect.snapshot_payload(run.sac.actor.cpu(), args.env, args.total_steps, [])
        common.save_checkpoint(
            os.path.join(run_dir, "model.pt"),
            payload | {"shift": dict(args.shift), "args": vars(args)},
        )
    # e.g. "true returns: SAC 2841.3, zero-shot expert 885.2, zero-shot recoil 3102.8"
    shown = {k.removesuffix("/return").replace("eval", "SAC").replace("zero_shot/", "zero-shot "): v
             for k, v in final.items() if k.endswith("/return")}  # fmt: skip
    print(
        f"transfer {args.env} {shift_tag(args.shift)} reward {args.reward}: true returns: "
        + ", ".join(f"{name} {v:.1f}" for name, v in shown.items())
        + f"; run folder {run_dir}"
    )
    return final


def benchmark(args):
    """--benchmark N: SAC iterations per second (env step, reward, update) after a warm-up
    that fills the buffer with --batch-size random steps. Nothing is written."""
    args.learning_starts = args.batch_size
    args.total_steps = args.batch_size + 50 + args.benchmark
    run = setup(args)
    for step in range(args.batch_size + 50):  # random steps, then 50 warm-up updates
        train_step(run, args, step)
    start = time.perf_counter()
    for step in range(args.batch_size + 50, args.total_steps):
        train_step(run, args, step)
    ups = args.benchmark / (time.perf_counter() - start)
    print(
        f"transfer benchmark {args.env}: {ups:.1f} updates/s over {args.benchmark} steps "
        f"({args.threads} threads, {run.device}; reward "
        f"{args.reward}{' ' + run.irl.script if run.irl else ''})"
    )
    return {"charts/updates_per_second": ups}


if __name__ == "__main__":
    common.run_cli(main, parse_args)
