"""The head-to-head benchmark: every algorithm script, many seeds, one table with intervals.

Runs each script's own command line once per (env, script, seed) in a subprocess, locally in
`--workers` processes or as Ray tasks on a cluster (`--backend ray`), then runs
`eval_stats.py` over exactly the runs it produced and prints the head-to-head table: the exact
expected return of the greedy policy (mean and range over seeds, on envs with a transition
model), then the sampled IQM and mean with their 95% intervals, success rate and training
seconds.

    python benchmark.py                                 # 5 scripts x 5 seeds on WindyGrid-v0
    python benchmark.py --scripts reinforce.py a2c.py ppo.py --extra-args "--total-episodes 500"
    python benchmark.py --backend ray --ray-address ray://head:10001
    python benchmark.py --scripts "td3_bc.py --alpha 0 --exp-name bc" td3_bc.py iql.py \
        --env-ids Hopper-v5 --datasets hopper-medium.pkl --extra-args "--total-updates 100000"

A `--scripts` entry may carry flags of its own ("td3_bc.py --alpha 0 --exp-name bc": BC under
its own name). With `--datasets` every run learns from each dataset in turn (`--dataset`),
and the statistics get each dataset's mean and best episode as reference rows: the offline
verdict of a dataset is one command.
"""

import ast
import contextlib
import csv
import json
import logging
import math
import os
import re
import shlex
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

ROOT = Path(__file__).resolve().parent
# Python files of the repository root that are not algorithm scripts (they have no per-seed run).
NOT_ALGORITHMS = ("envs.py", "eval_stats.py", "benchmark.py", "decision_transformer_eval.py")
# Flags the sweep sets on every run's command line: --extra-args must not set them again.
SWEEP_FLAGS = ("--seed", "--env-id", "--runs-dir")
SEED_MAX = 2**32 - 1  # NumPy's np.random.seed refuses anything outside [0, 2**32 - 1]
# How long an interrupted run gets to write its logs after SIGTERM, before SIGKILL.
GRACE_SECONDS = 5.0
POLL_SECONDS = 0.05  # how often the local backend looks for finished runs
STOP_CHECK_SECONDS = 0.5  # how often a Ray task asks whether the sweep was interrupted
# Gymnasium's "module:EnvId" makes EnvId: eval_stats names the task without the module.
MODULE_PREFIX = re.compile(r"^[A-Za-z_][\w.]*:")


@dataclass
class Args:
    scripts: tuple[str, ...] = (
        "qlearning_tabular.py",
        "dqn.py",
        "reinforce.py",
        "a2c.py",
        "ppo.py",
    )
    """the algorithm scripts to run"""
    env_ids: tuple[str, ...] = ("WindyGrid-v0",)
    """the environments to run every script on"""
    seeds: Annotated[
        tuple[int, ...] | None,
        tyro.conf.arg(
            metavar="INT [INT ...]",
            help_behavior_hint="(default: --num-seeds seeds from --start-seed)",
        ),
    ] = None
    """explicit seeds"""
    num_seeds: int = 5
    """how many consecutive seeds to run"""
    start_seed: int = 0
    """the first of those seeds"""
    extra_args: str = ""
    """arguments for every run, e.g. "--total-episodes 500" (not --seed, --env-id, --runs-dir)"""
    datasets: tuple[str, ...] = ()
    """datasets of the offline scripts: each run learns from each in turn (--dataset)"""
    runs_dir: str = "runs"
    """the folder that receives the run folders (and this sweep's logs and statistics)"""
    workers: int = os.cpu_count() or 1
    """runs at a time with the local backend"""
    backend: Literal["local", "ray"] = "local"
    """where the runs execute: local processes, or Ray tasks (one CPU each)"""
    ray_address: Annotated[
        str | None,
        tyro.conf.arg(metavar="ADDRESS", help_behavior_hint="(default: start Ray locally)"),
    ] = None
    """address of an existing Ray cluster, e.g. ray://head:10001"""
    stats_reps: int = 50_000
    """bootstrap resamples for the intervals"""
    dry_run: bool = False
    """print the commands and do nothing else"""


@dataclass
class Job:
    env_id: str
    script: str
    seed: int
    command: list[str]  # relative to the repository root, without the Python executable
    dataset: str | None = None

    @property
    def name(self) -> str:
        data = f"{Path(self.dataset).stem}__" if self.dataset else ""
        return f"{self.env_id}__{data}{exp_name(self.command)}__{self.seed}"


def exp_name(command: list[str]) -> str:
    """The run's exp_name, as its folder names it: the last --exp-name, else the script's."""
    name = Path(command[0]).stem
    for i, token in enumerate(command):
        if token.startswith("--exp-name="):
            name = token.split("=", 1)[1]
        elif token == "--exp-name" and i + 1 < len(command):
            name = command[i + 1]
    return name


def join_extra_args(argv: list[str]) -> list[str]:
    """`--extra-args "--total-episodes 500"` as `--extra-args=--total-episodes 500`: tyro would
    read a separate value that starts with `--` as a flag and report the value missing."""
    joined, tokens = [], iter(argv)
    for token in tokens:
        value = next(tokens, None) if token in ("--extra-args", "--extra_args") else None
        joined.append(token if value is None else f"{token}={value}")
    return joined


def parse_args(argv: list[str]) -> Args:
    return tyro.cli(Args, args=join_extra_args(argv))


def script_problem(script: str) -> str | None:
    """Why `script` is not an algorithm script: a .py file of the repository root, with an
    `Args` dataclass, that prints a summary line (None when it is one)."""
    if not script.strip():
        return "an empty script name"
    path = ROOT / script
    if not path.is_file():
        guess = f"{script}.py"
        hint = f"; did you mean {guess}?" if (ROOT / guess).is_file() else ""
        return f"no such script {script}{hint}"
    text = path.read_text(errors="replace")
    if (
        path.resolve().parent != ROOT
        or path.suffix != ".py"
        or path.name in NOT_ALGORITHMS
        or not re.search(r"^class Args\b", text, re.M)
        or not re.search(r"""["']summary[ "']""", text)  # print("summary ..." or "summary", ...)
    ):
        return (
            f"{script} is not an algorithm script (a .py file of the repository root with an "
            "Args dataclass that prints a summary line)"
        )
    lacking = [flag for flag in SWEEP_FLAGS if flag not in (script_flags(path) or SWEEP_FLAGS)]
    if lacking:
        return f"{script} has no {', '.join(lacking)}, which the sweep sets on every run"
    return None


def script_flags(path: Path) -> set[str] | None:
    """The long flags tyro gives the fields of a script's `@dataclass class Args`, read from its
    source with `ast` (importing a script would cost seconds of torch import): `--some-name` for
    field `some_name`, also `--no-some-name` for a bool, and `--help`. None where the source has
    no such class or does not parse (the run then reports its own error)."""
    try:
        tree = ast.parse(path.read_text(errors="replace"))
    except (OSError, SyntaxError, ValueError):
        return None

    def is_dataclass(decorator):
        target = decorator.func if isinstance(decorator, ast.Call) else decorator
        return ast.unparse(target) in ("dataclass", "dataclasses.dataclass")

    def is_bool(annotation):
        if isinstance(annotation, ast.Subscript) and ast.unparse(annotation.value).endswith(
            "Annotated"
        ):  # Annotated[bool, tyro.conf.arg(...)]
            inner = annotation.slice
            annotation = inner.elts[0] if isinstance(inner, ast.Tuple) else inner
        return isinstance(annotation, ast.Name) and annotation.id == "bool"

    for node in tree.body:
        if not (
            isinstance(node, ast.ClassDef)
            and node.name == "Args"
            and any(map(is_dataclass, node.decorator_list))
        ):
            continue
        flags = {"--help"}
        for field in node.body:
            if isinstance(field, ast.AnnAssign) and isinstance(field.target, ast.Name):
                name = field.target.id.replace("_", "-")
                flags.add(f"--{name}")
                if is_bool(field.annotation):
                    flags.add(f"--no-{name}")
        return flags
    return None


def unknown_flags(script: str, extra: list[str]) -> list[str]:
    """The flags of `extra` (as typed, without an attached `=value`) that `script` lacks."""
    flags = script_flags(ROOT / script)
    if flags is None:
        return []
    # tyro reads `--some_name` as `--some-name`; a value may be attached: `--flag=value`.
    typed = [token.split("=", 1)[0] for token in extra if token.startswith("--") and token != "--"]
    return [flag for flag in dict.fromkeys(typed) if flag.replace("_", "-") not in flags]


def split_entry(entry: str) -> list[str]:
    """A --scripts entry as tokens: the script, then the flags of its own."""
    try:
        return shlex.split(entry) or [""]
    except ValueError as error:
        return [f"{entry} ({error})"]


def check_args(args: Args) -> None:
    entries = {entry: split_entry(entry) for entry in args.scripts}
    script_problems = {tokens[0]: script_problem(tokens[0]) for tokens in entries.values()}
    problems = [f"--scripts: {p}" for p in script_problems.values() if p]
    for entry, (script, *own) in entries.items():
        owned = {t.split("=", 1)[0].replace("_", "-") for t in own} & set(SWEEP_FLAGS)
        lacking = [] if script_problems[script] else unknown_flags(script, own)
        if owned:
            problems.append(f"--scripts: {entry!r} must not set {', '.join(sorted(owned))}")
        if lacking:
            problems.append(f"--scripts: {script} has no {', '.join(lacking)}")
        if args.datasets and not script_problems[script] and unknown_flags(script, ["--dataset"]):
            problems.append(f"--datasets: {script} reads no --dataset (an online script)")
    try:
        extra_tokens = shlex.split(args.extra_args)
    except ValueError:
        extra_tokens = []  # reported below
    names = [exp_name([*tokens, *extra_tokens]) for tokens in entries.values()]
    same_name = sorted({name for name in names if names.count(name) > 1})
    if same_name and len(set(args.scripts)) == len(args.scripts):
        problems.append(
            f"--scripts: more than one entry runs as {', '.join(same_name)}: their runs would "
            "pool in one row; give each its own --exp-name"
        )
    seeds = args.seeds or ()
    repeated = sorted({seed for seed in seeds if seeds.count(seed) > 1})
    twice = {
        flag: sorted({value for value in values if values.count(value) > 1})
        for flag, values in (("--scripts", args.scripts), ("--env-ids", args.env_ids))
    }
    problems += [
        message
        for bad, message in [
            (not args.scripts, "--scripts needs at least one script"),
            (not args.env_ids, "--env-ids needs at least one environment"),
            (any(not env_id.strip() for env_id in args.env_ids),
             "--env-ids: an environment id must not be empty"),
            (args.seeds is not None and not args.seeds, "--seeds needs at least one seed"),
            (any(not 0 <= seed <= SEED_MAX for seed in seeds),
             "--seeds must all be in [0, 2**32 - 1] (NumPy's seed range)"),
            (bool(repeated), f"--seeds: {', '.join(map(str, repeated))} given more than once"),
            *((bool(values), f"{flag}: {', '.join(values)} given more than once")
              for flag, values in twice.items()),
            (args.seeds is None and args.num_seeds < 1, "--num-seeds must be at least 1"),
            (args.start_seed < 0, "--start-seed must be >= 0"),
            (args.seeds is None and args.start_seed + args.num_seeds - 1 > SEED_MAX,
             "--start-seed + --num-seeds - 1 must be <= 2**32 - 1 (NumPy's seed range)"),
            (args.workers < 1, "--workers must be at least 1"),
            (args.stats_reps < 1, "--stats-reps must be at least 1"),
            (args.ray_address is not None and args.backend != "ray",
             "--ray-address needs --backend ray"),
            (len(set(args.datasets)) < len(args.datasets), "--datasets: one given twice"),
        ]
        if bad
    ]  # fmt: skip
    try:
        extra = shlex.split(args.extra_args)
    except ValueError as error:
        problems.append(f"--extra-args: {error}")
    else:
        # `--seed=5` and `--seed 5` alike; tyro also accepts underscores (`--env_id`).
        sweep_flags = {*SWEEP_FLAGS, "--dataset"} if args.datasets else set(SWEEP_FLAGS)
        owned = {t.split("=", 1)[0].replace("_", "-") for t in extra} & sweep_flags
        if owned:
            problems.append(
                f"--extra-args must not set {', '.join(sorted(owned))}: the sweep sets them for "
                "every run (use --seeds/--num-seeds, --env-ids, --runs-dir, --datasets)"
            )
        # Before any run starts: otherwise every run of that script fails, after the others ran.
        lacking = {
            script: unknown_flags(script, extra)
            for script, problem in script_problems.items()
            if problem is None and script
        }
        lacking = [
            f"{script} has no {'flag' if len(flags) == 1 else 'flags'} {', '.join(flags)}"
            for script, flags in lacking.items()
            if flags
        ]
        if lacking:
            problems.append("--extra-args: " + "; ".join(lacking))
    if problems:
        raise SystemExit("error: " + "; ".join(problems))


def check_runs_dir(runs_dir: str) -> None:
    """One error line unless --runs-dir is a folder (created if need be) this process can write
    in: checked before any run starts."""
    if os.path.exists(runs_dir) and not os.path.isdir(runs_dir):
        raise SystemExit(f"error: --runs-dir {runs_dir} is a file, not a folder")
    try:
        os.makedirs(runs_dir, exist_ok=True)
        tempfile.TemporaryDirectory(dir=runs_dir).cleanup()
    except OSError as error:
        raise SystemExit(
            f"error: --runs-dir {runs_dir}: cannot write there ({error.strerror or error})"
        ) from None


def plan(args: Args) -> list[Job]:
    seeds = args.seeds
    if seeds is None:
        seeds = range(args.start_seed, args.start_seed + args.num_seeds)
    # the runs execute from the repository root: a dataset's path is made absolute
    datasets = [os.path.abspath(d) if os.path.exists(d) else d for d in args.datasets] or [None]
    return [
        Job(env_id, tokens[0], seed,
            [*tokens, "--env-id", env_id, "--seed", str(seed),
             *(["--dataset", dataset] if dataset else []), *shlex.split(args.extra_args)],
            dataset)
        for env_id in args.env_ids
        for dataset in datasets
        for tokens in map(split_entry, args.scripts)
        for seed in seeds
    ]  # fmt: skip


def dataset_references(jobs: list[Job]) -> list[list]:
    """Score-table rows of each dataset's mean and best episode return, per env it is swept on,
    beside which eval_stats ranks the offline runs (none without datasets). Read before any run
    starts: a dataset that cannot be read is one error line, not a sweep of failed runs."""
    pairs = sorted({(job.env_id, job.dataset) for job in jobs if job.dataset})
    if not pairs:
        return []
    import envs  # gymnasium and NumPy: only an offline sweep needs them

    rows = []
    for env_id, dataset in pairs:
        trajectories = envs.load_dataset(dataset, MODULE_PREFIX.sub("", env_id))
        returns = envs.dataset_returns(trajectories)
        for what, value in (("mean", returns.mean()), ("best", returns.max())):
            rows.append([env_id, f"dataset {what} episode", 0, repr(float(value)), dataset])
    return rows


def write_references(rows: list[list], path: Path) -> Path | None:
    if not rows:
        return None
    with open(path, "w", newline="") as file:
        table = csv.writer(file)
        table.writerow(["env_id", "algorithm", "seed", "score", "dataset"])
        table.writerows(rows)
    return path


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM: stop the sweep. No `except Exception` (connect_ray's, say) mistakes
    it for a failure. A KeyboardInterrupt, because Ray's blocking calls (ray.wait, ray.get)
    turn that, and only that, into an exception of their own (a plain KeyboardInterrupt):
    another exception raised by the handler inside them is printed and dropped, and the sweep
    would wait on with both signals ignored."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


class Interrupts:
    """SIGINT and SIGTERM as Interrupted in the main thread, once `catch` has been called.
    Inside `held()` one is kept back until the block ends: a run being started is recorded
    before the interrupt, so it is ended too, not left running."""

    def __init__(self):
        self.holding, self.held_signum = False, None

    def catch(self) -> None:
        for name in (signal.SIGINT, signal.SIGTERM):
            signal.signal(name, self.stop)

    def stop(self, signum, frame):
        # A second Ctrl-C must not cut short the ending of the runs that are going.
        for name in (signal.SIGINT, signal.SIGTERM):
            signal.signal(name, signal.SIG_IGN)
        if self.holding:
            self.held_signum = signum
            return
        raise Interrupted(signum)

    @contextlib.contextmanager
    def held(self):
        self.holding = True
        try:
            yield
        finally:
            self.holding = False
        if self.held_signum is not None:
            raise Interrupted(self.held_signum)


INTERRUPTS = Interrupts()


def start_run(command: list[str], runs_dir: str, cwd: str, output) -> subprocess.Popen:
    """Start one script, its output (stdout and stderr) into the open file `output` as it is
    printed (unbuffered: a run stopped or killed leaves every line it printed there)."""
    # one core a run: runs go in parallel
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    return subprocess.Popen(
        [sys.executable, *command, "--runs-dir", runs_dir],
        cwd=cwd,
        env=env,
        stdin=subprocess.DEVNULL,
        stdout=output,
        stderr=subprocess.STDOUT,
        # Its own process group: a Ctrl-C reaches the sweep alone, which ends each run with one
        # SIGTERM to the group (helpers included) instead of the run seeing two signals.
        start_new_session=os.name == "posix",
    )


def signal_run(process: subprocess.Popen, signum: int) -> None:
    try:
        if os.name == "posix":
            os.killpg(process.pid, signum)  # the group outlives a leader that has exited
        elif process.poll() is None:
            process.terminate()  # Windows has no gentler signal for another process
    except (ProcessLookupError, PermissionError):  # nothing left of it (macOS: EPERM)
        pass


def end_runs(processes: list[subprocess.Popen], grace: float = GRACE_SECONDS) -> None:
    """SIGTERM to every run (the scripts write their logs and exit on it), SIGKILL to what is
    left of each after `grace` seconds; returns when all have exited."""
    for process in processes:
        signal_run(process, signal.SIGTERM)
    deadline = time.monotonic() + grace
    for process in processes:
        with contextlib.suppress(subprocess.TimeoutExpired):
            process.wait(max(0.0, deadline - time.monotonic()))
    for process in processes:
        signal_run(process, getattr(signal, "SIGKILL", signal.SIGTERM))
        process.wait()


def read_output(output) -> str:
    output.seek(0)
    return output.read().decode(errors="replace")


def run_job(
    command: list[str], runs_dir: str, cwd: str, stopped: Callable[[], bool] = lambda: False
) -> tuple[int, str]:
    """Run one script to completion (a Ray task); return its exit status and its whole output.
    Once `stopped()` (asked every STOP_CHECK_SECONDS) says so, it ends the run (SIGTERM: the
    script writes its logs and says where it got to) and returns what the run printed.
    Interrupted (a cancelled task gets KeyboardInterrupt), it ends the run first."""
    with tempfile.TemporaryFile() as output:
        process = start_run(command, runs_dir, cwd, output)
        try:
            asked = time.monotonic()
            while process.poll() is None:  # a sleep, unlike a wait, sees the interrupt at once
                time.sleep(POLL_SECONDS)
                if time.monotonic() - asked >= STOP_CHECK_SECONDS:
                    asked = time.monotonic()
                    if stopped():
                        end_runs([process])
        except BaseException:
            end_runs([process])
            raise
        return process.returncode, read_output(output)


def parse_summary(output: str) -> dict[str, str] | None:
    lines = output.strip().splitlines()
    if not lines or not lines[-1].startswith("summary "):
        return None
    return dict(item.split("=", 1) for item in lines[-1].split()[1:])


class StopFlag:
    """A Ray actor the driver sets on an interrupt; the tasks ask it. ray.cancel would raise
    KeyboardInterrupt in a running task and drop whatever it returned: its run's output and
    folder would be lost."""

    def __init__(self):
        self.stopped = False

    def stop(self) -> None:
        self.stopped = True

    def is_set(self) -> bool:
        return self.stopped


def run_remote(command: list[str], flag=None) -> tuple[int | None, str, dict[str, bytes]]:
    """A Ray task: run in a scratch folder, send back the output and the run folder's files;
    once the sweep is stopped (`flag`, a StopFlag actor), it ends the run and sends back what
    it has, and a task that starts after that runs nothing (exit status None)."""
    import ray

    def stopped():
        return flag is not None and ray.get(flag.is_set.remote())

    if stopped():
        return None, "", {}
    with tempfile.TemporaryDirectory() as scratch:
        returncode, output = run_job(command, scratch, os.getcwd(), stopped)
        files = {
            str(path.relative_to(scratch)): path.read_bytes()
            for path in Path(scratch).rglob("*")
            if path.is_file()
        }
    return returncode, output, files


def receive_run_folder(files: dict[str, bytes], runs_dir: Path) -> str | None:
    """Write a run folder sent back by a Ray worker; a name already taken gets the next second."""
    names = {Path(relative).parts[0] for relative in files}
    if len(names) != 1:
        return None
    (name,) = names
    env_id, exp_name, seed, unix_time = name.rsplit("__", 3)
    target = runs_dir / name
    while target.exists():  # never overwrite another run's folder
        unix_time = str(int(unix_time) + 1)
        target = runs_dir / f"{env_id}__{exp_name}__{seed}__{unix_time}"
    for relative, content in files.items():
        path = target.joinpath(*Path(relative).parts[1:])
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(content)
    return str(target)


def local_backend(jobs: list[Job], args: Args, logs: Path, stopped: list[Job]):
    """Yield (job, exit status, output, run folder) as runs finish, `--workers` at a time; each
    run's output goes into its log in `logs` as it is printed. Closed early (an interrupt), it
    starts nothing more and ends the runs that are going (their logs then end with the line
    that says how far they got), listing them in `stopped`."""
    queue, running = list(jobs), {}  # process -> (job, its log file)
    try:
        while queue or running:
            while queue and len(running) < args.workers:
                with INTERRUPTS.held():
                    job = queue.pop(0)
                    output = open(logs / f"{job.name}.log", "w+b")  # noqa: SIM115
                    running[start_run(job.command, args.runs_dir, str(ROOT), output)] = job, output
            finished = [process for process in running if process.poll() is not None]
            if not finished:
                time.sleep(POLL_SECONDS)
            for process in finished:
                job, output = running.pop(process)
                with output:
                    text = read_output(output)
                summary = parse_summary(text) if process.returncode == 0 else None
                yield job, process.returncode, text, summary and summary.get("run_dir")
    finally:
        end_runs(list(running))
        for job, output in running.values():
            output.close()
            stopped.append(job)


def ray_excludes(runs_dir: str, root: Path = ROOT) -> list[str]:
    """What Ray must not upload from the repository: its `excludes` are gitignore-style patterns
    matched against paths relative to working_dir, so a runs folder inside the repository is
    given as its anchored relative path (an absolute path would match nothing)."""
    skip = [".git", ".venv", "runs", "__pycache__", ".pytest_cache", ".ruff_cache"]
    runs, root = Path(runs_dir).resolve(), root.resolve()
    if runs == root:  # run folders and sweep folders sit beside the scripts
        skip += ["/*__*__*__*", "/_benchmark__*"]
    elif runs.is_relative_to(root):
        skip.append("/" + runs.relative_to(root).as_posix())
    return skip


def ray_address_problem(address: str | None, timeout: float = 5.0) -> str | None:
    """Why nothing answers at a `ray://HOST:PORT` or `HOST:PORT` address (None when something
    accepts a connection): ray.init would retry for about 30 s before its traceback."""
    host, _, port = (address or "").removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        return None  # None, "auto", "local": ray.init resolves those itself
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout).close()
    except OSError as error:
        return f"nothing answers at --ray-address {address} ({error.strerror or error})"
    return None


def connect_ray(args: Args) -> None:
    """Start or reach Ray, shipping this folder's code to the workers; one error line if not."""
    try:
        import ray
    except ImportError:
        raise SystemExit(
            "error: --backend ray needs Ray: pip install ray==2.60.0 "
            "('ray[client]==2.60.0' to reach a cluster through ray://)"
        ) from None
    problem = ray_address_problem(args.ray_address)
    if problem:
        raise SystemExit(f"error: {problem}; start one with `ray start --head` or fix the address")
    # The workers get this folder's code; they may not share the driver's filesystem, so each
    # task sends its run folder back and the driver writes it under --runs-dir.
    runtime_env = {"working_dir": str(ROOT), "excludes": ray_excludes(args.runs_dir)}
    try:
        ray.init(
            address=args.ray_address,
            runtime_env=runtime_env,
            log_to_driver=False,
            logging_level=logging.WARNING,
        )
    except Exception as error:  # a refused handshake, a version mismatch, no resources
        where = f" at {args.ray_address}" if args.ray_address else ""
        first_line = (str(error).strip().splitlines() or [""])[0]
        raise SystemExit(
            f"error: could not start Ray{where}: {type(error).__name__}: {first_line}"
        ) from None


def ray_backend(jobs: list[Job], args: Args, logs: Path, stopped: list[Job]):
    """Yield (job, exit status, output, run folder) as Ray tasks finish (after connect_ray);
    each task's output is written to its log in `logs` and its run folder under --runs-dir
    as it comes back. Closed early (an interrupt), it sets the StopFlag: a queued task runs
    nothing, a running one ends its run and sends back its output and folder, which are kept
    likewise (the job listed in `stopped`)."""
    import ray

    def receive(job, result):
        returncode, output, files = result
        (logs / f"{job.name}.log").write_text(output)
        run_dir = receive_run_folder(files, Path(args.runs_dir)) if files else None
        return job, returncode, output, run_dir if returncode == 0 else None

    pending, flag = [], None
    try:
        flag = ray.remote(num_cpus=0)(StopFlag).remote()
        task = ray.remote(num_cpus=1)(run_remote)
        refs = {task.remote(job.command, flag): job for job in jobs}
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            try:
                result = ray.get(done[0])
            except ray.exceptions.RayError as error:  # a worker lost, say: that run failed
                first_line = (str(error).strip().splitlines() or [""])[0]
                result = 1, f"the Ray task failed: {type(error).__name__}: {first_line}\n", {}
            yield receive(refs[done[0]], result)
    finally:
        if pending:
            flag.stop.remote()
            # A run gets GRACE_SECONDS after its SIGTERM; then its files travel back.
            done, late = ray.wait(
                pending, num_returns=len(pending), timeout=STOP_CHECK_SECONDS + GRACE_SECONDS + 10
            )
            for ref in done:
                with contextlib.suppress(ray.exceptions.RayError):
                    result = ray.get(ref)
                    if result[0] is not None:  # None: it started after the stop, ran nothing
                        receive(refs[ref], result)
                        stopped.append(refs[ref])
            for ref in late:
                ray.cancel(ref, force=True)
        ray.shutdown()


def head_to_head(stats: dict, summaries: dict[tuple[str, str], list[dict]]) -> str:
    """The markdown table. The headline is the exact expected return of each run's greedy policy
    (its summary's eval_expected_return: no sampling noise, so the spread is the seeds'); then
    eval_stats' IQM and mean of the sampled evaluation returns with their intervals."""

    def values_of(key, group):
        names = group["dataset"]["names"] if group.get("dataset") else [None]
        rows = [
            r for n in names for r in summaries.get((group["env_id"], group["algorithm"], n), [])
        ]
        return [float(row[key]) for row in rows if key in row]

    def over_seeds(key, group, spread=False):
        values = values_of(key, group)
        if not values:
            return "-"
        mean = f"{sum(values) / len(values):.3f}"
        return f"{mean} [{min(values):.3f}, {max(values):.3f}]" if spread else mean

    def headline(group):  # best exact expected return first; groups without one keep their order
        values = values_of("eval_expected_return", group)
        return -sum(values) / len(values) if values else math.inf

    def cell(metric):
        if metric["ci_low"] is None:
            return f"{metric['point']:.2f}"
        return f"{metric['point']:.2f} [{metric['ci_low']:.2f}, {metric['ci_high']:.2f}]"

    header = [
        "env", "algorithm", "runs", "exact expected return, mean [min, max]", "IQM [95% CI]",
        "mean [95% CI]", "success rate", "train seconds",
    ]  # fmt: skip
    rows = []
    for group in stats["groups"]:  # a task is its env, and its dataset where it has several
        group.setdefault("task", group["env_id"])
    task_order = list(dict.fromkeys(group["task"] for group in stats["groups"]))
    groups = sorted(stats["groups"], key=lambda g: (task_order.index(g["task"]), headline(g)))
    for group in groups:
        iqm, mean = group["metrics"]["iqm"], group["metrics"]["mean"]
        rows.append(
            [group["task"], group["algorithm"], str(group["n_runs"]),
             over_seeds("eval_expected_return", group, spread=True), cell(iqm), cell(mean),
             over_seeds("eval_success_rate", group), over_seeds("train_seconds", group)]
        )  # fmt: skip
    # a column no run has (the exact return off WindyGrid, a success rate offline) goes
    shown = [i for i in range(len(header)) if i < 3 or any(row[i] != "-" for row in rows)]
    lines = ["| " + " | ".join(header[i] for i in shown) + " |", "|---" * len(shown) + "|"]
    lines += ["| " + " | ".join(row[i] for i in shown) + " |" for row in rows]
    return "\n".join(lines)


def summary_key(run_dir: str, dataset: str | None) -> tuple[str, str, str | None]:
    """(env, algorithm, dataset) of a run as eval_stats names them: its folder's env id without
    a module prefix, its exp_name (the script's name unless its flags give an --exp-name), and
    the dataset it learnt from, as its --dataset named it."""
    env_id, name, _, _ = Path(run_dir).name.rsplit("__", 3)
    return MODULE_PREFIX.sub("", env_id, count=1), name, dataset


def statistics(
    run_dirs: list[str], summaries: dict, sweep_dir: Path, reps: int, references: Path | None
):
    """eval_stats over the finished runs (and the datasets' reference rows), its table printed;
    (its command, exit status, output) where it failed, else None. In its own process group:
    after a Ctrl-C the sweep ignores a second one while it prints what finished, and eval_stats
    must not get it either. An offline sweep prints eval_stats' own report first: its normalised
    scores and the probabilities of improvement are the verdict."""
    stats_dir, stats_log = sweep_dir / "stats", sweep_dir / "eval_stats.log"
    inputs = [*run_dirs, *([str(references)] if references else [])]
    command = ["eval_stats.py", *inputs, "--out", str(stats_dir), "--reps", str(reps)]
    result = subprocess.run(
        [sys.executable, *command],
        cwd=ROOT,
        capture_output=True,
        text=True,
        start_new_session=os.name == "posix",
    )
    stats_log.write_text(result.stdout + result.stderr)
    if result.returncode != 0:
        return command, result.returncode, stats_log, result.stdout + result.stderr
    stats = json.loads((stats_dir / "stats.json").read_text())
    if references:
        print("\n" + result.stdout.strip())
    print("\n" + head_to_head(stats, summaries))
    print(f"\nstatistics and plots: {stats_dir}; eval_stats output: {stats_log}")
    return None


if __name__ == "__main__":
    args = parse_args(sys.argv[1:])
    check_args(args)
    args.runs_dir = os.path.abspath(args.runs_dir)  # the runs execute from the repository root
    jobs = plan(args)
    if args.dry_run:
        for job in jobs:
            print(shlex.join(["python", *job.command, "--runs-dir", args.runs_dir]))
        raise SystemExit(0)
    check_runs_dir(args.runs_dir)
    reference_rows = dataset_references(jobs)
    sys.stdout.reconfigure(line_buffering=True)  # progress as it happens, also through a pipe
    INTERRUPTS.catch()
    sweep_dir, failures, stopped, references = None, [], [], None
    run_dirs, summaries, finished = [], {}, 0
    try:
        if args.backend == "ray":
            connect_ray(args)  # before the sweep folder: a failed start leaves nothing behind
            INTERRUPTS.catch()  # ray.init installs its own SIGTERM handler
        backend = local_backend if args.backend == "local" else ray_backend

        sweep_dir = Path(args.runs_dir) / f"_benchmark__{int(time.time())}"
        while sweep_dir.exists():
            sweep_dir = sweep_dir.with_name(sweep_dir.name + "_")
        logs = sweep_dir / "logs"
        logs.mkdir(parents=True)
        print(f"{len(jobs)} runs, {args.backend} backend; logs in {logs}")
        references = write_references(reference_rows, sweep_dir / "dataset_references.csv")

        started = time.perf_counter()
        # closing: an interrupt between two results still ends the backend's runs
        with contextlib.closing(backend(jobs, args, logs, stopped)) as results:
            for job, returncode, output, run_dir in results:
                finished += 1
                if returncode == 0 and run_dir:
                    run_dirs.append(run_dir)
                    key = summary_key(run_dir, job.dataset)
                    summaries.setdefault(key, []).append(parse_summary(output))
                    status = "ok    "
                else:
                    failures.append((job, returncode, logs / f"{job.name}.log", output))
                    status = "FAILED"
                elapsed = time.perf_counter() - started
                eta = elapsed / finished * (len(jobs) - finished)
                print(
                    f"[{finished}/{len(jobs)}] {status} {job.name}  {elapsed:.0f} s, "
                    f"ETA {eta:.0f} s"
                )

        if run_dirs:
            failed = statistics(run_dirs, summaries, sweep_dir, args.stats_reps, references)
            if failed:
                command, returncode, stats_log, output = failed
                failures.append(
                    (Job("-", "eval_stats.py", -1, command), returncode, stats_log, output)
                )
    except KeyboardInterrupt:  # Interrupted, or the KeyboardInterrupt ray.wait makes of it
        if sweep_dir is None:
            print("interrupted before any run started", file=sys.stderr)
        elif finished == len(jobs):
            print(
                f"interrupted while computing the statistics: {finished} of {len(jobs)} runs "
                f"finished; their logs are in {logs}",
                file=sys.stderr,
            )
        else:
            failed = len(failures)
            not_started = len(jobs) - finished - len(stopped)
            print(
                f"interrupted: {finished} of {len(jobs)} runs finished"
                + (f" ({failed} of them failed)" if failed else "")
                + (f", {len(stopped)} stopped" if stopped else "")
                + (f", {not_started} not started" if not_started else "")
                + (
                    f"; the logs of the {finished + len(stopped)} that ran are in {logs}"
                    if finished or stopped
                    else ""
                )
                + ("; the table of the finished runs follows" if run_dirs else ""),
                file=sys.stderr,
            )
            if run_dirs:
                statistics(run_dirs, summaries, sweep_dir, args.stats_reps, references)
        # 130 after SIGINT and SIGTERM alike, as every script exits: a sweep that stopped
        # where it was asked to, its logs and table written, not a process the signal killed.
        raise SystemExit(130) from None
    for job, returncode, log, output in failures:
        tail = "\n    ".join(output.strip().splitlines()[-5:])
        status = f"exit {returncode}" if returncode else "exit 0 without a summary line"
        print(f"\nFAILED ({status}): python {shlex.join(job.command)}\n  log: {log}")
        print(f"    {tail}")
    print(
        f"\n{len(run_dirs)} of {len(jobs)} runs finished in {time.perf_counter() - started:.0f} s"
    )
    raise SystemExit(1 if failures else 0)
