"""PPO for continuous actions: the Gaussian, the normalisers, save and load, the script."""

import errno
import math
import os
import pickle
import re

import gymnasium as gym
import numpy as np
import pytest
import torch
from scripttools import assert_user_error, fill_disk_after, read_scalars, run_in_process

import ppo
import ppo_continuous_action as pca

# Where nothing has to be learnt: one epoch of a small network (the default, ten epochs of 64
# units, makes most of a small run's time).
SMALL = ["--update-epochs", "1", "--hidden-size", "8"]


def test_gaussian_log_prob_and_entropy_match_torch_distributions():
    torch.manual_seed(0)
    mean, log_std = torch.randn(5, 3), torch.randn(1, 3).expand(5, 3)
    actions = torch.randn(5, 3) * 2
    normal = torch.distributions.Normal(mean, log_std.exp())
    torch.testing.assert_close(
        pca.gaussian_log_prob(mean, log_std, actions), normal.log_prob(actions).sum(-1)
    )
    torch.testing.assert_close(pca.gaussian_entropy(log_std), normal.entropy().sum(-1))


def test_running_normaliser_merged_from_batches_equals_numpy_over_the_stream():
    rng = np.random.default_rng(0)
    stream = rng.normal(3.0, 2.0, size=(1000, 4)) * [1, 10, 0.1, 1]
    rms = pca.RunningMeanStd((4,))
    for batch in np.split(stream, [1, 7, 300, 301, 650]):  # batches of uneven sizes
        rms.update(batch)
    # the prior (count 1e-4, mean 0, var 1) weighs next to nothing against 1000 samples: a
    # relative 2.5e-6 on the dimension of variance 0.04
    np.testing.assert_allclose(rms.mean.numpy(), stream.mean(0), rtol=1e-6)
    np.testing.assert_allclose(rms.var.numpy(), stream.var(0), rtol=1e-5)
    assert rms.count.item() == pytest.approx(1000, abs=1e-3)


def test_reward_scaling_divides_by_the_spread_of_the_discounted_return():
    # two envs; env 0 ends an episode at t = 1 (its reset step t = 2 is no sample)
    rewards = np.array([[1.0, 2.0], [1.0, 2.0], [0.0, 2.0], [1.0, 2.0]])
    dones = np.array([[False, False], [True, False], [False, False], [False, True]])
    valid = np.array([[True, True], [True, True], [False, True], [True, True]])
    rms = pca.RunningMeanStd(())
    scaled = pca.scale_rewards(rewards, dones, valid, 0.5, rms)
    # discounted returns so far, restarted after each episode's end: env 0 1, 1.5, -, 1;
    # env 1 2, 3, 3.5, 3.75
    returns = np.array([1.0, 1.5, 1.0, 2.0, 3.0, 3.5, 3.75])
    assert rms.var.item() == pytest.approx(returns.var(), rel=1e-3)
    np.testing.assert_allclose(scaled, rewards / math.sqrt(rms.var.item() + 1e-8), rtol=1e-6)


def test_the_truncation_bootstrap_is_ppo_s():
    assert pca.generalized_advantages is not None
    rewards, values = np.array([[1.0]]), np.array([[2.0]])
    cut = pca.generalized_advantages(
        rewards, values, np.array([[4.0]]), np.array([[False]]), np.array([[True]]), 0.5, 0.5
    )
    assert cut[0, 0] == 1 + 0.5 * 4 - 2  # a time limit is no terminal state: V(s') counts
    np.testing.assert_allclose(
        cut, ppo.generalized_advantages(rewards, values, np.array([[4.0]]),
                                        np.array([[False]]), np.array([[True]]), 0.5, 0.5),
    )  # fmt: skip


def test_actions_are_sampled_unclipped_and_stepped_clipped():
    space = gym.spaces.Box(-1.0, 1.0, (2,))
    agent = pca.Agent(gym.spaces.Box(-np.inf, np.inf, (3,)), space, 8)
    with torch.no_grad():
        agent.actor_logstd.fill_(math.log(5.0))  # wide: most samples fall outside [-1, 1]
    rng = np.random.default_rng(0)
    actions = pca.sample_actions(pca.numpy_actor(agent), np.zeros((1000, 3)), rng)
    assert np.abs(actions).max() > 1.5  # the log-probability is of these
    stepped = np.clip(actions, space.low, space.high)
    assert np.abs(stepped).max() <= 1.0


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    runs = tmp_path_factory.mktemp("runs")
    flags = ["--env-id", "InvertedPendulum-v5", "--total-timesteps", "3000", "--num-steps",
             "500", *SMALL, "--eval-episodes", "3", "--seed", "2", "--runs-dir",
             str(runs)]  # fmt: skip
    episodes = runs / "episodes.pkl"  # every training episode, to check the logs against
    trained = run_in_process(
        "ppo_continuous_action.py", *flags, "--save-model", "--save-dataset", str(episodes)
    )
    model = os.path.join(trained.summary["run_dir"], "agent.pt")
    reloaded = run_in_process("ppo_continuous_action.py", *flags, "--load-model", model)
    with open(episodes, "rb") as file:
        return trained, reloaded, pickle.load(file)


def test_script_end_to_end(small_run):
    trained, _, episodes = small_run
    summary = trained.summary
    assert list(summary) == ["eval_mean_return", "train_seconds", "env_steps", "run_dir"]
    assert 3000 <= summary["env_steps"] < 3000 + 1000
    scalars = read_scalars(summary["run_dir"])
    assert sum(v for _, v in scalars["charts/episodic_length"]) == summary["env_steps"]
    losses = ["policy_loss", "value_loss", "entropy", "approx_kl", "clipfrac", "explained_variance"]
    for tag in [*(f"losses/{name}" for name in losses), "charts/learning_rate"]:
        assert scalars[tag], tag
    # the raw returns, episode by episode as the data holds them, not the scaled rewards':
    # InvertedPendulum pays 1 for each step that ends with the pole up
    returns = [value for _, value in scalars["charts/episodic_return"]]
    upright = [len(t["rewards"]) - t["terminals"][-1] for t in episodes]
    assert returns == [t["rewards"].sum() for t in episodes] == upright
    # annealed linearly from 3e-4 by the steps already spent
    logged = scalars["charts/learning_rate"]
    assert logged[0][1] == pytest.approx(3e-4)
    for (_, lr), (steps_before, _) in zip(logged[1:], logged, strict=False):
        assert lr == pytest.approx(3e-4 * (1 - steps_before / 3000), rel=1e-5)
    # the Gaussian's entropy is its log std's alone: the last minibatch's is the saved model's,
    # one Adam step (lr 5e-5) before it; an update earlier it was 4e-4 higher
    state = torch.load(os.path.join(summary["run_dir"], "agent.pt"), weights_only=True)
    entropy = pca.gaussian_entropy(state["actor_logstd"]).item()
    assert scalars["losses/entropy"][-1][1] == pytest.approx(entropy, abs=1e-4)
    evals = [v for _, v in scalars["eval/episodic_return"]]
    assert len(evals) == 3  # and their mean is the summary's, which prints 4 decimals
    assert np.mean(evals) == pytest.approx(summary["eval_mean_return"], abs=1e-4)


def test_the_normalisers_hold_the_statistics_of_every_training_step(small_run):
    trained, _, episodes = small_run
    state = torch.load(os.path.join(trained.summary["run_dir"], "agent.pt"), weights_only=True)
    steps = trained.summary["env_steps"]
    # the observations: every one the agent acted on, each once (not the resets' extra ones)
    obs = np.concatenate([t["observations"] for t in episodes]).astype(np.float64)
    assert len(obs) == steps and state["obs_rms.count"].item() == pytest.approx(steps + 1e-4)
    mean, var = with_the_prior(obs)
    np.testing.assert_allclose(state["obs_rms.mean"].numpy(), mean, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(state["obs_rms.var"].numpy(), var, rtol=1e-6)
    # the rewards' scale: the spread of the discounted return so far, restarted each episode
    so_far = np.concatenate([discounted_so_far(t["rewards"], 0.99) for t in episodes])
    assert state["return_rms.count"].item() == pytest.approx(steps + 1e-4)
    assert state["return_rms.var"].item() == pytest.approx(with_the_prior(so_far)[1], rel=1e-6)


def with_the_prior(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The mean and variance of `values` merged with RunningMeanStd's prior (count 1e-4, mean
    0, variance 1), which adds 1e-4 / len(values) to the variance."""
    n, prior = len(values), 1e-4
    mean, var, total = values.mean(0), values.var(0), n + prior
    return n * mean / total, (prior + n * var + mean**2 * prior * n / total) / total


def discounted_so_far(rewards: np.ndarray, gamma: float) -> np.ndarray:
    """G_t = r_t + gamma G_(t-1) from the episode's first step, in a plain loop."""
    returns, total = [], 0.0
    for reward in rewards.astype(np.float64):
        total = reward + gamma * total
        returns.append(total)
    return np.array(returns)


def test_the_saved_model_holds_the_normalisation_and_evaluates_to_the_same_return(small_run):
    trained, reloaded, _ = small_run
    state = torch.load(os.path.join(trained.summary["run_dir"], "agent.pt"), weights_only=True)
    assert state["obs_rms.count"].item() > 1000  # the statistics the agent was trained with
    assert reloaded.summary["env_steps"] == 0 and reloaded.summary["run_dir"].endswith("-eval")
    assert reloaded.summary["eval_mean_return"] == pytest.approx(
        trained.summary["eval_mean_return"], abs=1e-6
    )


def test_pendulum_runs_and_the_same_seed_gives_the_same_numbers(tmp_path):
    flags = ["--env-id", "Pendulum-v1", "--total-timesteps", "1000", "--num-steps", "400",
             *SMALL, "--eval-episodes", "2", "--runs-dir", str(tmp_path)]  # fmt: skip
    first, second = (run_in_process("ppo_continuous_action.py", *flags) for _ in range(2))
    logs = [read_scalars(r.summary["run_dir"]) for r in (first, second)]
    for tag in ["charts/episodic_return", "losses/policy_loss", "losses/approx_kl"]:
        assert logs[0][tag] == logs[1][tag]
    assert first.summary["eval_mean_return"] == second.summary["eval_mean_return"]


def test_a_batch_holds_the_episode_count_nearest_num_steps():
    vector_env = pca.make_envs("Pendulum-v1", 1)  # episodes of 200 steps, always
    vector_env.reset(seed=0)
    agent = pca.Agent(vector_env.single_observation_space, vector_env.single_action_space, 8)
    rng = np.random.default_rng(0)
    for num_steps, max_steps, lengths in [
        (550, math.inf, [200] * 3),  # 600 is nearer 550 than 400
        (450, math.inf, [200] * 2),
        (1, math.inf, [200]),  # one at least
        (1000, 500, [200] * 3),  # the budget's end: past it by the episode under way only
        (900, 1000, [200] * 5),  # 800 is nearer, but would leave a batch of 200 after it
    ]:
        batch = pca.collect_episodes(
            vector_env, agent, "cpu", 100, rng, max_steps=max_steps, num_steps=num_steps
        )
        assert batch["episode_lengths"].tolist() == lengths, (num_steps, max_steps)
        assert batch["valid"].sum() == sum(lengths)


@pytest.mark.parametrize(
    "env_id, num_envs, episode", [("Pendulum-v1", 1, 200), ("Pendulum-v1", 2, 200),
                                  ("HalfCheetah-v5", 1, 1000)],
)  # fmt: skip
def test_batches_fit_the_episodes_and_the_budget_is_overshot_by_one_episode_an_env(
    env_id, num_envs, episode, tmp_path
):
    num_steps, budget = 2 * episode, 5 * episode + 1
    result = run_in_process(
        "ppo_continuous_action.py", "--env-id", env_id, "--num-envs", str(num_envs),
        "--num-steps", str(num_steps), "--total-timesteps", str(budget), "--num-minibatches",
        "4", "--update-epochs", "1", "--hidden-size", "8", "--eval-episodes", "1",
        "--runs-dir", str(tmp_path),
    )  # fmt: skip
    updates = [step for step, _ in read_scalars(result.summary["run_dir"])["losses/policy_loss"]]
    assert updates[0] == num_steps  # from the first batch on, not num_steps / 20 episodes
    assert budget <= result.summary["env_steps"] <= budget + num_envs * episode
    assert result.summary["env_steps"] == updates[-1]


def test_bad_input_is_one_clear_line(tmp_path):
    cases = [
        (
            ["--env-id", "CartPole-v1"],
            ["needs Box observations and Box actions", "CartPole-v1", "Discrete"],
        ),
        (["--num-steps", "0"], ["--num-steps must be at least 1"]),
        (["--num-envs", "5", "--num-steps", "4"], ["--num-envs must be <= --num-steps"]),
        (["--num-envs", "100000", "--num-steps", "100000"], ["--num-envs must be <= 1024"]),
        (["--seed", "4294967296"], ["--seed must be in [0, 2**32 - 1]"]),
        (["--learning-rate", "nan"], ["--learning-rate must be a finite number"]),
        (["--load-model", "missing.pt"], ["no such file"]),
    ]
    runs = tmp_path / "runs"
    for flags, fragments in cases:
        result = run_in_process("ppo_continuous_action.py", *flags, "--runs-dir", str(runs),
                                check=False)  # fmt: skip
        assert_user_error(result, *fragments)
    assert not runs.exists()


def test_a_dataset_on_a_full_disk_is_one_line_saying_what_it_needs(tmp_path, monkeypatch):
    def full_disk(data, file, protocol):  # what pickle.dump met on a 2 MB tmpfs
        file.write(b"\x80\x05" + b"\0" * 1000)
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(pickle, "dump", full_disk)
    path = tmp_path / "data.pkl"
    result = run_in_process(
        "ppo_continuous_action.py", "--env-id", "Pendulum-v1", "--total-timesteps", "1000",
        "--num-steps", "400", *SMALL, "--eval-episodes", "2", "--save-dataset", str(path),
        "--runs-dir", str(tmp_path / "runs"), check=False,
    )  # fmt: skip
    assert_user_error(result, f"cannot write {path}: No space left on device (it needs 0.")
    # about 34 bytes a step (float32 observation, action, next observation, reward; 2 flags)
    assert re.search(r"it needs 0\.\d+ MB, [\d,]+\.\d+ MB free\)$", result.stderr.strip())
    assert not list(tmp_path.glob("data.pkl*"))


def test_a_full_disk_where_the_logs_go_still_saves_the_dataset(tmp_path, monkeypatch):
    fill_disk_after(monkeypatch, 4500)  # the event file fills it after the first batches
    monkeypatch.setattr(os, "fsync", lambda fd: None)  # ... onto another disk
    path = tmp_path / "data.pkl"
    result = run_in_process(
        "ppo_continuous_action.py", "--env-id", "Pendulum-v1", "--total-timesteps", "3000",
        "--num-steps", "200", *SMALL, "--eval-episodes", "2", "--save-dataset", str(path),
        "--runs-dir", str(tmp_path / "runs"), check=False,
    )  # fmt: skip
    assert result.returncode == 1 and "Traceback" not in result.stderr
    keeps, error = result.stderr.strip().splitlines()
    assert keeps.startswith(f"{path} keeps the ") and "events.out.tfevents" in error
    with open(path, "rb") as file:
        assert len(pickle.load(file)) >= 1


def test_a_saved_policy_collects_a_dataset_of_its_own_episodes(tmp_path):
    flags = ["--env-id", "Pendulum-v1", "--num-steps", "400", "--hidden-size", "8",
             "--eval-episodes", "2", "--runs-dir", str(tmp_path / "runs")]  # fmt: skip
    trained = run_in_process("ppo_continuous_action.py", *flags, "--total-timesteps", "800",
                             "--save-model")  # fmt: skip
    trained_state = torch.load(
        os.path.join(trained.summary["run_dir"], "agent.pt"), weights_only=True
    )
    state = {name: weight.clone() for name, weight in trained_state.items()}
    # a policy of its own, told apart from the trained one: its mean action 1 higher, std 0.25
    state["actor_mean.4.bias"] += 1.0
    state["actor_logstd"].fill_(math.log(0.25))
    torch.save(state, model := str(tmp_path / "shifted.pt"))
    path = tmp_path / "new.pkl"
    collected = run_in_process(
        "ppo_continuous_action.py", *flags, "--load-model", model, "--save-dataset", str(path),
        "--total-timesteps", "1000", "--save-model",
    )  # fmt: skip
    summary = collected.summary
    assert summary["run_dir"].endswith("-eval")  # no training run, for eval_stats.py
    with open(path, "rb") as file:
        trajectories = pickle.load(file)
    steps = sum(len(t["rewards"]) for t in trajectories)
    # the budget, overshot by the episode under way at most (Pendulum's are 200 steps)
    assert steps == summary["env_steps"] and 1000 <= steps < 1000 + 200
    for t in trajectories:
        assert len(t["rewards"]) == 200 and np.isfinite(t["rewards"].sum())
        assert not t["terminals"].any() and t["timeouts"].tolist() == [False] * 199 + [True]
    # the policy stayed fixed: the same weights and statistics after collecting, no update
    after = torch.load(os.path.join(summary["run_dir"], "agent.pt"), weights_only=True)
    assert state.keys() == after.keys()
    assert all(torch.equal(state[name], after[name]) for name in state)
    assert not [tag for tag in read_scalars(summary["run_dir"]) if tag.startswith("losses/")]
    # the data's actions are its samples, its mean plus noise of its std; not the trained one's
    obs, actions = (np.concatenate([t[key] for t in trajectories]) for key in
                    ("observations", "actions"))  # fmt: skip
    assert np.abs(actions).max() < 2.0  # none clipped: the noise is whole

    def noise_under(weights):  # actions less the policy's mean, were they this policy's
        agent = pca.Agent(gym.spaces.Box(-np.inf, np.inf, (3,)), gym.spaces.Box(-2, 2, (1,)), 8)
        agent.load_state_dict(weights)
        return actions - pca.sample_actions(pca.numpy_actor(agent), obs, None, greedy=True)

    noise = noise_under(state)
    assert abs(noise.mean()) < 0.025 and 0.225 < noise.std() < 0.275
    assert noise_under(trained_state).mean() == pytest.approx(1.0, abs=0.025)  # 1 lower
