"""benchmark.py: command expansion, bad input, a small sweep, failures, and the Ray backend."""

import dataclasses
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
import tyro
from scripttools import ROOT, assert_user_error, parse_summary, read_scalars, run_script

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
    (["--scripts", "a2c"], "--scripts: no such script a2c; did you mean a2c.py?"),
    (["--scripts", ""], "--scripts: an empty script name"),
    (["--scripts"], "--scripts needs at least one script"),
    (["--env-ids", ""], "--env-ids: an environment id must not be empty"),
    (["--env-ids", "WindyGrid-v0", " "], "--env-ids: an environment id must not be empty"),
    (["--seeds"], "--seeds needs at least one seed"),
    (["--seeds", "3", "1", "3"], "--seeds: 3 given more than once"),
    (["--seeds", "-1"], "--seeds must all be in [0, 2**32 - 1]"),
    (["--seeds", "0", str(2**32)], "--seeds must all be in [0, 2**32 - 1]"),
    (["--start-seed", "-2"], "--start-seed must be >= 0"),
    (["--start-seed", str(2**32 - 2), "--num-seeds", "3"],
     "--start-seed + --num-seeds - 1 must be <= 2**32 - 1"),
    (["--num-seeds", "0"], "--num-seeds must be at least 1"),
    (["--extra-args=--seed 5 --total-episodes 30"], "--extra-args must not set --seed"),
    (["--extra-args=--seed=5"], "--extra-args must not set --seed"),
    (["--extra-args=--env-id CartPole-v1"], "--extra-args must not set --env-id"),
    (["--extra-args=--env_id=CartPole-v1"], "--extra-args must not set --env-id"),
    (["--extra-args=--runs-dir elsewhere"], "--extra-args must not set --runs-dir"),
    (["--extra-args=--exp-name 'unclosed"], "--extra-args: No closing quotation"),
    (["--scripts", "a2c.py", "--extra-args=--total-episodes 5 --no-such-flag 3"],
     "--extra-args: a2c.py has no flag --no-such-flag"),
    (["--scripts", "qlearning_tabular.py", "reinforce.py", "--extra-args=--start-e=0.5"],
     "--extra-args: reinforce.py has no flag --start-e"),
    (["--scripts", "a2c.py", "--extra-args=--no-total-episodes --lr 1"],
     "--extra-args: a2c.py has no flags --no-total-episodes, --lr"),
    (["--scripts", "a2c.py", "ppo.py", "a2c.py"], "--scripts: a2c.py given more than once"),
    (["--env-ids", "CartPole-v1", "CartPole-v1"], "--env-ids: CartPole-v1 given more than once"),
    (["--workers", "0"], "--workers must be at least 1"),
    (["--ray-address", "ray://head:10001"], "--ray-address needs --backend ray"),
]  # fmt: skip


@pytest.mark.parametrize(("argv", "message"), BAD_ARGS)
def test_bad_arguments_are_one_error_line(argv, message):
    with pytest.raises(SystemExit) as exit_info:
        benchmark.check_args(tyro.cli(benchmark.Args, args=argv))
    text = str(exit_info.value)
    assert text.startswith("error: ") and "\n" not in text and message in text


def test_good_seeds_and_flags_pass():
    for argv in [
        ["--seeds", "0", str(2**32 - 1)],
        ["--start-seed", str(2**32 - 3), "--num-seeds", "3"],
        # the real flags of both scripts, as tyro takes them: `_` for `-`, `=value`, --no-*
        ["--scripts", "qlearning_tabular.py", "reinforce.py",
         "--extra-args=--total_episodes=30 --no-track --capture-video --help"],
        # an --exp-name for every run names one script's runs (two would pool in one row)
        ["--scripts", "reinforce.py", "--extra-args=--exp-name x"],
    ]:  # fmt: skip
        benchmark.check_args(tyro.cli(benchmark.Args, args=argv))


def test_script_flags_come_from_the_source_of_args(tmp_path):
    source = tmp_path / "algo.py"
    source.write_text(
        "import dataclasses\nfrom typing import Annotated\nimport tyro\nimport torch\n\n"
        "class Other:\n    hidden: int = 1\n\n"
        "@dataclasses.dataclass(frozen=True)\nclass Args:\n"
        '    exp_name: str = "algo"\n    """doc"""\n'
        "    capture_video: bool = False\n"
        "    cuda: Annotated[bool, tyro.conf.arg(help='x')] = True\n"
        "    max_episode_steps: Annotated[int | None, tyro.conf.arg(metavar='INT')] = None\n"
        "    LIMIT = 3\n"
        "    def method(self) -> int:\n        local: int = 1\n        return local\n"
    )
    assert benchmark.script_flags(source) == {
        "--help", "--exp-name", "--capture-video", "--no-capture-video", "--cuda", "--no-cuda",
        "--max-episode-steps",
    }  # fmt: skip
    source.write_text("class Args:\n    seed: int = 1\n")  # not a dataclass: no flags known
    assert benchmark.script_flags(source) is None
    source.write_text("def broken(:\n")
    assert benchmark.script_flags(source) is None
    # The conventions of every algorithm script: found without importing one.
    for script in benchmark.Args().scripts:
        flags = benchmark.script_flags(ROOT / script)
        assert {"--seed", "--env-id", "--runs-dir", "--track", "--no-track"} <= flags, script


def test_an_unknown_extra_flag_stops_before_any_run(tmp_path):
    runs = tmp_path / "runs"
    result = run_script(
        "benchmark.py", "--scripts", "qlearning_tabular.py", "reinforce.py",
        "--extra-args", "--total-episodes 30 --made-up-flag=2", "--runs-dir", str(runs),
        check=False,
    )  # fmt: skip
    assert_user_error(
        result,
        "error: --extra-args: qlearning_tabular.py has no flag --made-up-flag; "
        "reinforce.py has no flag --made-up-flag",
    )
    assert not runs.exists()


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
        ("WindyGrid-v0", "a2c", None): [
            {"eval_expected_return": "79.0", "eval_success_rate": "1.0", "train_seconds": "2.0"},
            {"eval_expected_return": "81.0", "eval_success_rate": "0.5", "train_seconds": "4.0"},
            {"eval_expected_return": "80.5", "eval_success_rate": "0.0", "train_seconds": "3.0"},
        ],
        ("CartPole-v1", "a2c", None): [{"train_seconds": "10.0"}],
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
        ("WindyGrid-v0", "noisy", None): [{"eval_expected_return": "79.5"}],
        ("WindyGrid-v0", "exact", None): [{"eval_expected_return": "79.9"}],
    }
    rows = benchmark.head_to_head(stats, summaries).splitlines()[2:]
    assert [row.split("|")[2].strip() for row in rows] == ["exact", "noisy", "b", "a"]


def test_summaries_are_keyed_as_eval_stats_names_the_runs():
    # --extra-args "--exp-name x" names the runs' algorithm x; a module prefix names no task
    assert benchmark.summary_key("/r/envs:WindyGrid-v0__x__3__1700000000", None) == (
        "WindyGrid-v0", "x", None
    )  # fmt: skip
    assert benchmark.summary_key("r/Hopper-v5__td3_continuous_action__0__1", "/d.pkl") == (
        "Hopper-v5", "td3_continuous_action", "/d.pkl"
    )  # fmt: skip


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
    for row in table:  # the headline column: the two runs' own exact returns, from their logs
        _, script, n_runs, exact = [cell.strip() for cell in row.strip("|").split("|")][:4]
        logs = sorted((sweep / "logs").glob(f"WindyGrid-v0__{script}__*.log"))
        values = [parse_summary(log.read_text())["eval_expected_return"] for log in logs]
        mean, low, high = map(float, re.fullmatch(r"(\S+) \[(\S+), (\S+)\]", exact).groups())
        assert n_runs == "2" and len(values) == 2
        assert (mean, low, high) == pytest.approx((sum(values) / 2, *sorted(values)), abs=5e-4)
    assert (sweep / "stats" / "stats.json").is_file() and (sweep / "stats" / "scores.csv").is_file()
    assert "4 of 4 runs finished" in result.stdout


def test_a_failing_run_does_not_stop_the_others(tmp_path):
    # Tabular Q-learning refuses CartPole's continuous observations; REINFORCE runs on it.
    result = run_script(
        "benchmark.py", "--scripts", "qlearning_tabular.py", "reinforce.py", "--num-seeds", "1",
        "--env-ids", "CartPole-v1", f"--extra-args={TINY}", "--runs-dir", str(tmp_path),
        "--stats-reps", "100", check=False,
    )  # fmt: skip
    assert result.returncode == 1
    assert set(completed_runs(tmp_path)) == {"CartPole-v1__reinforce__0"}
    failed = "FAILED (exit 1): python qlearning_tabular.py --env-id CartPole-v1 --seed 0"
    assert failed in result.stdout
    assert "error:" in result.stdout.split(failed)[-1]  # the log's tail
    assert "| CartPole-v1 | reinforce | 1 |" in result.stdout
    assert "1 of 2 runs finished" in result.stdout


def alive(pid: int) -> bool:
    """Whether a process runs (a zombie, dead but not yet reaped, does not)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


def descendants(pid: int) -> set[int]:
    """Every live process below `pid`, from /proc (Linux)."""
    children = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            parent = int(stat.read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        children.setdefault(parent, []).append(int(stat.parent.name))
    found, todo = set(), [pid]
    while todo:
        below = children.get(todo.pop(), [])
        found.update(below)
        todo.extend(below)
    return {p for p in found if alive(p)}


needs_proc = pytest.mark.skipif(
    not Path("/proc/self/stat").exists(), reason="reads the process tree from /proc (Linux)"
)


@needs_proc
def test_end_runs_gives_a_grace_then_kills_what_is_left(tmp_path):
    # One run exits on SIGTERM, writing a file first; the other ignores SIGTERM and has a helper
    # process (which inherits that): SIGKILL after the grace ends both, helper included.
    polite = (
        "import signal, sys, time\n"
        "def stop(signum, frame):\n"
        "    open(sys.argv[-1] + '/polite.txt', 'w').write('logs')\n"
        "    raise SystemExit(128 + signum)\n"
        "signal.signal(signal.SIGTERM, stop)\nprint('ready', flush=True)\ntime.sleep(60)\n"
    )
    stubborn = (
        "import signal, subprocess, sys, time\n"
        "signal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
        "helper = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)'])\n"
        "print('ready', helper.pid, flush=True)\ntime.sleep(60)\n"
    )
    with tempfile.TemporaryFile() as out1, tempfile.TemporaryFile() as out2:
        runs = [
            benchmark.start_run(["-c", code], str(tmp_path), str(tmp_path), output)
            for code, output in [(polite, out1), (stubborn, out2)]
        ]
        deadline = time.monotonic() + 300  # only a guard: a loaded machine starts slowly
        while not all(benchmark.read_output(o).startswith("ready") for o in (out1, out2)):
            assert time.monotonic() < deadline, "the test processes did not start"
            time.sleep(0.05)
        helper = int(benchmark.read_output(out2).split()[1])
        assert alive(helper)
        started = time.monotonic()
        benchmark.end_runs(runs, grace=1.0)
        seconds = time.monotonic() - started
    assert runs[0].returncode == 128 + signal.SIGTERM
    assert (tmp_path / "polite.txt").read_text() == "logs"
    assert runs[1].returncode == -signal.SIGKILL
    assert 1.0 <= seconds < 30  # the grace, then the kill: not the runs' own 60 s
    # SIGKILL lands when the kernel next runs the helper, and its parent is gone: whoever
    # adopts it reaps it
    deadline = time.monotonic() + 60
    while alive(helper):
        assert time.monotonic() < deadline, "the helper outlived the kill"
        time.sleep(0.05)


@needs_proc
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_an_interrupt_stops_the_sweep(tmp_path, sig):
    runs = tmp_path / "runs"
    sweep = subprocess.Popen(
        [sys.executable, "benchmark.py", "--scripts", "qlearning_tabular.py", "--seeds", "0", "1",
         "2", "3", "--workers", "1", f"--extra-args={TINY}", "--runs-dir", str(runs),
         "--stats-reps", "100"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env=dict(os.environ, OMP_NUM_THREADS="1"),
    )  # fmt: skip
    for line in sweep.stdout:
        if line.startswith("[1/4]"):
            break
    # Signal the sweep alone (not its process group) while its second run is going.
    deadline = time.monotonic() + 300  # only a guard: a loaded machine starts slowly
    while not (running := descendants(sweep.pid)):
        assert time.monotonic() < deadline and sweep.poll() is None, "no second run started"
        time.sleep(0.01)
    os.kill(sweep.pid, sig)
    stdout, stderr = sweep.communicate(timeout=300)
    assert sweep.returncode == 130  # after SIGTERM too, as the scripts exit (not 143)
    (sweep_dir,) = runs.glob("_benchmark__*")
    logs = sweep_dir / "logs"
    assert stderr.strip() == (
        f"interrupted: 1 of 4 runs finished, 1 stopped, 2 not started; the logs of the 2 that "
        f"ran are in {logs}; the table of the finished runs follows"
    )
    assert "Traceback" not in stdout and "[2/4]" not in stdout
    assert "| WindyGrid-v0 | qlearning_tabular | 1 |" in stdout  # the finished run's table
    assert sorted(p.name for p in logs.iterdir()) == [
        "WindyGrid-v0__qlearning_tabular__0.log", "WindyGrid-v0__qlearning_tabular__1.log"
    ]  # fmt: skip
    assert "summary " in (logs / "WindyGrid-v0__qlearning_tabular__0.log").read_text()

    # The finished run and perhaps the interrupted one: no queued run started.
    assert "WindyGrid-v0__qlearning_tabular__0" in completed_runs(runs)
    assert set(completed_runs(runs)) <= {f"WindyGrid-v0__qlearning_tabular__{s}" for s in (0, 1)}
    assert not any(map(alive, running))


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


# What Ray 2.60 says where a local node cannot start on the machine, after benchmark.py's
# "error: could not start Ray: TYPE: ": its GCS server could not start (as where its port is
# taken: RAY_GCS_SERVER_PORT set to a port in use), its raylet or object store never came up,
# no space left where it writes its session.
RAY_START_FAILURES = (
    "Failed to start GCS",
    "timed out during startup",
    "while waiting for node to startup",
    "may not have started successfully",
    "[Errno 28] No space left on device",
)


def ray_start_failure(result: subprocess.CompletedProcess) -> str | None:
    """The error line of a sweep that stopped at a known Ray start-up failure, before it began,
    or None: any other failure under Ray, a traceback through the project's Ray path or a
    runtime_env Ray refused included, is the project's own."""
    lines = result.stderr.strip().splitlines()
    line = lines[-1] if lines else ""
    known = line.startswith("error: could not start Ray: ") and any(
        failure in line for failure in RAY_START_FAILURES
    )
    return line if known and result.returncode == 1 and not result.stdout.strip() else None


def test_only_a_known_ray_start_up_failure_skips_the_ray_test():
    def skipped(stderr, stdout="", returncode=1):
        return ray_start_failure(subprocess.CompletedProcess([], returncode, stdout, stderr))

    gcs = "error: could not start Ray: RuntimeError: Failed to start GCS.  Last 1 lines of error"
    assert skipped(f"WARNING gcs_client.cc:210: Failed to get cluster ID\n{gcs}\n") == gcs
    # a bug in the project's Ray path, once the sweep began; a working_dir Ray would not take
    bug = 'File "benchmark.py", in ray_backend\n    ray.remote(num_cpus=0)(StopFlag)\nTypeError: x'
    assert skipped(bug, stdout="4 runs, ray backend; logs in runs/_benchmark__1/logs\n") is None
    assert skipped("error: could not start Ray: ValueError: Package size (600MiB) exceeds") is None
    assert skipped(gcs, returncode=0) is None


@pytest.mark.skipif(ray_can_start() is not None, reason=str(ray_can_start()))
def test_ray_backend_gives_the_same_runs_as_local(local_sweep, tmp_path):
    local_runs, _ = local_sweep
    result = run_script(
        "benchmark.py", "--backend", "ray", "--scripts", "qlearning_tabular.py", "reinforce.py",
        "--num-seeds", "2", f"--extra-args={TINY}", "--runs-dir", str(tmp_path),
        "--stats-reps", "200", check=False,
    )  # fmt: skip
    if line := ray_start_failure(result):
        pytest.skip(f"Ray cannot start on this machine: {line}")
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


# A stand-in for an algorithm script that follows the conventions (Args with --seed, --env-id,
# --runs-dir and the budgets, a progress line, interrupts, the summary line last) in a few
# lines and without torch: it logs an evaluation of 100 * (seed + 1) and, for --wait-seed,
# runs until it is stopped.
STAND_IN = """\"\"\"A stand-in algorithm script.\"\"\"

import os
import signal
import sys
import time
from dataclasses import dataclass

import tyro
from tensorboard.compat.proto import event_pb2, summary_pb2
from tensorboard.summary.writer.event_file_writer import EventFileWriter


@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    seed: int = 1
    env_id: str = "Hopper-v5"
    total_episodes: int | None = None
    total_timesteps: int | None = 1000
    runs_dir: str = "runs"
    wait_seed: int = -1


if __name__ == "__main__":
    args = tyro.cli(Args)
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    run_name = f"{args.env_id}__{args.exp_name}__{args.seed}__{int(time.time())}"
    run_dir = os.path.join(args.runs_dir, run_name)
    os.makedirs(run_dir)
    writer = EventFileWriter(run_dir)
    score = 100.0 * (args.seed + 1)
    try:
        print(f"[ 50%] episode=1 global_step=500 mean_return={score} SPS=1000")
        if args.seed == args.wait_seed:
            open(os.path.join(run_dir, "waiting"), "w").close()
            while True:
                time.sleep(0.01)
        for episode in range(2):
            value = summary_pb2.Summary.Value(tag="eval/episodic_return", simple_value=score)
            summary = summary_pb2.Summary(value=[value])
            writer.add_event(event_pb2.Event(step=episode, summary=summary))
    except KeyboardInterrupt:
        writer.close()
        print(f"interrupted at global_step=500: {run_dir} keeps the logs", file=sys.stderr)
        raise SystemExit(130) from None
    writer.close()
    print(f"summary eval_mean_return={score:.4f} train_seconds=0.0100 run_dir={run_dir}")
"""
OFF_POLICY = ("td3_continuous_action.py", "sac_continuous_action.py")


def repository_with_stand_ins(tmp_path: Path) -> Path:
    """A copy of benchmark.py and eval_stats.py beside quick stand-ins named as the off-policy
    scripts (a real run is minutes): benchmark finds scripts beside itself."""
    repo = tmp_path / "repo"
    repo.mkdir()
    for name in ("benchmark.py", "eval_stats.py"):
        shutil.copy(ROOT / name, repo / name)
    for name in OFF_POLICY:
        (repo / name).write_text(STAND_IN)
    return repo


def test_any_script_that_follows_the_conventions_is_benchmarked(tmp_path):
    repo = repository_with_stand_ins(tmp_path)
    result = subprocess.run(
        [sys.executable, "benchmark.py", "--scripts", *OFF_POLICY, "--env-ids", "Hopper-v5",
         "--seeds", "0", "1", "--runs-dir", str(tmp_path / "runs"), "--stats-reps", "100",
         "--extra-args", "--total-timesteps 2000"],
        cwd=repo, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout + result.stderr
    assert len(re.findall(r"^\[\d/4\] ok", result.stdout, re.M)) == 4
    table = [line for line in result.stdout.splitlines() if line.startswith("| Hopper-v5")]
    assert [row.split("|")[2:4] for row in table] == [
        [" sac_continuous_action ", " 2 "],
        [" td3_continuous_action ", " 2 "],
    ]
    assert all("150.00 [100.00, 200.00]" in row for row in table)  # mean of 100 and 200
    # The same conventions checked before any run: the sweep's own flags, the budgets.
    (repo / "no_runs_dir.py").write_text(STAND_IN.replace('    runs_dir: str = "runs"\n', ""))
    bad = subprocess.run(
        [sys.executable, "benchmark.py", "--scripts", "no_runs_dir.py", "--dry-run"],
        cwd=repo, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert_user_error(
        bad, "--scripts: no_runs_dir.py has no --runs-dir, which the sweep sets on every run"
    )


@needs_proc
def test_an_interrupt_keeps_the_output_of_the_runs_it_stops(tmp_path):
    """Each run's output goes to its log as it is printed: a stopped run's log holds its
    progress and the line that says where it stopped, and the finished runs get their table."""
    repo, runs = repository_with_stand_ins(tmp_path), tmp_path / "runs"
    sweep = subprocess.Popen(
        [sys.executable, "benchmark.py", "--scripts", *OFF_POLICY, "--env-ids", "Hopper-v5",
         "--seeds", "0", "1", "--workers", "2", "--extra-args=--wait-seed 1",
         "--runs-dir", str(runs), "--stats-reps", "100"],
        cwd=repo, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    printed = ""
    for line in sweep.stdout:  # seed 0 of each finishes; seed 1 of each waits to be stopped
        printed += line
        if line.startswith("[2/4]"):
            break
    (sweep_dir,) = runs.glob("_benchmark__*")
    waiting = [sweep_dir / "logs" / f"Hopper-v5__{Path(s).stem}__1.log" for s in OFF_POLICY]
    deadline = time.monotonic() + 120
    while not all(log.is_file() and "[ 50%]" in log.read_text() for log in waiting):
        assert time.monotonic() < deadline and sweep.poll() is None, printed
        time.sleep(0.05)
    sweep.send_signal(signal.SIGINT)
    stdout, stderr = sweep.communicate(timeout=120)
    stdout = printed + stdout
    assert sweep.returncode == 130, stdout + stderr
    logs = sweep_dir / "logs"
    assert stderr.strip() == (
        f"interrupted: 2 of 4 runs finished, 2 stopped; the logs of the 4 that ran are in "
        f"{logs}; the table of the finished runs follows"
    )
    for log in waiting:
        text = log.read_text()
        assert text.startswith("[ 50%] episode=1") and "interrupted at global_step=500" in text
    table = [line for line in stdout.splitlines() if line.startswith("| Hopper-v5")]
    assert [row.split("|")[2:4] for row in table] == [
        [" sac_continuous_action ", " 1 "],
        [" td3_continuous_action ", " 1 "],
    ]
    assert "Traceback" not in stdout + stderr


def test_a_stopped_ray_task_ends_its_run_and_keeps_its_output(tmp_path):
    """run_job, as a Ray task runs it once the sweep's StopFlag is set (no Ray needed here)."""
    script = tmp_path / "algo.py"
    script.write_text(STAND_IN)
    command = [str(script), "--seed", "3", "--wait-seed", "3"]

    def stopped():  # once the run printed its first line, as a Ctrl-C would come
        deadline = time.monotonic() + 60
        while not any(tmp_path.glob("runs/*/waiting")):
            assert time.monotonic() < deadline, "the run did not start"
            time.sleep(0.05)
        return True

    returncode, output = benchmark.run_job(command, str(tmp_path / "runs"), str(tmp_path), stopped)
    assert returncode == 130
    assert output.startswith("[ 50%] episode=1") and "interrupted at global_step=500" in output
    # Ray's ray.wait turns a KeyboardInterrupt raised by a signal handler into its own and drops
    # any other exception: the sweep's must be one, or a Ctrl-C in a Ray sweep does nothing.
    assert issubclass(benchmark.Interrupted, KeyboardInterrupt)
