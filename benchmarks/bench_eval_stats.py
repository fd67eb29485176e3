"""Benchmark of eval_stats.py's speed targets, with the measured seconds printed.

1. Bootstrap: 50,000 reps for 5 algorithms x 10 runs x 5 tasks, all four metrics (IQM,
   mean, median, optimality gap), as the aggregate across tasks (rliable's
   get_interval_estimates workload); also everything eval_stats computes from the scores
   (per-task groups, aggregate, probability of improvement, performance profile).
2. Reading: 50 runs of 10,000 scalars each, every scalar, no reservoir sampling; and one
   10,000-scalar file alone, the checksums' share of it.
3. The whole script, with and without its plots: 5 algorithms x 10 runs x 5 tasks of run
   folders (10 evaluation episodes and 200 training episodes each) at 50,000 reps. Wall
   time is what a user waits; CPU time (user + system) is the figure a shared machine
   disturbs least.

    OMP_NUM_THREADS=1 python benchmarks/bench_eval_stats.py
"""

import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from eval_stats import (  # noqa: E402
    ScoredRun,
    analyse,
    bootstrap,
    collect_runs,
    find_runs,
    parse_references,
    rng_for,
    summary_metrics,
)

ROOT = Path(__file__).resolve().parents[1]
ALGORITHMS, RUNS, TASKS, REPS = 5, 10, 5, 50_000
READ_RUNS, SCALARS = 50, 10_000


def best_of(repeats: int, function) -> float:
    """Fastest wall time of a few calls: the figure least disturbed by other load."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return min(times)


def bench_bootstrap() -> None:
    rng = np.random.default_rng(0)
    scores = {
        a: [np.sort(rng.normal(50 + 10 * a, 20, RUNS)) for _ in range(TASKS)]
        for a in range(ALGORITHMS)
    }

    def aggregate_only():
        for a, task_scores in scores.items():
            bootstrap(
                lambda counts, ts=task_scores: summary_metrics(ts, counts, 100.0),
                [RUNS] * TASKS,
                REPS,
                rng_for(1, "aggregate", str(a)),
            )

    seconds = best_of(3, aggregate_only)
    print(
        f"bootstrap, aggregate: {REPS} reps, {ALGORITHMS} algorithms x {RUNS} runs x {TASKS} tasks,"
        f" 4 metrics: {seconds:.3f} s (target < 2 s)"
    )

    runs = [
        ScoredRun(f"Env{t}-v0", f"alg{a}", seed, ".", float(score), "eval/episodic_return")
        for a, task_scores in scores.items()
        for t, x in enumerate(task_scores)
        for seed, score in enumerate(x)
    ]
    references = {f"Env{t}-v0": (0.0, 100.0) for t in range(TASKS)}
    seconds = best_of(3, lambda: analyse(runs, references, REPS, 1))
    print(
        f"bootstrap, all of analyse() ({ALGORITHMS * TASKS} task groups + {ALGORITHMS} aggregates "
        f"+ 10 improvement pairs at {REPS} reps, profiles at 2000): {seconds:.3f} s"
    )


def bench_reading() -> None:
    from crc32c import crc32c
    from torch.utils.tensorboard import SummaryWriter

    from eval_stats import read_event_records

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "runs"
        # Writing 10,000 scalars through SummaryWriter takes about a second: write one run and
        # copy its event file to the others (the reader does not care which run wrote it).
        first = root / "Bench-v0__alg__0__1700000000"
        writer = SummaryWriter(str(first))
        rng = np.random.default_rng(0)
        for step, value in enumerate(rng.normal(0, 1, SCALARS)):
            writer.add_scalar("charts/episodic_return", float(value), step * 37)
        writer.close()
        (event_file,) = first.iterdir()
        for seed in range(1, READ_RUNS):
            run = root / f"Bench-v0__alg__{seed}__{1700000000 + seed}"
            run.mkdir()
            shutil.copy(event_file, run / event_file.name)

        def read_all():
            # Training returns only: scored as unfinished runs, the same reading
            found = find_runs([str(root)], root / "_stats")
            runs, skipped, _ = collect_runs(found, include_unfinished_runs=True)
            assert len(runs) == READ_RUNS and not skipped and len(runs[0].curve[1]) == SCALARS

        seconds = best_of(3, read_all)
        print(
            f"reading: {READ_RUNS} runs x {SCALARS} scalars (every scalar, checksums verified): "
            f"{seconds:.3f} s (target < 5 s)"
        )

        path = Path(event_file)
        records = best_of(5, lambda: read_event_records(path))
        payloads = read_event_records(path)[0]
        checksums = best_of(5, lambda: [crc32c(p) for p in payloads])
        print(
            f"  one file, {len(payloads)} records: framing and checksums {records:.4f} s, of "
            f"which crc32c over the payloads {checksums:.4f} s"
        )

        from tensorboard.backend.event_processing.event_file_loader import EventFileLoader

        start = time.perf_counter()
        count = sum(1 for _ in EventFileLoader(str(event_file)).Load())
        seconds = time.perf_counter() - start
        print(
            f"  for comparison, tensorboard's EventFileLoader: {seconds:.3f} s for one run "
            f"({count} events), about {seconds * READ_RUNS:.0f} s for {READ_RUNS}"
        )


def write_study(root: Path) -> list[str]:
    """The whole-script workload as run folders; returns the reference flags for its tasks."""
    from torch.utils.tensorboard import SummaryWriter

    rng = np.random.default_rng(0)
    for t in range(TASKS):
        for a in range(ALGORITHMS):
            level = 50 + 10 * a
            for seed in range(RUNS):
                writer = SummaryWriter(
                    str(root / f"Env{t}-v0__alg{a}__{seed}__{1700000000 + seed}")
                )
                training = np.linspace(0, level, 200) + rng.normal(0, 10, 200)
                for episode, value in enumerate(training):
                    writer.add_scalar("charts/episodic_return", float(value), 50 * (episode + 1))
                for episode, value in enumerate(rng.normal(level, 20, 10)):
                    writer.add_scalar("eval/episodic_return", float(value), episode)
                writer.close()
    tasks = [f"Env{t}-v0" for t in range(TASKS)]
    return [
        "--random-score",
        *(f"{e}=0" for e in tasks),
        "--expert-score",
        *(f"{e}=100" for e in tasks),
    ]


def timed_run(command: list[str]) -> tuple[float, float]:
    """Wall and CPU (user + system) seconds of one subprocess."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    subprocess.run(command, check=True, capture_output=True, cwd=ROOT)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def bench_whole_script() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "runs"
        references = write_study(root)
        for plots in ("--plots", "--no-plots"):
            command = [sys.executable, str(ROOT / "eval_stats.py"), str(root), "--reps", str(REPS)]
            times = [timed_run([*command, *references, plots]) for _ in range(3)]
            wall, cpu = min(t[0] for t in times), min(t[1] for t in times)
            print(
                f"whole script {plots}: {ALGORITHMS} algorithms x {RUNS} runs x {TASKS} tasks, "
                f"{REPS} reps: {wall:.2f} s wall, {cpu:.2f} s CPU (best of 3; target < 3 s)"
            )


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    parse_references([], [])  # the built-in references parse
    bench_bootstrap()
    bench_reading()
    bench_whole_script()
