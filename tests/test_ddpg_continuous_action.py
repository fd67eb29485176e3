"""DDPG: one critic, a target from the target actor without noise, every network stepped every
step, and the script end to end on Pendulum (its faults and bad input are in
tests/test_no_silent_wrong_number.py, with its neighbours')."""

import copy
import os

import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.nn as nn
from scripttools import assert_user_error, read_scalars, run_in_process
from test_critic_ruler import BLIND, assert_each_evaluation_is_printed, replay_the_saved_agent

from ddpg_continuous_action import Actor, Args, Critic, ddpg_update

OBS = gym.spaces.Box(-np.inf, np.inf, (3,))
ACTIONS = gym.spaces.Box(np.array([-2.0, 0.0], np.float32), np.array([2.0, 1.0], np.float32))
TINY = ["--env-id", "Pendulum-v1", "--total-timesteps", "400", "--learning-starts", "100",
        "--batch-size", "16", "--buffer-size", "1000", "--hidden-sizes", "8", "8",
        "--eval-episodes", "2"]  # fmt: skip
# evaluations at steps 200 and 400, of one episode each (the final one has --eval-episodes)
INTERVAL = ["--eval-interval", "200", "--interval-eval-episodes", "1"]


def linear_critic(weights_of_actions: list[float], bias: float) -> Critic:
    """Q(s, a) = w . a + bias, whatever s: a critic whose target can be worked out by hand."""
    critic = Critic(OBS, ACTIONS, ())
    with torch.no_grad():
        critic.network[-1].weight.copy_(torch.tensor([[0.0, 0.0, 0.0, *weights_of_actions]]))
        critic.network[-1].bias.fill_(bias)
    return critic


def a_batch(size: int = 4) -> dict:
    return {
        "obs": torch.randn(size, 3),
        "actions": torch.rand(size, 2),
        "rewards": torch.arange(size, dtype=torch.float32),
        "next_obs": torch.randn(size, 3),
        "terminations": torch.tensor([False, True, False, True])[:size],
    }


def test_one_critic_its_target_from_the_target_actor_without_noise():
    actor = Actor(OBS, ACTIONS, (4,))
    target_actor = Actor(OBS, ACTIONS, (4,))
    with torch.no_grad():
        for parameter in target_actor.parameters():
            parameter.zero_()  # mu_target(s') = the middle of the bounds: (0, 0.5), exactly
    agent = nn.ModuleDict({"actor": actor, "critic": linear_critic([0.0, 0.0], 1.0)})
    target_agent = nn.ModuleDict({"actor": target_actor, "critic": linear_critic([1.0, 4.0], 3.0)})
    optimizers = {name: torch.optim.SGD(agent[name].parameters(), lr=0.0) for name in agent}
    losses = ddpg_update(agent, target_agent, optimizers, a_batch(), Args(gamma=0.5, tau=0.5))
    next_value = 1.0 * 0.0 + 4.0 * 0.5 + 3.0  # Q_target(s', (0, 0.5)) = 5, no noise added
    targets = np.array([0 + 0.5 * next_value, 1.0, 2 + 0.5 * next_value, 3.0])
    assert losses["losses/qf1_loss"].item() == pytest.approx(np.mean((1.0 - targets) ** 2))
    assert losses["losses/qf1_values"].item() == pytest.approx(1.0)
    assert set(losses) == {"losses/qf1_loss", "losses/qf1_values", "losses/actor_loss"}
    assert sum(p.numel() for p in agent["critic"].parameters()) == 6  # one Q, no twin


def test_the_actor_the_critic_and_the_targets_move_every_step():
    torch.manual_seed(0)
    agent = nn.ModuleDict(
        {"actor": Actor(OBS, ACTIONS, (8,)), "critic": Critic(OBS, ACTIONS, (8,))}
    )
    target_agent = copy.deepcopy(agent)
    optimizers = {name: torch.optim.Adam(agent[name].parameters(), lr=0.01) for name in agent}

    def snapshot(module):
        return torch.cat([p.detach().flatten().clone() for p in module.parameters()])

    for _ in range(4):
        before = [snapshot(m) for m in (agent["actor"], agent["critic"], target_agent)]
        ddpg_update(agent, target_agent, optimizers, a_batch(), Args(tau=0.5))
        after = [snapshot(m) for m in (agent["actor"], agent["critic"], target_agent)]
        assert all(not torch.equal(b, a) for b, a in zip(before, after, strict=True))


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    runs = tmp_path_factory.mktemp("runs")
    flags = [*TINY, *INTERVAL, "--save-model", "--runs-dir", str(runs)]
    trained = run_in_process("ddpg_continuous_action.py", *flags)
    model = os.path.join(trained.summary["run_dir"], "agent.pt")
    reloaded = run_in_process("ddpg_continuous_action.py", *TINY, "--load-model", model,
                              "--runs-dir", str(runs))  # fmt: skip
    return trained, reloaded


def test_script_end_to_end_save_and_reload(small_run):
    trained, reloaded = small_run
    summary = trained.summary
    assert list(summary) == ["eval_mean_return", "train_seconds", "env_steps", "run_dir"]
    scalars = read_scalars(summary["run_dir"])
    assert sum(v for _, v in scalars["charts/episodic_length"]) == 400
    for tag in ["qf1_loss", "qf1_values", "actor_loss"]:  # each episode's end, both trained
        assert [step for step, _ in scalars[f"losses/{tag}"]] == [200, 400], tag
    assert "losses/qf2_loss" not in scalars
    assert [step for step, _ in scalars["charts/greedy_return"]] == [200, 400]
    state = torch.load(os.path.join(summary["run_dir"], "agent.pt"), weights_only=True)
    assert {key.split(".")[0] for key in state} == {"actor", "critic"}
    assert reloaded.summary["eval_mean_return"] == summary["eval_mean_return"]
    assert reloaded.summary["run_dir"].endswith("-eval")


def test_the_logged_evaluations_are_the_saved_agent_s_and_the_blind_ruler_is_named(small_run):
    trained, reloaded = small_run
    run_dir = trained.summary["run_dir"]
    scalars = read_scalars(run_dir)
    replay = replay_the_saved_agent("ddpg_continuous_action", run_dir, "Pendulum-v1", 2)
    logged = [value for _, value in scalars["eval/episodic_return"]]
    np.testing.assert_allclose(logged, replay["returns"], rtol=1e-6)  # the saved actor's
    # the last interval evaluation ran the final weights from the same seed: its one episode
    # is the final evaluation's first
    step, value = scalars["charts/greedy_return"][-1]
    assert step == 400 and value == pytest.approx(replay["returns"][0], rel=1e-6)
    assert_each_evaluation_is_printed(trained.stdout, scalars)
    # Pendulum's 200 steps are all cut by its limit: no true value is told, the critic's ruler
    # logs nothing, and each run's evaluation line says so (once: not the interval ones)
    assert len(replay["true"]) == 0
    assert not [tag for tag in scalars if tag.endswith(("q_estimate", "q_true"))]
    for result in (trained, reloaded):
        (line,) = [line for line in result.stdout.splitlines() if BLIND in line]
        assert line.startswith("greedy evaluation, 2 episodes: mean return ")


def test_the_same_seed_gives_the_same_numbers(small_run, tmp_path):
    trained, _ = small_run
    again = run_in_process("ddpg_continuous_action.py", *TINY, *INTERVAL,
                           "--runs-dir", str(tmp_path))  # fmt: skip
    logs = [read_scalars(r.summary["run_dir"]) for r in (trained, again)]
    for tag in ["charts/episodic_return", "losses/qf1_loss", "losses/actor_loss"]:
        assert logs[0][tag] == logs[1][tag]
    assert again.summary["eval_mean_return"] == trained.summary["eval_mean_return"]


def test_bad_input_is_one_clear_line(tmp_path):
    cases = [
        (["--env-id", "CartPole-v1"], ["needs Box observations and Box actions"]),
        (["--tau", "0"], ["--tau must be in (0, 1]"]),
        (["--exploration-noise", "-1"], ["--exploration-noise must be >= 0"]),
        (["--load-model", "missing.pt"], ["no such file"]),
    ]
    for flags, fragments in cases:
        result = run_in_process("ddpg_continuous_action.py", *flags, "--runs-dir",
                                str(tmp_path / "runs"), check=False)  # fmt: skip
        assert_user_error(result, *fragments)
    assert not (tmp_path / "runs").exists()
