"""Break each loss term of a script on purpose and list the tests that catch it, golden file
excluded.

A golden snapshot detects change, not correctness: every break below must be caught by a test
that names the math. Run from the repository root (minutes; it works on a copy of the tree):

    python tools/break_losses.py irmirl            # or rmirl, recoil, ibc; prints the table of
                                                   # docs/<script>.md
    python tools/break_losses.py irmirl penalty    # only the breaks whose name contains "penalty"
    python tools/break_losses.py irmirl-loop       # the loop's breaks, against tests/test_loops.py

tests/test_copies.py checks that every break's source text is still in its script, so the
table cannot silently stop breaking anything.
"""

import pathlib
import shutil
import subprocess
import sys
import tempfile

ROOT = pathlib.Path(__file__).resolve().parents[1]
# (what is broken, the exact source text, its broken replacement)
# the helpers both scripts copy verbatim (tests/test_copies.py) and the lines of their loops that
# are the same word for word (actor step, adversarial phase, rollouts): the same break in each
SHARED_BREAKS = [
    (
        "adversarial step: the policy's mean fed to the model",
        "    with torch.no_grad():\n        act = actor.sample(obs)[0]\n",
        "    with torch.no_grad():\n        act = actor.act(obs)\n",
    ),
    ("V(s'): entropy term dropped", "return q_next - alpha * logp_next", "return q_next"),
    (
        "Polyak: 1 - tau",
        "torch._foreach_lerp_(run.target_params, run.critic_params, args.tau)",
        "torch._foreach_lerp_(run.target_params, run.critic_params, 1 - args.tau)",
    ),
    (
        "actor loss: sign of Q flipped",
        "return (alpha * logp - q_pi).mean()",
        "return (alpha * logp + q_pi).mean()",
    ),
    (
        "REINFORCE: detach removed",
        "return (advantage.detach() * log_prob).mean()",
        "return (advantage * log_prob).mean()",
    ),
    (
        "penalty: hinge target ignored",
        "return F.relu(grad_inf_norm - target).pow(2).mean()",
        "return F.relu(grad_inf_norm).pow(2).mean()",
    ),
    (
        "actor loss: sampled action detached from Q",
        "q = critic(obs, actions).min(0).values",
        "q = critic(obs, actions.detach()).min(0).values",
    ),
    (
        "adversarial phase: reads the target critic",
        "run.dynamics, run.actor, run.critic,",
        "run.dynamics, run.actor, run.critic_target,",
    ),
    (
        "model step: NLL dropped",
        'model_loss = terms["adversarial"] + terms["model_nll"] + terms["model_decay"]',
        'model_loss = terms["adversarial"] + terms["model_decay"]',
    ),
    (
        "model step: weight decay dropped",
        'model_loss = terms["adversarial"] + terms["model_nll"] + terms["model_decay"]',
        'model_loss = terms["adversarial"] + terms["model_nll"]',
    ),
    (
        "model step: adversarial term dropped",
        'model_loss = terms["adversarial"] + terms["model_nll"] + terms["model_decay"]',
        'model_loss = terms["model_nll"] + terms["model_decay"]',
    ),
    ("rollouts: the policy's mean", "lambda o: run.actor.sample(o)[0],", "run.actor.act,"),
]

IRMIRL_BREAKS = [
    (
        "actor step: reads the target critic",
        "policy_loss_terms, args.compile)(\n        run.actor, run.critic,",
        "policy_loss_terms, args.compile)(\n        run.actor, run.critic_target,",
    ),
    (
        "penalty, written-out gradient (--compile): a layer's SiLU slope dropped",
        "grad = torch.bmm(grad, layer.weight.transpose(1, 2)) * slope",
        "grad = torch.bmm(grad, layer.weight.transpose(1, 2))",
        "common.py",
    ),
    (
        "penalty, written-out gradient (--compile): silu' taken as sigmoid",
        "slopes.append(s * (1 + h[..., :rows, :] * (1 - s)))",
        "slopes.append(s)",
        "common.py",
    ),
    (
        "V(s') from the online critic",
        "q_next = critic_target(td_next, next_actions)",
        "q_next = critic(td_next, next_actions)",
    ),
    (
        "TD rows: expert only",
        "td_expert, td_rollout = td_batch if separate else (expert, rollout)",
        "td_expert, td_rollout = td_batch if separate else (expert, expert)",
    ),
    (
        "TD: gamma dropped",
        "td_regulariser(q_td, v_next, args.gamma, args.td_weight)",
        "td_regulariser(q_td, v_next, 1.0, args.td_weight)",
    ),
    (
        "TD: beta ignored",
        "td_regulariser(q_td, v_next, args.gamma, args.td_weight)",
        "td_regulariser(q_td, v_next, args.gamma, 1.0)",
    ),
    (
        "contrast: sign flipped",
        "return (q_learner.mean(-1) - q_expert.mean(-1)).mean()",
        "return (q_expert.mean(-1) - q_learner.mean(-1)).mean()",
    ),
    (
        "contrast: zeroed in the critic",
        '"contrastive": contrastive_loss(q_expert, q_rollout),',
        '"contrastive": 0 * contrastive_loss(q_expert, q_rollout),',
    ),
    (
        "online Q clipped again",
        "    q = critic(obs, act)\n",
        "    q = critic(obs, act).clamp(-args.q_clip, args.q_clip)\n",
    ),
    ("advantage: baseline dropped", "return gamma * q_next - q", "return gamma * q_next"),
    ("advantage: gamma dropped", "return gamma * q_next - q", "return q_next - q"),
    (
        "penalty: rollout rows only",
        "norm = torch.maximum(grad_obs[:, :n].abs().amax(-1), grad_act[:, :n].abs().amax(-1))",
        "norm = torch.maximum(grad_obs[:, n_expert:n].abs().amax(-1), grad_act[:, "
        "n_expert:n].abs().amax(-1))",
    ),
    (
        "penalty: out of the graph (no double backward)",
        "(q[:, :n].sum(), (obs, act), create_graph=True)",
        "(q[:, :n].sum(), (obs, act), create_graph=False)",
    ),
    (
        "penalty left out while one row is past the hinge (any taken as all)",
        "return bool((norm.detach() > target).any())",
        "return bool((norm.detach() > target).all())",
        "common.py",
    ),
    (
        "penalty left out against the wrong hinge",
        "if common.penalty_is_backpropagated(norm, args.gp_target, explicit_grad):",
        "if common.penalty_is_backpropagated(norm, 1000 * args.gp_target, explicit_grad):",
    ),
    (
        "penalty: heads share one input (their gradients summed)",
        "obs, act = (x.expand(heads, -1, -1).clone().requires_grad_(True) for x in (obs, act))",
        "obs, act = (x.clone().requires_grad_(True) for x in (obs, act))",
    ),
    (
        "kappa: inverted",
        "from_expert = torch.rand(n, device=device) < expert_ratio",
        "from_expert = torch.rand(n, device=device) > expert_ratio",
        "common.py",
    ),
    (
        "kappa: flag not wired",
        "return common.mixed_start_states(expert, subopt, n, args.expert_ratio, "
        "args.expert_ratio_mode)",
        "return common.mixed_start_states(expert, subopt, n, 0.5, args.expert_ratio_mode)",
    ),
    (
        "REINFORCE: no 1/(obs_dim+1)",
        "scale = args.adv_weight / (obs_dim + 1) if args.adv_dim_scale else args.adv_weight",
        "scale = args.adv_weight",
    ),
    ("model NLL summed over elites", '"mean" if only_elites else "sum"', '"sum"'),
    (
        "advantage: --adv-q-clip ignored",
        "        if args.adv_q_clip:\n",
        "        if False:\n",
    ),
]

RMIRL_BREAKS = [
    (
        "actor step: reads the target critic",
        "policy_loss_terms(run.actor, run.critic,",
        "policy_loss_terms(run.actor, run.critic_target,",
    ),
    (
        "reward contrast: sign flipped",
        "return r_rollout.mean() - r_expert.mean()",
        "return r_expert.mean() - r_rollout.mean()",
    ),
    (
        "reward: clip not applied",
        "return reward_net(obs, act)[0].clamp(-clip, clip)",
        "return reward_net(obs, act)[0]",
    ),
    (
        "penalty: at rollout rows, not interpolates",
        "return u * x_expert + (1 - u) * x_rollout",
        "return x_rollout",
    ),
    (
        "penalty: out of the graph (no double backward)",
        "(obs_hat, act_hat), create_graph=True)",
        "(obs_hat, act_hat), create_graph=False)",
    ),
    (
        "penalty: L-inf over states only",
        "norm = torch.maximum(grad_obs.abs().amax(-1), grad_act.abs().amax(-1))",
        "norm = grad_obs.abs().amax(-1)",
    ),
    (
        "penalty: weight dropped",
        '+ args.gp_weight * terms["reward_gradient_penalty"]',
        '+ terms["reward_gradient_penalty"]',
    ),
    (
        "L2: factor 1/2 dropped",
        "return sum(p.pow(2).sum() for p in params) / 2",
        "return sum(p.pow(2).sum() for p in params)",
    ),
    ("TD target: reward dropped", "return reward + gamma * v_next", "return gamma * v_next"),
    ("TD target: gamma dropped", "return reward + gamma * v_next", "return reward + v_next"),
    (
        "TD target: clip removed",
        "v_next = soft_value(q_next.clamp(-q_clip, q_clip), logp_next, alpha)",
        "v_next = soft_value(q_next, logp_next, alpha)",
    ),
    (
        "V(s') from the online critic",
        'q_next = critic_target(batch["next_observations"], next_act).min(0).values',
        'q_next = critic(batch["next_observations"], next_act).min(0).values',
    ),
    (
        "V(s'): max over heads",
        'q_next = critic_target(batch["next_observations"], next_act).min(0).values',
        'q_next = critic_target(batch["next_observations"], next_act).max(0).values',
    ),
    (
        "terminals: --use-terminals ignored",
        'not_done = 1 - batch["terminals"] if args.use_terminals else None',
        "not_done = None",
    ),
    (
        "alpha loss: sign flipped",
        "return -(log_alpha.exp() * (logp.detach() + target_entropy)).mean()",
        "return (log_alpha.exp() * (logp.detach() + target_entropy)).mean()",
    ),
    (
        "alpha loss: detach removed",
        "return -(log_alpha.exp() * (logp.detach() + target_entropy)).mean()",
        "return -(log_alpha.exp() * (logp + target_entropy)).mean()",
    ),
    (
        "advantage: reward dropped",
        "return reward + gamma * v_next - q",
        "return gamma * v_next - q",
    ),
    (
        "advantage: baseline dropped",
        "return reward + gamma * v_next - q",
        "return reward + gamma * v_next",
    ),
    (
        "advantage: gamma dropped",
        "return reward + gamma * v_next - q",
        "return reward + v_next - q",
    ),
    (
        "advantage: not standardised",
        "return ((advantage - advantage.mean()) / (advantage.std() + 1e-6)).clamp(-clip, clip)",
        "return (advantage - advantage.mean()).clamp(-clip, clip)",
    ),
    (
        "REINFORCE: no 1/(obs_dim+1)",
        "weight = args.adv_weight / (obs.shape[1] + 1 if args.adv_dim_scale else 1)",
        "weight = args.adv_weight",
    ),
    (
        "model NLL summed over elites",
        'model.max_logvar, model.min_logvar, "mean"',
        'model.max_logvar, model.min_logvar, "sum"',
    ),
    (
        "kappa: inverted",
        "from_expert = torch.rand(n, device=device) < expert_ratio",
        "from_expert = torch.rand(n, device=device) > expert_ratio",
        "common.py",
    ),
]

RECOIL_BREAKS = [
    (
        "batches: expert and offline sources swapped",
        "expert = common.sample_batch(run.expert, args.batch_size, run.generator, BATCH_KEYS)\n"
        "    offline = common.sample_batch(run.offline, args.batch_size, run.generator, "
        "BATCH_KEYS)",
        "expert = common.sample_batch(run.offline, args.batch_size, run.generator, BATCH_KEYS)\n"
        "    offline = common.sample_batch(run.expert, args.batch_size, run.generator, BATCH_KEYS)",
    ),
    (
        "batches: offline batch from the expert data",
        "offline = common.sample_batch(run.offline, args.batch_size, run.generator, BATCH_KEYS)",
        "offline = common.sample_batch(run.expert, args.batch_size, run.generator, BATCH_KEYS)",
    ),
]

IBC_BREAKS = [
    (
        "uniform negatives: setup builds the box [0, 1]^d",
        "run.bounds = (-torch.ones(act_dim, device=device), torch.ones(act_dim, device=device))",
        "run.bounds = (torch.zeros(act_dim, device=device), torch.ones(act_dim, device=device))",
    ),
    (
        "uniform negatives: train_step ignores run.bounds (batch range)",
        "run.energy, run.actor, batch, run.bounds, args, run.generator",
        'run.energy, run.actor, batch, (batch["actions"].amin(0), batch["actions"].amax(0)), args, '
        "run.generator",
    ),
    (
        "actor loss: sampled action detached from the energy",
        "return actor_loss(energy(net, obs, actions, args), logp, alpha), logp",
        "return actor_loss(energy(net, obs, actions.detach(), args), logp, alpha), logp",
    ),
    (
        "auto-alpha: target entropy +act_dim",
        "run.target_entropy = -float(act_dim)",
        "run.target_entropy = float(act_dim)",
    ),
    (
        "auto-alpha: target entropy -act_dim / 2",
        "run.target_entropy = -float(act_dim)",
        "run.target_entropy = -float(act_dim) / 2",
    ),
]

# the dynamics ensemble of irmirl.py and rmirl.py, in common.py
DYNAMICS_BREAKS = [
    (
        "decay: dropped from pretraining",
        "            loss = loss + model.decay_loss()\n",
        "            loss = loss\n",
    ),
    (
        "pretraining NLL summed over members",
        'mean, logvar, target[idx], model.max_logvar, model.min_logvar, "mean"',
        'mean, logvar, target[idx], model.max_logvar, model.min_logvar, "sum"',
    ),
    (
        "decay: MBPO's 1e-4 on the output layer",
        "DYNAMICS_WEIGHT_DECAYS = (2.5e-5, 5e-5, 7.5e-5, 7.5e-5)",
        "DYNAMICS_WEIGHT_DECAYS = (2.5e-5, 5e-5, 7.5e-5, 1e-4)",
    ),
    (
        "decay: factor 1/2 dropped",
        "c * layer.weight.pow(2).sum() / 2\n",
        "c * layer.weight.pow(2).sum()\n",
    ),
    (
        "log-variance bounds: the old -10 / 0.5",
        "LOGVAR_BOUNDS_INIT = (math.log(0.04**2), math.log(1.6**2))",
        "LOGVAR_BOUNDS_INIT = (-10.0, 0.5)",
    ),
    (
        "epoch: one pass whatever epoch_steps",
        "steps = epoch_steps or -(-train.numel() // batch_size)",
        "steps = -(-train.numel() // batch_size)",
    ),
]

# the loops around the losses (tests/test_loops.py): which rows, states, rates, clips, periods
# and restarts each line of train_step feeds the loss it calls; checked against the loop tests
SHARED_LOOP_BREAKS = [
    (
        "rollouts: refreshed one step late (at step % rollout_every)",
        "if (step - 1) % args.rollout_every == 0 or run.rollout_buffer.size == 0:",
        "if step % args.rollout_every == 0 or run.rollout_buffer.size == 0:",
    ),
    (
        "adversarial phase: one step early",
        "if step % args.adv_every == 0 and args.adv_steps > 0:",
        "if (step - 1) % args.adv_every == 0 and args.adv_steps > 0:",
    ),
]
IRMIRL_LOOP_BREAKS = [
    (
        "expert pairs from the offline data",
        "expert = common.sample_batch(run.expert, half, run.generator, BATCH_KEYS)",
        "expert = common.sample_batch(run.subopt, half, run.generator, BATCH_KEYS)",
    ),
    (
        "learner pairs from the offline data, not the rollout buffer",
        "rollout = run.rollout_buffer.sample(half, run.generator)",
        "rollout = common.sample_batch(run.subopt, half, run.generator, BATCH_KEYS)",
    ),
    (
        "separate TD batch: the contrast's rows again",
        "        td_batch = (\n            common.sample_batch(run.expert, half, run.generator, "
        "BATCH_KEYS),\n            run.rollout_buffer.sample(half, run.generator),\n        )",
        "        td_batch = (expert, rollout)",
    ),
    (
        "actor: expert states only",
        'policy_obs = torch.cat([expert["observations"], rollout["observations"]])',
        'policy_obs = torch.cat([expert["observations"], expert["observations"]])',
    ),
    (
        "critic rate: the schedule one step late",
        'group["lr"] = critic_lr(step, args)',
        'group["lr"] = critic_lr(step - 1, args)',
    ),
    (
        "critic rate: never annealed",
        'group["lr"] = critic_lr(step, args)',
        'group["lr"] = args.critic_lr',
    ),
    (
        "critic step: the actor's clip",
        'optimizer_step(run.critic_opt, terms["critic_total"], run.critic_params, args.grad_clip)',
        'optimizer_step(run.critic_opt, terms["critic_total"], run.critic_params, '
        "args.actor_grad_clip)",
    ),
    (
        "actor step: the critic's clip",
        "optimizer_step(run.actor_opt, loss_actor, run.actor_params, args.actor_grad_clip)",
        "optimizer_step(run.actor_opt, loss_actor, run.actor_params, args.grad_clip)",
    ),
    (
        "model step: unclipped",
        "optimizer_step(run.dynamics_opt, model_loss, params, args.grad_clip)",
        "optimizer_step(run.dynamics_opt, model_loss, params)",
    ),
    (
        "model step: fitted to the expert data, not D^ES",
        "data = common.sample_batch(run.model_data, args.adv_batch_size, run.generator)",
        "data = common.sample_batch(run.expert, args.adv_batch_size, run.generator)",
    ),
    (
        "adversarial restart: no age rule",
        "restart = (next_obs.abs() > args.obs_limit).any(-1) | (age >= args.rollout_length)",
        "restart = (next_obs.abs() > args.obs_limit).any(-1)",
    ),
    (
        "adversarial restart: no obs-limit rule",
        "restart = (next_obs.abs() > args.obs_limit).any(-1) | (age >= args.rollout_length)",
        "restart = age >= args.rollout_length",
    ),
    (
        "adversarial restart: rows go on from their last state",
        "obs = torch.where(restart[:, None], start_states(run, args, args.adv_batch_size), "
        "next_obs)",
        "obs = next_obs",
    ),
    (
        "adversarial restart: age not reset",
        "age = torch.where(restart, torch.zeros_like(age), age)",
        "age = age",
    ),
]
RMIRL_LOOP_BREAKS = [
    (
        "policy batch: offline part from the expert data",
        "data = common.sample_batch(run.policy_data, n_data, run.generator, BATCH_KEYS)",
        "data = common.sample_batch(run.expert, n_data, run.generator, BATCH_KEYS)",
    ),
    (
        "policy batch: rollout part from the offline data",
        "rollout = run.rollout_buffer.sample(args.batch_size - n_data, run.generator)",
        "rollout = common.sample_batch(run.policy_data, args.batch_size - n_data, run.generator, "
        "BATCH_KEYS)",
    ),
    (
        "actor: offline states only",
        'policy_loss_terms(run.actor, run.critic, batch["observations"], alpha)',
        'policy_loss_terms(run.actor, run.critic, batch["observations"][: batch["n_data"]], alpha)',
    ),
    (
        "reward step: one step early",
        "if step % args.reward_every == 0:",
        "if (step - 1) % args.reward_every == 0:",
    ),
    (
        "reward step: expert pairs from the offline data",
        "expert = common.sample_batch(run.expert, args.reward_batch_size, run.generator)",
        "expert = common.sample_batch(run.subopt, args.reward_batch_size, run.generator)",
    ),
    (
        "reward step: learner pairs from the offline data",
        "rollout = run.rollout_buffer.sample(args.reward_batch_size, run.generator)",
        "rollout = common.sample_batch(run.subopt, args.reward_batch_size, run.generator)",
    ),
    (
        "reward step: unclipped",
        'optimizer_step(run.reward_opt, terms["reward_total"], run.reward_params, args.grad_clip)',
        'optimizer_step(run.reward_opt, terms["reward_total"], run.reward_params)',
    ),
    (
        "temperature: the actor's rate",
        "run.alpha_opt = torch.optim.Adam(run.log_alpha.parameters(), lr=args.alpha_lr, **adam)",
        "run.alpha_opt = torch.optim.Adam(run.log_alpha.parameters(), lr=args.actor_lr, **adam)",
    ),
    (
        "adversarial restart: no whole-batch restart",
        "if (i + 1) % args.adv_rollout_length == 0:",
        "if False:",
    ),
    (
        "adversarial restart: rows past the limit go on",
        "obs = torch.where(restart[:, None], start_states(run, args, n), next_obs)",
        "obs = next_obs",
    ),
    (
        "model step: fitted to the expert data, not D^ES",
        "data = common.sample_batch(run.model_data, n, run.generator)",
        "data = common.sample_batch(run.expert, n, run.generator)",
    ),
]
RECOIL_LOOP_BREAKS = RECOIL_BREAKS + [
    (
        "actor step: unclipped",
        "optimizer_step(run.actor_opt, loss_actor, run.actor_params, args.grad_clip)",
        "optimizer_step(run.actor_opt, loss_actor, run.actor_params)",
    ),
    (
        "actor: the critic's rate",
        "run.actor_opt = torch.optim.Adam(run.actor.parameters(), lr=args.actor_lr, **adam)",
        "run.actor_opt = torch.optim.Adam(run.actor.parameters(), lr=args.critic_lr, **adam)",
    ),
]
IBC_LOOP_BREAKS = [
    (
        "energy step: unclipped",
        'run.energy_opt, terms["energy_total"], run.energy_params, args.grad_clip',
        'run.energy_opt, terms["energy_total"], run.energy_params',
    ),
    (
        "energy: the actor's rate",
        "run.energy_opt = torch.optim.Adam(run.energy.parameters(), lr=args.energy_lr, **adam)",
        "run.energy_opt = torch.optim.Adam(run.energy.parameters(), lr=args.actor_lr, **adam)",
    ),
]
COMMON_LOOP_BREAKS = [
    (
        "minibatch: a fresh index per column (pairs torn apart)",
        "return {k: tensors[k][idx] for k in keys}",
        "return {k: tensors[k][torch.randperm(first.shape[0], device=first.device)[:batch_size]] "
        "for k in keys}",
    ),
]

BREAKS = {
    "dynamics": DYNAMICS_BREAKS,
    "irmirl": IRMIRL_BREAKS + SHARED_BREAKS,
    "rmirl": RMIRL_BREAKS + SHARED_BREAKS,
    "recoil": RECOIL_BREAKS,
    "ibc": IBC_BREAKS,
    "irmirl-loop": IRMIRL_LOOP_BREAKS + SHARED_LOOP_BREAKS,
    "rmirl-loop": RMIRL_LOOP_BREAKS + SHARED_LOOP_BREAKS,
    "recoil-loop": RECOIL_LOOP_BREAKS,
    "ibc-loop": IBC_LOOP_BREAKS,
    "common-loop": COMMON_LOOP_BREAKS,
}
# the file each set of breaks edits (default: <name>.py)
SOURCE = {
    "dynamics": "common.py",
    **{f"{name}-loop": f"{name}.py" for name in ("irmirl", "rmirl", "recoil", "ibc", "common")},
}
# the test files each set runs: the model-based scripts' dynamics ensemble is tested in its own file
TESTS = {
    "dynamics": ["tests/test_dynamics.py", "tests/test_irmirl.py", "tests/test_rmirl.py"],
    "irmirl": ["tests/test_irmirl.py", "tests/test_dynamics.py"],
    "rmirl": ["tests/test_rmirl.py", "tests/test_dynamics.py"],
    **{f"{name}-loop": ["tests/test_loops.py"] for name in ("irmirl", "rmirl", "recoil", "ibc")},
    "common-loop": ["tests/test_loops.py"],
}


def source_file(name):
    return SOURCE.get(name, f"{name}.py")


SELECT = (
    "not golden and not smoke and not dynamics_path and not non_finite and not benchmark "
    "and not bad_flags"
)


def main():
    if len(sys.argv) not in (2, 3) or sys.argv[1] not in BREAKS:
        sys.exit(
            f"usage: python tools/break_losses.py {{{','.join(BREAKS)}}} [WORD: only "
            "the breaks naming it]"
        )
    script, word = sys.argv[1], (sys.argv[2:] or [""])[0]
    with tempfile.TemporaryDirectory() as tmp:
        copy = pathlib.Path(tmp)
        for path in ROOT.glob("*.py"):
            shutil.copy(path, copy)
        shutil.copytree(ROOT / "tests", copy / "tests")
        shutil.copytree(ROOT / "tools", copy / "tools")
        shutil.copy(ROOT / "pyproject.toml", copy)
        print("| break | tests that fail |\n|---|---|")
        for name, old, new, *file in [b for b in BREAKS[script] if word in b[0]]:
            # a break names its file where its code lives in common.py (the script calls it)
            target = copy / (file[0] if file else source_file(script))
            source = target.read_text()
            if old not in source:
                sys.exit(
                    f"error: the source of '{name}' is no longer in {target.name}; update "
                    "tools/break_losses.py"
                )
            target.write_text(source.replace(old, new, 1))
            cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--tb=no", "-rf",
                   *TESTS.get(script, [f"tests/test_{script}.py"]), "-k", SELECT]  # fmt: skip
            out = subprocess.run(cmd, cwd=copy, capture_output=True, text=True).stdout
            target.write_text(source)
            failed = sorted(
                {
                    line.split("::")[1].split(" ")[0].split("[")[0]
                    for line in out.splitlines()
                    if line.startswith("FAILED")
                }
            )
            print(
                f"| {name} | {', '.join(f'`{f}`' for f in failed) or '**not caught**'} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
