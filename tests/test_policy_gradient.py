"""REINFORCE and A2C: the pieces they share, what sets them apart, and both scripts end to end."""

import errno
import importlib
import os
import re
import signal
import subprocess
import sys
import time
import warnings

import envs

import gymnasium as gym
import numpy as np
import pytest
import torch
from scripttools import (
    ROOT,
    assert_user_error,
    fill_disk_after,
    interrupt_script,
    read_scalars,
    run_in_process,
)

import a2c
import reinforce

SCRIPTS = [reinforce, a2c]


@pytest.mark.parametrize("module", SCRIPTS)
def test_returns_to_go_on_hand_made_rewards(module):
    # Two envs side by side: env 0 runs one 3-step episode, env 1 two 2-step episodes.
    rewards = np.array([[1.0, 1.0], [2.0, 1.0], [3.0, 5.0], [0.0, 1.0]])
    dones = np.array([[False, False], [False, True], [True, False], [False, True]])
    returns = module.returns_to_go(rewards, dones, 0.5)
    np.testing.assert_allclose(returns[:3, 0], [1 + 0.5 * 2 + 0.25 * 3, 2 + 0.5 * 3, 3])
    np.testing.assert_allclose(returns[:, 1], [1 + 0.5 * 1, 1, 5 + 0.5 * 1, 1])
    assert module.returns_to_go(rewards, dones, 1.0)[0, 0] == 6.0


@pytest.mark.parametrize("module", SCRIPTS)
def test_normalize(module):
    x = torch.tensor([1.0, 2.0, 3.0, 10.0])
    z = module.normalize(x)
    assert z.mean().abs() < 1e-6 and (z.std(correction=0) - 1).abs() < 1e-6
    assert torch.equal(module.normalize(torch.full((3,), 7.0)), torch.zeros(3))


def one_step(module, args, obs, actions, returns):
    torch.manual_seed(0)
    agent = module.Agent(gym.spaces.Discrete(3), 2, 8)
    before = agent.action_probs(obs).detach()
    loss, _ = module.compute_loss(agent, obs, actions, returns, args)
    optimizer = torch.optim.SGD(agent.parameters(), lr=0.5)
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
    return before, agent.action_probs(obs).detach()


@pytest.mark.parametrize("module", SCRIPTS)
def test_a_positive_weight_makes_its_action_more_probable(module):
    obs, actions = torch.tensor([1, 1]), torch.tensor([0, 1])
    before, after = one_step(module, module.Args(), obs, actions, torch.tensor([5.0, -5.0]))
    assert after[0, 0] > before[0, 0] and after[1, 1] < before[1, 1]
    before, after = one_step(module, module.Args(), obs, actions, torch.tensor([-5.0, 5.0]))
    assert after[0, 0] < before[0, 0]


def test_reinforce_loss_and_its_normalisation_switch():
    torch.manual_seed(0)
    agent = reinforce.Agent(gym.spaces.Discrete(3), 2, 8)
    obs, actions, returns = (
        torch.tensor([0, 1, 2]),
        torch.tensor([0, 1, 1]),
        torch.tensor([-100.0, 0.0, 50.0]),
    )
    log_probs = torch.log(agent.action_probs(obs)[torch.arange(3), actions])
    for normalize in [True, False]:
        args = reinforce.Args(normalize_returns=normalize)
        loss, logs = reinforce.compute_loss(agent, obs, actions, returns, args)
        weights = reinforce.normalize(returns) if normalize else returns
        assert loss.item() == pytest.approx(-(log_probs * weights).mean().item(), rel=1e-5)
        assert logs["losses/policy_loss"] == pytest.approx(loss.item())
        assert set(logs) == {"losses/policy_loss", "losses/entropy", "charts/return_to_go_std"}
        assert logs["charts/return_to_go_std"] == pytest.approx(returns.std(correction=0).item())


def test_a2c_critic_target_switch_and_advantage():
    torch.manual_seed(0)
    agent = a2c.Agent(gym.spaces.Discrete(3), 2, 8)
    obs, actions, returns = (
        torch.tensor([0, 1, 2, 0]),
        torch.tensor([0, 1, 1, 0]),
        torch.tensor([-100.0, 0.0, 50.0, 20.0]),
    )
    logits, values = agent(obs)
    values = values.detach()
    for normalize_target in [True, False]:
        args = a2c.Args(normalize_critic_target=normalize_target, entropy_coef=0.0)
        loss, logs = a2c.compute_loss(agent, obs, actions, returns, args)
        target = a2c.normalize(returns) if normalize_target else returns
        assert logs["losses/value_loss"] == pytest.approx(((values - target) ** 2).mean().item())
        assert logs["charts/return_to_go_std"] == pytest.approx(returns.std(correction=0).item())
        advantage = target - values
        ratio = advantage.std(correction=0) / target.std(correction=0)
        assert logs["charts/advantage_std_ratio"] == pytest.approx(ratio.item(), rel=1e-5)
        log_probs = torch.log_softmax(logits, -1)[torch.arange(4), actions].detach()
        policy_loss = -(log_probs * a2c.normalize(advantage)).mean().item()
        assert logs["losses/policy_loss"] == pytest.approx(policy_loss, rel=1e-5)
        assert loss.item() == pytest.approx(policy_loss + 0.5 * logs["losses/value_loss"], 1e-5)


def test_a2c_has_no_std_ratio_when_every_return_is_equal():
    # FrozenLake before its first reward: std(G) = 0, and the ratio would divide by zero
    agent = a2c.Agent(gym.spaces.Discrete(3), 2, 8)
    _, logs = a2c.compute_loss(agent, torch.tensor([0, 1]), torch.tensor([0, 1]),
                               torch.zeros(2), a2c.Args())  # fmt: skip
    assert "charts/advantage_std_ratio" not in logs and logs["charts/return_to_go_std"] == 0


def test_a2c_actor_loss_does_not_train_the_critic():
    torch.manual_seed(0)
    agent = a2c.Agent(gym.spaces.Discrete(3), 2, 8)
    args = a2c.Args(value_coef=0.0, entropy_coef=0.0)
    loss, _ = a2c.compute_loss(agent, torch.tensor([0, 1]), torch.tensor([0, 1]),
                               torch.tensor([1.0, -1.0]), args)  # fmt: skip
    loss.backward()
    assert agent.critic.weight.grad is None or not agent.critic.weight.grad.any()


@pytest.mark.parametrize("module", SCRIPTS)
def test_discrete_observations_are_one_hot_and_box_ones_are_vectors(module):
    discrete = module.Agent(gym.spaces.Discrete(5), 3, 16)
    encoded = discrete.encode(torch.tensor([0, 4]))
    assert encoded.tolist() == [[1, 0, 0, 0, 0], [0, 0, 0, 0, 1]]
    assert discrete.trunk[0].in_features == 5
    box = module.Agent(gym.spaces.Box(-1, 1, (4,)), 2, 16)
    obs = torch.tensor([[0.5, -0.5, 0.25, 1.0]])
    assert torch.equal(box.encode(obs), obs) and box.trunk[0].in_features == 4
    probs = box.action_probs(obs)
    assert probs.shape == (1, 2) and torch.allclose(probs.sum(-1), torch.ones(1))


@pytest.mark.parametrize("module", SCRIPTS)
def test_the_policy_stream_is_not_the_env_stream(module):
    # Regression: seeded alike, the two NumPy generators drew identical numbers, which tied
    # every sampled action to the wind it met and left the greedy policies near lava.
    env = envs.make("WindyGrid-v0", num_envs=4)
    env.reset(seed=3)
    wind = env.np_random.random(1000)
    policy = module.sampling_rng(3).random(1000)
    assert abs(np.corrcoef(wind, policy)[0, 1]) < 0.15
    np.testing.assert_array_equal(policy, module.sampling_rng(3).random(1000))  # reproducible
    assert not np.array_equal(policy, module.sampling_rng(4).random(1000))


class FixedPolicy(torch.nn.Module):
    """Stands in for an Agent: the same action probabilities in every state."""

    def __init__(self, probs):
        super().__init__()
        self.probs = torch.tensor(probs)

    def action_probs(self, obs):
        return self.probs.expand(len(obs), -1)


CPU = torch.device("cpu")


@pytest.mark.parametrize("module", SCRIPTS)
@pytest.mark.parametrize("obs_space", [gym.spaces.Discrete(100), gym.spaces.Box(-1, 1, (3,))])
def test_sampled_actions_follow_the_network_probabilities(module, obs_space):
    probs = [0.1, 0.2, 0.0, 0.3, 0.4]
    obs = np.zeros(20_000, dtype=np.int64) if obs_space.shape == () else np.zeros((20_000, 3))
    cdf = module.action_table(FixedPolicy(probs), obs, CPU, greedy=False)
    actions = module.sample_actions(cdf, np.random.default_rng(0))
    frequencies = np.bincount(actions, minlength=5) / len(actions)
    assert np.abs(frequencies - probs).max() < 4 * np.sqrt(0.25 / len(actions))
    assert frequencies[2] == 0  # a zero-probability action is never drawn
    assert (cdf[:, -1] == 1).all()  # no float32 gap below 1 for a draw to fall into
    assert (module.action_table(FixedPolicy(probs), obs[:10], CPU, greedy=True) == 4).all()


@pytest.mark.parametrize("module", SCRIPTS)
def test_the_greedy_table_follows_the_network(module):
    torch.manual_seed(0)
    agent = module.Agent(gym.spaces.Discrete(100), 4, 32)
    greedy = module.action_table(agent, np.arange(100), CPU, greedy=True)
    expected = agent.action_probs(torch.arange(100)).argmax(-1).numpy()
    np.testing.assert_array_equal(greedy, expected)


@pytest.mark.parametrize("env_id", ["WindyGrid-v0", "CartPole-v1"])
def test_collect_samples_with_the_stream_it_is_given_or_acts_greedily(env_id):
    vector_env = reinforce.make_envs(env_id, 4)
    policy = FixedPolicy([0.4, 0.6] if env_id == "CartPole-v1" else [0.1, 0.2, 0.3, 0.4])
    actions = []
    for seed in [0, 0, 1]:
        vector_env.reset(seed=5)
        batch = reinforce.collect_episodes(vector_env, policy, CPU, 8, np.random.default_rng(seed))
        actions.append(batch["actions"][batch["valid"]])
    np.testing.assert_array_equal(actions[0], actions[1])  # the same stream, the same actions
    assert not np.array_equal(actions[0][:20], actions[2][:20])
    greedy = reinforce.collect_episodes(vector_env, policy, CPU, 8, None, greedy=True)
    assert (greedy["actions"] == len(policy.probs) - 1).all()


def test_evaluation_streams_long_runs_and_keeps_the_first_10000_returns():
    # CartPole pays +1 a step, so the mean return must equal the mean length; pushing always
    # right ends each episode in about 10 steps, so 12,000 episodes take a few seconds
    vector_env = reinforce.make_envs("CartPole-v1", 10)
    evaluation = reinforce.evaluate(vector_env, FixedPolicy([0.0, 1.0]), CPU, 12_000, 0)
    assert evaluation["mean_return"] == pytest.approx(evaluation["mean_length"], rel=1e-12)
    assert 8 < evaluation["mean_return"] < 11 and evaluation["success_rate"] is None
    assert 0 < evaluation["std_return"] < 2
    assert len(evaluation["returns"]) == 10_000  # the ones to log: the first 10,000
    # the running sums over ten chunks of 1,000 give the mean of the 10,000 returns
    again = reinforce.evaluate(vector_env, FixedPolicy([0.0, 1.0]), CPU, 10_000, 0)
    np.testing.assert_array_equal(again["returns"], evaluation["returns"])
    assert again["mean_return"] == pytest.approx(np.mean(again["returns"]), rel=1e-12)
    assert again["std_return"] == pytest.approx(np.std(again["returns"]), rel=1e-6)


def test_logs_episode_keeps_every_episode_then_fewer_per_decade():
    for module in SCRIPTS:
        logged = [n for n in range(1, 1_000_001) if module.logs_episode(n)]
        assert logged[:10_000] == list(range(1, 10_001))
        assert len([n for n in logged if 10_000 <= n < 100_000]) == 9_000
        assert len([n for n in logged if 100_000 <= n < 1_000_000]) == 9_000


@pytest.mark.parametrize("num_envs", [1, 3, 10, 16])
def test_collect_runs_exactly_the_asked_whole_episodes(num_envs):
    vector_env = envs.make("WindyGrid-v0", num_envs=num_envs)
    vector_env.reset(seed=0)
    rng, uniform = np.random.default_rng(0), FixedPolicy([0.25] * 4)
    for _ in range(3):  # several batches in a row: each starts from fresh resets
        batch = reinforce.collect_episodes(vector_env, uniform, CPU, 10, rng)
        valid, dones = batch["valid"], batch["dones"]
        assert len(batch["episode_returns"]) == 10 and dones.sum() == 10
        assert batch["episode_lengths"].sum() == valid.sum()
        assert not (dones & ~valid).any()
        # env i ran its fixed share of the 10 episodes
        share = [10 // num_envs + (i < 10 % num_envs) for i in range(num_envs)]
        assert dones.sum(axis=0).tolist() == share
        for env in range(num_envs):  # every episode starts at the start cell
            steps = np.flatnonzero(valid[:, env])
            if len(steps):
                starts = [steps[0], *(steps[1:][dones[steps[:-1], env]])]
                assert all(batch["obs"][t, env] == 0 for t in starts)
        rewards = batch["rewards"]
        assert batch["episode_returns"].sum() == pytest.approx(rewards[valid].sum())
        # each episode at the sample count when it ended: a distinct point, not a comb
        end_steps = batch["episode_end_steps"]
        assert end_steps.max() == valid.sum() and (end_steps >= batch["episode_lengths"]).all()
        if num_envs == 1:
            np.testing.assert_array_equal(end_steps, batch["episode_lengths"].cumsum())
        assert set(batch["episode_successes"]) <= {True, False}


@pytest.mark.parametrize("env_id", ["CartPole-v1", "Acrobot-v1"])
def test_collect_on_builtin_vector_envs(env_id):
    vector_env = reinforce.make_envs(env_id, 4)
    vector_env.reset(seed=0)
    agent = reinforce.Agent(
        vector_env.single_observation_space, vector_env.single_action_space.n, 8
    )
    batch = reinforce.collect_episodes(vector_env, agent, CPU, 6, np.random.default_rng(0))
    assert len(batch["episode_returns"]) == 6 and batch["episode_successes"] is None
    if env_id == "CartPole-v1":  # +1 a step: returns equal lengths
        np.testing.assert_array_equal(batch["episode_returns"], batch["episode_lengths"])
    assert batch["obs"].shape[1:] == (4, vector_env.single_observation_space.shape[0])


@pytest.fixture(scope="module", params=["reinforce", "a2c"])
def small_runs(request, tmp_path_factory):
    name = request.param
    runs = str(tmp_path_factory.mktemp(name))
    args = ["--total-episodes", "300", "--eval-episodes", "10", "--seed", "2", "--runs-dir", runs]
    first = run_in_process(f"{name}.py", *args, "--save-model")
    second = run_in_process(f"{name}.py", *args)
    return name, first, second


def test_script_end_to_end(small_runs):
    name, result, _ = small_runs
    summary = result.summary
    expected = ["eval_mean_return", "eval_success_rate", "eval_expected_return", "train_seconds",
                "env_steps", "run_dir"]  # fmt: skip
    assert list(summary) == expected
    run_dir = summary["run_dir"]
    assert os.path.basename(run_dir).startswith(f"WindyGrid-v0__{name}__2__")
    scalars = read_scalars(run_dir)
    assert len(scalars["charts/episodic_return"]) == 300
    assert sum(v for _, v in scalars["charts/episodic_length"]) == summary["env_steps"]
    episode_steps = [step for step, _ in scalars["charts/episodic_return"]]
    assert episode_steps == sorted(episode_steps) and episode_steps[-1] == summary["env_steps"]
    assert len(set(episode_steps)) > 200  # each episode where it ended, not 30 combs of 10
    assert len(scalars["losses/policy_loss"]) == len(scalars["losses/entropy"]) == 30
    assert scalars["charts/SPS"] and "charts/greedy_return" not in scalars
    evals = [v for _, v in scalars["eval/episodic_return"]]
    assert len(evals) == 10 and np.mean(evals) == pytest.approx(summary["eval_mean_return"])
    assert scalars["eval/success_rate"][0][1] == pytest.approx(summary["eval_success_rate"])
    # the raw return's spread (tens of reward units here), not the normalised one's 1.0
    assert all(v > 2 for _, v in scalars["charts/return_to_go_std"])
    if name == "a2c":
        assert len(scalars["losses/value_loss"]) == 30
        ratios = [v for _, v in scalars["charts/advantage_std_ratio"]]
        assert len(ratios) == 30 and all(0 < v < 2 for v in ratios)
        line = f"std(G - V(s)) / std(G): {np.mean(ratios):.3f} over the first 30 updates, "
        assert line + f"{np.mean(ratios):.3f} over the last 30\n" in result.stdout
    else:
        assert "losses/value_loss" not in scalars


def test_same_seed_same_logged_returns(small_runs):
    _, first, second = small_runs
    assert first.summary["run_dir"] != second.summary["run_dir"]
    logs = [read_scalars(r.summary["run_dir"]) for r in (first, second)]
    for tag in ["charts/episodic_return", "losses/policy_loss", "eval/episodic_return"]:
        assert logs[0][tag] == logs[1][tag]


def test_saved_model_evaluates_again_without_training(small_runs, tmp_path):
    name, first, _ = small_runs
    model = os.path.join(first.summary["run_dir"], "agent.pt")
    module = importlib.import_module(name)
    agent = module.Agent(gym.spaces.Discrete(100), 4, 128)
    agent.load_state_dict(torch.load(model))  # a plain state_dict
    again = run_in_process(
        f"{name}.py", "--load-model", model, "--eval-episodes", "10", "--seed", "2",
        "--runs-dir", str(tmp_path),
    )  # fmt: skip
    assert again.summary["env_steps"] == 0
    # the same seeded evaluation episodes as at the end of training
    for key in ["eval_mean_return", "eval_success_rate", "eval_expected_return"]:
        assert again.summary[key] == first.summary[key]
    # a re-evaluation is named apart from the training runs of its seed
    assert again.summary["run_dir"].endswith("-eval")
    assert os.path.basename(again.summary["run_dir"]).startswith(f"WindyGrid-v0__{name}__2__")


def independent_expected_return(probs: np.ndarray, horizon: int = 200) -> float:
    """Policy evaluation on WindyGrid's P, written apart from the scripts' own code."""
    model = gym.make("WindyGrid-v0").unwrapped.P
    values = np.zeros(100)
    for _ in range(horizon):
        values = np.array([
            sum(probs[s, a] * sum(p * (r + (0.0 if done else values[n]))
                                  for p, n, r, done in model[s][a])
                for a in range(4))
            for s in range(100)
        ])  # fmt: skip
    return values[0]


def test_exact_ruler_matches_an_independent_evaluation_of_the_saved_policy(small_runs):
    name, first, _ = small_runs
    run_dir = first.summary["run_dir"]
    module = importlib.import_module(name)
    agent = module.Agent(gym.spaces.Discrete(100), 4, 128)
    agent.load_state_dict(torch.load(os.path.join(run_dir, "agent.pt")))
    with torch.no_grad():
        probs = agent.action_probs(torch.arange(100)).double().numpy()
    greedy = np.eye(4)[probs.argmax(axis=1)]
    exact = first.summary["eval_expected_return"]
    independent = independent_expected_return(greedy)
    ruler = envs.exact_ruler(gym.make("WindyGrid-v0"))  # the scripts' ruler
    assert ruler.expected_return(probs.argmax(axis=1)) == pytest.approx(independent, abs=1e-6)
    assert exact == pytest.approx(independent, abs=1e-4)  # printed with 4 decimals
    scalars = read_scalars(run_dir)
    assert scalars["eval/expected_return"][0][1] == pytest.approx(exact, abs=1e-4)
    sampling = independent_expected_return(probs)
    assert scalars["eval/expected_return_stochastic"][0][1] == pytest.approx(sampling, abs=1e-3)
    # Learnt, though 300 episodes leave the greedy policy short of the goal: the sampling policy
    # gains 10 on the uniform one (-94.58) and on this seed's untrained network. Seeds 0-29:
    # -76 to -24, 15 to 71 above their untrained networks.
    torch.manual_seed(2)  # the script's first draws are its network's initial weights
    with torch.no_grad():
        untrained = module.Agent(gym.spaces.Discrete(100), 4, 128).action_probs(torch.arange(100))
    start = ruler.expected_return(untrained.double().numpy())
    uniform = ruler.expected_return(np.full((100, 4), 0.25))
    assert sampling >= max(uniform, start) + 10, (sampling, uniform, start)
    assert scalars["eval/optimal_return"][0][1] == pytest.approx(80.2079, abs=1e-3)
    # the noise-free learning curve: one point at each of the 10 progress reports
    curve = scalars["charts/expected_return"]
    assert len(curve) == 10 and curve[-1] == (first.summary["env_steps"], pytest.approx(exact))
    # cumulative regret, one point per training episode, at the episode's end step
    regret, returns = scalars["charts/regret"], scalars["charts/episodic_return"]
    assert [step for step, _ in regret] == [step for step, _ in returns]
    shortfall = np.cumsum([80.2079 - value for _, value in returns])
    np.testing.assert_allclose([value for _, value in regret], shortfall, rtol=1e-4)


def cartpole_baselines(module, seed: int, num_envs: int, episodes: int) -> tuple[float, float]:
    """The mean returns of the uniform random policy and of the untrained network of `seed` on
    the evaluation episodes that end a run of that seed (its env reset with seed + 10,000)."""
    eval_env = module.make_envs("CartPole-v1", num_envs)
    eval_env.reset(seed=seed + 10_000)  # CartPole draws only its start states: the same ones
    uniform = module.collect_episodes(
        eval_env, FixedPolicy([0.5, 0.5]), CPU, episodes, np.random.default_rng(0)
    )["episode_returns"].mean()
    torch.manual_seed(seed)  # the script's first draws are its network's initial weights
    untrained = module.Agent(eval_env.single_observation_space, 2, 128)
    greedy = module.evaluate(eval_env, untrained, CPU, episodes, seed + 10_000)
    return uniform, greedy["mean_return"]


@pytest.mark.parametrize("name", ["reinforce", "a2c"])
def test_learns_on_a_box_observation_env(name, tmp_path):
    result = run_in_process(
        f"{name}.py", "--env-id", "CartPole-v1", "--total-episodes", "200", "--num-envs", "4",
        "--episodes-per-batch", "4", "--eval-episodes", "10", "--eval-interval", "1500",
        "--interval-eval-episodes", "2", "--runs-dir", str(tmp_path),
    )  # fmt: skip
    assert "eval_success_rate" not in result.summary
    scalars = read_scalars(result.summary["run_dir"])
    update_ends = [step for step, _ in scalars["losses/policy_loss"]]
    assert len(update_ends) == 50
    # --eval-interval counts environment steps: at the first update at or past each multiple
    multiples = range(1500, update_ends[-1] + 1, 1500)
    expected = sorted({min(end for end in update_ends if end >= m) for m in multiples})
    assert [step for step, _ in scalars["charts/greedy_return"]] == expected and expected
    assert [step for step, _ in scalars["charts/train_seconds"]] == expected
    # Learnt: twice the random policy's return on the same 10 episodes (about 22), and 20 above
    # the untrained network's. Seeds 0-29 of this run: 81-424 (REINFORCE), 56-336 (A2C); random
    # 15-30, untrained 9-112, 39 or more below each seed's trained return.
    uniform, untrained = cartpole_baselines(importlib.import_module(name), 1, 4, 10)
    assert result.summary["eval_mean_return"] >= 2 * uniform, (result.summary, uniform)
    assert result.summary["eval_mean_return"] >= untrained + 20, (result.summary, untrained)


def bad_files(folder):
    """Files a user may pass to --load-model by mistake, by what they are."""
    files = {
        "random bytes": os.urandom(2000),
        "a text file": b"not a model\n",
    }
    paths = {}
    for what, content in files.items():
        paths[what] = folder / what.replace(" ", "_")
        paths[what].write_bytes(content)
    paths["a Q table"] = folder / "q_table.npy"
    np.save(paths["a Q table"], np.zeros((100, 4)))
    paths["a saved tensor"] = folder / "tensor.pt"
    torch.save(torch.zeros(3), paths["a saved tensor"])
    paths["a pickled module"] = folder / "module.pt"
    torch.save(a2c.Agent(gym.spaces.Discrete(100), 4, 128), paths["a pickled module"])
    return paths


@pytest.mark.parametrize("name", ["reinforce", "a2c"])
def test_bad_input_is_one_clear_line(name, tmp_path):
    files = bad_files(tmp_path)
    module = importlib.import_module(name)
    other_env, other_script, not_finite = (
        tmp_path / "frozenlake.pt", tmp_path / "other_script.pt", tmp_path / "nan.pt"
    )  # fmt: skip
    torch.save(module.Agent(gym.spaces.Discrete(16), 4, 128).state_dict(), other_env)
    other_module = reinforce if name == "a2c" else a2c
    torch.save(other_module.Agent(gym.spaces.Discrete(100), 4, 128).state_dict(), other_script)
    weights = module.Agent(gym.spaces.Discrete(100), 4, 128).state_dict()
    weights["actor.bias"][1] = float("nan")
    torch.save(weights, not_finite)
    missing_package = "tabular/CliffWalking-v0"  # a jax env
    cases = [
        (["--env-id", "Pendulum-v1"], ["Discrete actions", "Pendulum-v1", "Box"]),
        (["--env-id", "NoSuchEnv-v0"], ["cannot make environment"]),
        (["--num-envs", "0"], ["--num-envs"]),
        (["--num-envs", "11"], ["--num-envs must be <= --episodes-per-batch"]),
        (["--num-envs", "2000", "--episodes-per-batch", "2000"], ["--num-envs must be <= 1024"]),
        (["--episodes-per-batch", "0", "--gamma", "1.5"], ["--episodes-per-batch", "--gamma"]),
        (["--seed", "-1"], ["--seed must be in [0, 2**32 - 1]"]),
        (["--seed", "4294967296"], ["--seed must be in [0, 2**32 - 1]"]),
        (["--exp-name", "../x"], ["--exp-name must be one plain folder name"]),
        (["--exp-name", "a/b"], ["--exp-name must be one plain folder name"]),
        (["--exp-name", "x__1__2"], ["--exp-name must be one plain folder name"]),
        (["--total-episodes", "None"], ["set --total-episodes or --total-timesteps"]),
        (["--total-episodes", "0", "--eval-interval", "-1"],
         ["--total-episodes must be at least 1", "--eval-interval must be >= 0"]),
        (["--learning-rate", "nan"], ["--learning-rate must be a finite number"]),
        (["--gamma", "nan", "--max-grad-norm", "inf"], ["--gamma must be a finite", "--max-grad"]),
        (["--load-model", "missing.pt"], ["no such file", "missing.pt"]),
        (["--load-model", str(other_env)],
         ["size mismatch for trunk.0.weight", "torch.Size([128, 16])", "torch.Size([128, 100])"]),
        (["--load-model", str(other_script)],
         ["Missing key(s)" if name == "a2c" else "Unexpected key(s)", '"critic.weight"']),
        (["--load-model", str(not_finite)], ["it holds NaN or infinite weights"]),
    ]  # fmt: skip
    for path in files.values():  # foreign files: one generic reason, naming the file
        cases.append((["--load-model", str(path)], [f"cannot load {path}: not a state dict"]))
    if importlib.util.find_spec("jax") is None:
        cases.append((["--env-id", missing_package], ["needs the Python package 'jax'"]))
    if name == "a2c":
        cases.append((["--entropy-coef", "nan"], ["--entropy-coef must be a finite number"]))
        cases.append((["--value-coef", "-1"], ["--value-coef must be >= 0"]))
    runs = tmp_path / "runs"
    for flags, fragments in cases:
        result = run_in_process(f"{name}.py", *flags, "--runs-dir", str(runs), check=False)
        assert_user_error(result, *fragments)
    assert not runs.exists()  # a rejected run writes nothing


class DeviceChosen(Exception):
    """Raised where a script moves its network to a device: the run stops there."""


@pytest.mark.parametrize("name", ["reinforce", "a2c"])
def test_cuda_is_on_by_default_and_used_only_when_present(name, tmp_path, monkeypatch):
    assert importlib.import_module(name).Args().cuda is True

    def moved(module, *args, **kwargs):
        device = next((a for a in args if isinstance(a, torch.device | str)), kwargs.get("device"))
        raise DeviceChosen(torch.device(device).type)

    monkeypatch.setattr(torch.nn.Module, "to", moved)

    def device_chosen(gpu_present: bool, *flags: str) -> str:
        # no GPU is needed to see a present one chosen: the run stops at the network's move
        monkeypatch.setattr(torch.cuda, "is_available", lambda: gpu_present)
        with pytest.raises(DeviceChosen) as chosen:
            run_in_process(f"{name}.py", *flags, "--runs-dir", str(tmp_path))
        return str(chosen.value)

    assert device_chosen(True) == "cuda"  # --cuda is the default
    assert device_chosen(True, "--no-cuda") == "cpu"
    assert device_chosen(False) == "cpu"
    assert device_chosen(False, "--cuda") == "cpu"


def test_a2c_on_frozenlake_warns_of_nothing(tmp_path):
    # every early return is 0: the std ratio once divided by zero and printed "-inf% smaller"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        result = run_in_process("a2c.py", "--env-id", "FrozenLake-v1", "--total-episodes", "20",
                                "--eval-episodes", "5", "--runs-dir", str(tmp_path))  # fmt: skip
    assert "inf" not in result.stdout and "nan" not in result.stdout
    assert "eval_expected_return" in result.summary  # FrozenLake has P too


@pytest.mark.parametrize("name", ["reinforce", "a2c"])
def test_progress_follows_the_budget_that_ends_the_run(name, tmp_path):
    result = run_in_process(
        f"{name}.py", "--env-id", "CartPole-v1", "--num-envs", "4", "--episodes-per-batch", "4",
        "--total-timesteps", "2000", "--eval-episodes", "2", "--runs-dir", str(tmp_path),
    )  # fmt: skip
    progress = [line for line in result.stdout.splitlines() if line.startswith("[")]
    assert len(progress) >= 8 and progress[-1].startswith("[100%]")
    assert 2000 <= result.summary["env_steps"] < 2000 + 4 * 500


@pytest.mark.parametrize("name", ["reinforce", "a2c"])
@pytest.mark.parametrize("num_envs", [1, 2])
def test_a_step_budget_starts_no_episode_once_spent(name, num_envs, tmp_path):
    # MountainCar's episodes all last 200 steps for a new policy: 10 a batch would be 2,000
    result = run_in_process(
        f"{name}.py", "--env-id", "MountainCar-v0", "--episodes-per-batch", "10", "--num-envs",
        str(num_envs), "--total-timesteps", "300", "--total-episodes", "None", "--hidden-size",
        "8", "--eval-episodes", "1", "--runs-dir", str(tmp_path),
    )  # fmt: skip
    assert result.summary["env_steps"] == 400  # past 300 only by the episodes under way
    lengths = read_scalars(result.summary["run_dir"])["charts/episodic_length"]
    assert [length for _, length in lengths] == [200, 200]


def test_a_killed_run_keeps_its_scalars(tmp_path):
    # Runs far from their first progress report, killed with SIGKILL once their event files
    # hold episodes (scalars are written at least every 5 s of training), whatever the load.
    runs = tmp_path / "runs"
    processes = [
        subprocess.Popen(
            [sys.executable, script, "--total-episodes", "10000000", "--runs-dir", str(runs)],
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            env=dict(os.environ, OMP_NUM_THREADS="1"),
        )
        for script in ["a2c.py", "qlearning_tabular.py"]
    ]  # fmt: skip
    written = {}  # episodes each event file held before the kill

    def episodes_logged(run_dir):
        return len(read_scalars(run_dir).get("charts/episodic_return", []))

    deadline = time.monotonic() + 600  # only a guard against a run that never writes
    while len(written) < 2 or min(written.values()) <= 10:
        assert all(p.poll() is None for p in processes), "a run stopped by itself"
        assert time.monotonic() < deadline, f"no scalars written: {written}"
        written = {run_dir: episodes_logged(run_dir) for run_dir in runs.glob("*")}
        time.sleep(0.2)
    for process in processes:
        process.kill()
        process.wait()
    assert sorted(runs.iterdir()) == sorted(written)
    for run_dir, episodes in written.items():
        assert episodes_logged(run_dir) >= episodes, run_dir.name  # the kill lost none


def test_ctrl_c_keeps_the_logs_and_exits_130(tmp_path):
    # a real process: the signal reaches it once the first tenth's progress line is out
    result = interrupt_script(
        "reinforce.py", "--total-episodes", "5000", "--runs-dir", str(tmp_path),
        sig=signal.SIGINT, wait_for="[ 10%]",
    )  # fmt: skip
    assert result.stdout.splitlines()[-1].startswith("[ 10%] episode=500 global_step=")
    assert result.returncode == 130 and "Traceback" not in result.stderr
    (line,) = result.stderr.strip().splitlines()
    (run_dir,) = tmp_path.iterdir()
    assert line.startswith("interrupted at global_step=") and f"{run_dir} keeps the logs" in line
    scalars = read_scalars(run_dir)
    assert len(scalars["charts/episodic_return"]) >= 500 and scalars["losses/policy_loss"]
    assert "summary" not in result.stdout


def test_a_step_budget_alone_ends_the_run(tmp_path):
    result = run_in_process(
        "a2c.py", "--total-episodes", "None", "--total-timesteps", "3000", "--eval-episodes", "2",
        "--runs-dir", str(tmp_path),
    )  # fmt: skip
    assert 3000 <= result.summary["env_steps"] < 3000 + 10 * 200
    progress = [line for line in result.stdout.splitlines() if line.startswith("[")]
    assert progress[-1].startswith("[100%] episode=") and "entropy=" in progress[-1]


@pytest.mark.parametrize("name", ["reinforce", "a2c"])
def test_a_kill_while_saving_leaves_no_part_and_a_truncated_file_is_named(
    name, tmp_path, monkeypatch
):
    def killed_saving(state, file):  # SIGTERM inside torch.save, deterministically
        assert file.name.endswith("agent.pt.partial"), "written beside it, then renamed"
        file.write(b"PK\x03\x04")  # a part of the file
        raise KeyboardInterrupt

    save = torch.save
    monkeypatch.setattr(torch, "save", killed_saving)
    flags = ["--total-episodes", "20", "--eval-episodes", "2", "--runs-dir", str(tmp_path)]
    result = run_in_process(f"{name}.py", *flags, "--save-model", check=False)
    assert result.returncode == 130 and "interrupted at global_step=" in result.stderr
    (run_dir,) = tmp_path.iterdir()
    assert not [file for file in os.listdir(run_dir) if file.startswith("agent")]
    model = tmp_path / "agent.pt"
    save(importlib.import_module(name).Agent(gym.spaces.Discrete(100), 4, 8).state_dict(), model)
    model.write_bytes(model.read_bytes()[:-30])  # cut off before its end
    result = run_in_process(f"{name}.py", "--load-model", str(model), check=False)
    assert_user_error(result, f"cannot load {model}: the file is truncated")


@pytest.mark.parametrize("name", ["reinforce", "a2c"])
def test_a_full_disk_is_one_line_and_what_was_written_stays_readable(name, tmp_path, monkeypatch):
    flags = ["--total-episodes", "600", "--eval-episodes", "2", "--runs-dir", str(tmp_path)]
    first = run_in_process(f"{name}.py", *flags)
    fill_disk_after(monkeypatch, 20_000)  # the second run's event file fills it
    result = run_in_process(f"{name}.py", *flags, "--seed", "2", check=False)
    assert_user_error(result, "cannot write", "events.out.tfevents", "No space left", "MB free")
    (run_dir,) = tmp_path.glob(f"*__{name}__2__*")
    assert read_scalars(first.summary["run_dir"])["eval/episodic_return"]
    assert read_scalars(run_dir)["charts/episodic_return"]  # up to where the disk filled
    fill_disk_after(monkeypatch, 0)  # the run folder can be made, nothing written in it
    result = run_in_process(f"{name}.py", *flags, "--seed", "3", check=False)
    assert_user_error(result, "cannot write", "events.out.tfevents", "No space left")
    assert not list(tmp_path.glob(f"*__{name}__3__*"))  # it would hold an empty event file only
    monkeypatch.undo()

    def full(fd):  # the logs fit, the model does not
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", full)
    result = run_in_process(f"{name}.py", *flags, "--seed", "4", "--save-model", check=False)
    assert_user_error(result, "agent.pt: No space left on device (it needs 0.0", "MB free)")
    (run_dir,) = tmp_path.glob(f"*__{name}__4__*")
    assert not [file for file in os.listdir(run_dir) if file.startswith("agent")]


@pytest.mark.parametrize("name", ["reinforce", "a2c"])
def test_the_exact_value_comes_first_and_a_long_evaluation_prints_its_progress(
    name, tmp_path, monkeypatch
):
    monkeypatch.setattr(envs, "PROGRESS_SECONDS", 0.0)  # a line at every step, none waited for
    flags = ["--total-episodes", "20", "--eval-episodes", "3", "--runs-dir", str(tmp_path)]
    lines = run_in_process(f"{name}.py", *flags).stdout.splitlines()
    progress = [i for i, line in enumerate(lines) if line.startswith("[eval ")]
    (exact,) = [i for i, line in enumerate(lines) if line.startswith("exact expected return")]
    assert exact < progress[0] and len(progress) >= 3
    assert re.fullmatch(r"\[eval +\d+%\] episode=\d/3 steps=\d+ mean_return=\S+", lines[-3])
