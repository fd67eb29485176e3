"""CQL (cql.py): its conservative penalty against a hand computation, the penalty's samples and
their log-densities, what the penalty does to the critic, the FLOPs of an update, and the
script end to end on a small Hopper dataset that this file writes itself."""

import copy
import math
import os
import pickle

import envs

import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.nn as nn
from scripttools import assert_user_error, read_scalars, run_in_process
from test_critic_ruler import assert_each_evaluation_is_printed, replay_the_evaluation
from torch.distributions import AffineTransform, Normal, TanhTransform, TransformedDistribution
from torch.utils.flop_counter import FlopCounterMode

import cql

TINY = ["--hidden-sizes", "16", "16", "--batch-size", "32"]
TINY_EVAL = ["--interval-eval-episodes", "1", "--eval-episodes", "2"]
OBS, BOX = gym.spaces.Box(-np.inf, np.inf, (3,)), gym.spaces.Box(-1.0, 1.0, (2,), np.float32)


def write(path, trajectories) -> str:
    with open(path, "wb") as file:
        pickle.dump(trajectories, file)
    return str(path)


@pytest.fixture(scope="module")
def hopper_data(tmp_path_factory):
    """12 Hopper-v5 episodes of a fixed noisy policy, tanh(s W + b + noise), in D4RL's layout;
    Hopper falls within 35 to 45 steps of it: short episodes, cheap evaluations."""
    root = tmp_path_factory.mktemp("cql")
    env, rng = gym.make("Hopper-v5"), np.random.default_rng(0)
    weights, bias = rng.normal(size=(11, 3)) * 0.3, np.array([0.5, 0.5, -0.5])
    trajectories = []
    for episode in range(12):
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


def test_the_penalty_is_the_importance_weighted_logsumexp_less_q_at_the_data_s_action():
    # 2 critics, 3 samples, 2 states: fixed values of Q and of the samples' log-densities
    q_data = np.array([[1.0, -2.0], [0.5, 3.0]])
    q_sampled = np.array([[[0.0, 1.0], [2.0, -1.0], [1.5, 0.5]],
                          [[-1.0, 2.0], [0.0, 0.0], [3.0, 1.0]]])  # fmt: skip
    log_densities = np.array([[-0.7, -0.7], [0.3, -1.2], [-2.0, 0.4]])
    for temperature in (1.0, 0.5, 4.0):
        expected = np.empty(2)
        for critic in range(2):
            per_state = [
                temperature * math.log(sum(math.exp((q_sampled[critic, i, s] - log_densities[i, s])
                                                    / temperature) for i in range(3)))
                - q_data[critic, s]
                for s in range(2)
            ]  # fmt: skip
            expected[critic] = np.mean(per_state)
        penalty = cql.cql_penalty(
            *(torch.tensor(x, dtype=torch.float32) for x in (q_data, q_sampled, log_densities)),
            temperature,
        )
        np.testing.assert_allclose(penalty.numpy(), expected, rtol=1e-6)
    # towards temperature 0 the soft maximum is the largest importance-weighted sample
    cold = cql.cql_penalty(
        *(torch.tensor(x, dtype=torch.float32) for x in (q_data, q_sampled, log_densities)), 1e-3
    )
    hardest = (q_sampled - log_densities).max(axis=1) - q_data
    np.testing.assert_allclose(cold.numpy(), hardest.mean(axis=1), atol=1e-2)


def agent_valuing_the_first_action():
    """A tiny agent whose twins say Q(s, a) = a[0] and 2 a[0], whatever s: relu(a[0] + 100)
    - 100 through one hidden unit. Its best action in the box [-1, 1]^2 has a[0] = 1."""
    torch.manual_seed(0)
    agent = nn.ModuleDict(
        {"actor": cql.Actor(OBS, BOX, (4,)), "critic": cql.TwinCritic(OBS, BOX, (1,))}
    )
    with torch.no_grad():
        first, last = agent["critic"].weights
        first.zero_()
        first[:, 3, 0] = 1.0  # the input is (s, a): a[0] is the fourth
        agent["critic"].biases[0].fill_(100.0)
        last.copy_(torch.tensor([1.0, 2.0]).view(2, 1, 1))
        agent["critic"].biases[1].copy_(torch.tensor([-100.0, -200.0]).view(2, 1, 1))
    return agent


def one_update(agent, data_actions, seed=3, **flags):
    """cql_update on 4 states with the given data actions (optimizers at rate 0: the losses are
    those of the weights above), the penalty's samples drawn from torch's seed `seed`."""
    batch = {
        "obs": torch.randn(4, 3, generator=torch.Generator().manual_seed(1)),
        "actions": torch.tensor(data_actions, dtype=torch.float32), "rewards": torch.ones(4),
        "next_obs": torch.zeros(4, 3), "terminations": torch.zeros(4, dtype=torch.bool),
    }  # fmt: skip
    log_alpha = torch.tensor(0.0, requires_grad=True)
    optimizers = {"actor": torch.optim.Adam(agent["actor"].parameters(), lr=0.0),
                  "critic": torch.optim.Adam(agent["critic"].parameters(), lr=0.0),
                  "alpha": torch.optim.Adam([log_alpha], lr=0.0)}  # fmt: skip
    torch.manual_seed(seed)
    return cql.cql_update(
        agent, copy.deepcopy(agent), optimizers, log_alpha, batch, cql.Args(**flags)
    )


def test_the_penalty_is_smaller_where_the_data_s_action_is_the_critic_s_best():
    agent = agent_valuing_the_first_action()
    best = one_update(agent, [[1.0, 0.3], [1.0, -0.5], [1.0, 0.0], [1.0, 1.0]])
    worst = one_update(agent, [[-1.0, 0.3], [-1.0, -0.5], [-1.0, 0.0], [-1.0, 1.0]])
    assert best["losses/cql_penalty"] < worst["losses/cql_penalty"]
    # the same samples (the same seed): only Q(s, a_data) differs, by 2 and by 4 (the twins)
    difference = worst["losses/cql_penalty"] - best["losses/cql_penalty"]
    assert difference.item() == pytest.approx((2 + 4) / 2, rel=1e-5)
    # the TD error is the data's Q against r + gamma min Q(s', a'), its own loss
    assert best["losses/qf1_values"].item() == pytest.approx(1.0)
    assert best["losses/qf2_values"].item() == pytest.approx(2.0)
    # a larger temperature, a larger soft maximum of the same samples
    warm = one_update(agent, [[1.0, 0.3], [1.0, -0.5], [1.0, 0.0], [1.0, 1.0]], cql_temp=5.0)
    assert warm["losses/cql_penalty"] > best["losses/cql_penalty"]


def test_the_samples_are_uniform_in_the_box_and_the_policy_s_with_their_log_densities():
    box = gym.spaces.Box(np.array([-2.0, 0.0], np.float32), np.array([2.0, 1.0], np.float32))
    torch.manual_seed(0)
    actor = cql.Actor(OBS, box, (8,))
    with torch.no_grad():  # a policy that varies with s, never near the bounds' +-1 of tanh
        actor.network[-1].weight.normal_(0.0, 0.3)
    obs, next_obs, n = torch.randn(5, 3), torch.randn(5, 3) + 1.0, 7
    with torch.no_grad():
        sampled, log_densities, target_action = cql.penalty_samples(actor, obs, next_obs, n)
    assert sampled.shape == (3 * n, 5, 2) and log_densities.shape == (3 * n, 5)
    assert target_action.shape == (5, 2)
    low, high = torch.tensor(box.low), torch.tensor(box.high)
    assert ((sampled >= low) & (sampled <= high)).all()
    # the uniform's density is 1 / (4 * 1), everywhere in the box
    torch.testing.assert_close(log_densities[:n], torch.full((n, 5), -math.log(4.0)))
    assert sampled[:n, :, 0].std() > 0.5  # spread over the box, not the policy's
    # the policy's samples: log pi from torch's own tanh-Gaussian with the bounds' affine map
    for rows, states in ((slice(n, 2 * n), obs), (slice(2 * n, 3 * n), next_obs)):
        with torch.no_grad():
            mean, log_std = actor(states)
        policy = TransformedDistribution(
            Normal(mean, log_std.exp()),
            [TanhTransform(), AffineTransform(actor.action_bias, actor.action_scale)],
        )
        expected = policy.log_prob(sampled[rows].double()).sum(-1)  # atanh of the action
        torch.testing.assert_close(log_densities[rows].double(), expected, rtol=1e-4, atol=1e-3)


def test_the_penalty_pushes_q_down_away_from_the_data_s_actions():
    torch.manual_seed(0)
    obs, data_actions = torch.randn(64, 3), torch.rand(64, 2) * 0.4 + 0.3  # a corner of the box
    batch = {"obs": obs, "actions": data_actions, "rewards": torch.zeros(64),
             "next_obs": torch.randn(64, 3),
             "terminations": torch.ones(64, dtype=torch.bool)}  # fmt: skip
    uniform = torch.rand(64, 2) * 2 - 1
    gaps = {}
    for cql_alpha in (0.0, 10.0):
        torch.manual_seed(1)
        agent = nn.ModuleDict(
            {"actor": cql.Actor(OBS, BOX, (16,)), "critic": cql.TwinCritic(OBS, BOX, (16, 16))}
        )
        target_agent, log_alpha = copy.deepcopy(agent), torch.tensor(0.0, requires_grad=True)
        optimizers = {"actor": torch.optim.Adam(agent["actor"].parameters(), lr=1e-3),
                      "critic": torch.optim.Adam(agent["critic"].parameters(), lr=1e-2),
                      "alpha": torch.optim.Adam([log_alpha], lr=1e-3)}  # fmt: skip
        args = cql.Args(cql_alpha=cql_alpha, cql_n_actions=4)
        for _ in range(60):
            cql.cql_update(agent, target_agent, optimizers, log_alpha, batch, args)
        with torch.no_grad():  # Q away from the data less Q at the data: 0 a target away
            q = agent["critic"](obs, uniform).mean() - agent["critic"](obs, data_actions).mean()
        gaps[cql_alpha] = q.item()
    assert gaps[10.0] < -1.0 < gaps[0.0], gaps  # rewards 0, terminal: Q's target is 0


def test_an_update_s_flops_are_the_hand_count():
    # the hand count of cql.py's comment above cql_update, at its defaults
    critic, actor = 14 * 256 + 2 * 256 * 256 + 256, 11 * 256 + 2 * 256 * 256 + 256 * 6
    rows, batch = (1 + 3 * 10) * 256, 256
    macs = rows * 2 * (critic + critic + critic - 14 * 256)  # the twins, forward and backward
    macs += batch * (2 * critic + 2 * actor)  # target twins at s', the actor at s and s'
    macs += batch * (3 * actor - 11 * 256 + 4 * critic)  # the actor's step
    assert 2 * macs == 13_493_862_400
    obs_space = gym.spaces.Box(-np.inf, np.inf, (11,))
    box = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
    args = cql.Args()
    torch.manual_seed(0)
    agent = nn.ModuleDict(
        {
            "actor": cql.Actor(obs_space, box, args.hidden_sizes),
            "critic": cql.TwinCritic(obs_space, box, args.hidden_sizes),
        }
    )
    log_alpha = torch.tensor(0.0, requires_grad=True)
    optimizers = {"actor": torch.optim.Adam(agent["actor"].parameters()),
                  "critic": torch.optim.Adam(agent["critic"].parameters()),
                  "alpha": torch.optim.Adam([log_alpha])}  # fmt: skip
    batch = {"obs": torch.randn(256, 11), "actions": torch.rand(256, 3) * 2 - 1,
             "rewards": torch.randn(256), "next_obs": torch.randn(256, 11),
             "terminations": torch.zeros(256, dtype=torch.bool)}  # fmt: skip
    with FlopCounterMode(display=False) as counter:
        cql.cql_update(agent, copy.deepcopy(agent), optimizers, log_alpha, batch, args)
    assert counter.get_total_flops() == 2 * macs


def test_bf16_keeps_the_actor_s_and_the_critics_outputs_in_fp32():
    actor, critic = cql.Actor(OBS, BOX, (8,)), cql.TwinCritic(OBS, BOX, (8,))
    with torch.autocast("cpu", torch.bfloat16):
        mean, log_std = actor(torch.randn(5, 3))
        actions, log_probs = actor.sample(torch.randn(5, 3), 4)
        q_values = critic(torch.randn(5, 3), torch.rand(5, 2))
    assert mean.dtype == log_std.dtype == log_probs.dtype == q_values.dtype == torch.float32
    assert actions.shape == (4, 5, 2) and log_probs.shape == (4, 5)


@pytest.fixture(scope="module")
def runs(hopper_data):
    """A run of 1000 updates (evaluations at 500 and 1000, the losses logged at 1000), two
    identical runs of 100, and a reload of the first's saved model."""
    root = hopper_data["root"] / "runs"
    flags = ["--dataset", hopper_data["path"], *TINY, *TINY_EVAL, "--runs-dir", str(root)]
    learned = run_in_process(
        "cql.py", *flags, "--total-updates", "1000", "--eval-interval", "500", "--save-model"
    )
    short = ["--total-updates", "100", "--eval-interval", "50", "--save-model"]
    first, second = (run_in_process("cql.py", *flags, *short) for _ in range(2))
    model = os.path.join(learned.summary["run_dir"], "agent.pt")
    reloaded = run_in_process(
        "cql.py", *TINY, *TINY_EVAL, "--load-model", model, "--runs-dir", str(root),
        "--dataset", str(root / "not-read.pkl"),  # a re-evaluation needs no data
    )  # fmt: skip
    return {"learned": learned, "first": first, "second": second, "reloaded": reloaded,
            "model": model}  # fmt: skip


def test_a_run_logs_finite_losses_and_its_summary(runs, hopper_data):
    result = runs["learned"]
    summary = result.summary
    assert list(summary) == [
        "eval_mean_return", "eval_normalized_score", "train_seconds", "updates", "precision",
        "run_dir",
    ]  # fmt: skip
    assert summary["updates"] == 1000
    assert summary["eval_normalized_score"] == pytest.approx(
        envs.normalized_score("Hopper-v5", summary["eval_mean_return"]), abs=1e-4
    )
    fingerprint = envs.dataset_fingerprint(hopper_data["data"])
    assert f"sha256:{fingerprint}" in result.stdout
    scalars = read_scalars(summary["run_dir"])
    for tag in ["losses/cql_penalty", "losses/qf_loss", "losses/qf1_loss", "losses/qf2_loss",
                "losses/qf1_values", "losses/qf2_values", "losses/actor_loss", "losses/alpha",
                "losses/alpha_loss"]:  # fmt: skip
        assert [step for step, _ in scalars[tag]] == [1000], tag
        assert all(math.isfinite(value) for _, value in scalars[tag]), tag
    # the tuned alpha moved from its start at 1 at the actor's rate: Adam's steps of log alpha
    # are about 3e-5 each (the critics' 3e-4 would move it ten times as far)
    alpha = dict(scalars["losses/alpha"])[1000]
    assert 0 < abs(math.log(alpha)) < 2 * 1000 * 3e-5
    for tag in ["charts/SPS", "charts/train_seconds"]:
        assert scalars[tag], tag
    assert_each_evaluation_is_printed(result.stdout, scalars)
    assert "cql_penalty=" in result.stdout
    evals = [value for _, value in scalars["eval/episodic_return"]]
    assert len(evals) == 2 and np.mean(evals) == pytest.approx(
        summary["eval_mean_return"], abs=1e-4
    )
    # the normaliser holds the dataset's statistics
    state = torch.load(runs["model"], weights_only=True)
    data = envs.transitions(hopper_data["data"])
    np.testing.assert_allclose(state["normalizer.mean"], data["obs"].mean(0), rtol=1e-5)
    np.testing.assert_allclose(state["normalizer.std"], data["obs"].std(0) + 1e-3, rtol=1e-4)


def test_the_critic_s_ruler_is_its_own_q_of_the_greedy_steps(runs):
    run_dir = runs["learned"].summary["run_dir"]
    scalars = read_scalars(run_dir)
    for tag in ["charts/greedy_return", "charts/normalized_score", "charts/q_estimate",
                "charts/q_true"]:  # fmt: skip
        assert [step for step, _ in scalars[tag]] == [500, 1000], tag
    for tag in ["eval/q_estimate", "eval/q_true"]:
        assert [step for step, _ in scalars[tag]] == [1000], tag
    # the saved agent, reloaded here, replays the final evaluation: the greedy action is the
    # squashed mean, Q the smaller twin's at it, both fed the normalised s, rewards raw
    env = cql.make_env("Hopper-v5", None)
    spaces = (env.observation_space, env.action_space)
    agent = nn.ModuleDict({"normalizer": cql.Normalizer(spaces[0]),
                           "actor": cql.Actor(*spaces, (16, 16)),
                           "critic": cql.TwinCritic(*spaces, (16, 16))})  # fmt: skip
    agent.load_state_dict(torch.load(runs["model"], weights_only=True))

    def act(obs):
        with torch.no_grad():
            mean, _ = agent["actor"](agent["normalizer"](torch.as_tensor(obs)))
        return torch.tanh(mean).numpy()  # Hopper's bounds are [-1, 1]

    def q_of(obs, actions):
        return agent["critic"](agent["normalizer"](obs), actions).min(dim=0).values

    replay = replay_the_evaluation(env, act, q_of, 2, 1 + 10_000, 0.99)  # --seed 1's
    logged = [value for _, value in scalars["eval/episodic_return"]]
    np.testing.assert_allclose(logged, replay["returns"], rtol=1e-5)
    assert scalars["eval/q_estimate"][0][1] == pytest.approx(replay["q"].mean(), rel=1e-5)
    assert scalars["eval/q_true"][0][1] == pytest.approx(replay["true"].mean(), rel=1e-5)
    assert dict(scalars["charts/greedy_return"])[1000] == pytest.approx(
        replay["returns"][0], rel=1e-5
    )


def test_the_saved_model_reloaded_evaluates_to_the_same_return(runs):
    learned, reloaded = runs["learned"].summary, runs["reloaded"].summary
    assert reloaded["run_dir"].endswith("-eval") and reloaded["updates"] == 0
    assert reloaded["eval_mean_return"] == learned["eval_mean_return"]
    assert "transitions; trajectory returns" not in runs["reloaded"].stdout  # no data read
    assert "--dataset and --total-updates unread" in runs["reloaded"].stdout
    logs = [read_scalars(summary["run_dir"]) for summary in (learned, reloaded)]
    for tag in ["eval/q_estimate", "eval/q_true", "eval/episodic_return"]:
        assert [v for _, v in logs[0][tag]] == [v for _, v in logs[1][tag]], tag


def test_the_same_seed_gives_the_same_agent_bit_for_bit(runs):
    first, second = runs["first"].summary, runs["second"].summary
    assert first["run_dir"] != second["run_dir"]
    numbers = [{k: v for k, v in s.items() if k not in ("train_seconds", "run_dir")}
               for s in (first, second)]  # fmt: skip
    assert numbers[0] == numbers[1]
    logs = [read_scalars(summary["run_dir"]) for summary in (first, second)]
    for tag in ["charts/greedy_return", "charts/q_estimate", "eval/episodic_return",
                "losses/cql_penalty", "losses/actor_loss"]:  # fmt: skip
        assert logs[0][tag] == logs[1][tag], tag
    states = [
        torch.load(os.path.join(summary["run_dir"], "agent.pt"), weights_only=True)
        for summary in (first, second)
    ]
    assert list(states[0]) == list(states[1])
    for name, weight in states[0].items():
        assert torch.equal(weight, states[1][name]), name


def test_bad_flag_values_are_one_line_and_no_run_folder(runs, hopper_data, tmp_path):
    steps = sum(len(t["rewards"]) for t in hopper_data["data"])
    cases = [
        (["--cql-alpha", "-1"], ["--cql-alpha must be >= 0"]),
        (["--cql-alpha", "nan"], ["--cql-alpha must be a finite number"]),
        (["--cql-temp", "0"], ["--cql-temp must be > 0"]),
        (["--cql-n-actions", "0"], ["--cql-n-actions must be at least 1"]),
        (["--policy-lr", "0"], ["--policy-lr and --q-lr must be > 0"]),
        (["--q-lr", "-3e-4"], ["--policy-lr and --q-lr must be > 0"]),
        (["--alpha", "-0.1", "--no-autotune"], ["--alpha must be >= 0"]),
        (["--tau", "0"], ["--tau must be in (0, 1]"]),
        (["--hidden-sizes", "16", "0"], ["--hidden-sizes needs at least one layer"]),
        (["--batch-size", str(steps + 1)],
         [f"--batch-size {steps + 1} is more than the dataset's {steps} transitions"]),
        (["--load-model", runs["model"], "--hidden-sizes", "8", "8"],
         [f"cannot load {runs['model']}: size mismatch"]),
        (["--dataset", str(tmp_path / "missing.pkl")], ["no such file", "missing.pkl"]),
    ]  # fmt: skip
    runs_dir = tmp_path / "runs"
    for flags, fragments in cases:
        every = ["--dataset", hopper_data["path"], *TINY, *flags, "--runs-dir", str(runs_dir)]
        result = run_in_process("cql.py", *every, check=False)
        assert_user_error(result, *fragments)
    assert not runs_dir.exists()
