"""DQN: the TD target, the replay buffer, the schedule, the target network, the script."""

import errno
import os
import signal

import envs  # noqa: F401  (registers WindyGrid-v0)

import gymnasium as gym
import imageio.v3 as iio
import numpy as np
import pytest
import torch
import tyro
from scripttools import (
    assert_user_error,
    interrupt_script,
    read_scalars,
    run_in_process,
    run_script,
)
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from test_critic_ruler import assert_each_evaluation_is_printed

from dqn import (
    Args,
    QNetwork,
    ReplayBuffer,
    budget_spent,
    dqn_update,
    epsilon_at,
    td_target,
    update_target,
)


def test_td_target_stops_at_a_termination_and_bootstraps_through_a_truncation():
    rewards = torch.tensor([-1.0, -1.0, 100.0])
    next_values = torch.tensor([10.0, 5.0, 7.0])
    # the second step was cut off by the time limit: not terminated, so it bootstraps
    terminations = torch.tensor([False, False, True])
    targets = td_target(rewards, next_values, terminations, 0.9)
    assert targets.tolist() == pytest.approx([-1.0 + 9.0, -1.0 + 4.5, 100.0])


def constant_network(num_states: int, values: list[float]) -> QNetwork:
    """A Q-network whose Q(s, .) is `values` in every state: zero weights, output bias only."""
    network = QNetwork(gym.spaces.Discrete(num_states), len(values), (2,))
    with torch.no_grad():
        for parameter in network.parameters():
            parameter.zero_()
        network.network[-1].bias.copy_(torch.tensor(values))
    return network


@pytest.mark.parametrize("double_dqn", [False, True])
def test_one_update_on_a_hand_made_batch(double_dqn):
    # the online net prefers action 1, the target net action 0
    q_network, target_network = constant_network(3, [1.0, 2.0]), constant_network(3, [4.0, 3.0])
    # a step, a time-limit truncation (stored as not terminated) and a termination
    batch = {
        "obs": torch.tensor([0, 1, 2]),
        "actions": torch.tensor([0, 1, 1]),
        "rewards": torch.tensor([-1.0, -1.0, 100.0]),
        "next_obs": torch.tensor([1, 2, 0]),
        "terminations": torch.tensor([False, False, True]),
    }
    args = Args(gamma=0.5, double_dqn=double_dqn, learning_rate=0.1, max_grad_norm=1e3)
    optimizer = torch.optim.SGD(q_network.parameters(), lr=args.learning_rate)
    td_loss, q_values = dqn_update(q_network, target_network, optimizer, batch, args)
    # target net: max_a' Q = 4; double DQN values the online net's choice (action 1) at 3
    next_value = 3.0 if double_dqn else 4.0
    targets = np.array([-1.0 + 0.5 * next_value, -1.0 + 0.5 * next_value, 100.0])
    taken = np.array([1.0, 2.0, 2.0])
    assert td_loss.item() == pytest.approx(np.mean((taken - targets) ** 2))
    assert q_values.item() == pytest.approx(taken.mean())
    # one SGD step on the output bias: -lr * d(MSE)/d(bias), summed over the rows of each action
    gradient = [2 * (1.0 - targets[0]) / 3, 2 * ((2.0 - targets[1]) + (2.0 - targets[2])) / 3]
    expected_bias = [1.0 - 0.1 * gradient[0], 2.0 - 0.1 * gradient[1]]
    assert q_network.network[-1].bias.tolist() == pytest.approx(expected_bias)
    assert target_network.network[-1].bias.tolist() == [4.0, 3.0]  # the target net is not trained


def test_huber_loss_is_linear_beyond_one():
    q_network, target_network = constant_network(2, [0.0]), constant_network(2, [0.0])
    batch = {
        "obs": torch.tensor([0, 1]),
        "actions": torch.tensor([0, 0]),
        "rewards": torch.tensor([0.5, 3.0]),
        "next_obs": torch.tensor([0, 1]),
        "terminations": torch.tensor([True, True]),
    }
    optimizer = torch.optim.SGD(q_network.parameters(), lr=0.0)
    td_loss, _ = dqn_update(q_network, target_network, optimizer, batch, Args(loss="huber"))
    assert td_loss.item() == pytest.approx((0.5 * 0.5**2 + (3.0 - 0.5)) / 2)


def test_buffer_wraps_around_and_keeps_the_last_transitions():
    buffer = ReplayBuffer(3, gym.spaces.Discrete(10))
    for t in range(5):
        buffer.add(t, t % 2, float(-t), t + 1, t == 4)
    assert buffer.size == 3 and buffer.position == 2
    assert buffer.obs.tolist() == [3, 4, 2]  # slots 0 and 1 overwritten by transitions 3 and 4
    assert buffer.next_obs.tolist() == [4, 5, 3]
    assert buffer.rewards.tolist() == [-3.0, -4.0, -2.0]
    assert buffer.terminations.tolist() == [False, True, False]


def test_sampling_draws_whole_transitions_from_the_filled_slots_only():
    buffer = ReplayBuffer(100, gym.spaces.Box(-1, 1, (2,)))
    for t in range(10):
        buffer.add([t, -t], t % 3, float(t), [t + 1, -t - 1], t % 4 == 0)
    batches = buffer.sample(np.random.default_rng(0), 5, 32)
    assert batches["obs"].shape == (5, 32, 2) and batches["actions"].shape == (5, 32)
    t = batches["obs"][..., 0]
    assert set(np.unique(t)) == set(range(10))  # 160 draws reach every filled slot, none other
    assert (batches["next_obs"][..., 0] == t + 1).all() and (batches["rewards"] == t).all()
    assert (batches["actions"] == t % 3).all() and (batches["terminations"] == (t % 4 == 0)).all()
    again = buffer.sample(np.random.default_rng(0), 5, 32)
    assert (again["obs"] == batches["obs"]).all()


def test_epsilon_decays_linearly_over_the_exploration_fraction():
    args = Args(total_timesteps=1000, exploration_fraction=0.5, start_e=1.0, end_e=0.05)
    assert epsilon_at(budget_spent(0, 0, args), args) == 1.0
    assert epsilon_at(budget_spent(3, 250, args), args) == pytest.approx(0.525)
    assert epsilon_at(budget_spent(5, 500, args), args) == pytest.approx(0.05)
    assert epsilon_at(budget_spent(9, 999, args), args) == 0.05


def test_target_update_hard_copy_and_polyak():
    space = gym.spaces.Box(-1, 1, (3,))
    online, target = QNetwork(space, 2, (4,)), QNetwork(space, 2, (4,))
    before = [p.clone() for p in target.parameters()]
    update_target(target, online, 0.25)
    for new, old, source in zip(target.parameters(), before, online.parameters(), strict=True):
        assert torch.allclose(new, 0.25 * source + 0.75 * old)
    update_target(target, online, 1.0)
    for new, source in zip(target.parameters(), online.parameters(), strict=True):
        assert torch.equal(new, source)


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    runs = tmp_path_factory.mktemp("runs")
    flags = ["--total-timesteps", "2000", "--learning-starts", "400", "--eval-episodes", "20",
             "--seed", "3", "--runs-dir", str(runs)]  # fmt: skip
    trained = run_in_process("dqn.py", *flags, "--save-model")
    # the same seed again, recording videos: no logged number may change
    again = run_in_process("dqn.py", *flags, "--capture-video", "--video-episodes", "2")
    model = os.path.join(trained.summary["run_dir"], "q_network.pt")
    reloaded = run_in_process("dqn.py", *flags, "--load-model", model)
    return trained, again, reloaded


def test_script_writes_logs_summary_heatmap_and_model(small_run):
    result = small_run[0]
    summary = result.summary
    assert list(summary) == [
        "eval_mean_return",
        "eval_success_rate",
        "eval_expected_return",
        "train_seconds",
        "env_steps",
        "run_dir",
    ]
    run_dir = summary["run_dir"]
    assert os.path.basename(run_dir).startswith("WindyGrid-v0__dqn__3__")
    assert summary["env_steps"] == 2000
    assert "greedy policy (?: never visited):" in result.stdout and "# # # #" in result.stdout
    scalars = read_scalars(run_dir)
    lengths = scalars["charts/episodic_length"]
    steps = [step for step, _ in scalars["charts/episodic_return"]]
    # every episode is logged at the step at which it ended: the lengths add up to the steps
    assert np.cumsum([v for _, v in lengths]).tolist() == steps
    epsilons = [v for _, v in scalars["charts/epsilon"]]
    assert epsilons[0] < 1.0 and all(a >= b for a, b in zip(epsilons, epsilons[1:], strict=False))
    assert epsilons[-1] == pytest.approx(0.05)  # the schedule ends at half the budget
    # the last update's loss of each episode, once learning has started (step 402, train every 2)
    loss_steps = [step for step, _ in scalars["losses/td_loss"]]
    cut = [2000] if steps[-1] < 2000 else []  # the budget's cut episode: no return, its losses
    assert loss_steps == [step for step in steps if step >= 402] + cut
    assert [step for step, _ in scalars["losses/q_values"]] == loss_steps
    evals = [v for _, v in scalars["eval/episodic_return"]]
    assert len(evals) == 20 and np.mean(evals) == pytest.approx(summary["eval_mean_return"], 1e-4)
    assert scalars["eval/success_rate"][0][1] == pytest.approx(summary["eval_success_rate"])
    assert scalars["eval/expected_return"][0][1] == pytest.approx(summary["eval_expected_return"])
    assert scalars["eval/optimal_return"][0][1] == pytest.approx(80.2079, abs=1e-3)
    assert summary["eval_expected_return"] <= 80.2079 + 1e-6
    # the noise-free learning curve: at the first episode end at or past each tenth
    curve = scalars["charts/expected_return"]
    curve_steps = [step for step, _ in curve]
    assert curve_steps[-1] == 2000 and set(curve_steps) <= {*steps, 2000}
    assert all(any(m <= step < m + 200 for step in curve_steps) for m in range(200, 2001, 200))
    assert curve[-1][1] == pytest.approx(summary["eval_expected_return"], abs=1e-4)
    regret = scalars["charts/regret"]
    assert [step for step, _ in regret] == steps
    shortfall = np.cumsum([80.2079 - value for _, value in scalars["charts/episodic_return"]])
    np.testing.assert_allclose([value for _, value in regret], shortfall, rtol=1e-4)
    assert os.path.getsize(os.path.join(run_dir, "value_heatmap.png")) > 10_000


def test_same_seed_same_numbers_in_a_new_folder(small_run):
    first, second, _ = small_run
    assert first.summary["run_dir"] != second.summary["run_dir"]
    timed = {"charts/SPS", "charts/train_seconds"}
    logs = [read_scalars(r.summary["run_dir"]) for r in (first, second)]
    assert [{k: v for k, v in log.items() if k not in timed} for log in logs[1:]] == [
        {k: v for k, v in logs[0].items() if k not in timed}
    ]
    for key in ["eval_mean_return", "eval_success_rate", "eval_expected_return"]:
        assert first.summary[key] == second.summary[key]


def test_capture_video_records_the_greedy_episodes(small_run):
    _, recorded, _ = small_run
    run_dir = recorded.summary["run_dir"]
    videos = sorted(os.listdir(os.path.join(run_dir, "videos")))
    assert videos == ["greedy-episode-0.mp4", "greedy-episode-1.mp4"]
    # the recording env is seeded like the evaluation: its first episode is the first one logged
    first_length = len(iio.imread(os.path.join(run_dir, "videos", videos[0]))) - 1
    returns = [value for _, value in read_scalars(run_dir)["eval/episodic_return"]]
    # -1 a step, except the last into the goal (+100) or lava (-50); or cut off at 200 steps
    assert returns[0] in (101 - first_length, -49 - first_length, -first_length)
    events = EventAccumulator(run_dir, size_guidance={"images": 0})
    events.Reload()
    assert [gif.step for gif in events.Images("eval/video")] == [0, 1]


def test_saved_model_evaluates_again_without_training(small_run):
    trained, _, reloaded = small_run
    assert reloaded.summary["env_steps"] == 0
    assert reloaded.summary["run_dir"].endswith("-eval")  # not mistaken for a training run
    for key in ["eval_mean_return", "eval_success_rate", "eval_expected_return"]:
        assert reloaded.summary[key] == trained.summary[key]


def test_runs_on_box_observations(tmp_path):
    result = run_in_process(
        "dqn.py", "--env-id", "CartPole-v1", "--total-timesteps", "600", "--learning-starts",
        "300", "--eval-episodes", "2", "--eval-interval", "250", "--runs-dir", str(tmp_path),
    )  # fmt: skip
    summary = result.summary
    assert "eval_success_rate" not in summary and "eval_expected_return" not in summary
    scalars = read_scalars(summary["run_dir"])
    evaluated = [step for step, _ in scalars["charts/greedy_return"]]
    # at the episode ends past steps 250 and 500 (the first between two tenths' reports)
    assert 250 <= evaluated[0] < 300 and 500 <= evaluated[1] < 540 and len(evaluated) == 2
    assert [step for step, _ in scalars["charts/train_seconds"]] == evaluated
    assert_each_evaluation_is_printed(result.stdout, scalars)
    assert "greedy policy" not in result.stdout


def test_help_states_each_default_once(capsys):
    with pytest.raises(SystemExit):
        tyro.cli(Args, args=["--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    assert "(default: the env's limit; 1000 where it has none)" in help_text
    assert "none) (default: None)" not in help_text


def test_bad_input_is_one_clear_line(tmp_path):
    paths = {"random bytes": tmp_path / "random.pt", "a text file": tmp_path / "text.pt"}
    paths["random bytes"].write_bytes(os.urandom(2000))
    paths["a text file"].write_text("not a model\n")
    paths["a Q table"] = tmp_path / "q_table.npy"
    np.save(paths["a Q table"], np.zeros((100, 4)))
    paths["a saved tensor"] = tmp_path / "tensor.pt"
    torch.save(torch.zeros(3), paths["a saved tensor"])
    paths["a pickled module"] = tmp_path / "module.pt"
    torch.save(QNetwork(gym.spaces.Discrete(100), 4, (8,)), paths["a pickled module"])
    paths["weights of another env"] = tmp_path / "frozenlake.pt"
    torch.save(
        QNetwork(gym.spaces.Discrete(16), 4, (128,)).state_dict(), paths["weights of another env"]
    )
    paths["weights holding NaN"] = tmp_path / "nan.pt"
    nan_network = QNetwork(gym.spaces.Discrete(100), 4, (128,))
    torch.nn.init.constant_(nan_network.network[0].bias, float("nan"))
    torch.save(nan_network.state_dict(), paths["weights holding NaN"])
    paths["weights of a deeper network"] = tmp_path / "deeper.pt"
    torch.save(
        QNetwork(gym.spaces.Discrete(100), 4, (128, 128)).state_dict(),
        paths["weights of a deeper network"],
    )
    cases = [
        (["--env-id", "Pendulum-v1"], ["Discrete actions", "Pendulum-v1", "Box"]),
        (["--env-id", "NoSuchEnv-v0"], ["cannot make environment"]),
        (["--total-timesteps", "0", "--gamma", "1.5"], ["--total-timesteps", "--gamma"]),
        (["--tau", "0"], ["--tau must be in (0, 1]"]),
        (["--end-e", "0.5", "--start-e", "0.1"], ["--end-e"]),
        (["--exploration-fraction", "0"], ["--exploration-fraction"]),
        (["--train-frequency", "0", "--gradient-steps", "0"], ["--train-freq", "--gradient-st"]),
        (["--batch-size", "0", "--buffer-size", "0"], ["--batch-size", "--buffer-size"]),
        (["--batch-size", "100000"],
         ["--batch-size 100000 is larger than --buffer-size 30000: every minibatch would repeat",
          "--batch-size 100000 is larger than --learning-starts 1000: the first minibatches"]),
        (["--buffer-size", "1"],
         [f"--batch-size {Args.batch_size} is larger than --buffer-size 1"]),
        (["--learning-starts", "10"],
         [f"--batch-size {Args.batch_size} is larger than --learning-starts 10"]),
        (["--hidden-sizes", "0"], ["--hidden-sizes"]),
        (["--seed", "-1"], ["--seed must be in [0, 2**32 - 1]"]),
        (["--seed", "4294967296"], ["--seed must be in [0, 2**32 - 1]"]),
        (["--exp-name", "../x"], ["--exp-name must be one plain folder name"]),
        (["--learning-starts", "50000", "--total-timesteps", "2000"],
         ["--learning-starts 50000 is not below --total-timesteps 2000", "never train"]),
        (["--total-timesteps", "None"], ["set --total-episodes or --total-timesteps"]),
        (["--learning-rate", "nan", "--tau", "inf"], ["--learning-rate must be a finite", "--tau"]),
        (["--load-model", "missing.pt"], ["no such file", "missing.pt"]),
        (["--load-model", str(paths["random bytes"])], ["cannot load", "not a state dict"]),
        (["--load-model", str(paths["a text file"])], ["cannot load", "not a state dict"]),
        (["--load-model", str(paths["a Q table"])], ["cannot load", "not a state dict"]),
        (["--load-model", str(paths["a saved tensor"])],
         ["not a state dict saved with --save-model (TypeError)"]),
        (["--load-model", str(paths["a pickled module"])], ["cannot load", "not a state dict"]),
        (["--load-model", str(paths["weights of another env"])],
         ["size mismatch for network.0.weight", "torch.Size([128, 16]) from checkpoint",
          "current model is torch.Size([128, 100])"]),
        (["--load-model", str(paths["weights of a deeper network"])],
         ['Unexpected key(s) in state_dict: "network.4.weight"']),
        (["--load-model", str(paths["weights holding NaN"])], ["NaN or infinite weights"]),
    ]  # fmt: skip
    runs = tmp_path / "runs"
    for flags, fragments in cases:
        result = run_in_process("dqn.py", *flags, "--runs-dir", str(runs), check=False)
        assert_user_error(result, *fragments)
    assert not runs.exists()  # a rejected run writes nothing


def test_a_bad_flag_is_one_line_from_the_command_line_too(tmp_path):
    result = run_script("dqn.py", "--batch-size", "0", "--runs-dir", str(tmp_path), check=False)
    assert_user_error(result, "--batch-size must be at least 1")
    assert not os.listdir(tmp_path)


def test_a_kill_stops_the_run_and_keeps_its_logs(tmp_path):
    # the first tenth ends with the episode past 500 steps (episodes last at most 200, so its
    # line reads "[ 10%]" to "[ 14%]")
    result = interrupt_script(
        "dqn.py", "--total-timesteps", "5000", "--learning-starts", "200", "--runs-dir",
        str(tmp_path), sig=signal.SIGTERM, wait_for="[ 1",
    )  # fmt: skip
    assert result.returncode == 130 and "Traceback" not in result.stderr
    (line,) = result.stderr.strip().splitlines()
    assert line.startswith("interrupted at global_step=") and "keeps the logs" in line
    (run_dir,) = tmp_path.iterdir()
    scalars = read_scalars(run_dir)
    assert scalars["charts/episodic_return"][-1][0] >= 500  # past the first tenth
    assert "eval/episodic_return" not in scalars  # it stopped before the evaluation


def test_a_kill_while_saving_leaves_no_part_and_a_truncated_file_is_named(tmp_path, monkeypatch):
    def killed_saving(state, file):  # SIGTERM inside torch.save, deterministically
        assert file.name.endswith("q_network.pt.partial"), "written beside it, then renamed"
        file.write(b"PK\x03\x04")  # a part of the file
        raise KeyboardInterrupt

    save = torch.save
    monkeypatch.setattr(torch, "save", killed_saving)
    flags = ["--env-id", "FrozenLake-v1", "--total-timesteps", "300", "--learning-starts", "200",
             "--eval-episodes", "2", "--save-model", "--runs-dir", str(tmp_path)]  # fmt: skip
    result = run_in_process("dqn.py", *flags, check=False)
    assert result.returncode == 130 and "interrupted at global_step=300" in result.stderr
    (run_dir,) = tmp_path.iterdir()
    assert not [name for name in os.listdir(run_dir) if name.startswith("q_network")]
    model = tmp_path / "q_network.pt"
    save(QNetwork(gym.spaces.Discrete(16), 4, (8,)).state_dict(), model)
    model.write_bytes(model.read_bytes()[:-30])  # cut off before its end
    result = run_in_process("dqn.py", *flags[:2], "--load-model", str(model), check=False)
    assert_user_error(result, f"cannot load {model}: the file is truncated")


def test_a_full_disk_at_the_save_is_one_line_and_no_part_of_a_file(tmp_path, monkeypatch):
    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", full)
    result = run_in_process(
        "dqn.py", "--env-id", "FrozenLake-v1", "--total-timesteps", "300", "--learning-starts",
        "200", "--eval-episodes", "2", "--save-model", "--runs-dir", str(tmp_path), check=False,
    )  # fmt: skip
    assert_user_error(result, "q_network.pt: No space left on device (it needs 0.0", "MB free)")
    (run_dir,) = tmp_path.iterdir()
    assert not [name for name in os.listdir(run_dir) if name.startswith("q_network")]
    assert read_scalars(run_dir)["eval/episodic_return"]  # the logs are kept
