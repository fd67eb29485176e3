"""TD3: the smoothed target action, the twin-minimum target, the delayed updates, Polyak
averaging, and the script end to end on Pendulum."""

import copy
import errno
import os
import re
import signal

import envs

import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.nn as nn
from scripttools import (
    assert_user_error,
    fill_disk_after,
    interrupt_script,
    read_scalars,
    run_in_process,
)
from test_critic_ruler import BLIND, assert_each_evaluation_is_printed, replay_the_saved_agent

from td3_continuous_action import (
    Actor,
    Args,
    TwinCritic,
    smoothed_target_actions,
    td3_update,
    update_target,
)

OBS = gym.spaces.Box(-np.inf, np.inf, (3,))
ACTIONS = gym.spaces.Box(
    np.array([-2.0, 0.0], np.float32), np.array([2.0, 1.0], np.float32)
)  # scale 2 and 0.5
TINY = ["--env-id", "Pendulum-v1", "--total-timesteps", "400", "--learning-starts", "100",
        "--batch-size", "16", "--buffer-size", "1000", "--hidden-sizes", "8", "8",
        "--eval-episodes", "2"]  # fmt: skip
# evaluations at steps 200 and 400, of one episode each (the final one has --eval-episodes)
INTERVAL = ["--eval-interval", "200", "--interval-eval-episodes", "1"]
TWIN_LOSSES = ["losses/qf_loss", "losses/qf1_loss", "losses/qf2_loss"]


class UnboundedActions(gym.Env):
    observation_space = gym.spaces.Box(-1.0, 1.0, (2,))

    def __init__(self, low=-np.inf, render_mode=None):
        self.action_space = gym.spaces.Box(low, np.inf, (1,))


gym.register("UnboundedActions-v0", entry_point=UnboundedActions)
gym.register("HalfBoundedActions-v0", entry_point=lambda **kwargs: UnboundedActions(-1.0, **kwargs))


def constant_critic(q1: float, q2: float) -> TwinCritic:
    """Twin critics whose Q_1(s, a) is `q1` and Q_2(s, a) is `q2` everywhere."""
    critic = TwinCritic(OBS, ACTIONS, (4,))
    with torch.no_grad():
        for parameter in critic.parameters():
            parameter.zero_()
        critic.biases[-1].copy_(torch.tensor([q1, q2]).view(2, 1, 1))
    return critic


def agent_of(actor: Actor, critic: TwinCritic) -> nn.ModuleDict:
    return nn.ModuleDict({"actor": actor, "critic": critic})


def optimizers_of(agent: nn.ModuleDict, lr: float = 0.01) -> dict:
    return {name: torch.optim.SGD(agent[name].parameters(), lr=lr) for name in agent}


def a_batch(size: int = 4) -> dict:
    return {
        "obs": torch.randn(size, 3),
        "actions": torch.rand(size, 2),
        "rewards": torch.arange(size, dtype=torch.float32),
        "next_obs": torch.randn(size, 3),
        "terminations": torch.tensor([False, True, False, True])[:size],
    }


def test_the_actor_maps_tanh_to_the_bounds():
    actor = Actor(OBS, ACTIONS, (4,))
    with torch.no_grad():
        actor.network[-1].bias.copy_(torch.tensor([100.0, -100.0]))  # tanh at +1 and -1
    assert actor(torch.zeros(1, 3)).tolist() == [[2.0, 0.0]]


def test_target_smoothing_noise_is_clipped_and_the_action_kept_in_bounds():
    torch.manual_seed(0)
    actor = Actor(OBS, ACTIONS, (4,))
    with torch.no_grad():
        for parameter in actor.parameters():
            parameter.zero_()  # mu(s) = the middle of the bounds: (0, 0.5)
    args = Args(policy_noise=10.0, noise_clip=0.3)  # almost every draw is clipped
    actions = smoothed_target_actions(actor, torch.zeros(1000, 3), args)
    offsets = (actions - torch.tensor([0.0, 0.5])) / torch.tensor([2.0, 0.5])
    assert offsets.abs().max().item() == pytest.approx(0.3)
    assert (offsets.abs() > 0.299).float().mean() > 0.9
    args = Args(policy_noise=10.0, noise_clip=5.0)  # past the bounds: clipped to them
    actions = smoothed_target_actions(actor, torch.zeros(1000, 3), args)
    assert actions.min(0).values.tolist() == [-2.0, 0.0]
    assert actions.max(0).values.tolist() == [2.0, 1.0]
    no_noise = smoothed_target_actions(actor, torch.zeros(5, 3), Args(policy_noise=0.0))
    assert no_noise.tolist() == [[0.0, 0.5]] * 5


def test_the_target_takes_the_smaller_critic_stops_at_a_termination_and_bootstraps_else():
    # (and with --no-clipped-double-q, the first critic's value: DDPG's one critic)
    agent = agent_of(Actor(OBS, ACTIONS, (4,)), constant_critic(1.0, 2.0))
    target_agent = agent_of(Actor(OBS, ACTIONS, (4,)), constant_critic(5.0, 3.0))
    batch = a_batch()  # rows 1 and 3 terminated; 0 and 2 not (a time-limit cut is stored so)
    args = Args(gamma=0.5, policy_frequency=2)
    losses = td3_update(agent, target_agent, optimizers_of(agent), batch, 1, args)
    targets = np.array([0 + 0.5 * 3.0, 1.0, 2 + 0.5 * 3.0, 3.0])  # min(5, 3) = 3
    assert losses["losses/qf1_loss"].item() == pytest.approx(np.mean((1.0 - targets) ** 2))
    assert losses["losses/qf2_loss"].item() == pytest.approx(np.mean((2.0 - targets) ** 2))
    assert losses["losses/qf1_values"].item() == pytest.approx(1.0)
    assert losses["losses/qf2_values"].item() == pytest.approx(2.0)
    assert "losses/actor_loss" not in losses  # step 1: no actor update with frequency 2
    args = Args(gamma=0.5, policy_frequency=2, clipped_double_q=False)  # the first's 5 alone
    agent = agent_of(Actor(OBS, ACTIONS, (4,)), constant_critic(1.0, 2.0))  # not yet stepped
    losses = td3_update(agent, target_agent, optimizers_of(agent), batch, 1, args)
    targets = np.array([0 + 0.5 * 5.0, 1.0, 2 + 0.5 * 5.0, 3.0])
    assert losses["losses/qf1_loss"].item() == pytest.approx(np.mean((1.0 - targets) ** 2))


def test_the_actor_and_the_targets_move_every_policy_frequency_steps_the_critics_every_step():
    torch.manual_seed(0)
    agent = agent_of(Actor(OBS, ACTIONS, (8,)), TwinCritic(OBS, ACTIONS, (8,)))
    target_agent = copy.deepcopy(agent)
    optimizers = optimizers_of(agent, lr=0.1)
    args = Args(policy_frequency=3, tau=0.5)

    def snapshot(module):
        return torch.cat([p.detach().flatten().clone() for p in module.parameters()])

    moved = {"actor": [], "critic": [], "target": []}
    for step in range(1, 10):
        before = {
            "actor": snapshot(agent["actor"]),
            "critic": snapshot(agent["critic"]),
            "target": snapshot(target_agent),
        }
        losses = td3_update(agent, target_agent, optimizers, a_batch(), step, args)
        assert ("losses/actor_loss" in losses) == (step % 3 == 0)
        moved["actor"].append(not torch.equal(before["actor"], snapshot(agent["actor"])))
        moved["critic"].append(not torch.equal(before["critic"], snapshot(agent["critic"])))
        moved["target"].append(not torch.equal(before["target"], snapshot(target_agent)))
    every_third = [step % 3 == 0 for step in range(1, 10)]
    assert moved == {"actor": every_third, "critic": [True] * 9, "target": every_third}


def test_polyak_averaging_and_the_hard_copy():
    online, target = nn.Linear(3, 2), nn.Linear(3, 2)
    old = [p.detach().clone() for p in target.parameters()]
    update_target(target, online, 0.25)
    for new, before, source in zip(target.parameters(), old, online.parameters(), strict=True):
        assert torch.allclose(new, 0.75 * before + 0.25 * source)
    update_target(target, online, 1.0)
    for new, source in zip(target.parameters(), online.parameters(), strict=True):
        assert torch.equal(new, source)


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    runs = tmp_path_factory.mktemp("runs")
    flags = [*TINY, *INTERVAL, "--save-model", "--runs-dir", str(runs)]
    trained = run_in_process("td3_continuous_action.py", *flags)
    model = os.path.join(trained.summary["run_dir"], "agent.pt")
    reloaded = run_in_process("td3_continuous_action.py", *TINY, "--load-model", model,
                              "--runs-dir", str(runs))  # fmt: skip
    return trained, reloaded


def test_script_end_to_end(small_run):
    trained, _ = small_run
    summary = trained.summary
    assert list(summary) == ["eval_mean_return", "train_seconds", "env_steps", "run_dir"]
    assert summary["env_steps"] == 400
    scalars = read_scalars(summary["run_dir"])
    assert sum(v for _, v in scalars["charts/episodic_length"]) == 400
    for tag in ["qf1_loss", "qf2_loss", "qf1_values", "qf2_values", "qf_loss", "actor_loss"]:
        assert [step for step, _ in scalars[f"losses/{tag}"]] == [200, 400], tag  # both trained
    for both, first, second in zip(*(scalars[tag] for tag in TWIN_LOSSES), strict=True):
        assert both[1] == pytest.approx((first[1] + second[1]) / 2, rel=1e-6)  # the twins' mean
    assert [step for step, _ in scalars["charts/greedy_return"]] == [200, 400]
    assert scalars["charts/SPS"]
    evals = [v for _, v in scalars["eval/episodic_return"]]
    assert len(evals) == 2 and np.mean(evals) == pytest.approx(summary["eval_mean_return"])
    run_files = os.listdir(summary["run_dir"])
    assert "agent.pt" in run_files and not any(f.endswith(".partial") for f in run_files)


def test_the_logged_evaluations_are_the_saved_agent_s_and_the_blind_ruler_is_named(small_run):
    trained, reloaded = small_run
    run_dir = trained.summary["run_dir"]
    scalars = read_scalars(run_dir)
    replay = replay_the_saved_agent("td3_continuous_action", run_dir, "Pendulum-v1", 2)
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


def test_the_saved_actor_and_critics_evaluate_again_to_the_same_return(small_run):
    trained, reloaded = small_run
    state = torch.load(os.path.join(trained.summary["run_dir"], "agent.pt"), weights_only=True)
    assert {key.split(".")[0] for key in state} == {"actor", "critic"}
    assert reloaded.summary["env_steps"] == 0 and reloaded.summary["run_dir"].endswith("-eval")
    assert reloaded.summary["eval_mean_return"] == trained.summary["eval_mean_return"]


def test_the_same_seed_gives_the_same_numbers(small_run, tmp_path):
    trained, _ = small_run
    again = run_in_process("td3_continuous_action.py", *TINY, *INTERVAL,
                           "--runs-dir", str(tmp_path))  # fmt: skip
    logs = [read_scalars(r.summary["run_dir"]) for r in (trained, again)]
    for tag in ["charts/episodic_return", "losses/qf1_loss", "losses/actor_loss"]:
        assert logs[0][tag] == logs[1][tag]
    assert again.summary["eval_mean_return"] == trained.summary["eval_mean_return"]


def test_bad_input_is_one_clear_line(tmp_path):
    cases = [
        (["--env-id", "CartPole-v1"], ["needs Box observations and Box actions", "Discrete"]),
        (["--env-id", "UnboundedActions-v0"], ["needs bounded Box actions"]),
        (["--env-id", "HalfBoundedActions-v0"], ["needs bounded Box actions"]),
        (["--batch-size", "2000", "--buffer-size", "1000"], ["larger than --buffer-size 1000"]),
        (
            ["--batch-size", "512", "--learning-starts", "100"],
            ["larger than --learning-starts 100"],
        ),
        (["--noise-clip", "-1"], ["--noise-clip must be >= 0"]),
        (["--tau", "0"], ["--tau must be in (0, 1]"]),
        (["--policy-frequency", "0"], ["--policy-frequency must be at least 1"]),
        (["--load-model", "missing.pt"], ["no such file"]),
    ]
    runs = tmp_path / "runs"
    for flags, fragments in cases:
        result = run_in_process("td3_continuous_action.py", *flags, "--runs-dir", str(runs),
                                check=False)  # fmt: skip
        assert_user_error(result, *fragments)
    assert not runs.exists()


def test_a_kill_stops_the_run_and_keeps_its_logs(tmp_path):
    flags = [*TINY, "--total-timesteps", "3000", "--runs-dir", str(tmp_path)]  # a line at 300
    result = interrupt_script("td3_continuous_action.py", *flags, sig=signal.SIGTERM, wait_for="[")
    assert result.returncode == 130, result.stderr
    assert "interrupted at global_step=" in result.stderr and "Traceback" not in result.stderr
    (run_dir,) = tmp_path.iterdir()
    assert read_scalars(run_dir)["charts/episodic_return"]  # the episodes logged so far


def test_a_kill_while_saving_leaves_no_part_and_a_truncated_file_is_named(tmp_path, monkeypatch):
    def killed_saving(state, file):  # SIGTERM inside torch.save, deterministically
        assert file.name.endswith("agent.pt.partial"), "written beside it, then renamed"
        file.write(b"PK\x03\x04")  # a part of the file
        raise KeyboardInterrupt

    save = torch.save
    monkeypatch.setattr(torch, "save", killed_saving)
    flags = [*TINY, "--save-model", "--runs-dir", str(tmp_path)]
    result = run_in_process("td3_continuous_action.py", *flags, check=False)
    assert result.returncode == 130 and "interrupted at global_step=400" in result.stderr
    (run_dir,) = tmp_path.iterdir()
    assert not [name for name in os.listdir(run_dir) if name.startswith("agent")]
    model = tmp_path / "agent.pt"
    pendulum = gym.make("Pendulum-v1")
    spaces = (pendulum.observation_space, pendulum.action_space)
    save(agent_of(Actor(*spaces, (8, 8)), TwinCritic(*spaces, (8, 8))).state_dict(), model)
    model.write_bytes(model.read_bytes()[:-30])  # cut off before its end
    result = run_in_process("td3_continuous_action.py", *TINY, "--load-model", str(model),
                            "--runs-dir", str(tmp_path), check=False)  # fmt: skip
    assert_user_error(result, f"cannot load {model}: the file is truncated")


def test_a_full_disk_is_one_line_and_what_was_written_stays_readable(tmp_path, monkeypatch):
    flags = [*TINY, "--runs-dir", str(tmp_path)]
    fill_disk_after(monkeypatch, 1800)  # the event file (1.9 kB) fills it at the end
    result = run_in_process("td3_continuous_action.py", *flags, check=False)
    assert_user_error(result, "cannot write", "events.out.tfevents", "No space left", "MB free")
    (run_dir,) = tmp_path.iterdir()
    assert read_scalars(run_dir)["charts/episodic_return"]  # up to where the disk filled
    fill_disk_after(monkeypatch, 0)  # the run folder can be made, nothing written in it
    result = run_in_process("td3_continuous_action.py", *flags, "--seed", "2", check=False)
    assert_user_error(result, "cannot write", "events.out.tfevents", "No space left")
    assert not list(tmp_path.glob("*__2__*"))  # it would hold an empty event file only
    monkeypatch.undo()

    def full(fd):  # the logs fit, the model does not
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", full)
    result = run_in_process("td3_continuous_action.py", *flags, "--seed", "3", "--save-model",
                            check=False)  # fmt: skip
    assert_user_error(result, "agent.pt: No space left on device (it needs 0.0", "MB free)")
    (run_dir,) = tmp_path.glob("*__3__*")
    assert not [name for name in os.listdir(run_dir) if name.startswith("agent")]
    assert read_scalars(run_dir)["eval/episodic_return"]  # the logs are kept


def test_a_long_evaluation_prints_its_progress(tmp_path, monkeypatch):
    monkeypatch.setattr(envs, "PROGRESS_SECONDS", 0.0)  # a line at every step, none waited for
    flags = [*TINY, "--eval-episodes", "3", "--runs-dir", str(tmp_path)]
    lines = run_in_process("td3_continuous_action.py", *flags).stdout.splitlines()
    progress = [line for line in lines if line.startswith("[eval ")]
    assert progress[0] == "[eval   0%] episode=0/3 steps=1 mean_return=nan" and len(progress) > 3
    assert re.fullmatch(
        r"\[eval  67%\] episode=2/3 steps=600 mean_return=-?\d+\.\d\d", progress[-1]
    )
    assert lines[lines.index(progress[-1]) + 1].startswith("greedy evaluation, 3 episodes")
