"""benchmark.py: command expansion, bad input, a small sweep, failures, and the Ray backend."""

import dataclasses
import os
import re
import sys
from pathlib import Path

import pytest
import tyro
from scripttools import ROOT, assert_user_error, read_scalars, run_script

import benchmark

TINY = "--total-episodes 30 --eval-episodes 5"


def test_dry_run_expands_every_command(tmp_path):
    result = run_script(
        "benchmark.py", "--dry-run", "--scripts", "reinforce.py", "a2c.py",
        "--env-ids", "WindyGrid-v0", "CartPole-v1", "--seeds", "3", "7",
        "--extra-args=--total-episodes 10", "--runs-dir", str(tmp_path), check=False,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    lines = result.stdout.strip().splitlines()
    assert len(lines) == 8
    assert lines[0] == (
        f"python reinforce.py --env-id WindyGrid-v0 --seed 3 --total-episodes 10 "
        f"--runs-dir {tmp_path}"
    )
    assert {re.search(r"--seed (\d+)", line).group(1) for line in lines} == {"3", "7"}
    assert not os.listdir(tmp_path)  # a dry run does nothing


def test_default_seeds_and_bad_flags(tmp_path):
    result = run_script("benchmark.py", "--dry-run", "--num-seeds", "3", "--start-seed", "4",
                        check=False)  # fmt: skip
    assert result.returncode == 0
    seeds = [re.search(r"--seed (\d+)", line).group(1) for line in result.stdout.splitlines()]
    assert seeds == ["4", "5", "6"] * 5  # the five default scripts
    scripts = [line.split()[1] for line in result.stdout.splitlines()][::3]
    assert scripts == ["qlearning_tabular.py", "dqn.py", "reinforce.py", "a2c.py", "ppo.py"]
    bad = run_script("benchmark.py", "--scripts", "nope.py", "--workers", "0", check=False)
    assert bad.returncode != 0 and "Traceback" not in bad.stderr
    assert bad.stderr.strip().startswith("error:") and "nope.py" in bad.stderr
    assert "--workers" in bad.stderr


BAD_ARGS = [
    (["--scripts", "envs.py"], "--scripts: envs.py is not an algorithm script"),
    (["--scripts", "eval_stats.py"], "eval_stats.py is not an algorithm script"),
    (["--scripts", "decision_transformer_eval.py"], "is not an algorithm script"),
    (["--scripts", "README.md"], "README.md is not an algorithm script"),
    (["--scripts", "tests/test_benchmark.py"], "is not an algorithm script"),
    (["--scripts", "nope.py"], "--scripts: no such script nope.py"),
    (["--scripts"], "--scripts needs at least one script"),
    (["--seeds"], "--seeds needs at least one seed"),
    (["--seeds", "3", "1", "3"], "--seeds: 3 given more than once"),
    (["--seeds", "-1"], "--seeds must all be >= 0"),
    (["--start-seed", "-2"], "--start-seed must be >= 0"),
    (["--num-seeds", "0"], "--num-seeds must be at least 1"),
    (["--extra-args=--seed 5 --total-episodes 30"], "--extra-args must not set --seed"),
    (["--extra-args=--seed=5"], "--extra-args must not set --seed"),
    (["--extra-args=--env-id CartPole-v1"], "--extra-args must not set --env-id"),
    (["--extra-args=--env_id=CartPole-v1"], "--extra-args must not set --env-id"),
    (["--extra-args=--runs-dir elsewhere"], "--extra-args must not set --runs-dir"),
    (["--extra-args=--exp-name 'unclosed"], "--extra-args: No closing quotation"),
    (["--workers", "0"], "--workers must be at least 1"),
    (["--ray-address", "ray://head:10001"], "--ray-address needs --backend ray"),
]


@pytest.mark.parametrize(("argv", "message"), BAD_ARGS)
def test_bad_arguments_are_one_error_line(argv, message):
    with pytest.raises(SystemExit) as exit_info:
        benchmark.check_args(tyro.cli(benchmark.Args, args=argv))
    text = str(exit_info.value)
    assert text.startswith("error: ") and "\n" not in text and message in text


def test_extra_args_with_a_space(tmp_path):
    args = benchmark.parse_args(["--extra-args", "--total-episodes 500", "--seeds", "2"])
    assert args.extra_args == "--total-episodes 500" and args.seeds == (2,)
    assert benchmark.parse_args(["--extra-args=--total-episodes 5"]).extra_args == (
        "--total-episodes 5"
    )
    benchmark.check_args(args)
    # The way a user types it, through the real command line.
    result = run_script(
        "benchmark.py", "--dry-run", "--scripts", "a2c.py", "--seeds", "2",
        "--extra-args", "--total-episodes 500", "--runs-dir", str(tmp_path), check=False,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == [
        "python", "a2c.py", "--env-id", "WindyGrid-v0", "--seed", "2", "--total-episodes", "500",
        "--runs-dir", str(tmp_path),
    ]  # fmt: skip


def test_unusable_runs_dir_is_one_error_line(tmp_path):
    a_file = tmp_path / "a_file"
    a_file.write_text("not a folder")
    cases = [(a_file, "is a file, not a folder"), (a_file / "sub", "Not a directory")]
    if os.path.isdir("/proc/self"):  # Linux: nothing can be created in /proc, even by root
        cases.append((Path("/proc/benchmark-runs"), "cannot write there"))
    for runs_dir, message in cases:
        with pytest.raises(SystemExit, match=f"^error: --runs-dir {runs_dir}.*{message}"):
            benchmark.check_runs_dir(str(runs_dir))
    benchmark.check_runs_dir(str(tmp_path / "new" / "runs"))  # created
    assert (tmp_path / "new" / "runs").is_dir() and not os.listdir(tmp_path / "new" / "runs")
    result = run_script("benchmark.py", "--runs-dir", str(a_file), check=False)
    assert_user_error(result, "--runs-dir", "is a file")


def test_unreachable_ray_cluster_fails_fast_and_leaves_nothing(tmp_path):
    # Nothing listens on port 1: one line, and no empty sweep folder in --runs-dir.
    result = run_script(
        "benchmark.py", "--backend", "ray", "--ray-address", "ray://127.0.0.1:1",
        f"--extra-args={TINY}", "--runs-dir", str(tmp_path), check=False,
    )  # fmt: skip
    assert_user_error(result, "nothing answers at --ray-address ray://127.0.0.1:1")
    assert not os.listdir(tmp_path)
    assert benchmark.ray_address_problem("127.0.0.1:1") is not None
    for address in [None, "auto", "local"]:  # ray.init resolves these itself
        assert benchmark.ray_address_problem(address) is None


def test_ray_excludes_the_runs_folder_relative_to_the_repository(tmp_path):
    inside = benchmark.ray_excludes(str(ROOT / "results" / "sweep1"))
    assert "/results/sweep1" in inside
    assert not any(str(ROOT) in pattern for pattern in inside)  # Ray would match nothing
    outside = benchmark.ray_excludes(str(tmp_path))  # not in the upload at all
    assert outside == [p for p in inside if p != "/results/sweep1"]
    at_root = benchmark.ray_excludes(str(ROOT))
    try:  # Ray's own matcher, as it filters the working_dir upload
        from ray._private.runtime_env.packaging import _get_excludes
    except ImportError:
        return
    for excludes, path, excluded in [
        (inside, ROOT / "results" / "sweep1" / "WindyGrid-v0__a2c__0__1" / "events", True),
        (inside, ROOT / "results" / "sweep1", True),
        (inside, ROOT / "results" / "notes.md", False),
        (inside, ROOT / "a2c.py", False),
        (outside, ROOT / "runs" / "WindyGrid-v0__a2c__0__1" / "events", True),
        (outside, ROOT / "tests" / "test_benchmark.py", False),
        (at_root, ROOT / "WindyGrid-v0__a2c__0__1" / "events", True),
        (at_root, ROOT / "_benchmark__1" / "logs" / "x.log", True),
        (at_root, ROOT / "envs.py", False),
    ]:
        assert _get_excludes(ROOT, excludes)(path) == excluded, (excludes, path)


def test_head_to_head_leads_with_the_exact_expected_return():
    def metric(point, low, high):
        return {"point": point, "ci_low": low, "ci_high": high}

    stats = {
        "groups": [
            {"env_id": "WindyGrid-v0", "algorithm": "a2c", "n_runs": 3,
             "metrics": {"iqm": metric(80.1, 79.0, 81.0), "mean": metric(79.5, 78.0, 80.5)}},
            {"env_id": "CartPole-v1", "algorithm": "a2c", "n_runs": 1,
             "metrics": {"iqm": metric(500.0, None, None), "mean": metric(500.0, None, None)}},
        ]
    }  # fmt: skip
    summaries = {
        ("WindyGrid-v0", "a2c"): [
            {"eval_expected_return": "79.0", "eval_success_rate": "1.0", "train_seconds": "2.0"},
            {"eval_expected_return": "81.0", "eval_success_rate": "0.5", "train_seconds": "4.0"},
            {"eval_expected_return": "80.5", "eval_success_rate": "0.0", "train_seconds": "3.0"},
        ],
        ("CartPole-v1", "a2c"): [{"train_seconds": "10.0"}],
    }
    header, rule, windy, cartpole = benchmark.head_to_head(stats, summaries).splitlines()
    columns = [c.strip() for c in header.strip("|").split("|")]
    assert columns[:5] == [
        "env", "algorithm", "runs", "exact expected return, mean [min, max]", "IQM [95% CI]"
    ]  # fmt: skip
    assert columns[5:] == ["mean [95% CI]", "success rate", "train seconds"]
    assert rule.count("|---") == len(columns)
    cells = [c.strip() for c in windy.strip("|").split("|")]
    assert cells == [
        "WindyGrid-v0", "a2c", "3", "80.167 [79.000, 81.000]", "80.10 [79.00, 81.00]",
        "79.50 [78.00, 80.50]", "0.500", "3.000",
    ]  # fmt: skip
    cells = [c.strip() for c in cartpole.strip("|").split("|")]
    assert cells == ["CartPole-v1", "a2c", "1", "-", "500.00", "500.00", "-", "10.000"]


def test_head_to_head_ranks_by_the_exact_expected_return_within_each_env():
    def group(env_id, algorithm, iqm):
        point = {"point": iqm, "ci_low": None, "ci_high": None}
        return {"env_id": env_id, "algorithm": algorithm, "n_runs": 1,
                "metrics": {"iqm": point, "mean": point}}  # fmt: skip

    # eval_stats orders by the sampled IQM; the exact figure says otherwise
    groups = [("WindyGrid-v0", "noisy", 80.3), ("WindyGrid-v0", "exact", 79.9),
              ("CartPole-v1", "b", 500.0), ("CartPole-v1", "a", 400.0)]  # fmt: skip
    stats = {"groups": [group(*g) for g in groups]}
    summaries = {
        ("WindyGrid-v0", "noisy"): [{"eval_expected_return": "79.5"}],
        ("WindyGrid-v0", "exact"): [{"eval_expected_return": "79.9"}],
    }
    rows = benchmark.head_to_head(stats, summaries).splitlines()[2:]
    assert [row.split("|")[2].strip() for row in rows] == ["exact", "noisy", "b", "a"]


def test_help_prints_each_default_once(capsys):
    with pytest.raises(SystemExit):
        tyro.cli(benchmark.Args, args=["--help"])
    text = capsys.readouterr().out
    assert "(default: None)" not in text
    assert text.count("(default:") == len(dataclasses.fields(benchmark.Args))
    assert "(default: start Ray locally)" in text
    assert "(default: --num-seeds seeds from" in text


def completed_runs(runs_dir: Path) -> dict[str, Path]:
    """Run folders by name without the timestamp."""
    return {p.name.rsplit("__", 1)[0]: p for p in runs_dir.iterdir() if not p.name.startswith("_")}


@pytest.fixture(scope="module")
def local_sweep(tmp_path_factory):
    runs = tmp_path_factory.mktemp("local")
    result = run_script(
        "benchmark.py", "--scripts", "qlearning_tabular.py", "reinforce.py", "--num-seeds", "2",
        f"--extra-args={TINY}", "--runs-dir", str(runs), "--stats-reps", "200", check=False,
    )  # fmt: skip
    return runs, result


def test_small_local_sweep(local_sweep):
    runs, result = local_sweep
    assert result.returncode == 0, result.stdout + result.stderr
    assert set(completed_runs(runs)) == {
        f"WindyGrid-v0__{script}__{seed}" for script in ["qlearning_tabular", "reinforce"]
        for seed in [0, 1]
    }  # fmt: skip
    assert len(re.findall(r"^\[\d/4\] ok", result.stdout, re.M)) == 4
    table = [line for line in result.stdout.splitlines() if line.startswith("| WindyGrid-v0")]
    assert len(table) == 2 and {row.split("|")[2].strip() for row in table} == {
        "qlearning_tabular",
        "reinforce",
    }
    (sweep,) = runs.glob("_benchmark__*")
    assert len(list((sweep / "logs").glob("*.log"))) == 4
    assert (sweep / "stats" / "stats.json").is_file() and (sweep / "stats" / "scores.csv").is_file()
    assert "4 of 4 runs finished" in result.stdout


def test_a_failing_run_does_not_stop_the_others(tmp_path):
    # --start-e is a Q-learning flag: reinforce.py rejects it, qlearning_tabular.py runs.
    result = run_script(
        "benchmark.py", "--scripts", "qlearning_tabular.py", "reinforce.py", "--num-seeds", "1",
        f"--extra-args={TINY} --start-e 0.5", "--runs-dir", str(tmp_path), "--stats-reps", "100",
        check=False,
    )  # fmt: skip
    assert result.returncode != 0
    assert set(completed_runs(tmp_path)) == {"WindyGrid-v0__qlearning_tabular__0"}
    assert "FAILED (exit 2): python reinforce.py --env-id WindyGrid-v0 --seed 0" in result.stdout
    assert "--start-e" in result.stdout.split("FAILED (exit 2)")[-1]  # the log's tail
    assert "| WindyGrid-v0 | qlearning_tabular | 1 |" in result.stdout
    assert "1 of 2 runs finished" in result.stdout


def test_missing_ray_says_how_to_install(tmp_path):
    fake = tmp_path / "no_ray"
    fake.mkdir()
    (fake / "ray.py").write_text("raise ImportError('No module named ray')\n")
    env = dict(os.environ, PYTHONPATH=str(fake))
    import subprocess

    result = subprocess.run(
        [sys.executable, "benchmark.py", "--backend", "ray", f"--extra-args={TINY}",
         "--runs-dir", str(tmp_path / "runs")],
        cwd=ROOT, capture_output=True, text=True, env=env,
    )  # fmt: skip
    assert result.returncode != 0 and "Traceback" not in result.stderr
    assert "pip install" in result.stderr and "ray" in result.stderr


def ray_can_start() -> str | None:
    try:
        import ray  # noqa: F401
    except ImportError:
        return "Ray is not installed (pip install -r requirements-dev.txt installs it)"
    return None


@pytest.mark.skipif(ray_can_start() is not None, reason=str(ray_can_start()))
def test_ray_backend_gives_the_same_runs_as_local(local_sweep, tmp_path):
    local_runs, _ = local_sweep
    result = run_script(
        "benchmark.py", "--backend", "ray", "--scripts", "qlearning_tabular.py", "reinforce.py",
        "--num-seeds", "2", f"--extra-args={TINY}", "--runs-dir", str(tmp_path),
        "--stats-reps", "200", check=False,
    )  # fmt: skip
    if result.returncode != 0 and "ray" in result.stderr.lower() and "[1/4]" not in result.stdout:
        pytest.skip(f"Ray could not start here: {result.stderr.strip().splitlines()[-1]}")
    assert result.returncode == 0, result.stdout + result.stderr
    ray_runs, local = completed_runs(tmp_path), completed_runs(local_runs)
    assert set(ray_runs) == set(local)
    for name, folder in ray_runs.items():
        assert sorted(p.name.split(".")[0] for p in folder.iterdir()) == sorted(
            p.name.split(".")[0] for p in local[name].iterdir()
        )
        assert read_scalars(folder).keys() == read_scalars(local[name]).keys()
        for tag in ["charts/episodic_return", "eval/episodic_return"]:
            assert read_scalars(folder)[tag] == read_scalars(local[name])[tag]
