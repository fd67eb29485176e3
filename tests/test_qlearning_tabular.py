"""Tabular Q-learning: the update, the schedule, exact evaluation, and the script end to end."""

import errno
import importlib.util
import os
import re
import signal

import envs

import numpy as np
import pytest
import torch
import tyro
from scripttools import (
    assert_user_error,
    fill_disk_after,
    interrupt_script,
    read_scalars,
    run_in_process,
)

from qlearning_tabular import (
    Args,
    budget_spent,
    epsilon_at,
    logs_episode,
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


def test_epsilon_decays_exponentially_with_the_run_s_progress():
    args = Args(total_episodes=3000)
    assert epsilon_at(budget_spent(0, 0, args), args) == 1.0
    assert epsilon_at(budget_spent(1000, 0, args), args) == pytest.approx(0.05 + 0.95 * np.exp(-1))
    assert epsilon_at(budget_spent(3000, 0, args), args) == pytest.approx(0.05 + 0.95 * np.exp(-3))


def test_the_budget_that_ends_the_run_first_sets_its_progress():
    both = Args(total_episodes=100, total_timesteps=1000)
    assert budget_spent(10, 500, both) == 0.5 and budget_spent(60, 500, both) == 0.6
    assert budget_spent(10, 500, Args(total_episodes=None, total_timesteps=1000)) == 0.5


def test_long_runs_log_fewer_episodes_per_decade():
    logged = [n for n in range(1, 1_000_001) if logs_episode(n)]
    assert logged[:10_000] == list(range(1, 10_001))  # every episode of a default run
    assert len([n for n in logged if 10_000 <= n < 100_000]) == 9_000  # then every 10th
    assert len([n for n in logged if 100_000 <= n < 1_000_000]) == 9_000  # every 100th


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
    # each episode's epsilon, from the fraction of the 400 done before it: 1 decaying to 0.05
    epsilons = [v for _, v in scalars["charts/epsilon"]]
    np.testing.assert_allclose(epsilons, 0.05 + 0.95 * np.exp(-3.0 * np.arange(400) / 400), 1e-6)
    assert len(scalars["losses/td_error"]) == 400 and scalars["charts/SPS"]
    evals = [v for _, v in scalars["eval/episodic_return"]]
    assert len(evals) == 20 and np.mean(evals) == pytest.approx(summary["eval_mean_return"], 1e-4)
    assert scalars["eval/success_rate"][0][1] == pytest.approx(summary["eval_success_rate"])
    assert scalars["eval/expected_return"][0][1] == pytest.approx(summary["eval_expected_return"])
    assert scalars["eval/optimal_return"][0][1] == pytest.approx(80.2079, abs=1e-3)
    # Learnt: 400 episodes take the greedy policy most of the way from the uniform random
    # policy's -94.58 to the optimum, 80.21 (seeds 0-159: 67.5-80.0, 5 of them below 77)
    assert 60 <= summary["eval_expected_return"] <= 80.2079 + 1e-6
    assert "mean |TD error|: first 2000 updates" in result.stdout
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
    # the optimum, -13, along the cliff's edge (not a safer path further from it, -15 or -17,
    # as SARSA's epsilon-greedy learns): seeds 0-19, 100-119 and 200-279 all reach it
    assert summary["eval_expected_return"] == pytest.approx(-13.0, abs=1e-4)
    assert "optimum -13.000" in result.stdout
    assert "greedy policy (?" not in result.stdout  # the arrow grid is WindyGrid's alone


def bad_tables(folder):
    """Files a user may pass to --load-model by mistake, by what they are."""
    paths = {what: folder / name for what, name in [
        ("a torch agent.pt", "agent.pt"), ("an npz archive", "tables.npz"),
        ("a table of strings", "strings.npy"), ("an object array", "objects.npy"),
        ("random bytes", "random.npy"), ("a table of the wrong shape", "frozenlake.npy"),
        ("a table holding NaN", "nan.npy"),
    ]}  # fmt: skip
    torch.save({"trunk.0.weight": torch.zeros(2, 2)}, paths["a torch agent.pt"])
    np.savez(paths["an npz archive"], q=np.zeros((100, 4)))
    np.save(paths["a table of strings"], np.full((100, 4), "up"))
    np.save(paths["an object array"], np.full((100, 4), None), allow_pickle=True)
    paths["random bytes"].write_bytes(os.urandom(1000))
    np.save(paths["a table of the wrong shape"], np.zeros((16, 4)))
    np.save(paths["a table holding NaN"], np.full((100, 4), np.nan))
    return paths


def test_bad_input_is_one_clear_line(tmp_path):
    tables = bad_tables(tmp_path)
    cases = [
        (
            ["--env-id", "CartPole-v1"],
            ["needs Discrete observations and Discrete actions", "CartPole-v1"],
        ),
        (["--env-id", "NoSuchEnv-v0"], ["cannot make environment", "NoSuchEnv-v0"]),
        (["--total-episodes", "0"], ["--total-episodes"]),
        (["--learning-rate", "1.5", "--gamma", "2"], ["--learning-rate", "--gamma"]),
        (["--end-e", "0.5", "--start-e", "0.1"], ["--end-e"]),
        (["--seed", "-1"], ["--seed must be in [0, 2**32 - 1]"]),
        (["--seed", "4294967296"], ["--seed must be in [0, 2**32 - 1]"]),
        (["--exp-name", "../../escape"], ["--exp-name must be one plain folder name"]),
        (["--exp-name", "a/b"], ["--exp-name must be one plain folder name"]),
        (["--exp-name", "x__1__2"], ["--exp-name must be one plain folder name"]),
        (["--total-episodes", "None"], ["set --total-episodes or --total-timesteps"]),
        (["--eval-interval", "-5"], ["--eval-interval must be >= 0"]),
        (["--learning-rate", "nan"], ["--learning-rate must be a finite number"]),
        (["--end-e", "nan", "--exploration-decay", "inf"], ["--end-e must", "--exploration-decay"]),
        (["--load-model", "missing/q_table.npy"], ["no such file", "missing/q_table.npy"]),
        (["--load-model", str(tables["a torch agent.pt"])], ["an archive, not a .npy Q table"]),
        (["--load-model", str(tables["an npz archive"])], ["an archive, not a .npy Q table"]),
        (["--load-model", str(tables["a table of strings"])], ["<U2 values, not numbers"]),
        (["--load-model", str(tables["an object array"])], ["not a .npy file saved"]),
        (["--load-model", str(tables["random bytes"])], ["not a .npy file saved"]),
        (["--load-model", str(tables["a table of the wrong shape"])], ["(16, 4)", "(100, 4)"]),
        (["--load-model", str(tables["a table holding NaN"])], ["NaN or infinite values"]),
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


def test_the_step_budget_ends_the_run_mid_episode_and_the_interval_evaluations_follow(tmp_path):
    result = run_in_process(
        "qlearning_tabular.py", "--total-episodes", "None", "--total-timesteps", "5000",
        "--eval-interval", "1000", "--interval-eval-episodes", "3", "--eval-episodes", "5",
        "--runs-dir", str(tmp_path),
    )  # fmt: skip
    assert result.summary["env_steps"] == 5000
    scalars = read_scalars(result.summary["run_dir"])
    # at the first episode end at or past each 1000 steps, and the last at the budget's end
    steps = [step for step, _ in scalars["charts/greedy_return"]]
    assert len(steps) == 5 and steps[-1] == 5000
    assert [step // 1000 for step in steps] == [1, 2, 3, 4, 5]
    assert all(0 <= step % 1000 < 200 for step in steps)  # within an episode of the multiple
    progress = [line for line in result.stdout.splitlines() if line.startswith("[")]
    assert len(progress) == 10 and progress[-1].startswith("[100%]")
    assert "global_step=5000" in progress[-1] and "epsilon=" in progress[-1]


def test_ctrl_c_stops_keeps_the_logs_and_exits_130(tmp_path):
    result = interrupt_script(
        "qlearning_tabular.py", "--total-episodes", "20000", "--runs-dir", str(tmp_path),
        sig=signal.SIGINT, wait_for="[ 10%]",
    )  # fmt: skip
    assert result.returncode == 130
    assert "Traceback" not in result.stderr
    (line,) = result.stderr.strip().splitlines()
    assert line.startswith("interrupted at global_step=") and "keeps the logs" in line
    (run_dir,) = tmp_path.iterdir()
    assert str(run_dir) in line
    returns = read_scalars(run_dir)["charts/episodic_return"]
    assert len(returns) >= 2_000  # all the episodes of the first tenth of the run, and more


def test_a_kill_while_the_table_is_saved_leaves_no_part_of_it(tmp_path, monkeypatch):
    def killed_saving(file, table):  # SIGTERM inside np.save, deterministically
        assert file.name.endswith("q_table.npy.partial"), "written beside it, then renamed"
        file.write(b"\x93NUMPY\x01\x00")  # a part of the file
        raise KeyboardInterrupt

    monkeypatch.setattr(np, "save", killed_saving)
    flags = ["--total-episodes", "50", "--save-model", "--runs-dir", str(tmp_path)]
    result = run_in_process("qlearning_tabular.py", *flags, check=False)
    assert result.returncode == 130 and "interrupted at global_step=" in result.stderr
    (run_dir,) = tmp_path.iterdir()
    assert not [name for name in os.listdir(run_dir) if name.startswith("q_table")]
    assert read_scalars(run_dir)["eval/episodic_return"]  # the logs are kept


def test_a_truncated_table_is_named_as_such(tmp_path):
    table = tmp_path / "q_table.npy"
    np.save(table, np.ones((100, 4)))
    table.write_bytes(table.read_bytes()[:-100])
    result = run_in_process("qlearning_tabular.py", "--load-model", str(table), check=False)
    assert_user_error(result, f"cannot load {table}: the file is truncated")


def test_a_full_disk_is_one_line_and_what_was_written_stays_readable(tmp_path, monkeypatch):
    flags = ["--total-episodes", "300", "--save-model", "--runs-dir", str(tmp_path)]
    first = run_in_process("qlearning_tabular.py", *flags)
    fill_disk_after(monkeypatch, 20_000)  # the event file fills it before the end
    result = run_in_process("qlearning_tabular.py", *flags, check=False)
    assert_user_error(result, "cannot write", "events.out.tfevents", "No space left", "MB free")
    (run_dir,) = set(tmp_path.iterdir()) - {tmp_path / os.path.basename(first.summary["run_dir"])}
    assert read_scalars(first.summary["run_dir"])["eval/episodic_return"]
    assert read_scalars(run_dir)["charts/episodic_return"]  # up to where the disk filled
    monkeypatch.undo()

    def full(fd):  # the logs fit, the table does not
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", full)
    # FrozenLake: no heatmap is saved before the table; 16 x 4 values, 512 bytes
    result = run_in_process(
        "qlearning_tabular.py", *flags, "--env-id", "FrozenLake-v1", check=False
    )
    assert_user_error(result, "q_table.npy: No space left on device (it needs 0.001 MB, ")
    assert not list(tmp_path.glob("FrozenLake*/q_table.npy*"))


def test_the_exact_value_comes_first_and_a_long_evaluation_prints_its_progress(
    tmp_path, monkeypatch
):
    monkeypatch.setattr(envs, "PROGRESS_SECONDS", 0.0)  # a line at every step, none waited for
    result = run_in_process(
        "qlearning_tabular.py", "--env-id", "CliffWalking-v1", "--max-episode-steps", "50",
        "--total-episodes", "20", "--eval-episodes", "3", "--runs-dir", str(tmp_path),
    )  # fmt: skip
    lines = result.stdout.splitlines()
    progress = [i for i, line in enumerate(lines) if line.startswith("[eval ")]
    (exact,) = [i for i, line in enumerate(lines) if line.startswith("exact expected return")]
    assert exact < progress[0] and len(progress) >= 3
    assert re.fullmatch(
        r"\[eval +\d+%\] episode=\d/3 steps=\d+ mean_return=\S+", lines[progress[-1]]
    )
