"""Break each term of irmirl.py on purpose and list the tests that catch it, golden file excluded.

A golden snapshot detects change, not correctness: every break below must be caught by a test
that names the math. Run from the repository root (minutes; it works on a copy of the tree):

    python tests/break_irmirl.py
"""

import pathlib
import shutil
import subprocess
import sys
import tempfile

ROOT = pathlib.Path(__file__).resolve().parents[1]
# (what is broken, the exact source text, its broken replacement)
BREAKS = [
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
    ("V(s'): entropy term dropped", "return q_next - alpha * logp_next", "return q_next"),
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
    (
        "Polyak: 1 - tau",
        "torch._foreach_lerp_(run.target_params, run.critic_params, args.tau)",
        "torch._foreach_lerp_(run.target_params, run.critic_params, 1 - args.tau)",
    ),
    ("actor loss: sign of Q flipped", "return (alpha * logp - q_pi).mean()", "return (alpha * logp + q_pi).mean()"),
    ("advantage: baseline dropped", "return gamma * q_next - q", "return gamma * q_next"),
    ("advantage: gamma dropped", "return gamma * q_next - q", "return q_next - q"),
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
        "penalty: rollout rows only",
        "norm = critic_grad_inf_norm(critic, obs[: n_expert + n_rollout], act[: n_expert + n_rollout])",
        "norm = critic_grad_inf_norm(critic, obs[n_expert : n_expert + n_rollout], "
        "act[n_expert : n_expert + n_rollout])",
    ),
    (
        "kappa: inverted",
        "from_expert = torch.rand(n, device=device) < expert_ratio",
        "from_expert = torch.rand(n, device=device) > expert_ratio",
    ),
    (
        "kappa: flag not wired",
        "return mixed_start_states(expert, subopt, n, args.expert_ratio, args.expert_ratio_mode)",
        "return mixed_start_states(expert, subopt, n, 0.5, args.expert_ratio_mode)",
    ),
    (
        "REINFORCE: no 1/(obs_dim+1)",
        "scale = args.adv_weight / (obs_dim + 1) if args.adv_dim_scale else args.adv_weight",
        "scale = args.adv_weight",
    ),
    ("model NLL summed over elites", '"mean" if only_elites else "sum"', '"sum"'),
]

SELECT = "not golden and not smoke and not dynamics_path and not non_finite and not benchmark and not bad_flags"


def main():
    with tempfile.TemporaryDirectory() as tmp:
        copy = pathlib.Path(tmp)
        for path in ROOT.glob("*.py"):
            shutil.copy(path, copy)
        shutil.copytree(ROOT / "tests", copy / "tests")
        shutil.copy(ROOT / "pyproject.toml", copy)
        source = (copy / "irmirl.py").read_text()
        print("| break | tests that fail |\n|---|---|")
        for name, old, new in BREAKS:
            if old not in source:
                sys.exit(f"error: the source of '{name}' is no longer in irmirl.py; update tests/break_irmirl.py")
            (copy / "irmirl.py").write_text(source.replace(old, new, 1))
            cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--tb=no", "-rf",
                   "tests/test_irmirl.py", "tests/test_dynamics.py", "-k", SELECT]  # fmt: skip
            out = subprocess.run(cmd, cwd=copy, capture_output=True, text=True).stdout
            failed = sorted(
                {
                    line.split("::")[1].split(" ")[0].split("[")[0]
                    for line in out.splitlines()
                    if line.startswith("FAILED")
                }
            )
            print(f"| {name} | {', '.join(f'`{f}`' for f in failed) or '**not caught**'} |", flush=True)


if __name__ == "__main__":
    main()
