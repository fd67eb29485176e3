"""The head-to-head benchmark: every algorithm script, many seeds, one table with intervals.

Runs each script's own command line once per (env, script, seed) in a subprocess, locally in
`--workers` processes or as Ray tasks on a cluster (`--backend ray`), then runs
`eval_stats.py` over exactly the runs it produced and prints the head-to-head table:
IQM with its 95% interval, mean, success rate, exact expected return and training seconds.

    python benchmark.py                                 # 3 scripts x 5 seeds on WindyGrid-v0
    python benchmark.py --backend ray --ray-address ray://head:10001
"""

import json
import logging
import os
import shlex
import subprocess
import sys
import tempfile
import time
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import tyro

ROOT = Path(__file__).resolve().parent


@dataclass
class Args:
    scripts: tuple[str, ...] = ("qlearning_tabular.py", "reinforce.py", "a2c.py")
    """the algorithm scripts to run"""
    env_ids: tuple[str, ...] = ("WindyGrid-v0",)
    """the environments to run every script on"""
    seeds: tuple[int, ...] | None = None
    """explicit seeds (default: --num-seeds seeds from --start-seed)"""
    num_seeds: int = 5
    """how many consecutive seeds to run"""
    start_seed: int = 0
    """the first of those seeds"""
    extra_args: str = ""
    """arguments passed through to every run, e.g. "--total-episodes 500" """
    runs_dir: str = "runs"
    """the folder that receives the run folders (and this sweep's logs and statistics)"""
    workers: int = os.cpu_count() or 1
    """runs at a time with the local backend"""
    backend: Literal["local", "ray"] = "local"
    """where the runs execute: local processes, or Ray tasks (one CPU each)"""
    ray_address: str | None = None
    """address of an existing Ray cluster, e.g. ray://head:10001 (default: start Ray locally)"""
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

    @property
    def name(self) -> str:
        return f"{self.env_id}__{Path(self.script).stem}__{self.seed}"


def check_args(args: Args) -> None:
    missing = [s for s in args.scripts if not (ROOT / s).is_file()]
    problems = [
        message
        for bad, message in [
            (bool(missing), f"--scripts: no such script {', '.join(missing)}"),
            (not args.env_ids, "--env-ids needs at least one environment"),
            (args.seeds is None and args.num_seeds < 1, "--num-seeds must be at least 1"),
            (args.workers < 1, "--workers must be at least 1"),
            (args.stats_reps < 1, "--stats-reps must be at least 1"),
            (args.ray_address is not None and args.backend != "ray",
             "--ray-address needs --backend ray"),
        ]
        if bad
    ]  # fmt: skip
    try:
        shlex.split(args.extra_args)
    except ValueError as error:
        problems.append(f"--extra-args: {error}")
    if problems:
        raise SystemExit("error: " + "; ".join(problems))


def plan(args: Args) -> list[Job]:
    seeds = args.seeds
    if seeds is None:
        seeds = range(args.start_seed, args.start_seed + args.num_seeds)
    return [
        Job(env_id, script, seed,
            [script, "--env-id", env_id, "--seed", str(seed), *shlex.split(args.extra_args)])
        for env_id in args.env_ids
        for script in args.scripts
        for seed in seeds
    ]  # fmt: skip


def run_job(command: list[str], runs_dir: str, cwd: str) -> tuple[int, str]:
    """Run one script to completion; return its exit status and its whole output."""
    env = dict(os.environ, OMP_NUM_THREADS="1")  # one core a run: runs go in parallel
    result = subprocess.run(
        [sys.executable, *command, "--runs-dir", runs_dir],
        cwd=cwd,
        env=env,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    return result.returncode, result.stdout


def parse_summary(output: str) -> dict[str, str] | None:
    lines = output.strip().splitlines()
    if not lines or not lines[-1].startswith("summary "):
        return None
    return dict(item.split("=", 1) for item in lines[-1].split()[1:])


def run_remote(command: list[str]) -> tuple[int, str, dict[str, bytes]]:
    """A Ray task: run in a scratch folder, send back the output and the run folder's files."""
    with tempfile.TemporaryDirectory() as scratch:
        returncode, output = run_job(command, scratch, os.getcwd())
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


def local_backend(jobs: list[Job], args: Args):
    """Yield (job, exit status, output, run folder) as runs finish, `--workers` at a time."""
    with ThreadPoolExecutor(args.workers) as pool:
        futures = {pool.submit(run_job, job.command, args.runs_dir, str(ROOT)): job for job in jobs}
        pending = set(futures)
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                returncode, output = future.result()
                summary = parse_summary(output) if returncode == 0 else None
                yield futures[future], returncode, output, summary and summary.get("run_dir")


def ray_backend(jobs: list[Job], args: Args):
    """Yield (job, exit status, output, run folder) as Ray tasks finish."""
    try:
        import ray
    except ImportError:
        raise SystemExit(
            "error: --backend ray needs Ray: pip install ray==2.60.0 "
            "('ray[client]==2.60.0' to reach a cluster through ray://)"
        ) from None
    # The workers get this folder's code; they may not share the driver's filesystem, so each
    # task sends its run folder back and the driver writes it under --runs-dir.
    skip = [".git", ".venv", "runs", args.runs_dir, "__pycache__", ".pytest_cache", ".ruff_cache"]
    runtime_env = {"working_dir": str(ROOT), "excludes": skip}
    ray.init(
        address=args.ray_address,
        runtime_env=runtime_env,
        log_to_driver=False,
        logging_level=logging.WARNING,
    )
    try:
        task = ray.remote(num_cpus=1)(run_remote)
        refs = {task.remote(job.command): job for job in jobs}
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            returncode, output, files = ray.get(done[0])
            run_dir = receive_run_folder(files, Path(args.runs_dir)) if returncode == 0 else None
            yield refs[done[0]], returncode, output, run_dir
    finally:
        ray.shutdown()


def head_to_head(stats: dict, summaries: dict[tuple[str, str], list[dict]]) -> str:
    """The markdown table: eval_stats' intervals beside the runs' own summary figures."""

    def mean_of(key, rows):
        values = [float(row[key]) for row in rows if key in row]
        return f"{sum(values) / len(values):.3f}" if values else "-"

    lines = [
        "| env | algorithm | runs | IQM [95% CI] | mean [95% CI] | success rate "
        "| exact expected return | train seconds |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for group in stats["groups"]:
        rows = summaries.get((group["env_id"], group["algorithm"]), [])
        iqm, mean = group["metrics"]["iqm"], group["metrics"]["mean"]

        def cell(metric):
            if metric["ci_low"] is None:
                return f"{metric['point']:.2f}"
            return f"{metric['point']:.2f} [{metric['ci_low']:.2f}, {metric['ci_high']:.2f}]"

        lines.append(
            f"| {group['env_id']} | {group['algorithm']} | {group['n_runs']} | {cell(iqm)} "
            f"| {cell(mean)} | {mean_of('eval_success_rate', rows)} "
            f"| {mean_of('eval_expected_return', rows)} | {mean_of('train_seconds', rows)} |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    args = tyro.cli(Args)
    check_args(args)
    args.runs_dir = os.path.abspath(args.runs_dir)  # the runs execute from the repository root
    jobs = plan(args)
    if args.dry_run:
        for job in jobs:
            print(shlex.join(["python", *job.command, "--runs-dir", args.runs_dir]))
        raise SystemExit(0)

    sweep_dir = Path(args.runs_dir) / f"_benchmark__{int(time.time())}"
    while sweep_dir.exists():
        sweep_dir = sweep_dir.with_name(sweep_dir.name + "_")
    (sweep_dir / "logs").mkdir(parents=True)
    backend = local_backend if args.backend == "local" else ray_backend
    print(f"{len(jobs)} runs, {args.backend} backend; logs in {sweep_dir / 'logs'}")

    started = time.perf_counter()
    run_dirs, failures, summaries = [], [], {}
    for finished, (job, returncode, output, run_dir) in enumerate(backend(jobs, args), start=1):
        log = sweep_dir / "logs" / f"{job.name}.log"
        log.write_text(output)
        if returncode == 0 and run_dir:
            run_dirs.append(run_dir)
            key = (job.env_id, Path(job.script).stem)
            summaries.setdefault(key, []).append(parse_summary(output))
            status = "ok    "
        else:
            failures.append((job, returncode, log, output))
            status = "FAILED"
        elapsed = time.perf_counter() - started
        eta = elapsed / finished * (len(jobs) - finished)
        print(f"[{finished}/{len(jobs)}] {status} {job.name}  {elapsed:.0f} s, ETA {eta:.0f} s")

    if run_dirs:
        stats_dir, stats_log = sweep_dir / "stats", sweep_dir / "eval_stats.log"
        command = [
            "eval_stats.py",
            *run_dirs,
            "--out",
            str(stats_dir),
            "--reps",
            str(args.stats_reps),
        ]
        result = subprocess.run(
            [sys.executable, *command], cwd=ROOT, capture_output=True, text=True
        )
        stats_log.write_text(result.stdout + result.stderr)
        if result.returncode == 0:
            stats = json.loads((stats_dir / "stats.json").read_text())
            print("\n" + head_to_head(stats, summaries))
            print(f"\nstatistics and plots: {stats_dir}; eval_stats output: {stats_log}")
        else:
            job = Job("-", "eval_stats.py", -1, command)
            failures.append((job, result.returncode, stats_log, result.stdout + result.stderr))
    for job, returncode, log, output in failures:
        tail = "\n    ".join(output.strip().splitlines()[-5:])
        print(f"\nFAILED (exit {returncode}): python {shlex.join(job.command)}\n  log: {log}")
        print(f"    {tail}")
    print(
        f"\n{len(run_dirs)} of {len(jobs)} runs finished in {time.perf_counter() - started:.0f} s"
    )
    raise SystemExit(1 if failures else 0)
