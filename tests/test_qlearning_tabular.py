"""Tabular Q-learning: the update, the schedule, exact evaluation, and the script end to end."""

import importlib.util
import os

import gymnasium as gym
import numpy as np
import pytest
import torch
import tyro
from scripttools import assert_user_error, read_scalars, run_in_process

import envs  # noqa: F401  (registers WindyGrid-v0)
from qlearning_tabular import (
    Args,
    epsilon_at,
    exact_expected_return,
    q_learning_update,
    visited_states,
)


def test_update_on_a_hand_made_transition():
    q_table = [[0.0, 0.0], [1.0, 3.0]]
    td_error = q_learning_update(q_table, 0, 1, -1.0, 1, False, 0.5, 0.9)
    assert td_error == pytest.approx(-1.0 + 0.9 * 3.0)  # bootstraps on max_a' Q(s', a')
    assert q_table[0] == pytest.approx([0.0, 0.5 * 1.7])
    assert q_table[1] == [1.0, 3.0]


def test_no_bootstrap_past_a_terminal_state():
    q_table = [[2.0, 0.0], [10.0, 10.0]]
    td_error = q_learning_update(q_table, 0, 0, 100.0, 1, True, 0.1, 0.99)
    assert td_error == pytest.approx(98.0)  # target is r alone
    assert q_table[0][0] == pytest.approx(2.0 + 9.8)


def test_epsilon_decays_exponentially_from_start_to_end():
    args = Args(total_episodes=3000)
    assert epsilon_at(0, args) == 1.0
    assert epsilon_at(1000, args) == pytest.approx(0.05 + 0.95 * np.exp(-1))
    assert epsilon_at(3000, args) == pytest.approx(0.05 + 0.95 * np.exp(-3))


def test_exact_expected_return_on_windygrid_and_frozenlake():
    grid = gym.make("WindyGrid-v0")
    assert exact_expected_return(grid, 200) == pytest.approx(80.2079, abs=1e-4)
    uniform = np.full((100, 4), 0.25)
    assert exact_expected_return(grid, 200, uniform) == pytest.approx(-94.5849, abs=1e-4)
    lake = gym.make("FrozenLake-v1")
    assert exact_expected_return(lake, 100) == pytest.approx(0.744, abs=0.001)


def test_exact_expected_return_matches_monte_carlo():
    env = gym.make("WindyGrid-v0")
    rng = np.random.default_rng(0)
    policy_actions = rng.integers(4, size=100)
    policy_actions[:50] = 1  # down through the first rows, so episodes do end
    exact = exact_expected_return(env, 200, np.eye(4)[policy_actions])
    returns = []
    env.reset(seed=0)
    for _ in range(3000):
        obs, _ = env.reset()
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(policy_actions[obs])
            total, done = total + reward, terminated or truncated
        returns.append(total)
    assert abs(np.mean(returns) - exact) < 4 * np.std(returns) / np.sqrt(len(returns))


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    runs = tmp_path_factory.mktemp("runs")
    args = ["--total-episodes", "400", "--eval-episodes", "20", "--seed", "3"]
    first = run_in_process("qlearning_tabular.py", *args, "--runs-dir", str(runs), "--save-model")
    second = run_in_process("qlearning_tabular.py", *args, "--runs-dir", str(runs))
    return first, second


def test_script_writes_logs_summary_heatmap_and_model(small_run):
    result, _ = small_run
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
    assert os.path.basename(run_dir).startswith("WindyGrid-v0__qlearning_tabular__3__")
    assert "greedy policy (?: never visited):" in result.stdout and "# # # #" in result.stdout
    scalars = read_scalars(run_dir)
    returns = scalars["charts/episodic_return"]
    assert len(returns) == 400 and len(scalars["charts/episodic_length"]) == 400
    steps = [step for step, _ in returns]
    assert steps == sorted(steps) and steps[-1] == summary["env_steps"]
    assert sum(v for _, v in scalars["charts/episodic_length"]) == summary["env_steps"]
    epsilons = [v for _, v in scalars["charts/epsilon"]]
    assert epsilons[0] == 1.0 and all(a > b for a, b in zip(epsilons, epsilons[1:], strict=False))
    assert len(scalars["losses/td_error"]) == 400 and scalars["charts/SPS"]
    evals = [v for _, v in scalars["eval/episodic_return"]]
    assert len(evals) == 20 and np.mean(evals) == pytest.approx(summary["eval_mean_return"], 1e-4)
    assert scalars["eval/success_rate"][0][1] == pytest.approx(summary["eval_success_rate"])
    assert scalars["eval/expected_return"][0][1] == pytest.approx(summary["eval_expected_return"])
    assert scalars["eval/optimal_return"][0][1] == pytest.approx(80.2079, abs=1e-3)
    assert summary["eval_expected_return"] <= 80.2079 + 1e-6
    # the noise-free learning curve at each of the 10 progress reports
    curve = scalars["charts/expected_return"]
    assert len(curve) == 10 and curve[-1][0] == summary["env_steps"]
    assert curve[-1][1] == pytest.approx(summary["eval_expected_return"], abs=1e-4)
    regret = scalars["charts/regret"]
    assert [step for step, _ in regret] == steps
    shortfall = np.cumsum([80.2079 - value for _, value in returns])
    np.testing.assert_allclose([value for _, value in regret], shortfall, rtol=1e-4)
    assert os.path.getsize(os.path.join(run_dir, "value_heatmap.png")) > 10_000
    assert np.load(os.path.join(run_dir, "q_table.npy")).shape == (100, 4)


def test_same_seed_same_returns_in_a_new_folder(small_run):
    first, second = small_run
    assert first.summary["run_dir"] != second.summary["run_dir"]
    returns = [read_scalars(r.summary["run_dir"])["charts/episodic_return"] for r in small_run]
    assert returns[0] == returns[1]
    assert first.summary["eval_mean_return"] == second.summary["eval_mean_return"]


def test_different_seeds_differ(small_run, tmp_path):
    other = run_in_process(
        "qlearning_tabular.py", "--total-episodes", "400", "--eval-episodes", "1",
        "--seed", "4", "--runs-dir", str(tmp_path),
    )  # fmt: skip
    ours = read_scalars(small_run[0].summary["run_dir"])["charts/episodic_return"]
    assert read_scalars(other.summary["run_dir"])["charts/episodic_return"] != ours


def test_saved_table_evaluates_again_without_training(small_run, tmp_path):
    first, _ = small_run
    table = os.path.join(first.summary["run_dir"], "q_table.npy")
    again = run_in_process(
        "qlearning_tabular.py", "--load-model", table, "--eval-episodes", "20", "--seed", "3",
        "--runs-dir", str(tmp_path),
    )  # fmt: skip
    assert again.summary["env_steps"] == 0
    assert again.summary["run_dir"].endswith("-eval")  # not mistaken for a training run
    for key in ["eval_mean_return", "eval_success_rate", "eval_expected_return"]:
        assert again.summary[key] == first.summary[key]


def test_runs_on_a_toy_text_env(tmp_path):
    result = run_in_process(
        "qlearning_tabular.py", "--env-id", "CliffWalking-v1", "--total-episodes", "300",
        "--eval-episodes", "5", "--runs-dir", str(tmp_path),
    )  # fmt: skip
    summary = result.summary
    assert "eval_success_rate" not in summary  # CliffWalking reports no success
    assert summary["eval_expected_return"] <= -13  # nothing beats the optimum
    assert "optimum -13.000" in result.stdout
    assert "greedy policy (?" not in result.stdout  # the arrow grid is WindyGrid's alone


def bad_tables(folder):
    """Files a user may pass to --load-model by mistake, by what they are."""
    paths = {what: folder / name for what, name in [
        ("a torch agent.pt", "agent.pt"), ("an npz archive", "tables.npz"),
        ("a table of strings", "strings.npy"), ("an object array", "objects.npy"),
        ("random bytes", "random.npy"), ("a table of the wrong shape", "frozenlake.npy"),
    ]}  # fmt: skip
    torch.save({"trunk.0.weight": torch.zeros(2, 2)}, paths["a torch agent.pt"])
    np.savez(paths["an npz archive"], q=np.zeros((100, 4)))
    np.save(paths["a table of strings"], np.full((100, 4), "up"))
    np.save(paths["an object array"], np.full((100, 4), None), allow_pickle=True)
    paths["random bytes"].write_bytes(os.urandom(1000))
    np.save(paths["a table of the wrong shape"], np.zeros((16, 4)))
    return paths


def test_bad_input_is_one_clear_line(tmp_path):
    tables = bad_tables(tmp_path)
    cases = [
        (["--env-id", "CartPole-v1"], ["Discrete observations and actions", "CartPole-v1"]),
        (["--env-id", "NoSuchEnv-v0"], ["cannot make environment", "NoSuchEnv-v0"]),
        (["--total-episodes", "0"], ["--total-episodes"]),
        (["--learning-rate", "1.5", "--gamma", "2"], ["--learning-rate", "--gamma"]),
        (["--end-e", "0.5", "--start-e", "0.1"], ["--end-e"]),
        (["--seed", "-1"], ["--seed must be >= 0"]),
        (["--learning-rate", "nan"], ["--learning-rate must be a finite number"]),
        (["--end-e", "nan", "--exploration-decay", "inf"], ["--end-e must", "--exploration-decay"]),
        (["--load-model", "missing/q_table.npy"], ["no such file", "missing/q_table.npy"]),
        (["--load-model", str(tables["a torch agent.pt"])], ["an archive, not a .npy Q table"]),
        (["--load-model", str(tables["an npz archive"])], ["an archive, not a .npy Q table"]),
        (["--load-model", str(tables["a table of strings"])], ["<U2 values, not numbers"]),
        (["--load-model", str(tables["an object array"])], ["not a .npy file saved"]),
        (["--load-model", str(tables["random bytes"])], ["not a .npy file saved"]),
        (["--load-model", str(tables["a table of the wrong shape"])], ["(16, 4)", "(100, 4)"]),
    ]
    if importlib.util.find_spec("jax") is None:
        cases.append((["--env-id", "tabular/CliffWalking-v0"], ["needs the Python package 'jax'"]))
    runs = tmp_path / "runs"
    for flags, fragments in cases:
        result = run_in_process(
            "qlearning_tabular.py", *flags, "--runs-dir", str(runs), check=False
        )
        assert_user_error(result, *fragments)
        assert "allow_pickle" not in result.stderr  # never advise loading a pickle
    assert not runs.exists()  # nothing written for a rejected run


def test_help_states_each_default_once(capsys):
    with pytest.raises(SystemExit):
        tyro.cli(Args, args=["--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    assert "(default: the env's limit; 1000 where it has none)" in help_text
    assert "none) (default: None)" not in help_text


def test_unvisited_states_are_marked():
    q_table = np.zeros((100, 4))
    q_table[[0, 1, 10], 2] = -0.1
    assert visited_states(q_table).nonzero()[0].tolist() == [0, 1, 10]


def test_a_short_run_marks_the_states_it_never_visited(tmp_path):
    result = run_in_process(
        "qlearning_tabular.py", "--total-episodes", "1", "--start-e", "0", "--end-e", "0",
        "--eval-episodes", "1", "--runs-dir", str(tmp_path),
    )  # fmt: skip
    grid = result.stdout.split("greedy policy (?: never visited):\n")[1].splitlines()[:10]
    assert sum(row.count("?") for row in grid) > 50  # one greedy episode sees little of the grid
    assert grid[0].split()[0] != "?"  # the start cell was visited


def test_a_runs_dir_that_is_a_file_is_one_clear_line(tmp_path):
    not_a_folder = tmp_path / "runs"
    not_a_folder.write_text("")
    result = run_in_process(
        "qlearning_tabular.py", "--total-episodes", "5", "--runs-dir", str(not_a_folder),
        check=False,
    )  # fmt: skip
    assert_user_error(result, "cannot create", str(not_a_folder))


def test_a_table_of_the_wrong_shape_is_rejected(tmp_path):
    table = tmp_path / "q_table.npy"
    np.save(table, np.zeros((16, 4)))
    result = run_in_process(
        "qlearning_tabular.py", "--load-model", str(table), "--runs-dir", str(tmp_path / "r"),
        check=False,
    )  # fmt: skip
    assert_user_error(result, "(16, 4)", "(100, 4)")
    assert not (tmp_path / "r").exists()
