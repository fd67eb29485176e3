"""benchmark.py: command expansion, a small sweep, failures, and the Ray backend."""

import os
import re
import sys
from pathlib import Path

import pytest
from scripttools import ROOT, read_scalars, run_script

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
    assert seeds == ["4", "5", "6"] * 3
    bad = run_script("benchmark.py", "--scripts", "nope.py", "--workers", "0", check=False)
    assert bad.returncode != 0 and "Traceback" not in bad.stderr
    assert bad.stderr.strip().startswith("error:") and "nope.py" in bad.stderr
    assert "--workers" in bad.stderr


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
