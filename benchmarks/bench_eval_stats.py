"""Benchmark of eval_stats.py's two speed targets, with the measured seconds printed.

1. Bootstrap: 50,000 reps for 5 algorithms x 10 runs x 5 tasks, all four metrics (IQM,
   mean, median, optimality gap), as the aggregate across tasks (rliable's
   get_interval_estimates workload); also everything eval_stats computes from the scores
   (per-task groups, aggregate, probability of improvement, performance profile).
2. Reading: 50 runs of 10,000 scalars each, every scalar, no reservoir sampling.

    python benchmarks/bench_eval_stats.py
"""

import shutil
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
    from torch.utils.tensorboard import SummaryWriter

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
            runs, skipped, _ = collect_runs(find_runs([str(root)], root / "_stats"))
            assert len(runs) == READ_RUNS and not skipped and len(runs[0].curve[1]) == SCALARS

        seconds = best_of(3, read_all)
        print(
            f"reading: {READ_RUNS} runs x {SCALARS} scalars (every scalar, checksums verified): "
            f"{seconds:.3f} s (target < 5 s)"
        )

        from tensorboard.backend.event_processing.event_file_loader import EventFileLoader

        start = time.perf_counter()
        count = sum(1 for _ in EventFileLoader(str(event_file)).Load())
        seconds = time.perf_counter() - start
        print(
            f"  for comparison, tensorboard's EventFileLoader: {seconds:.3f} s for one run "
            f"({count} events), about {seconds * READ_RUNS:.0f} s for {READ_RUNS}"
        )


if __name__ == "__main__":
    parse_references([], [])  # the built-in references parse
    bench_bootstrap()
    bench_reading()
