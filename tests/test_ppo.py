"""PPO: its pure pieces against hand-computed values, and the script end to end."""

import math
import os
import signal
import warnings

import envs

import gymnasium as gym
import numpy as np
import pytest
import torch
from scripttools import (
    assert_user_error,
    interrupt_script,
    read_scalars,
    run_in_process,
    run_script,
)

import a2c
import ppo


def test_gae_on_a_batch_with_a_termination_and_a_truncation():
    # Two envs, four steps, gamma = lambda = 0.5. Env 0: a terminal state at t = 2 (the reset
    # step t = 3 follows). Env 1: a time limit cuts its episode at t = 1, where V of the real
    # last observation is 4; a new episode runs from t = 2.
    rewards = np.array([[1.0, 1.0], [2.0, 1.0], [3.0, 5.0], [0.0, 1.0]])
    values = np.array([[0.5, 1.0], [0.25, 2.0], [1.0, 0.0], [0.0, 3.0]])
    next_values = np.array([[0.25, 2.0], [1.0, 4.0], [9.0, 3.0], [0.0, 7.0]])
    terminations = np.array([[False, False], [False, False], [True, False], [False, False]])
    dones = np.array([[False, False], [False, True], [True, False], [False, False]])
    advantages = ppo.generalized_advantages(
        rewards, values, next_values, terminations, dones, 0.5, 0.5
    )
    # env 0: deltas 0.625, 2.25, 3 - 1 = 2 (the 9 past the terminal state is ignored), 0
    np.testing.assert_allclose(advantages[:, 0], [0.625 + 0.25 * 2.75, 2.25 + 0.25 * 2, 2, 0])
    # env 1: the truncated step bootstraps, delta = 1 + 0.5 * 4 - 2 = 1, and ends the sum there
    np.testing.assert_allclose(advantages[:, 1], [1 + 0.25 * 1, 1, 6.5 + 0.25 * 1.5, 1.5])
    # treating the time limit as a terminal state (CleanRL's ppo.py) would give 1 - 2 = -1
    as_terminal = ppo.generalized_advantages(rewards, values, next_values, dones, dones, 0.5, 0.5)
    assert as_terminal[1, 1] == -1.0


def test_gae_with_lambda_one_and_no_critic_is_the_return_to_go():
    rewards = np.array([[1.0], [2.0], [3.0], [4.0]])
    dones = np.array([[False], [True], [False], [True]])
    zeros = np.zeros_like(rewards)
    advantages = ppo.generalized_advantages(rewards, zeros, zeros, dones, dones, 0.9, 1.0)
    np.testing.assert_allclose(advantages[:, 0], a2c.returns_to_go(rewards, dones, 0.9)[:, 0])


def test_clipped_surrogate_inside_and_outside_the_clip():
    ratios = torch.tensor([0.5, 1.1, 1.5, 1.5, 0.5])
    advantages = torch.tensor([1.0, 1.0, 1.0, -1.0, -1.0])
    log_ratio = ratios.log().requires_grad_()
    loss, clipfrac = ppo.clipped_surrogate(log_ratio, advantages, 0.2)
    # min(r A, clip(r) A) = 0.5, 1.1, 1.2 (clipped), -1.5, -0.8 (clipped)
    assert loss.item() == pytest.approx(-(0.5 + 1.1 + 1.2 - 1.5 - 0.8) / 5)
    assert clipfrac.item() == pytest.approx(4 / 5)  # |r - 1| > 0.2, as CleanRL counts it
    loss.backward()
    # d loss / d log r = -r A / n where the unclipped term is the smaller, 0 where clipped
    np.testing.assert_allclose(log_ratio.grad, [-0.1, -0.22, 0.0, 0.3, 0.0], rtol=1e-6)


def test_approx_kl_is_the_kl_divergence_in_expectation():
    log_ratio = torch.tensor([math.log(2.0), math.log(0.5), 0.0])
    assert ppo.approx_kl(log_ratio).item() == pytest.approx((1 - 0.5) / 3)
    # samples drawn from pi_old = (0.2, 0.8) in exact proportion, pi = (0.5, 0.5)
    old, new = torch.tensor([0.2, 0.8]), torch.tensor([0.5, 0.5])
    samples = torch.tensor([0, 1, 1, 1, 1])
    kl = (old * (old / new).log()).sum()
    estimate = ppo.approx_kl(new.log()[samples] - old.log()[samples])
    assert estimate.item() == pytest.approx(kl.item(), rel=1e-6)
    assert ppo.approx_kl(torch.zeros(4)).item() == 0.0


def minibatch(agent, obs, actions, shift_old_values=0.0):
    with torch.no_grad():
        logits, values = agent(obs)
    old_log_probs = logits.log_softmax(-1).gather(1, actions[:, None])[:, 0]
    return old_log_probs, values - shift_old_values


def test_compute_loss_on_the_batch_it_collected():
    torch.manual_seed(0)
    agent = ppo.Agent(gym.spaces.Discrete(3), 2, 8)
    obs, actions = torch.tensor([0, 1, 2, 0]), torch.tensor([0, 1, 1, 1])
    advantages = torch.tensor([2.0, -1.0, 0.5, 3.0])
    old_log_probs, old_values = minibatch(agent, obs, actions)
    returns = old_values + advantages
    args = ppo.Args(entropy_coef=0.0)
    loss, logs = ppo.compute_loss(
        agent, obs, actions, old_log_probs, old_values, advantages, returns, args
    )
    # pi = pi_old: ratio 1, nothing clipped, no divergence; the normalised advantages average 0
    assert logs["losses/approx_kl"] == 0.0 and logs["losses/clipfrac"] == 0.0
    assert logs["losses/policy_loss"] == pytest.approx(0.0, abs=1e-6)
    assert logs["losses/value_loss"] == pytest.approx((advantages**2).mean().item(), rel=1e-6)
    assert loss.item() == pytest.approx(0.5 * logs["losses/value_loss"], rel=1e-5)


def test_the_value_loss_clip():
    torch.manual_seed(0)
    agent = ppo.Agent(gym.spaces.Discrete(3), 2, 8)
    obs, actions = torch.tensor([0, 1]), torch.tensor([0, 1])
    # the old critic said V - 1: the clipped V is old + 0.2 = V - 0.8, 1.8 short of V + 1
    old_log_probs, old_values = minibatch(agent, obs, actions, shift_old_values=1.0)
    returns = old_values + 2.0
    for clip_vloss, expected in [(False, 1.0), (True, 1.8**2)]:
        args = ppo.Args(clip_vloss=clip_vloss)
        _, logs = ppo.compute_loss(agent, obs, actions, old_log_probs, old_values,
                                   torch.tensor([1.0, -1.0]), returns, args)  # fmt: skip
        assert logs["losses/value_loss"] == pytest.approx(expected, rel=1e-5)


def test_actor_and_critic_share_no_weights():
    torch.manual_seed(0)
    agent = ppo.Agent(gym.spaces.Box(-1, 1, (4,)), 2, 8)
    obs, actions = torch.randn(6, 4), torch.tensor([0, 1, 0, 1, 1, 0])
    old_log_probs, old_values = minibatch(agent, obs, actions)
    advantages = torch.tensor([1.0, -1.0, 2.0, 0.5, -0.5, 0.0])
    for value_coef, trained, untouched in [(0.0, agent.trunk, agent.critic),
                                           (1.0, agent.critic, agent.trunk)]:  # fmt: skip
        args = ppo.Args(value_coef=value_coef, entropy_coef=0.0)
        agent.zero_grad()
        loss, _ = ppo.compute_loss(agent, obs, actions, old_log_probs, old_values, advantages,
                                   old_values + 5.0, args)  # fmt: skip
        if value_coef:  # the value loss alone
            loss = loss - ppo.compute_loss(
                agent, obs, actions, old_log_probs, old_values, advantages, old_values + 5.0,
                ppo.Args(value_coef=0.0, entropy_coef=0.0),
            )[0]  # fmt: skip
        loss.backward()
        assert trained[0].weight.grad.abs().sum() > 0
        assert untouched[0].weight.grad is None or not untouched[0].weight.grad.any()


class FixedPolicy(torch.nn.Module):
    """Stands in for an Agent: the same action probabilities in every state."""

    def __init__(self, probs):
        super().__init__()
        self.probs = torch.tensor(probs)

    def action_probs(self, obs):
        return self.probs.expand(len(obs), -1)


CPU = torch.device("cpu")


def test_collect_keeps_the_real_last_observation_of_a_cut_episode():
    # FrozenLake without slip, always "right": states 0, 1, 2, 3, then 3 until the 100-step
    # limit cuts the episode; the reset that follows shows state 0.
    vector_env = gym.make_vec("FrozenLake-v1", num_envs=2, is_slippery=False)
    vector_env.reset(seed=0)
    right = FixedPolicy([0.0, 0.0, 1.0, 0.0])
    batch = ppo.collect_episodes(vector_env, right, CPU, 2, None, greedy=True)
    dones, valid = batch["dones"], batch["valid"]
    assert batch["episode_lengths"].tolist() == [100, 100]
    assert not batch["terminations"].any() and dones[99].all()
    assert (batch["next_obs"][99] == 3).all()  # not the reset state 0
    steps = valid[:-1] & ~dones[:-1]
    np.testing.assert_array_equal(batch["next_obs"][:-1][steps], batch["obs"][1:][steps])
    cartpole = ppo.make_envs("CartPole-v1", 3)
    cartpole.reset(seed=0)
    batch = ppo.collect_episodes(cartpole, FixedPolicy([1.0, 0.0]), CPU, 3, None, greedy=True)
    # always pushing left topples the pole: every episode ends in a terminal state
    np.testing.assert_array_equal(batch["terminations"], batch["dones"])
    assert batch["dones"].sum() == 3 and batch["next_obs"].shape == batch["obs"].shape


@pytest.fixture(scope="module")
def small_runs(tmp_path_factory):
    runs = str(tmp_path_factory.mktemp("ppo"))
    args = ["--total-episodes", "60", "--eval-episodes", "10", "--seed", "2", "--runs-dir", runs]
    first = run_script("ppo.py", *args, "--save-model")  # once as a user runs it
    second = run_in_process("ppo.py", *args)
    return first, second


def test_script_end_to_end(small_runs):
    result, _ = small_runs
    summary = result.summary
    expected = ["eval_mean_return", "eval_success_rate", "eval_expected_return", "train_seconds",
                "env_steps", "run_dir"]  # fmt: skip
    assert list(summary) == expected
    run_dir = summary["run_dir"]
    assert os.path.basename(run_dir).startswith("WindyGrid-v0__ppo__2__")
    scalars = read_scalars(run_dir)
    assert len(scalars["charts/episodic_return"]) == 60
    assert sum(v for _, v in scalars["charts/episodic_length"]) == summary["env_steps"]
    assert scalars["charts/episodic_return"][-1][0] == summary["env_steps"]
    for tag in ["losses/policy_loss", "losses/value_loss", "losses/entropy", "losses/approx_kl",
                "losses/clipfrac", "losses/explained_variance"]:  # fmt: skip
        assert len(scalars[tag]) == 3, tag  # one per update of 20 episodes
    assert all(v >= 0 for _, v in scalars["losses/approx_kl"])
    assert all(0 <= v <= 1 for _, v in scalars["losses/clipfrac"])
    # annealed linearly from 3e-3 by the fraction of the episodes already spent
    lrs = [v for _, v in scalars["charts/learning_rate"]]
    np.testing.assert_allclose(lrs, [3e-3, 2e-3, 1e-3], rtol=1e-6)
    assert len(scalars["charts/regret"]) == 60 and scalars["charts/expected_return"]
    assert scalars["eval/expected_return"][0][1] == pytest.approx(
        summary["eval_expected_return"], abs=1e-4
    )
    assert scalars["eval/optimal_return"][0][1] == pytest.approx(80.2079, abs=1e-3)
    evals = [v for _, v in scalars["eval/episodic_return"]]
    assert len(evals) == 10 and np.mean(evals) == pytest.approx(summary["eval_mean_return"])


def test_same_seed_same_logged_numbers(small_runs):
    first, second = small_runs
    assert first.summary["run_dir"] != second.summary["run_dir"]
    logs = [read_scalars(r.summary["run_dir"]) for r in (first, second)]
    for tag in ["charts/episodic_return", "losses/policy_loss", "losses/approx_kl"]:
        assert logs[0][tag] == logs[1][tag]


def test_saved_model_evaluates_again_without_training(small_runs, tmp_path):
    first, _ = small_runs
    model = os.path.join(first.summary["run_dir"], "agent.pt")
    agent = ppo.Agent(gym.spaces.Discrete(100), 4, 128)
    agent.load_state_dict(torch.load(model))  # a plain state_dict
    again = run_in_process("ppo.py", "--load-model", model, "--eval-episodes", "10", "--seed", "2",
                           "--runs-dir", str(tmp_path))  # fmt: skip
    assert again.summary["env_steps"] == 0
    for key in ["eval_mean_return", "eval_success_rate", "eval_expected_return"]:
        assert again.summary[key] == first.summary[key]
    assert again.summary["run_dir"].endswith("-eval")


def cartpole_baselines(seed: int, num_envs: int, episodes: int) -> tuple[float, float]:
    """The mean returns of the uniform random policy and of the untrained network of `seed` on
    the evaluation episodes that end a run of that seed (its env reset with seed + 10,000)."""
    eval_env = ppo.make_envs("CartPole-v1", num_envs)
    eval_env.reset(seed=seed + 10_000)  # CartPole draws only its start states: the same ones
    uniform = ppo.collect_episodes(
        eval_env, FixedPolicy([0.5, 0.5]), CPU, episodes, np.random.default_rng(0)
    )["episode_returns"].mean()
    torch.manual_seed(seed)  # the script's first draws are its network's initial weights
    untrained = ppo.Agent(eval_env.single_observation_space, 2, 128)
    greedy = ppo.evaluate(eval_env, untrained, CPU, episodes, seed + 10_000)
    return uniform, greedy["mean_return"]


def test_learns_on_a_box_observation_env_with_a_step_budget(tmp_path):
    result = run_in_process(
        "ppo.py", "--env-id", "CartPole-v1", "--num-envs", "4", "--episodes-per-batch", "4",
        "--total-timesteps", "5000", "--total-episodes", "None", "--eval-episodes", "10",
        "--eval-interval", "1000", "--interval-eval-episodes", "2", "--target-kl", "0.001",
        "--clip-vloss", "--runs-dir", str(tmp_path),
    )  # fmt: skip
    assert "eval_success_rate" not in result.summary
    assert 5000 <= result.summary["env_steps"] < 5000 + 4 * 500
    scalars = read_scalars(result.summary["run_dir"])
    update_ends = [step for step, _ in scalars["losses/policy_loss"]]
    assert len(update_ends) >= 2
    # --eval-interval counts environment steps: at the first update at or past each multiple
    multiples = range(1000, update_ends[-1] + 1, 1000)
    expected = sorted({min(end for end in update_ends if end >= m) for m in multiples})
    assert [step for step, _ in scalars["charts/greedy_return"]] == expected and expected
    # annealed by the step budget, the one that ends this run
    logged = scalars["charts/learning_rate"]
    for (_, lr), (steps_before, _) in zip(logged[1:], logged, strict=False):
        assert lr == pytest.approx(3e-3 * (1 - steps_before / 5000), rel=1e-5)
    # Learnt: twice the random policy's return on the same 10 episodes (about 22), and 20 above
    # the untrained network's. Seeds 0-19 of this run: 73-500; random 15-30, untrained 9-112,
    # 60 or more below each seed's trained return.
    uniform, untrained = cartpole_baselines(1, 4, 10)
    assert result.summary["eval_mean_return"] >= 2 * uniform, (result.summary, uniform)
    assert result.summary["eval_mean_return"] >= untrained + 20, (result.summary, untrained)


@pytest.mark.parametrize("num_envs", [1, 2])
def test_a_step_budget_starts_no_episode_once_spent(num_envs, tmp_path):
    # MountainCar's episodes all last 200 steps for a new policy: 20 a batch would be 4,000
    result = run_in_process(
        "ppo.py", "--env-id", "MountainCar-v0", "--num-envs", str(num_envs), "--total-timesteps",
        "300", "--total-episodes", "None", "--hidden-size", "8", "--eval-episodes", "1",
        "--runs-dir", str(tmp_path),
    )  # fmt: skip
    assert result.summary["env_steps"] == 400  # past 300 only by the episodes under way
    lengths = read_scalars(result.summary["run_dir"])["charts/episodic_length"]
    assert [length for _, length in lengths] == [200, 200]


def test_bad_input_is_one_clear_line(tmp_path):
    other, truncated = tmp_path / "a2c_agent.pt", tmp_path / "truncated.pt"
    torch.save(a2c.Agent(gym.spaces.Discrete(100), 4, 128).state_dict(), other)
    truncated.write_bytes(other.read_bytes()[: other.stat().st_size // 2])
    cases = [
        (["--env-id", "nomod:Foo-v0"], ["needs the Python package 'nomod'"]),
        (["--load-model", str(truncated)], ["the file is truncated (cut off while it was"]),
        (["--env-id", "Pendulum-v1"], ["Discrete actions", "Pendulum-v1", "Box"]),
        (["--num-envs", "0"], ["--num-envs"]),
        (["--num-envs", "21"], ["--num-envs must be <= --episodes-per-batch"]),
        (["--num-envs", "2000", "--episodes-per-batch", "2000"], ["--num-envs must be <= 1024"]),
        (["--update-epochs", "0", "--num-minibatches", "0"],
         ["--update-epochs must be at least 1", "--num-minibatches must be at least 1"]),
        (["--gae-lambda", "1.5", "--clip-coef", "0"], ["--gae-lambda", "--clip-coef must be > 0"]),
        (["--target-kl", "-0.1"], ["--target-kl must be > 0"]),
        (["--target-kl", "nan"], ["--target-kl must be a finite number"]),
        (["--clip-coef", "inf"], ["--clip-coef must be a finite number"]),
        (["--seed", "-1"], ["--seed must be in [0, 2**32 - 1]"]),
        (["--seed", "4294967296"], ["--seed must be in [0, 2**32 - 1]"]),
        (["--exp-name", "../x"], ["--exp-name must be one plain folder name"]),
        (["--total-episodes", "None"], ["set --total-episodes or --total-timesteps"]),
        (["--load-model", "missing.pt"], ["no such file", "missing.pt"]),
        (["--load-model", str(other)], ['Missing key(s) in state_dict: "critic.0.weight"']),
    ]  # fmt: skip
    runs = tmp_path / "runs"
    for flags, fragments in cases:
        result = run_in_process("ppo.py", *flags, "--runs-dir", str(runs), check=False)
        assert_user_error(result, *fragments)
    assert not runs.exists()  # a rejected run writes nothing


def test_frozenlake_where_every_early_return_is_zero(tmp_path):
    # no reward yet: only the critic's own noise to explain, and nothing to warn about
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        result = run_in_process("ppo.py", "--env-id", "FrozenLake-v1", "--total-episodes", "20",
                                "--eval-episodes", "5", "--runs-dir", str(tmp_path))  # fmt: skip
    assert "eval_expected_return" in result.summary  # FrozenLake has P too
    explained = [v for _, v in read_scalars(result.summary["run_dir"])["losses/explained_variance"]]
    assert len(explained) == 1 and math.isfinite(explained[0]) and explained[0] <= 1


def test_a_minibatch_of_one_sample_is_one_clear_line_not_a_silent_zero_gradient(tmp_path):
    # Seed 1's first batch holds 839 samples: 1000 minibatches would leave some of 1 sample,
    # whose normalised advantage is 0: such a minibatch trains no policy.
    result = run_in_process(
        "ppo.py", "--total-episodes", "40", "--num-minibatches", "1000", "--runs-dir",
        str(tmp_path), check=False,
    )  # fmt: skip
    assert_user_error(
        result, "--num-minibatches 1000 leaves minibatches of 1 sample", "(batch size 839)",
        "normalised advantage is 0",
    )  # fmt: skip
    # 419 minibatches of 839 samples: 418 of 2 and one of 3, none of 1
    fine = run_in_process("ppo.py", "--total-episodes", "20", "--num-minibatches", "419",
                          "--update-epochs", "1", "--eval-episodes", "2", "--runs-dir",
                          str(tmp_path))  # fmt: skip
    assert fine.summary["env_steps"] == 839
    unnormalised = run_in_process(
        "ppo.py", "--total-episodes", "40", "--num-minibatches", "1000", "--no-norm-adv",
        "--update-epochs", "1", "--eval-episodes", "2", "--runs-dir", str(tmp_path),
    )  # fmt: skip
    assert unnormalised.summary["env_steps"] > 839  # a raw advantage trains a minibatch of 1


def test_ctrl_c_keeps_the_logs_and_exits_130(tmp_path):
    result = interrupt_script(
        "ppo.py", "--total-episodes", "5000", "--runs-dir", str(tmp_path), sig=signal.SIGINT,
        wait_for="[ 10%]",
    )  # fmt: skip
    assert result.stdout.splitlines()[-1].startswith("[ 10%] episode=500 global_step=")
    assert result.returncode == 130 and "Traceback" not in result.stderr
    (line,) = result.stderr.strip().splitlines()
    (run_dir,) = tmp_path.iterdir()
    assert line.startswith("interrupted at global_step=") and f"{run_dir} keeps the logs" in line
    scalars = read_scalars(run_dir)
    assert len(scalars["charts/episodic_return"]) >= 500 and scalars["losses/approx_kl"]


def test_a_long_evaluation_prints_its_progress_and_a_kill_while_saving_leaves_no_part(
    tmp_path, monkeypatch
):
    def killed_saving(state, file):  # SIGTERM inside torch.save, deterministically
        assert file.name.endswith("agent.pt.partial"), "written beside it, then renamed"
        file.write(b"PK\x03\x04")  # a part of the file
        raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", killed_saving)
    monkeypatch.setattr(envs, "PROGRESS_SECONDS", 0.0)  # a line at every step, none waited for
    flags = ["--total-episodes", "20", "--eval-episodes", "3", "--save-model"]
    result = run_in_process("ppo.py", *flags, "--runs-dir", str(tmp_path), check=False)
    lines = result.stdout.splitlines()
    progress = [i for i, line in enumerate(lines) if line.startswith("[eval ")]
    (exact,) = [i for i, line in enumerate(lines) if line.startswith("exact expected return")]
    # the 3 episodes run side by side, in one chunk: the steps tell the evaluation goes on
    assert exact < progress[0] and lines[progress[-1]].startswith("[eval   0%] episode=0/3 steps=")
    assert result.returncode == 130 and "interrupted at global_step=" in result.stderr
    (run_dir,) = tmp_path.iterdir()
    assert not [file for file in os.listdir(run_dir) if file.startswith("agent")]
