"""The offline scripts, TD3+BC (td3_bc.py) and IQL (iql.py): their losses against hand
computations, the Q target's mask, and each script end to end on a small Hopper dataset that
this file writes itself."""

import copy
import math
import os
import pickle
import re

import envs

import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F
from scripttools import assert_user_error, read_scalars, run_in_process
from test_critic_ruler import replay_the_evaluation

import iql
import td3_bc

SCRIPTS = ["td3_bc.py", "iql.py"]
TINY = ["--hidden-sizes", "16", "16", "--batch-size", "32"]
TINY_EVAL = ["--interval-eval-episodes", "1", "--eval-episodes", "2"]


def write(path, trajectories) -> str:
    with open(path, "wb") as file:
        pickle.dump(trajectories, file)
    return str(path)


@pytest.fixture(scope="module")
def hopper_data(tmp_path_factory):
    """20 Hopper-v5 episodes of a fixed noisy policy, tanh(s W + b + noise), in D4RL's layout:
    its actions are far from an untrained actor's (about 0), so cloning them shows. Hopper falls
    within 35 to 45 steps of it: short episodes, and cheap evaluations of the clones."""
    root = tmp_path_factory.mktemp("offline")
    env, rng = gym.make("Hopper-v5"), np.random.default_rng(0)
    weights, bias = rng.normal(size=(11, 3)) * 0.3, np.array([0.5, 0.5, -0.5])
    trajectories = []
    for episode in range(20):
        obs, _ = env.reset(seed=episode)
        steps, done = [], False
        while not done:
            action = np.tanh(obs @ weights + bias + 0.2 * rng.normal(size=3)).astype(np.float32)
            next_obs, reward, terminated, truncated, _ = env.step(action)
            steps.append((obs, action, reward, terminated, truncated, next_obs))
            obs, done = next_obs, terminated or truncated
        columns = [np.array(column) for column in zip(*steps, strict=True)]
        keys = ("observations", "actions", "rewards", "terminals", "timeouts", "next_observations")
        trajectories.append(
            {key: c.astype(bool if key in ("terminals", "timeouts") else np.float32)
             for key, c in zip(keys, columns, strict=True)}
        )  # fmt: skip
    env.close()
    return {"root": root, "path": write(root / "hopper.pkl", trajectories), "data": trajectories}


# TD3+BC's actor loss, by hand: Q = (1, -2, 3, 2), mean |Q| = 2, mean Q = 1, so with alpha 2.5
# lambda = 1.25 and the Q term is -1.25; mu(s) - a = (1, 0), (0, 1), (2, 0), (0, 0), whose
# squares sum to 6 over 8 numbers: the cloning term is 0.75.
Q_VALUES = [1.0, -2.0, 3.0, 2.0]
DATA_ACTIONS = [[0.0, 0.0], [1.0, -1.0], [-1.0, 0.5], [0.5, 0.5]]
ACTIONS = [[1.0, 0.0], [1.0, 0.0], [1.0, 0.5], [0.5, 0.5]]


def actor_loss(**flags):
    q_values = torch.tensor(Q_VALUES, requires_grad=True)
    actions = torch.tensor(ACTIONS, requires_grad=True)
    loss, bc_loss = td3_bc.td3_bc_actor_loss(
        q_values, actions, torch.tensor(DATA_ACTIONS), td3_bc.Args(**flags)
    )
    loss.backward()
    return loss, bc_loss, q_values.grad, actions.grad


def test_td3_bc_actor_loss_weighs_q_by_alpha_over_mean_abs_q_undifferentiated():
    loss, bc_loss, q_grad, action_grad = actor_loss(alpha=2.5)
    assert loss.item() == pytest.approx(0.75 - 1.25)
    assert bc_loss.item() == pytest.approx(0.75) and not bc_loss.requires_grad
    # lambda is a constant: d loss / d Q_i = -lambda / n, with no term through mean |Q|
    # (differentiated, it would add lambda mean(Q) sign(Q_i) / (n mean |Q|))
    assert torch.equal(q_grad, torch.full((4,), -1.25 / 4))
    differences = torch.tensor(ACTIONS) - torch.tensor(DATA_ACTIONS)
    torch.testing.assert_close(action_grad, 2 * differences / 8)


def test_td3_bc_with_alpha_0_is_behaviour_cloning_and_without_cloning_offline_td3():
    loss, bc_loss, q_grad, _ = actor_loss(alpha=0.0)  # BC: the MSE, nothing from Q
    expected = F.mse_loss(torch.tensor(ACTIONS), torch.tensor(DATA_ACTIONS))
    assert loss.item() == bc_loss.item() == expected.item() == pytest.approx(0.75)
    assert q_grad is None
    loss, bc_loss, q_grad, action_grad = actor_loss(alpha=2.5, behavior_cloning=False)
    assert loss.item() == pytest.approx(-1.25)
    assert bc_loss.item() == pytest.approx(0.75)  # still returned, to log
    assert torch.equal(q_grad, torch.full((4,), -1.25 / 4))
    assert action_grad is None  # here the actor moves through Q alone


def test_expectile_loss_is_asymmetric():
    up, down = torch.tensor([2.0]), torch.tensor([-2.0])
    assert iql.expectile_loss(up, 0.7).item() == pytest.approx(0.7 * 4)
    assert iql.expectile_loss(down, 0.7).item() == pytest.approx(0.3 * 4)
    mixed = torch.tensor([2.0, -1.0])
    assert iql.expectile_loss(mixed, 0.9).item() == pytest.approx((0.9 * 4 + 0.1 * 1) / 2)
    differences = torch.tensor([0.5, -3.0, 1.5, 0.0])
    assert iql.expectile_loss(differences, 0.5).item() == pytest.approx(
        F.mse_loss(differences, torch.zeros(4)).item() / 2
    )


def test_advantage_weights_are_exp_beta_a_clipped_at_max_weight():
    advantages = torch.tensor([0.0, 1.0, -1.0, 2.0])
    weights = iql.advantage_weights(advantages, iql.Args(beta=3.0, max_weight=100.0))
    # exp(6) = 403 is clipped to 100
    torch.testing.assert_close(weights, torch.tensor([1.0, math.exp(3.0), math.exp(-3.0), 100.0]))


def test_iql_actor_loss_is_the_advantage_weighted_squared_error_of_the_data_s_actions():
    obs_space, action_space = gym.spaces.Box(-np.inf, np.inf, (3,)), gym.spaces.Box(-1, 1, (2,))
    agent = nn.ModuleDict(
        {
            "actor": iql.Actor(obs_space, action_space, (4,)),
            "critic": iql.TwinCritic(obs_space, action_space, (4,)),
            "value": iql.ValueNetwork(obs_space, (1,)),
        }
    )
    target_agent = copy.deepcopy(agent)
    with torch.no_grad():
        for parameter in [*agent.parameters(), *target_agent.parameters()]:
            parameter.zero_()
        # V(s) = s[0], as relu(s[0] + 100) - 100; the online twins say 7 and 9 everywhere, the
        # target twins 2.5 and 1.5 (their min, 1.5, is the one to read); mu(s) = (0.5, -0.25)
        first, last = agent["value"].network[0], agent["value"].network[2]
        first.weight[0, 0], first.bias[0], last.weight[0, 0], last.bias[0] = 1, 100, 1, -100
        agent["critic"].biases[-1].copy_(torch.tensor([7.0, 9.0]).view(2, 1, 1))
        target_agent["critic"].biases[-1].copy_(torch.tensor([2.5, 1.5]).view(2, 1, 1))
        agent["actor"].network[-1].bias.copy_(torch.atanh(torch.tensor([0.5, -0.25])))
    data_actions = np.array([[0.0, 0.0], [1.0, -1.0], [0.5, 0.5], [-1.0, 1.0]], np.float32)
    v = np.array([0.0, 1.0, -1.0, 2.0])
    batch = {
        "obs": torch.tensor(np.stack([v, np.ones(4), -np.ones(4)], 1), dtype=torch.float32),
        "actions": torch.tensor(data_actions), "rewards": torch.zeros(4),
        "next_obs": torch.zeros(4, 3), "terminations": torch.zeros(4, dtype=torch.bool),
    }  # fmt: skip
    optimizers = {name: torch.optim.Adam(agent[name].parameters(), lr=1e-3) for name in agent}
    args = iql.Args(beta=2.0, max_weight=100.0)
    losses = iql.iql_update(agent, target_agent, optimizers, batch, args)
    # by hand: A = min target Q - V(s) before V's step = (1.5, 0.5, 2.5, -0.5); weights
    # exp(2 A) = (e^3, e, e^5 = 148.4 -> 100, e^-1); squared errors summed over the action's
    # two numbers: (0.3125, 0.8125, 0.5625, 3.8125); the loss is their weighted mean
    weights = np.minimum(np.exp(2.0 * (1.5 - v)), 100.0)
    squared_errors = ((np.array([0.5, -0.25]) - data_actions) ** 2).sum(axis=1)
    np.testing.assert_allclose(squared_errors, [0.3125, 0.8125, 0.5625, 3.8125])
    expected = np.mean(weights * squared_errors)
    assert losses["losses/actor_loss"].item() == pytest.approx(expected, rel=1e-5)
    assert losses["losses/advantage_weight"].item() == pytest.approx(weights.mean(), rel=1e-5)


def test_iql_reward_scale_is_1000_over_the_spread_of_the_trajectory_returns():
    def trajectory(rewards):  # returns 6, 10 and -4 below: the spread is 14
        steps = len(rewards)
        return {"observations": np.arange(2.0 * steps).reshape(steps, 2), "actions":
                np.zeros((steps, 1)), "rewards": np.array(rewards, np.float32), "terminals":
                np.eye(steps, dtype=bool)[-1]}  # fmt: skip

    trajectories = [trajectory([1.0, 2.0, 3.0]), trajectory([10.0]), trajectory([-4.0, 0.0])]
    data = envs.transitions(trajectories)
    normalizer = iql.Normalizer(gym.spaces.Box(-np.inf, np.inf, (2,)))
    normalizer.fit(data["obs"], envs.dataset_returns(trajectories))
    assert normalizer.reward_scale.item() == pytest.approx(1000 / 14)
    equal = [trajectory([1.0, 2.0]), trajectory([3.0])]  # no spread: rewards left as they are
    normalizer.fit(envs.transitions(equal)["obs"], envs.dataset_returns(equal))
    assert normalizer.reward_scale.item() == 1.0


def test_iql_bootstraps_q_from_v_of_the_next_state_and_a_terminal_from_r_alone():
    obs_space, action_space = gym.spaces.Box(-np.inf, np.inf, (3,)), gym.spaces.Box(-1, 1, (2,))
    torch.manual_seed(0)
    agent = nn.ModuleDict(
        {
            "actor": iql.Actor(obs_space, action_space, (8,)),
            "critic": iql.TwinCritic(obs_space, action_space, (8,)),
            "value": iql.ValueNetwork(obs_space, (1,)),
        }
    )
    with torch.no_grad():  # V(s) = s[0]: relu(s[0] + 100) - 100
        first, last = agent["value"].network[0], agent["value"].network[2]
        first.weight.zero_()
        first.weight[0, 0], first.bias[0], last.weight[0, 0], last.bias[0] = 1, 100, 1, -100
    target_agent = copy.deepcopy(agent)
    with torch.no_grad():  # the target twins differ from the online ones
        for parameter in target_agent["critic"].parameters():
            parameter.mul_(-2)
    optimizers = {name: torch.optim.Adam(agent[name].parameters(), lr=1e-3) for name in agent}
    obs = torch.tensor([[0.0, 1.0, 2.0], [0.0, -1.0, 0.5]])  # V(s) = 0
    next_obs = torch.tensor([[5.0, 0.0, 0.0], [7.0, 3.0, -3.0]])  # V(s') = 5 and 7
    batch = {
        "obs": obs, "actions": torch.tensor([[0.5, -0.5], [0.1, 0.9]]),
        "rewards": torch.tensor([1.0, 2.0]), "next_obs": next_obs,
        "terminations": torch.tensor([True, False]),
    }  # fmt: skip
    with torch.no_grad():
        q_before = agent["critic"](obs, batch["actions"])
        q_data = target_agent["critic"](obs, batch["actions"]).min(0).values
    args = iql.Args(gamma=0.9, expectile=0.7, tau=0.005)
    losses = iql.iql_update(agent, target_agent, optimizers, batch, args)
    # terminal: r alone; not terminal: r + gamma V(s') = 2 + 0.9 * 7 (not V(s) = 0, not any Q)
    targets = torch.tensor([1.0, 2.0 + 0.9 * 7.0])
    for i in (0, 1):
        expected = ((q_before[i] - targets) ** 2).mean()
        assert losses[f"losses/qf{i + 1}_loss"].item() == pytest.approx(expected.item(), rel=1e-6)
    # V regresses on the target twins' min Q at the data's actions, V(s) = 0 here
    assert losses["losses/value_loss"].item() == pytest.approx(
        iql.expectile_loss(q_data, 0.7).item(), rel=1e-6
    )
    assert losses["losses/advantage_weight"].item() == pytest.approx(
        iql.advantage_weights(q_data, args).mean().item(), rel=1e-6
    )


def test_a_time_limit_cut_is_no_termination():
    trajectory = {
        "observations": np.arange(6.0).reshape(3, 2), "actions": np.zeros((3, 1)),
        "rewards": np.ones(3), "terminals": np.zeros(3, bool),
        "timeouts": np.array([False, False, True]), "next_observations": np.ones((3, 2)),
    }  # fmt: skip
    data = envs.transitions([trajectory])
    assert data["terminations"].tolist() == [False, False, False]  # all three bootstrap
    np.testing.assert_array_equal(data["next_obs"], np.ones((3, 2)))
    del trajectory["next_observations"]  # the cut step's next state is then unknown: left out
    data = envs.transitions([trajectory])
    assert data["terminations"].tolist() == [False, False]
    np.testing.assert_array_equal(data["next_obs"], [[2.0, 3.0], [4.0, 5.0]])
    # the targets the scripts build from them bootstrap at the cut
    targets = td3_bc.td_target(
        torch.ones(2), torch.full((2,), 10.0), torch.tensor([False, True]), 0.5
    )
    assert targets.tolist() == [6.0, 1.0]


@pytest.fixture(scope="module", params=SCRIPTS)
def runs(request, hopper_data):
    """Per script: a run of 2000 updates (losses logged at 1000 and 2000), two identical runs
    of 200, and a reload of the first's saved model."""
    script, root = request.param, hopper_data["root"] / request.param
    flags = ["--dataset", hopper_data["path"], *TINY, *TINY_EVAL, "--runs-dir", str(root)]
    learned = run_in_process(
        script, *flags, "--total-updates", "2000", "--eval-interval", "1000", "--save-model"
    )
    short = ["--total-updates", "200", "--eval-interval", "100", "--save-model"]
    first, second = (run_in_process(script, *flags, *short) for _ in range(2))
    model = os.path.join(learned.summary["run_dir"], "agent.pt")
    reloaded = run_in_process(
        script, *TINY, *TINY_EVAL, "--load-model", model, "--runs-dir", str(root),
        "--dataset", str(root / "not-read.pkl"),  # a re-evaluation needs no data
    )  # fmt: skip
    module = {"td3_bc.py": td3_bc, "iql.py": iql}[script]
    return {"script": script, "module": module, "learned": learned, "first": first,
            "second": second, "reloaded": reloaded}  # fmt: skip


def test_the_actor_learns_to_act_as_the_data_did(runs, hopper_data):
    summary = runs["learned"].summary
    assert list(summary) == [
        "eval_mean_return", "eval_normalized_score", "train_seconds", "updates", "precision",
        "run_dir",
    ]  # fmt: skip
    assert summary["updates"] == 2000
    assert summary["eval_normalized_score"] == pytest.approx(
        envs.normalized_score("Hopper-v5", summary["eval_mean_return"]), abs=1e-4
    )
    obs_space = gym.spaces.Box(-np.inf, np.inf, (11,))  # Hopper-v5's
    action_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
    state = torch.load(os.path.join(summary["run_dir"], "agent.pt"), weights_only=True)
    data = envs.transitions(hopper_data["data"])
    # the normaliser holds the dataset's statistics
    np.testing.assert_allclose(state["normalizer.mean"], data["obs"].mean(0), rtol=1e-5)
    np.testing.assert_allclose(state["normalizer.std"], data["obs"].std(0) + 1e-3, rtol=1e-4)
    obs = (torch.as_tensor(data["obs"]) - state["normalizer.mean"]) / state["normalizer.std"]
    torch.manual_seed(1)  # the script's --seed, drawn first: the untrained actor
    actor = runs["module"].Actor(obs_space, action_space, (16, 16))
    with torch.no_grad():
        untrained = F.mse_loss(actor(obs), torch.as_tensor(data["actions"])).item()
        actor.load_state_dict({k[len("actor.") :]: v for k, v in state.items() if "actor." in k})
        trained = F.mse_loss(actor(obs), torch.as_tensor(data["actions"])).item()
    assert trained < untrained / 2, (trained, untrained)
    scalars = read_scalars(summary["run_dir"])
    for tag in ["losses/actor_loss", "losses/qf_loss"]:
        assert [step for step, _ in scalars[tag]] == [1000, 2000], tag
    if runs["script"] == "td3_bc.py":  # the minibatches' cloning term: down from the start's
        assert max(value for _, value in scalars["losses/bc_loss"]) < untrained / 2
    else:
        assert [step for step, _ in scalars["losses/value_loss"]] == [1000, 2000]
    evals = [value for _, value in scalars["eval/episodic_return"]]
    assert len(evals) == 2 and np.mean(evals) == pytest.approx(
        summary["eval_mean_return"], abs=1e-4
    )
    assert len(scalars["eval/normalized_score"]) == 2


def test_the_critic_s_ruler_is_its_own_q_of_the_greedy_steps(runs, hopper_data):
    run_dir = runs["learned"].summary["run_dir"]
    scalars = read_scalars(run_dir)
    for tag in ["charts/greedy_return", "charts/normalized_score", "charts/q_estimate",
                "charts/q_true"]:  # fmt: skip
        assert [step for step, _ in scalars[tag]] == [1000, 2000], tag
    for tag in ["eval/q_estimate", "eval/q_true"]:
        assert [step for step, _ in scalars[tag]] == [2000], tag
    # The saved agent, reloaded here, replays the final evaluation: Q is the smaller twin's at
    # (s, mu(s)), both fed the normalised s; IQL's read in the env's units, divided by its
    # reward scale 1000 / (best - worst trajectory return), worked out here from the data.
    module, state = runs["module"], torch.load(f"{run_dir}/agent.pt", weights_only=True)
    env = module.make_env("Hopper-v5", None)
    spaces = (env.observation_space, env.action_space)
    agent = nn.ModuleDict({"normalizer": module.Normalizer(spaces[0]),
                           "actor": module.Actor(*spaces, (16, 16)),
                           "critic": module.TwinCritic(*spaces, (16, 16))})  # fmt: skip
    scale = 1.0
    if runs["script"] == "iql.py":
        agent["value"] = iql.ValueNetwork(spaces[0], (16, 16))
        returns = [float(np.sum(t["rewards"], dtype=np.float64)) for t in hopper_data["data"]]
        scale = 1000 / (max(returns) - min(returns))
        assert state["normalizer.reward_scale"].item() == pytest.approx(scale, rel=1e-6)
    agent.load_state_dict(state)

    def act(obs):
        normalized = agent["normalizer"](torch.as_tensor(obs))
        return module.greedy_action(agent["actor"], normalized, torch.device("cpu"))

    def q_of(obs, actions):
        return agent["critic"](agent["normalizer"](obs), actions).min(dim=0).values / scale

    replay = replay_the_evaluation(env, act, q_of, 2, 1 + 10_000, 0.99)  # --seed 1's
    logged = [value for _, value in scalars["eval/episodic_return"]]
    np.testing.assert_allclose(logged, replay["returns"], rtol=1e-5)  # the same two episodes
    assert scalars["eval/q_estimate"][0][1] == pytest.approx(replay["q"].mean(), rel=1e-5)
    assert scalars["eval/q_true"][0][1] == pytest.approx(replay["true"].mean(), rel=1e-5)
    # the interval evaluation at 2000 ran the same weights on the first of those episodes
    first = replay["judged"][0]
    values = {tag: dict(scalars[f"charts/{tag}"])[2000] for tag in
              ("greedy_return", "normalized_score", "q_estimate", "q_true")}  # fmt: skip
    assert values["greedy_return"] == pytest.approx(replay["returns"][0], rel=1e-5)
    assert values["normalized_score"] == pytest.approx(
        envs.normalized_score("Hopper-v5", replay["returns"][0]), rel=1e-5
    )
    assert values["q_estimate"] == pytest.approx(replay["q"][:first].mean(), rel=1e-5)
    assert values["q_true"] == pytest.approx(replay["true"][:first].mean(), rel=1e-5)
    # the greedy episodes fall (terminate): every step of the 2 is judged
    line = next(line for line in runs["learned"].stdout.splitlines() if "the critic's Q" in line)
    length, judged = re.search(r"mean length ([\d.]+); .* over (\d+) steps$", line).groups()
    assert int(judged) == 2 * float(length) == sum(replay["judged"])


def test_the_saved_model_reloaded_evaluates_to_the_same_return(runs):
    learned, reloaded = runs["learned"].summary, runs["reloaded"].summary
    assert reloaded["run_dir"].endswith("-eval") and reloaded["updates"] == 0
    assert reloaded["eval_mean_return"] == learned["eval_mean_return"]
    assert "transitions; trajectory returns" not in runs["reloaded"].stdout  # no data read
    # the critic too, read in the env's units: IQL's reward scale is kept in agent.pt
    logs = [read_scalars(summary["run_dir"]) for summary in (learned, reloaded)]
    for tag in ["eval/q_estimate", "eval/q_true", "eval/episodic_return"]:
        assert [v for _, v in logs[0][tag]] == [v for _, v in logs[1][tag]], tag


def test_the_same_seed_gives_the_same_numbers(runs):
    first, second = runs["first"].summary, runs["second"].summary
    assert first["run_dir"] != second["run_dir"]
    assert first["eval_mean_return"] == second["eval_mean_return"]
    numbers = [{k: v for k, v in s.items() if k not in ("train_seconds", "run_dir")}
               for s in (first, second)]  # fmt: skip
    assert numbers[0] == numbers[1]
    logs = [read_scalars(summary["run_dir"]) for summary in (first, second)]
    for tag in ["charts/greedy_return", "charts/q_estimate", "eval/episodic_return"]:
        assert logs[0][tag] == logs[1][tag], tag
    states = [
        torch.load(os.path.join(summary["run_dir"], "agent.pt"), weights_only=True)
        for summary in (first, second)
    ]
    for name, weight in states[0].items():
        assert torch.equal(weight, states[1][name]), name


def test_td3_bc_with_alpha_0_clones_the_data(hopper_data, tmp_path):
    result = run_in_process(
        "td3_bc.py", "--dataset", hopper_data["path"], *TINY, *TINY_EVAL, "--alpha", "0",
        "--total-updates", "1000", "--eval-interval", "0", "--runs-dir", str(tmp_path),
    )  # fmt: skip
    assert result.summary["updates"] == 1000
    scalars = read_scalars(result.summary["run_dir"])
    # BC: the actor's loss is the cloning term alone
    assert scalars["losses/actor_loss"] == scalars["losses/bc_loss"]
    assert "charts/greedy_return" not in scalars  # --eval-interval 0: only after training


@pytest.mark.parametrize("script", SCRIPTS)
def test_bad_input_is_one_line_and_no_run_folder(script, hopper_data, tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    (tmp_path / "minari").mkdir()
    good = hopper_data["data"]
    wide = [{**t, "observations": np.pad(t["observations"], ((0, 0), (0, 6)))} for t in good]
    nan = copy.deepcopy(good)
    nan[2]["rewards"][3] = np.nan
    (tmp_path / "empty.pkl").write_bytes(b"")
    own = {"td3_bc.py": (["--alpha", "0", "--no-behavior-cloning"], ["leaves the actor no loss"]),
           "iql.py": (["--expectile", "1"], ["--expectile must be in (0, 1)"])}[script]  # fmt: skip
    length = len(good[0]["rewards"])
    cases = [
        (["--dataset", write(tmp_path / "wide.pkl", wide)],
         [f"trajectory 0's observations have shape ({length}, 17), not ({length}, 11)"]),
        (["--dataset", write(tmp_path / "nan.pkl", nan)],
         ["trajectory 2's rewards at step 3 hold nan", "NaN or infinite"]),
        (["--dataset", str(tmp_path / "empty.pkl")], ["the file is empty"]),
        (["--dataset", str(tmp_path / "missing.pkl")], ["no such file", "missing.pkl"]),
        (["--dataset", "mujoco/hopper/medium-v0"],
         ["nor a Minari dataset in the local store", str(tmp_path / "minari")]),
        (["--dataset", hopper_data["path"], *own[0]], own[1]),
    ]  # fmt: skip
    runs_dir = tmp_path / "runs"
    for flags, fragments in cases:
        result = run_in_process(script, *flags, *TINY, "--runs-dir", str(runs_dir), check=False)
        assert_user_error(result, *fragments)
    assert not runs_dir.exists()
