"""What every algorithm script owes its numbers: a final evaluation that no interval evaluation
moves, a diverged run stopped and marked, no episode the budget cut logged as whole, the run
folder named first, one line for a full disk inside torch.save, and runs that cannot train
refused."""

import errno
import math
import os

import envs

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.classic_control.pendulum import PendulumEnv
from scripttools import assert_user_error, read_scalars, run_in_process

TABULAR = ["qlearning_tabular", "dqn", "reinforce", "a2c", "ppo"]  # WindyGrid by default
CONTINUOUS = ["ppo_continuous_action", "ddpg_continuous_action", "td3_continuous_action",
              "sac_continuous_action"]  # fmt: skip
OFF_POLICY = ["dqn", "ddpg_continuous_action", "td3_continuous_action",
              "sac_continuous_action"]  # --learning-starts  # fmt: skip
PENDULUM_OFF_POLICY = ["--env-id", "Pendulum-v1", "--total-timesteps", "400",
                       "--learning-starts", "100", "--batch-size", "16", "--buffer-size", "1000",
                       "--hidden-sizes", "8", "8"]  # fmt: skip
# one epoch of a small network: nothing here has to be learnt
PENDULUM_PPO = ["--env-id", "Pendulum-v1", "--total-timesteps", "800", "--num-steps", "400",
                "--update-epochs", "1", "--hidden-size", "8"]  # fmt: skip
TINY = {
    "qlearning_tabular": ["--total-episodes", "200"],
    "dqn": ["--total-timesteps", "1000", "--learning-starts", "200"],
    "reinforce": ["--total-episodes", "60"],
    "a2c": ["--total-episodes", "60"],
    "ppo": ["--total-episodes", "60"],
    "ppo_continuous_action": PENDULUM_PPO,
    "ddpg_continuous_action": PENDULUM_OFF_POLICY,
    "td3_continuous_action": PENDULUM_OFF_POLICY,
    "sac_continuous_action": PENDULUM_OFF_POLICY,
}
INTERVAL = {name: "500" for name in TABULAR} | {name: "200" for name in CONTINUOUS}
ALL = [*TABULAR, *CONTINUOUS]


class NanAfter(gym.Wrapper):
    """An env whose rewards turn NaN from its `after`-th step on: a run fed NaN must stop."""

    def __init__(self, env: gym.Env, after: int):
        super().__init__(env)
        self.after, self.steps = after, 0

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.steps += 1
        return obs, math.nan if self.steps > self.after else reward, terminated, truncated, info


gym.register(
    "NanGrid-v0",
    entry_point=lambda **kwargs: NanAfter(envs.WindyGrid(**kwargs), 600),
    max_episode_steps=200,
)
gym.register(
    "NanPendulum-v0",
    entry_point=lambda **kwargs: NanAfter(PendulumEnv(**kwargs), 300),
    max_episode_steps=200,
)


def run(name: str, *flags: str, check: bool = True):
    return run_in_process(f"{name}.py", *TINY[name], "--eval-episodes", "3", *flags, check=check)


@pytest.mark.parametrize("name", ALL)
def test_the_final_evaluation_is_the_same_with_or_without_evaluations_before_it(name, tmp_path):
    plain = run(name, "--runs-dir", str(tmp_path / "plain"))
    interval = run(name, "--eval-interval", INTERVAL[name], "--interval-eval-episodes", "2",
                   "--runs-dir", str(tmp_path / "evals"))  # fmt: skip
    logs = [read_scalars(result.summary["run_dir"]) for result in (plain, interval)]
    assert len(logs[1]["charts/greedy_return"]) >= 2  # evaluations came before the last
    assert logs[0]["eval/episodic_return"] == logs[1]["eval/episodic_return"]
    assert plain.summary["eval_mean_return"] == interval.summary["eval_mean_return"]
    # and the first line named the run folder, for TensorBoard
    first = plain.stdout.splitlines()[0]
    run_dir, runs = plain.summary["run_dir"], tmp_path / "plain"
    assert first == f"logging to {run_dir} (tensorboard --logdir {runs})"


@pytest.mark.parametrize("name", ALL)
def test_a_run_fed_nan_stops_with_one_line_keeps_its_logs_and_is_marked(name, tmp_path):
    env_id = "NanGrid-v0" if name in TABULAR else "NanPendulum-v0"
    result = run(name, "--env-id", env_id, "--runs-dir", str(tmp_path), check=False)
    assert_user_error(result, "error: training diverged at global_step=")
    assert not result.stdout.strip().splitlines()[-1].startswith("summary")
    (run_dir,) = tmp_path.iterdir()
    scalars = read_scalars(run_dir)  # closed and readable
    (step, value), *_ = scalars["charts/diverged"]
    assert value == 1.0 and f"global_step={step}:" in result.stderr
    assert "eval/episodic_return" not in scalars


@pytest.mark.parametrize(
    "name, flags",
    [
        ("ddpg_continuous_action", ["--learning-rate", "1e10"]),
        ("td3_continuous_action", ["--learning-rate", "1e10"]),
        ("sac_continuous_action", ["--alpha", "1e30", "--no-autotune"]),
    ],
)
def test_a_diverging_update_stops_the_run(name, flags, tmp_path):
    result = run(name, *flags, "--runs-dir", str(tmp_path), check=False)
    assert_user_error(result, "error: training diverged at global_step=")
    (run_dir,) = tmp_path.iterdir()
    assert read_scalars(run_dir)["charts/diverged"]


@pytest.mark.parametrize("name", ["qlearning_tabular", *OFF_POLICY])
def test_an_episode_the_step_budget_cut_is_no_episode(name, tmp_path):
    # Pendulum's episodes are 200 steps: 450 steps end two episodes and cut a third.
    flags = ["--env-id", "Pendulum-v1"] if name in CONTINUOUS else []
    if name == "qlearning_tabular":  # a greedy-ish walk on a grid with no goal in 450 steps
        flags = ["--env-id", "FrozenLake-v1", "--total-episodes", "None"]
    result = run(name, *flags, "--total-timesteps", "450", "--runs-dir", str(tmp_path))
    scalars = read_scalars(result.summary["run_dir"])
    lengths = [length for _, length in scalars["charts/episodic_length"]]
    steps = [step for step, _ in scalars["charts/episodic_return"]]
    assert sum(lengths) == steps[-1] < 450 == result.summary["env_steps"]
    if name in CONTINUOUS:
        assert lengths == [200, 200]


@pytest.mark.parametrize("name", OFF_POLICY)
def test_an_episode_budget_that_ends_before_learning_starts_is_an_error(name, tmp_path):
    flags = ["--total-episodes", "2", "--total-timesteps", "None", "--learning-starts", "450"]
    if name in CONTINUOUS:
        flags += ["--batch-size", "16"]
    result = run(name, *flags, "--runs-dir", str(tmp_path), check=False)
    assert_user_error(result, "never trained", "before --learning-starts 450")
    progress = [line for line in result.stdout.splitlines() if line.startswith("[")]
    if name in ("ddpg_continuous_action", "td3_continuous_action"):  # they show the TD loss
        assert all("no update yet (learning starts after step 450)" in line for line in progress)
    (run_dir,) = tmp_path.iterdir()
    assert len(read_scalars(run_dir)["charts/episodic_return"]) == 2  # its logs are kept


@pytest.mark.parametrize("name", OFF_POLICY)
def test_a_buffer_larger_than_the_memory_is_one_line_before_any_run_folder(name, tmp_path):
    flags = ["--buffer-size", str(10**12), "--runs-dir", str(tmp_path)]
    result = run(name, *flags, check=False)
    assert_user_error(result, f"--buffer-size {10**12} needs", "MB of memory", "MB are available")
    assert not tmp_path.exists() or not list(tmp_path.iterdir())


@pytest.mark.parametrize("name", OFF_POLICY)
def test_negative_learning_starts_is_named(name, tmp_path):
    result = run(name, "--learning-starts", "-5", "--runs-dir", str(tmp_path), check=False)
    assert_user_error(result, "--learning-starts must be >= 0, not -5")
    assert "--batch-size" not in result.stderr


@pytest.mark.parametrize("name", ALL)
def test_load_model_of_a_folder_says_it_is_a_folder(name, tmp_path):
    result = run(name, "--load-model", str(tmp_path), "--runs-dir", str(tmp_path), check=False)
    assert_user_error(result, f"--load-model {tmp_path} is a folder")


class FullFile:
    """A file on a disk that is full: every write fails with ENOSPC, as on a small tmpfs."""

    def __init__(self, file):
        self.file = file

    def write(self, data):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    def __getattr__(self, name):
        return getattr(self.file, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.file.close()


@pytest.mark.parametrize("name", [name for name in ALL if name != "qlearning_tabular"])
def test_a_full_disk_inside_torch_save_is_one_line(name, tmp_path, monkeypatch):
    real_open = open

    def open_full(path, mode="r", *args, **kwargs):  # only the saves' partial files are full
        file = real_open(path, mode, *args, **kwargs)
        return FullFile(file) if str(path).endswith(".partial") else file

    monkeypatch.setattr("builtins.open", open_full)
    result = run(name, "--save-model", "--runs-dir", str(tmp_path), check=False)
    monkeypatch.undo()
    assert_user_error(result, "cannot write", "No space left on device", "MB free")
    (run_dir,) = tmp_path.iterdir()
    assert not [file for file in os.listdir(run_dir) if file.endswith((".pt", ".partial"))]
    assert read_scalars(run_dir)["eval/episodic_return"]  # the logs are kept


def test_sac_without_its_entropy_term_is_allowed(tmp_path):
    result = run("sac_continuous_action", "--alpha", "0", "--no-autotune", "--runs-dir",
                 str(tmp_path))  # fmt: skip
    assert np.isfinite(result.summary["eval_mean_return"])
    scalars = read_scalars(result.summary["run_dir"])
    assert {value for _, value in scalars["losses/alpha"]} == {0.0}
