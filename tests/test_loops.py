"""The loops around the losses: what each line of Algorithm 1, as each script's train_step runs
it, feeds the loss it calls. The loss functions have tests of their own (tests/test_<script>.py);
these watch the real loop on small real data (conftest's hopper files) through spies on the
functions train_step calls, and assert, per line: the buffer each batch comes from (expert,
offline or rollout rows, whole rows), the states the actor is handed, the learning rate each
optimizer holds when it steps at step t, the gradient norm each optimizer step sees after its
clip, the periods of the rollout, adversarial and reward phases, and which adversarial rows
restart, and from where. tools/break_losses.py's "loop" breaks name what each test catches.
"""

import math

import pytest
import torch
from test_scripts import argv

import common
import ibc
import irmirl
import recoil
import rmirl


# ---------------------------------------------------------------- helpers
def rows(batch, keys):
    """A batch's (observation, action, next observation, ...) rows as one matrix."""
    return torch.cat([batch[k].reshape(batch[k].shape[0], -1) for k in keys], 1)


def share_in(x, source):
    """The share of the rows of x that are rows of `source`, whole rows (every column at once)."""
    return (x[:, None, :] == source[None, :, :]).all(-1).any(-1).float().mean().item()


def buffer_rows(buffer, keys):
    return rows({k: buffer.data[k][: buffer.size] for k in keys}, keys)


class Steps:
    """A spy on a script's optimizer_step: per call, the train_step it came from, the optimizer,
    the learning rate it held, the max norm it was given, and the norm of the gradient the
    optimizer stepped with (after the clip)."""

    def __init__(self, script, monkeypatch):
        self.calls, self.step = [], 0
        original = common.optimizer_step

        def spy(optimizer, loss, params, max_grad_norm=0.0):
            lr = optimizer.param_groups[0]["lr"]
            before = original(optimizer, loss, params, max_grad_norm)
            grads = [p.grad for p in params if p.grad is not None]
            seen = torch.linalg.vector_norm(
                torch.stack([torch.linalg.vector_norm(g) for g in grads])
            )
            self.calls.append({
                "step": self.step, "optimizer": optimizer, "lr": lr, "max_norm": max_grad_norm,
                "before": before.item(), "seen": seen.item(),
            })  # fmt: skip
            return before

        monkeypatch.setattr(common, "optimizer_step", spy)

    def of(self, optimizer):
        return [c for c in self.calls if c["optimizer"] is optimizer]


def spy_on(script, name, monkeypatch, record):
    """Record the arguments (and result) of each call of script.<name>."""
    original = getattr(script, name)

    def spy(*a, **k):
        out = original(*a, **k)
        record.append({"args": a, "out": out})
        return out

    monkeypatch.setattr(script, name, spy)


def make_run(script, hopper_files, tmp_path, *extra):
    args = script.parse_args(argv(script.__name__, hopper_files, tmp_path / "o", tmp_path, *extra))
    run = script.setup(args)
    if hasattr(run, "dynamics"):  # an untrained model: give it the data's scale of steps
        delta = run.model_data["next_observations"] - run.model_data["observations"]
        run.dynamics.delta_std.copy_(delta.std(0))
    return run, args


def train(script, run, args, steps, tracker=None, first=1):
    means = common.RunningMeans(0)
    for step in range(first, first + steps):
        if tracker is not None:
            tracker.step = step
        if script in (recoil, ibc):
            script.train_step(run, args, means)
        else:
            script.train_step(run, args, step, means)


KEYS = ("observations", "actions", "next_observations", "terminals")
MODEL_KEYS = ("observations", "actions", "next_observations")


# ================================================================ i-RMIRL (Algorithm 1)
@pytest.mark.parametrize("script", [irmirl, rmirl], ids=["irmirl", "rmirl"])
def test_line2_rollouts_refresh_every_rollout_every_steps_from_the_first(
    script, hopper_files, tmp_path, monkeypatch
):
    run, args = make_run(script, hopper_files, tmp_path, "--rollout-every", "4")
    calls, steps = [], Steps(script, monkeypatch)
    original = script.refresh_rollouts

    def spy(run, args):
        calls.append(steps.step)
        return original(run, args)

    monkeypatch.setattr(script, "refresh_rollouts", spy)
    train(script, run, args, 13, steps)
    assert calls == [1, 5, 9, 13]


@pytest.mark.parametrize("separate", [False, True])
def test_irmirl_lines3_4_expert_pairs_from_d_e_and_learner_pairs_from_the_rollout_buffer(
    hopper_files, tmp_path, monkeypatch, separate
):
    """The contrast's first half is whole rows of D^E (the 10 expert trajectories), its second
    whole rows of the rollout buffer (never the offline data); so is the release's separate TD
    batch, a second draw."""
    extra = ("--separate-td-batch",) if separate else ()
    run, args = make_run(irmirl, hopper_files, tmp_path, *extra)
    seen = []
    spy_on(irmirl, "critic_loss_terms", monkeypatch, seen)
    train(irmirl, run, args, 3)
    expert_rows, buffer = rows(run.expert, KEYS), buffer_rows(run.rollout_buffer, KEYS)
    subopt_rows = rows(run.subopt, KEYS)
    for call in seen:
        _, _, _, expert, rollout, _, td = call["args"]
        assert expert["observations"].shape[0] == args.batch_size // 2
        assert rollout["observations"].shape[0] == args.batch_size // 2
        assert share_in(rows(expert, KEYS), expert_rows) == 1.0
        assert share_in(rows(expert, KEYS), subopt_rows) == 0.0
        assert share_in(rows(rollout, KEYS), buffer) == 1.0
        if separate:
            td_expert, td_rollout = td
            assert share_in(rows(td_expert, KEYS), expert_rows) == 1.0
            assert share_in(rows(td_rollout, KEYS), buffer) == 1.0
            assert not torch.equal(td_expert["observations"], expert["observations"])
        else:
            assert td is None


def test_irmirl_line5_the_actor_is_handed_the_critic_batchs_expert_and_rollout_states(
    hopper_files, tmp_path, monkeypatch
):
    run, args = make_run(irmirl, hopper_files, tmp_path)
    critic_calls, actor_calls = [], []
    spy_on(irmirl, "critic_loss_terms", monkeypatch, critic_calls)
    spy_on(irmirl, "policy_loss_terms", monkeypatch, actor_calls)
    train(irmirl, run, args, 3)
    for c, a in zip(critic_calls, actor_calls, strict=True):
        expert, rollout = c["args"][3], c["args"][4]
        states = torch.cat([expert["observations"], rollout["observations"]])
        assert torch.equal(a["args"][2], states)


def test_irmirl_line5_the_critic_steps_at_the_cosine_rate_of_step_t_the_others_at_theirs(
    hopper_files, tmp_path, monkeypatch
):
    """Appendix C: the critic's rate falls from --critic-lr to --critic-lr-min along a half cosine
    over --critic-lr-anneal-epochs epochs (here 5 of 2 steps), then stays there; at step t the
    optimizer holds the rate of step t (the first step is already t = 1). The actor and the model
    keep their constant rates."""
    flags = ("--steps-per-epoch", "2", "--critic-lr-anneal-epochs", "5", "--critic-lr", "1e-3",
             "--critic-lr-min", "1e-5", "--adv-every", "3")  # fmt: skip
    run, args = make_run(irmirl, hopper_files, tmp_path, *flags)
    steps = Steps(irmirl, monkeypatch)
    train(irmirl, run, args, 14, steps)
    critic = {c["step"]: c["lr"] for c in steps.of(run.critic_opt)}
    assert sorted(critic) == list(range(1, 15))
    for t, lr in critic.items():
        assert lr == pytest.approx(irmirl.critic_lr(t, args), rel=1e-12)
    assert critic[1] < 1e-3 and critic[1] == pytest.approx(1e-5 + 0.5 * (1e-3 - 1e-5) * (
        1 + math.cos(math.pi / 10)))  # fmt: skip
    assert critic[5] == pytest.approx((1e-3 + 1e-5) / 2)  # half way: the cosine's mid-point
    assert all(critic[t] >= critic[t + 1] for t in range(1, 14))
    assert all(critic[t] == pytest.approx(1e-5) for t in range(10, 15))
    assert {c["lr"] for c in steps.of(run.actor_opt)} == {args.actor_lr}
    model = steps.of(run.dynamics_opt)
    assert len(model) == 4 * args.adv_steps and {c["lr"] for c in model} == {args.dynamics_lr}


@pytest.mark.parametrize("which", ["critic_and_model", "actor"])
def test_irmirl_each_optimizer_step_sees_its_clipped_gradient(
    hopper_files, tmp_path, monkeypatch, which
):
    """--grad-clip bounds the norm of the critic's and the model's gradient at each step; the
    actor's is --actor-grad-clip's (off by default, as the release's i-RMIRL)."""
    flags = ("--grad-clip", "1e-3", "--adv-every", "2") if which != "actor" else (
        "--actor-grad-clip", "1e-3")  # fmt: skip
    run, args = make_run(irmirl, hopper_files, tmp_path, *flags)
    steps = Steps(irmirl, monkeypatch)
    train(irmirl, run, args, 4, steps)
    clipped = (run.critic_opt, run.dynamics_opt) if which != "actor" else (run.actor_opt,)
    free = (run.actor_opt,) if which != "actor" else (run.critic_opt, run.dynamics_opt)
    for opt in clipped:
        calls = steps.of(opt)
        assert calls and all(c["before"] > 1e-3 for c in calls)  # the clip had work to do
        assert all(c["seen"] <= 1e-3 * (1 + 1e-4) for c in calls)
    for opt in free:
        for c in steps.of(opt):
            assert c["seen"] == pytest.approx(c["before"], rel=1e-5)
            assert c["seen"] > 1e-3 * 10


@pytest.mark.parametrize("script", [irmirl, rmirl], ids=["irmirl", "rmirl"])
def test_lines6_8_an_adversarial_phase_every_adv_every_steps_of_adv_steps_model_steps(
    script, hopper_files, tmp_path, monkeypatch
):
    run, args = make_run(script, hopper_files, tmp_path, "--adv-every", "3", "--adv-steps", "2")
    steps = Steps(script, monkeypatch)
    train(script, run, args, 10, steps)
    assert [c["step"] for c in steps.of(run.dynamics_opt)] == [3, 3, 6, 6, 9, 9]


def adversarial_trace(script, run, args, monkeypatch, *phase_args):
    """One adversarial phase; per model step, the states it started from and the model's
    next states, and the D^ES batch it was fitted to."""
    seen = []
    spy_on(script, "adversarial_loss_terms", monkeypatch, seen)
    script.adversarial_phase(run, args, *phase_args)
    monkeypatch.undo()
    obs_arg = 4 if script is rmirl else 3
    return [
        {"obs": c["args"][obs_arg], "data": c["args"][obs_arg + 1], "next": c["out"][1]}
        for c in seen
    ]


def start_state_rows(run):
    return torch.cat([run.expert["observations"], run.subopt["observations"]])


def test_irmirl_line7_the_model_is_fitted_to_whole_rows_of_d_es(
    hopper_files, tmp_path, monkeypatch
):
    """D^ES = the 10 expert trajectories and the suboptimal data: the batches are whole rows of
    it, mostly suboptimal ones here (120 expert rows beside 1500)."""
    run, args = make_run(irmirl, hopper_files, tmp_path)
    source = rows(run.model_data, MODEL_KEYS)
    batches = torch.cat(
        [rows(s["data"], MODEL_KEYS) for s in adversarial_trace(irmirl, run, args, monkeypatch)]
    )
    assert share_in(batches, source) == 1.0
    assert share_in(batches, rows(run.subopt, MODEL_KEYS)) > 0.5


def test_irmirl_adversarial_rows_restart_alone_at_the_limit_or_after_rollout_length_steps(
    hopper_files, tmp_path, monkeypatch
):
    """Each branched rollout row goes on from the model's next state until it passes the obs
    limit or has taken --rollout-length steps; then it alone restarts from D^ES_kappa."""
    flags = ("--adv-steps", "9", "--rollout-length", "3", "--obs-limit", "2.5")
    run, args = make_run(irmirl, hopper_files, tmp_path, *flags)
    trace = adversarial_trace(irmirl, run, args, monkeypatch)
    starts = start_state_rows(run)
    assert share_in(trace[0]["obs"], starts) == 1.0
    age = torch.zeros(args.adv_batch_size)
    restarted = {"limit": 0, "age": 0}
    for before, after in zip(trace[:-1], trace[1:]):
        age += 1
        at_limit = (before["next"].abs() > args.obs_limit).any(-1)
        old = age >= args.rollout_length
        restart = at_limit | old
        assert torch.equal(after["obs"][~restart], before["next"][~restart])
        assert share_in(after["obs"][restart], starts) == 1.0
        restarted["limit"] += int((at_limit & ~old).sum())
        restarted["age"] += int(old.sum())
        age[restart] = 0
    assert restarted["limit"] > 0 and restarted["age"] > 0  # both rules were exercised


# ================================================================ RMIRL
def test_rmirl_policy_batch_is_offline_rows_then_rollout_rows_for_critic_and_actor(
    hopper_files, tmp_path, monkeypatch
):
    run, args = make_run(rmirl, hopper_files, tmp_path)
    critic_calls, actor_calls = [], []
    spy_on(rmirl, "critic_loss_terms", monkeypatch, critic_calls)
    spy_on(rmirl, "policy_loss_terms", monkeypatch, actor_calls)
    train(rmirl, run, args, 3)
    data, buffer = rows(run.policy_data, KEYS), buffer_rows(run.rollout_buffer, KEYS)
    n_data = round(args.batch_size * args.data_ratio)
    for c, a in zip(critic_calls, actor_calls, strict=True):
        batch = c["args"][4]
        assert batch["n_data"] == n_data and batch["observations"].shape[0] == args.batch_size
        both = rows(batch, KEYS)
        assert share_in(both[:n_data], data) == 1.0
        assert share_in(both[n_data:], buffer) == 1.0
        assert torch.equal(a["args"][2], batch["observations"])  # the actor's states


def test_rmirl_reward_step_every_reward_every_steps_on_expert_pairs_against_rollout_rows(
    hopper_files, tmp_path, monkeypatch
):
    run, args = make_run(rmirl, hopper_files, tmp_path, "--reward-every", "3")
    seen = []
    spy_on(rmirl, "reward_loss_terms", monkeypatch, seen)
    steps = Steps(rmirl, monkeypatch)
    train(rmirl, run, args, 7, steps)
    assert [c["step"] for c in steps.of(run.reward_opt)] == [3, 6]
    expert_rows = rows(run.expert, MODEL_KEYS)
    for call in seen:
        _, expert, rollout, _ = call["args"]
        assert expert["observations"].shape[0] == args.reward_batch_size
        assert share_in(rows(expert, MODEL_KEYS), expert_rows) == 1.0
        assert (
            share_in(rows(rollout, MODEL_KEYS), buffer_rows(run.rollout_buffer, MODEL_KEYS)) == 1.0
        )


def test_rmirl_every_optimizer_steps_at_its_flags_rate_and_clip(
    hopper_files, tmp_path, monkeypatch
):
    flags = ("--grad-clip", "1e-3", "--adv-every", "2", "--reward-every", "2", "--critic-lr",
             "1e-3", "--actor-lr", "2e-4", "--alpha-lr", "5e-4", "--reward-lr", "7e-4",
             "--dynamics-lr", "3e-5")  # fmt: skip
    run, args = make_run(rmirl, hopper_files, tmp_path, *flags)
    steps = Steps(rmirl, monkeypatch)
    train(rmirl, run, args, 4, steps)
    for opt, lr in ((run.critic_opt, 1e-3), (run.actor_opt, 2e-4), (run.alpha_opt, 5e-4),
                    (run.reward_opt, 7e-4), (run.dynamics_opt, 3e-5)):  # fmt: skip
        calls = steps.of(opt)
        assert calls and {c["lr"] for c in calls} == {lr}
        assert all(c["seen"] <= 1e-3 * (1 + 1e-4) for c in calls)
        assert any(c["before"] > 1e-3 for c in calls)


def test_rmirl_adversarial_batch_restarts_whole_every_adv_rollout_length_rows_at_the_limit(
    hopper_files, tmp_path, monkeypatch
):
    """The release's rule: rows past the obs limit restart from fresh starts; every
    --adv-rollout-length model steps the whole batch does."""
    flags = ("--adv-steps", "8", "--adv-rollout-length", "3", "--obs-limit", "2.5")
    run, args = make_run(rmirl, hopper_files, tmp_path, *flags)
    alpha = run.log_alpha.value.detach().exp()
    trace = adversarial_trace(rmirl, run, args, monkeypatch, alpha)
    starts = start_state_rows(run)
    assert share_in(trace[0]["obs"], starts) == 1.0
    for i, (before, after) in enumerate(zip(trace[:-1], trace[1:]), start=1):
        if i % args.adv_rollout_length == 0:
            assert share_in(after["obs"], starts) == 1.0
            continue
        restart = (before["next"].abs() > args.obs_limit).any(-1)
        assert torch.equal(after["obs"][~restart], before["next"][~restart])
        assert share_in(after["obs"][restart], starts) == 1.0
    batches = torch.cat([rows(s["data"], MODEL_KEYS) for s in trace])
    assert share_in(batches, rows(run.model_data, MODEL_KEYS)) == 1.0
    assert share_in(batches, rows(run.subopt, MODEL_KEYS)) > 0.5  # all of D^ES, not D^E


# ================================================================ RECOIL and IBC
def test_recoil_critic_and_actor_read_expert_rows_and_offline_rows(
    hopper_files, tmp_path, monkeypatch
):
    flags = ("--grad-clip", "1e-3", "--critic-lr", "1e-3", "--actor-lr", "2e-4")
    run, args = make_run(recoil, hopper_files, tmp_path, *flags)
    critic_calls, actor_calls = [], []
    spy_on(recoil, "critic_loss_terms", monkeypatch, critic_calls)
    spy_on(recoil, "policy_loss_terms", monkeypatch, actor_calls)
    steps = Steps(recoil, monkeypatch)
    train(recoil, run, args, 3, steps)
    keys = recoil.BATCH_KEYS
    expert_rows, offline_rows = rows(run.expert, keys), rows(run.offline, keys)
    subopt_rows = rows(run.subopt, keys)
    for c, a in zip(critic_calls, actor_calls, strict=True):
        expert, offline = c["args"][3], c["args"][4]
        assert share_in(rows(expert, keys), expert_rows) == 1.0
        assert share_in(rows(offline, keys), offline_rows) == 1.0
        # D = the suboptimal data + the expert trajectories (release): mostly suboptimal rows
        assert share_in(rows(offline, keys), subopt_rows) > 0.5
        assert a["args"][2] is expert and a["args"][3] is offline  # the actor: the same rows
    for opt, lr in ((run.critic_opt, args.critic_lr), (run.actor_opt, args.actor_lr)):
        calls = steps.of(opt)
        assert {c["lr"] for c in calls} == {lr}
        assert all(c["seen"] <= 1e-3 * (1 + 1e-4) for c in calls)


def test_ibc_actor_on_expert_states_energy_on_a_fresh_batch_of_expert_pairs(
    hopper_files, tmp_path, monkeypatch
):
    flags = ("--grad-clip", "1e-3", "--energy-lr", "1e-3", "--actor-lr", "2e-4")
    run, args = make_run(ibc, hopper_files, tmp_path, *flags)
    actor_calls, energy_calls = [], []
    spy_on(ibc, "policy_loss_terms", monkeypatch, actor_calls)
    spy_on(ibc, "energy_loss_terms", monkeypatch, energy_calls)
    steps = Steps(ibc, monkeypatch)
    train(ibc, run, args, 3, steps)
    pairs = rows(run.expert, ("observations", "actions"))
    for a, e in zip(actor_calls, energy_calls, strict=True):
        states, batch = a["args"][2], e["args"][2]
        assert share_in(states, run.expert["observations"]) == 1.0
        assert share_in(rows(batch, ("observations", "actions")), pairs) == 1.0
        assert not torch.equal(states, batch["observations"])  # a second draw
    for opt, lr in ((run.actor_opt, args.actor_lr), (run.energy_opt, args.energy_lr)):
        calls = steps.of(opt)
        assert {c["lr"] for c in calls} == {lr}
        assert all(c["seen"] <= 1e-3 * (1 + 1e-4) for c in calls)
