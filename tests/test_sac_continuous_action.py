"""SAC: the tanh-squashed Gaussian's log-probability, the soft target, the delayed updates,
alpha's tuning, and the script end to end on Pendulum."""

import errno
import math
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
from torch.distributions import AffineTransform, Normal, TanhTransform, TransformedDistribution

from sac_continuous_action import Actor, Args, TwinCritic, sac_update, squashed_gaussian

OBS = gym.spaces.Box(-np.inf, np.inf, (3,))
ACTIONS = gym.spaces.Box(np.array([-2.0, 0.0], np.float32), np.array([2.0, 1.0], np.float32))
TINY = ["--env-id", "Pendulum-v1", "--total-timesteps", "400", "--learning-starts", "100",
        "--batch-size", "16", "--buffer-size", "1000", "--hidden-sizes", "8", "8",
        "--eval-episodes", "2"]  # fmt: skip
# evaluations at steps 200 and 400, of one episode each (the final one has --eval-episodes)
INTERVAL = ["--eval-interval", "200", "--interval-eval-episodes", "1"]
TWIN_LOSSES = ["losses/qf_loss", "losses/qf1_loss", "losses/qf2_loss"]


def test_the_squashed_gaussian_log_prob_is_torch_distributions():
    torch.manual_seed(0)
    mean, log_std = torch.randn(1000, 2) * 2, torch.rand(1000, 2) * 3 - 2
    scale, bias = torch.tensor([2.0, 0.5]), torch.tensor([0.0, 0.5])
    noise = torch.randn(1000, 2)
    actions, log_probs = squashed_gaussian(mean, log_std, noise, scale, bias)
    reference = TransformedDistribution(
        Normal(mean, log_std.exp()), [TanhTransform(), AffineTransform(bias, scale)]
    )
    u = mean + log_std.exp() * noise
    assert torch.allclose(actions, torch.tanh(u) * scale + bias)
    assert (actions >= bias - scale).all() and (actions <= bias + scale).all()
    # TanhTransform's inverse of an action rounded to +-1 is inf: compare where it is finite
    inside = (torch.tanh(u).abs() < 0.999).all(-1)
    expected = reference.log_prob(actions).sum(-1)
    assert torch.allclose(log_probs[inside], expected[inside], atol=1e-3)
    # far out in the tails the log density stays finite (the 1e-6 form would err by far more)
    _, tail = squashed_gaussian(torch.tensor([[20.0]]), torch.tensor([[-5.0]]), torch.zeros(1, 1),
                                torch.ones(1), torch.zeros(1))  # fmt: skip
    normal = 5.0 - 0.5 * math.log(2 * math.pi)  # log N(u; u, e^-5)
    assert tail.item() == pytest.approx(normal - 2 * (math.log(2) - 20.0), rel=1e-5)


def test_the_actor_s_log_std_stays_within_its_bounds():
    actor = Actor(OBS, ACTIONS, (4,))
    with torch.no_grad():
        actor.network[-1].bias.copy_(torch.tensor([0.0, 0.0, 100.0, -100.0]))
    _, log_std = actor(torch.zeros(1, 3))
    assert log_std.tolist() == [[2.0, -5.0]]


def constant_critic(q1: float, q2: float) -> TwinCritic:
    """Twin critics whose Q_1(s, a) is `q1` and Q_2(s, a) is `q2` everywhere."""
    critic = TwinCritic(OBS, ACTIONS, (4,))
    with torch.no_grad():
        for parameter in critic.parameters():
            parameter.zero_()
        critic.biases[-1].copy_(torch.tensor([q1, q2]).view(2, 1, 1))
    return critic


def a_batch(size: int = 4) -> dict:
    return {
        "obs": torch.randn(size, 3),
        "actions": torch.rand(size, 2),
        "rewards": torch.arange(size, dtype=torch.float32),
        "next_obs": torch.randn(size, 3),
        "terminations": torch.tensor([False, True, False, True])[:size],
    }


def test_the_soft_target_takes_the_smaller_critic_less_alpha_log_pi_and_stops_at_termination():
    torch.manual_seed(0)
    actor = Actor(OBS, ACTIONS, (4,))
    agent = nn.ModuleDict({"actor": actor, "critic": constant_critic(1.0, 2.0)})
    target_agent = nn.ModuleDict({"critic": constant_critic(5.0, 3.0)})
    optimizers = {name: torch.optim.SGD(agent[name].parameters(), lr=0.01) for name in agent}
    batch, args = a_batch(), Args(gamma=0.5, policy_frequency=2, autotune=False)
    log_alpha = torch.tensor(math.log(0.2))
    torch.manual_seed(1)
    losses = sac_update(agent, target_agent, optimizers, log_alpha, batch, 1, args)
    torch.manual_seed(1)  # the same draw of a' ~ pi(.|s') as the update's
    _, next_log_probs = actor.sample(batch["next_obs"])
    soft_value = 3.0 - 0.2 * next_log_probs.detach().numpy()  # min(5, 3) - alpha log pi
    rewards, terminations = batch["rewards"].numpy(), batch["terminations"].numpy()
    targets = np.where(terminations, rewards, rewards + 0.5 * soft_value)
    assert losses["losses/qf1_loss"].item() == pytest.approx(np.mean((1.0 - targets) ** 2))
    assert losses["losses/qf2_loss"].item() == pytest.approx(np.mean((2.0 - targets) ** 2))
    assert losses["losses/alpha"].item() == pytest.approx(0.2)
    assert "losses/actor_loss" not in losses  # step 1: no actor update with frequency 2


def test_actor_rounds_every_policy_frequency_steps_targets_every_target_network_frequency():
    torch.manual_seed(0)
    agent = nn.ModuleDict(
        {"actor": Actor(OBS, ACTIONS, (8,)), "critic": TwinCritic(OBS, ACTIONS, (8,))}
    )
    target_agent = nn.ModuleDict({"critic": TwinCritic(OBS, ACTIONS, (8,))})
    log_alpha = torch.tensor(0.0, requires_grad=True)
    optimizers = {name: torch.optim.Adam(agent[name].parameters()) for name in agent}
    optimizers["alpha"] = torch.optim.Adam([log_alpha], lr=0.1)
    args = Args(policy_frequency=3, target_network_frequency=2, tau=0.5)
    weight = next(agent["actor"].parameters())
    targets_moved, alphas = [], []
    for step in range(1, 10):
        before = target_agent["critic"].weights[0].detach().clone()
        losses = sac_update(agent, target_agent, optimizers, log_alpha, a_batch(), step, args)
        targets_moved.append(not torch.equal(before, target_agent["critic"].weights[0]))
        assert ("losses/actor_loss" in losses) == (step % 3 == 0)
        # each round makes up for the critic steps it waited: as many actor steps
        actor_steps = optimizers["actor"].state[weight].get("step", torch.tensor(0.0)).item()
        assert actor_steps == 3 * (step // 3)
        alphas.append(losses["losses/alpha"].item())
    assert targets_moved == [step % 2 == 0 for step in range(1, 10)]
    assert alphas[0] == 1.0 and alphas[2] != 1.0  # alpha is tuned with the actor's rounds


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    runs = tmp_path_factory.mktemp("runs")
    flags = [*TINY, *INTERVAL, "--save-model", "--runs-dir", str(runs)]
    trained = run_in_process("sac_continuous_action.py", *flags)
    model = os.path.join(trained.summary["run_dir"], "agent.pt")
    reloaded = run_in_process("sac_continuous_action.py", *TINY, "--load-model", model,
                              "--runs-dir", str(runs))  # fmt: skip
    return trained, reloaded


def test_script_end_to_end(small_run):
    trained, _ = small_run
    summary = trained.summary
    assert list(summary) == ["eval_mean_return", "train_seconds", "env_steps", "run_dir"]
    assert summary["env_steps"] == 400
    scalars = read_scalars(summary["run_dir"])
    assert sum(v for _, v in scalars["charts/episodic_length"]) == 400
    for tag in ["qf1_loss", "qf2_loss", "qf1_values", "qf_loss", "actor_loss", "alpha",
                "alpha_loss"]:  # fmt: skip
        assert [step for step, _ in scalars[f"losses/{tag}"]] == [200, 400], tag  # both trained
    for both, first, second in zip(*(scalars[tag] for tag in TWIN_LOSSES), strict=True):
        assert both[1] == pytest.approx((first[1] + second[1]) / 2, rel=1e-6)  # the twins' mean
    # the alpha logged at each episode's end is the one its progress line printed, tuned down
    # from 1 by its rounds
    printed = re.findall(r"global_step=(\d+) .* alpha=(\S+) ", trained.stdout)
    alphas = dict(scalars["losses/alpha"])
    assert [(int(step), float(alpha)) for step, alpha in printed if int(step) in alphas] == [
        (step, pytest.approx(alpha, abs=5e-4)) for step, alpha in alphas.items()
    ]
    assert 0 < alphas[400] < alphas[200] < 1
    assert [step for step, _ in scalars["charts/greedy_return"]] == [200, 400]
    evals = [v for _, v in scalars["eval/episodic_return"]]
    assert len(evals) == 2 and np.mean(evals) == pytest.approx(summary["eval_mean_return"])


def test_the_logged_evaluations_are_the_saved_agent_s_and_the_blind_ruler_is_named(small_run):
    trained, reloaded = small_run
    run_dir = trained.summary["run_dir"]
    scalars = read_scalars(run_dir)
    replay = replay_the_saved_agent("sac_continuous_action", run_dir, "Pendulum-v1", 2)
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


def test_the_same_seed_gives_the_same_numbers_and_a_fixed_alpha_stays(small_run, tmp_path):
    trained, _ = small_run
    again = run_in_process("sac_continuous_action.py", *TINY, *INTERVAL,
                           "--runs-dir", str(tmp_path))  # fmt: skip
    logs = [read_scalars(r.summary["run_dir"]) for r in (trained, again)]
    for tag in ["charts/episodic_return", "losses/qf1_loss", "losses/alpha"]:
        assert logs[0][tag] == logs[1][tag]
    assert again.summary["eval_mean_return"] == trained.summary["eval_mean_return"]
    fixed = run_in_process("sac_continuous_action.py", *TINY, "--no-autotune", "--alpha", "0.3",
                           "--runs-dir", str(tmp_path))  # fmt: skip
    alphas = {v for _, v in read_scalars(fixed.summary["run_dir"])["losses/alpha"]}
    assert len(alphas) == 1 and alphas.pop() == pytest.approx(0.3)


def test_bad_input_is_one_clear_line(tmp_path):
    import test_td3_continuous_action  # noqa: F401  (registers the unbounded-action envs)

    cases = [
        (["--env-id", "CartPole-v1"], ["needs Box observations and Box actions", "Discrete"]),
        (["--env-id", "UnboundedActions-v0"], ["needs bounded Box actions"]),
        (["--batch-size", "2000", "--buffer-size", "1000"], ["larger than --buffer-size 1000"]),
        (
            ["--batch-size", "512", "--learning-starts", "100"],
            ["larger than --learning-starts 100"],
        ),
        (["--alpha", "-1"], ["--alpha must be >= 0"]),
        (["--q-lr", "-1"], ["--policy-lr and --q-lr must be > 0"]),
        (["--load-model", "missing.pt"], ["no such file"]),
    ]
    runs = tmp_path / "runs"
    for flags, fragments in cases:
        result = run_in_process("sac_continuous_action.py", *flags, "--runs-dir", str(runs),
                                check=False)  # fmt: skip
        assert_user_error(result, *fragments)
    assert not runs.exists()


def test_a_kill_stops_the_run_and_keeps_its_logs(tmp_path):
    flags = [*TINY, "--total-timesteps", "3000", "--runs-dir", str(tmp_path)]  # a line at 300
    result = interrupt_script("sac_continuous_action.py", *flags, sig=signal.SIGTERM, wait_for="[")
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
    result = run_in_process("sac_continuous_action.py", *flags, check=False)
    assert result.returncode == 130 and "interrupted at global_step=400" in result.stderr
    (run_dir,) = tmp_path.iterdir()
    assert not [name for name in os.listdir(run_dir) if name.startswith("agent")]
    model = tmp_path / "agent.pt"
    pendulum = gym.make("Pendulum-v1")
    spaces = (pendulum.observation_space, pendulum.action_space)
    agent = {"actor": Actor(*spaces, (8, 8)), "critic": TwinCritic(*spaces, (8, 8))}
    save(nn.ModuleDict(agent).state_dict(), model)
    model.write_bytes(model.read_bytes()[:-30])  # cut off before its end
    result = run_in_process("sac_continuous_action.py", *TINY, "--load-model", str(model),
                            "--runs-dir", str(tmp_path), check=False)  # fmt: skip
    assert_user_error(result, f"cannot load {model}: the file is truncated")


def test_a_full_disk_is_one_line_and_what_was_written_stays_readable(tmp_path, monkeypatch):
    flags = [*TINY, "--runs-dir", str(tmp_path)]
    fill_disk_after(monkeypatch, 1800)  # the event file (1.9 kB) fills it at the end
    result = run_in_process("sac_continuous_action.py", *flags, check=False)
    assert_user_error(result, "cannot write", "events.out.tfevents", "No space left", "MB free")
    (run_dir,) = tmp_path.iterdir()
    assert read_scalars(run_dir)["charts/episodic_return"]  # up to where the disk filled
    fill_disk_after(monkeypatch, 0)  # the run folder can be made, nothing written in it
    result = run_in_process("sac_continuous_action.py", *flags, "--seed", "2", check=False)
    assert_user_error(result, "cannot write", "events.out.tfevents", "No space left")
    assert not list(tmp_path.glob("*__2__*"))  # it would hold an empty event file only
    monkeypatch.undo()

    def full(fd):  # the logs fit, the model does not
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", full)
    result = run_in_process("sac_continuous_action.py", *flags, "--seed", "3", "--save-model",
                            check=False)  # fmt: skip
    assert_user_error(result, "agent.pt: No space left on device (it needs 0.0", "MB free)")
    (run_dir,) = tmp_path.glob("*__3__*")
    assert not [name for name in os.listdir(run_dir) if name.startswith("agent")]
    assert read_scalars(run_dir)["eval/episodic_return"]  # the logs are kept


def test_a_long_evaluation_prints_its_progress(tmp_path, monkeypatch):
    monkeypatch.setattr(envs, "PROGRESS_SECONDS", 0.0)  # a line at every step, none waited for
    flags = [*TINY, "--eval-episodes", "3", "--runs-dir", str(tmp_path)]
    lines = run_in_process("sac_continuous_action.py", *flags).stdout.splitlines()
    progress = [line for line in lines if line.startswith("[eval ")]
    assert progress[0] == "[eval   0%] episode=0/3 steps=1 mean_return=nan" and len(progress) > 3
    assert re.fullmatch(
        r"\[eval  67%\] episode=2/3 steps=600 mean_return=-?\d+\.\d\d", progress[-1]
    )
    assert lines[lines.index(progress[-1]) + 1].startswith("greedy evaluation, 3 episodes")
