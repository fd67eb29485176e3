"""The critic's ruler: a critic's estimate of its greedy policy's value beside the true value,
from evaluation episodes (the discounted return-to-go where the episode tells it) or, where the
env has a model, exactly."""

import importlib
import math
import os
import re

import envs

import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.nn as nn
from scripttools import read_scalars, run_in_process


def test_true_values_of_a_terminated_episode_are_its_returns_to_go():
    rewards = np.array([1.0, 2.0, 4.0])
    np.testing.assert_allclose(envs.true_values(rewards, True, 0.5), [1 + 1 + 1, 2 + 2, 4])
    np.testing.assert_allclose(envs.true_values(rewards, True, 1.0), [7, 6, 4])
    np.testing.assert_allclose(envs.true_values(rewards, True, 0.0), [1, 2, 4])


def test_a_cut_episode_tells_only_the_values_whose_unseen_tail_is_negligible():
    rewards = np.ones(1000)
    values = envs.true_values(rewards, False, 0.99)
    known = ~np.isnan(values)
    # 0.99^459 < 1% <= 0.99^458: the steps 459 or more before the cut are known
    assert 0.99**459 < envs.UNSEEN_TAIL <= 0.99**458
    assert known.sum() == 1000 - 458 and known[:542].all() and not known[542:].any()
    np.testing.assert_allclose(values[0], (1 - 0.99**1000) / 0.01)
    np.testing.assert_allclose(values[541], (1 - 0.99**459) / 0.01)
    assert np.isnan(envs.true_values(rewards, False, 1.0)).all()  # gamma 1: no tail is small
    assert np.isnan(envs.true_values(rewards[:200], False, 0.99)).all()  # Pendulum's 200 steps


class Corridor(gym.Env):
    """Three steps right to the goal, reward 1 each; 'stay' (action 0) goes nowhere."""

    observation_space = gym.spaces.Box(0.0, 3.0, (1,))
    action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.position = 0
        return np.array([0.0], np.float32), {}

    def step(self, action):
        self.position += int(action)
        obs = np.array([self.position], np.float32)
        return obs, 1.0, self.position == 3, False, {}


def test_evaluate_judges_the_critic_on_the_steps_it_took():
    env = gym.wrappers.TimeLimit(Corridor(), max_episode_steps=600)
    seen = []

    def q_value(obs, actions):  # a critic that says 2 + position
        seen.append((obs.copy(), actions.copy()))
        return 2.0 + obs[:, 0]

    result = envs.evaluate(env, lambda obs: 1, 2, seed=0, q_value=q_value, gamma=0.5)
    assert result["q_steps"] == 6  # both episodes, every step: they terminated
    assert result["q_estimate"] == pytest.approx(np.mean([2, 3, 4]))
    assert result["q_true"] == pytest.approx(np.mean([1.75, 1.5, 1.0]))
    np.testing.assert_array_equal(seen[0][0][:, 0], [0, 1, 2])  # the states acted from
    np.testing.assert_array_equal(seen[0][1], [1, 1, 1])  # and the actions taken in them
    # A policy that stays is cut by the limit: the last 458 of its 600 steps tell nothing.
    stays = envs.evaluate(env, lambda obs: 0, 1, seed=0, q_value=q_value, gamma=0.99)
    assert stays["q_steps"] == 600 - 458
    assert stays["q_true"] == pytest.approx(np.mean((1 - 0.99 ** np.arange(600, 458, -1)) / 0.01))
    none = envs.evaluate(env, lambda obs: 0, 1, seed=0, q_value=q_value, gamma=1.0)
    assert none["q_steps"] == 0 and none["q_estimate"] is None and none["q_true"] is None
    plain = envs.evaluate(env, lambda obs: 1, 2, seed=0)
    assert plain["q_steps"] == 0 and plain["mean_return"] == result["mean_return"] == 3.0


def policy_evaluation(env: gym.Env, actions: np.ndarray, gamma: float) -> np.ndarray:
    """Q^pi by sweeping the toy-text model `P` until it settles: no matrix solve."""
    model = env.unwrapped.P
    q = np.zeros((len(model), len(model[0])))
    for _ in range(2500):  # 0.99^2500: the tail is below 1e-10 of the values
        v = q[np.arange(len(q)), actions]
        q = np.array(
            [
                [
                    sum(p * (r + (0 if done else gamma * v[s2])) for p, s2, r, done in model[s][a])
                    for a in range(len(model[s]))
                ]  # fmt: skip
                for s in range(len(model))
            ]
        )
    return q


def test_the_exact_q_of_a_greedy_policy_matches_a_sweep_of_the_model(gamma=0.99):
    env = gym.make("WindyGrid-v0")
    ruler = envs.exact_ruler(env)
    actions = np.random.default_rng(0).integers(4, size=100)
    actions[np.arange(100) % 10 < 9] = 3  # right, then down the last column: it ends
    actions[np.arange(100) % 10 == 9] = 1
    exact = ruler.discounted_q_values(actions, gamma)
    np.testing.assert_allclose(exact, policy_evaluation(env, actions, gamma), atol=1e-6)
    critic = np.where(np.eye(4, dtype=bool)[actions], exact, -1e6)  # knows Q^pi, greedy = pi
    estimate, true = envs.exact_ruler(env).judge_critic(critic, gamma)
    assert estimate == pytest.approx(true) == pytest.approx(exact[0, 3])
    estimate, _ = ruler.judge_critic(critic + 5.0, gamma)  # one that overestimates by 5
    assert estimate == pytest.approx(true + 5.0)


def test_an_endless_policy_has_no_exact_value_at_gamma_one():
    ruler = envs.exact_ruler(gym.make("WindyGrid-v0"))
    up = np.zeros(100, dtype=int)  # against the top wall: it may never end
    assert ruler.discounted_q_values(up, 1.0) is None
    assert ruler.judge_critic(np.tile([1.0, 0.0, 0.0, 0.0], (100, 1)), 1.0) is None
    assert math.isfinite(ruler.discounted_q_values(up, 0.99)[0, 0])


def replay_the_evaluation(env, act, q_of, episodes: int, seed: int, gamma: float) -> dict:
    """The final evaluation's greedy episodes again, outside the script (reset with `seed`, then
    unseeded, as envs.evaluate does): their returns and, over the steps whose true value an
    episode tells (envs.true_values not NaN), the critic's Q `q_of(obs, actions)` and those true
    values, step by step, and `judged`, how many steps of each episode they are."""
    returns, estimates, true = [], [], []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed if episode == 0 else None)
        steps, done = [], False
        while not done:
            action = act(obs)
            next_obs, reward, terminated, truncated, _ = env.step(action)
            steps.append((obs, action, float(reward)))
            obs, done = next_obs, terminated or truncated
        visited, actions, rewards = (np.array(column) for column in zip(*steps, strict=True))
        values = envs.true_values(rewards, terminated, gamma)
        known = ~np.isnan(values)
        with torch.no_grad():
            q = q_of(torch.as_tensor(visited[known]), torch.as_tensor(actions[known]))
        returns.append(rewards.sum())
        estimates.append(q.numpy())
        true.append(values[known])
    judged = [len(values) for values in true]
    return {"returns": returns, "q": np.concatenate(estimates), "true": np.concatenate(true),
            "judged": judged}  # fmt: skip


def assert_each_evaluation_is_printed(stdout: str, scalars: dict) -> None:
    """Each --eval-interval evaluation puts its greedy return on a progress line, at its step,
    as logged (and no other line carries one)."""
    printed = re.findall(r"^\[.* global_step=(\d+) .*greedy_return=(\S+) SPS=", stdout, re.M)
    logged = scalars["charts/greedy_return"]
    assert [int(step) for step, _ in printed] == [step for step, _ in logged]
    for (_, text), (_, value) in zip(printed, logged, strict=True):
        assert float(text) == pytest.approx(value, abs=0.0051)  # 2 decimals of a float32
    assert stdout.count("greedy_return=") == len(logged)


BLIND = "the critic's ruler judged no step: every episode was cut by the time limit"
OFF_POLICY = ["ddpg_continuous_action", "td3_continuous_action", "sac_continuous_action"]
# InvertedPendulum's episodes end when the pole falls: every step's true value is known.
# Evaluations at the first episode ends past steps 250 and 500: between the tenths' reports.
FLAGS = ["--env-id", "InvertedPendulum-v5", "--total-timesteps", "600", "--learning-starts",
         "200", "--batch-size", "16", "--buffer-size", "1000", "--hidden-sizes", "8", "8",
         "--eval-episodes", "3", "--eval-interval", "250"]  # fmt: skip


def replay_the_saved_agent(name: str, run_dir: str, env_id: str, episodes: int) -> dict:
    """An online continuous script's agent.pt from `run_dir`, loaded into the script's own Actor
    and critic here, and its final evaluation replayed (--seed 1's seed, gamma 0.99): the critic's
    estimate is Q(s, mu(s)), the smaller twin's where there are two. Also `twins_differ`: whether
    the first twin's value alone would have passed for the minimum (DDPG: None, one critic)."""
    module = importlib.import_module(name)
    env = module.make_env(env_id, None)
    critic_class = getattr(module, "TwinCritic", None) or module.Critic  # DDPG's one critic
    spaces = (env.observation_space, env.action_space)
    agent = nn.ModuleDict(
        {"actor": module.Actor(*spaces, (8, 8)), "critic": critic_class(*spaces, (8, 8))}
    )
    agent.load_state_dict(torch.load(os.path.join(run_dir, "agent.pt"), weights_only=True))
    asked = []

    def q_of(obs, actions):
        q = agent["critic"](obs, actions)
        asked.append(q)
        return q.min(dim=0).values if q.ndim == 2 else q

    def act(obs):
        return module.greedy_action(agent["actor"], obs, torch.device("cpu"))

    replay = replay_the_evaluation(env, act, q_of, episodes, 1 + 10_000, 0.99)
    q = torch.cat(asked, dim=-1)
    replay["twins_differ"] = not torch.allclose(q[0], q[1]) if q.ndim == 2 else None
    return replay


@pytest.mark.parametrize("name", OFF_POLICY)
def test_the_continuous_critics_log_their_estimate_beside_the_true_value(name, tmp_path):
    result = run_in_process(f"{name}.py", *FLAGS, "--save-model", "--runs-dir", str(tmp_path))
    run_dir = result.summary["run_dir"]
    scalars = read_scalars(run_dir)
    for tag in ("q_estimate", "q_true"):  # at each interval's evaluation, and the last
        assert [step // 250 for step, _ in scalars[f"charts/{tag}"]] == [1, 2], tag
        assert [step for step, _ in scalars[f"eval/{tag}"]] == [600], tag
    assert_each_evaluation_is_printed(result.stdout, scalars)
    # the saved critic, asked here about each step the ruler counts, said what was logged
    replay = replay_the_saved_agent(name, run_dir, "InvertedPendulum-v5", 3)
    logged = [value for _, value in scalars["eval/episodic_return"]]
    np.testing.assert_allclose(logged, replay["returns"], rtol=1e-6)  # the same episodes
    assert scalars["eval/q_estimate"][0][1] == pytest.approx(replay["q"].mean(), rel=1e-5)
    assert scalars["eval/q_true"][0][1] == pytest.approx(replay["true"].mean(), rel=1e-5)
    assert replay["twins_differ"] is (None if name == "ddpg_continuous_action" else True)
    assert 0 < replay["true"].mean() < (1 - 0.99**1000) / 0.01  # rewards of 1 a step, discounted
    line = next(line for line in result.stdout.splitlines() if line.startswith("greedy evalua"))
    q_true = scalars["eval/q_true"][0][1]
    assert f"against a true {q_true:.2f} over {len(replay['true'])} steps" in line
    assert BLIND not in result.stdout


def test_no_true_value_no_ruler(tmp_path):
    # MountainCar's episodes, for a policy that does not reach the flag, last its 200-step
    # limit (Pendulum's, for the continuous scripts, in their own tests): no step's value is
    # told, none is logged, and the evaluation's line says why, once.
    flags = [*FLAGS[2:], "--env-id", "MountainCar-v0", "--interval-eval-episodes", "1",
             "--runs-dir", str(tmp_path)]  # fmt: skip
    result = run_in_process("dqn.py", *flags)
    scalars = read_scalars(result.summary["run_dir"])
    assert [step // 250 for step, _ in scalars["charts/greedy_return"]] == [1, 2]
    assert not [tag for tag in scalars if tag.endswith(("q_estimate", "q_true"))]
    assert "the critic's Q" not in result.stdout
    (line,) = [line for line in result.stdout.splitlines() if BLIND in line]
    assert line.startswith("greedy evaluation, 3 episodes: mean return -200.000 (std 0.000), ")
    assert line.endswith("too soon for any step's true value to be known at gamma 0.99")


def test_dqn_on_windygrid_is_judged_exactly(tmp_path):
    flags = ["--total-timesteps", "1200", "--learning-starts", "300", "--eval-interval", "600",
             "--eval-episodes", "2", "--save-model", "--runs-dir", str(tmp_path)]  # fmt: skip
    result = run_in_process("dqn.py", *flags)
    scalars = read_scalars(result.summary["run_dir"])
    assert [step // 600 for step, _ in scalars["charts/q_true"]] == [1, 2]
    import torch

    from dqn import QNetwork, q_table_of

    network = QNetwork(gym.spaces.Discrete(100), 4, (128,))
    network.load_state_dict(torch.load(f"{result.summary['run_dir']}/q_network.pt"))
    q_table = q_table_of(network, 100, torch.device("cpu"))
    estimate, true = envs.exact_ruler(gym.make("WindyGrid-v0")).judge_critic(q_table, 0.99)
    assert scalars["eval/q_estimate"][0][1] == pytest.approx(estimate, rel=1e-5)
    assert scalars["eval/q_true"][0][1] == pytest.approx(true, rel=1e-5)
    assert "(exact, at the start)" in result.stdout
