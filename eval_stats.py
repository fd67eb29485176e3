"""Honest multi-seed reporting from TensorBoard run logs (Agarwal et al. 2021).

Reads every run folder `{env_id}__{exp_name}__{seed}__{time}` below the given folders, scores
each run (mean of its `eval/episodic_return`, else of its last `--last-n` training returns),
and reports per task and algorithm, and across tasks on normalised scores: the interquartile
mean (IQM), mean, median and optimality gap with 95% stratified percentile bootstrap
confidence intervals, the probability of improvement between algorithms, performance
profiles and learning curves. The definitions are rliable's, computed here with numpy: runs
are resampled within each task, all reps at once, from counts rather than copies.

    python eval_stats.py runs/ --reps 50000 --seed 1
"""

import csv
import json
import math
import os
import re
import struct
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import matplotlib
import numpy as np
import tyro
from google.protobuf.message import DecodeError
from matplotlib.figure import Figure
from tensorboard.compat.proto import event_pb2
from tensorboard.util import tensor_util


@dataclass
class Args:
    runs_dirs: tyro.conf.Positional[tuple[str, ...]] = ("runs",)
    """folders searched (recursively) for run folders named ENV__EXP__SEED__TIME"""
    out: str | None = None
    """folder for stats.json, scores.csv and the plots (None: _stats inside the first folder)"""
    tag: str | None = None
    """scalar to score instead (eval/* tags: mean of all values, others: of the last --last-n)"""
    last_n: int = 100
    """training episodes averaged when a run has no eval/episodic_return, or for a non-eval --tag"""
    reps: int = 50_000
    """bootstrap resamples per confidence interval"""
    seed: int = 1
    """seed of the bootstrap: same seed, same intervals"""
    random_score: tuple[str, ...] = ()
    """random-policy reference scores as ENV=VALUE (override or add to the built-in ones)"""
    expert_score: tuple[str, ...] = ()
    """expert reference scores as ENV=VALUE (override or add to the built-in ones)"""
    plots: bool = True
    """write the PNG plots (--no-plots skips them)"""


# Normalisation references (random, expert) in raw return. Normalised = 100 * (x - random) /
# (expert - random), so 0 is a uniform random policy and 100 the expert.
BUILTIN_REFERENCES = {
    # Exact expected returns of the uniform random and the optimal policy, by value iteration
    # on the known transition model of envs.py.
    "WindyGrid-v0": (-94.58, 80.21),
    # Random: mean return of a uniform random policy over 10,000 gymnasium episodes, episode i
    # seeded with reset(seed=i) and action_space.seed(i): 22.885 (std 11.95, so the standard
    # error is 0.12). Expert: the 500-step cap.
    "CartPole-v1": (22.8854, 500.0),
    # D4RL's hopper references (random and expert policy returns), as D4RL normalises them.
    "Hopper-v5": (-20.272305, 3234.3),
}
EVAL_TAG = "eval/episodic_return"
TRAIN_TAG = "charts/episodic_return"
SUCCESS_TAG = "eval/success_rate"
METRICS = ("iqm", "mean", "median", "optimality_gap")
METRIC_LABELS = {
    "iqm": "IQM",
    "mean": "mean",
    "median": "median",
    "optimality_gap": "optimality gap",
}
CONFIDENCE = 0.95
# Bands drawn in plots (profiles, learning curves) need fewer reps than the reported
# intervals; rliable uses 2,000 for profiles. Curve bands hold reps x seeds x points counts.
BAND_REPS = 2_000
REPS_BLOCK = 2_500
SMOOTH_EPISODES = 50
STEP_POINTS = 100
FRACTION_POINTS = 200
PROFILE_POINTS = 101
RUN_NAME = re.compile(r"^(?P<env_id>.+?)__(?P<algorithm>.+)__(?P<seed>-?\d+)__(?P<time>\d+)$")
EVENT_FILE_PREFIX = "events.out.tfevents."


# ---------------------------------------------------------------------------------------
# Reading event files. TensorBoard's own loader checks each record's CRC-32C byte by byte in
# Python (about 80 us a record) and its accumulator keeps a reservoir sample; this reader walks
# the TFRecord framing once, checks every checksum vectorised across records, and keeps every
# scalar. A record is: uint64 length, masked CRC of the length, payload, masked CRC of payload.


class CorruptEventFile(ValueError):
    """An event file whose bytes fail a checksum or do not decode."""


@cache
def crc32c_table() -> np.ndarray:
    """Byte table of CRC-32C (Castagnoli, reflected polynomial 0x82F63B78), as TFRecord uses."""
    table = np.arange(256, dtype=np.uint32)
    for _ in range(8):
        table = np.where(table & 1, (table >> 1) ^ np.uint32(0x82F63B78), table >> 1)
    return table


def masked_crc32c(rows: np.ndarray) -> np.ndarray:
    """TFRecord's masked CRC-32C of every row of a (k, length) uint8 matrix at once."""
    table = crc32c_table()
    crc = np.full(len(rows), 0xFFFFFFFF, dtype=np.uint32)
    for column in np.ascontiguousarray(rows.T):
        crc = table[(crc ^ column) & 0xFF] ^ (crc >> 8)
    crc ^= 0xFFFFFFFF
    return ((crc >> 15) | (crc << 17)) + np.uint32(0xA282EAD8)  # uint32 arithmetic wraps


def check_crcs(path: Path, data: np.ndarray, starts: np.ndarray, length: int, what: str) -> None:
    """Raise CorruptEventFile unless the `length` bytes at each start match the CRC after them."""
    span = starts[:, None] + np.arange(length)
    stored = data[starts[:, None] + length + np.arange(4)].copy().view("<u4")[:, 0]
    bad = np.flatnonzero(masked_crc32c(data[span]) != stored)
    if len(bad):
        raise CorruptEventFile(
            f"{path.name}: the {what} at byte {starts[bad[0]]} fails its checksum"
        )


def read_event_records(path: Path) -> tuple[list[bytes], bool]:
    """Payloads of the complete records of an event file, and whether the last was cut short.

    A run killed mid-write leaves a partial last record: it is dropped and reported, not an
    error. A checksum that fails anywhere else raises CorruptEventFile.
    """
    buffer = path.read_bytes()
    starts, lengths = [], []
    position = 0
    while len(buffer) - position >= 12:
        starts.append(position)
        lengths.append(struct.unpack_from("<Q", buffer, position)[0])
        position += 16 + lengths[-1]
    data = np.frombuffer(buffer, dtype=np.uint8)
    # Check the length fields first: the walk above trusted them, and a garbage length is the
    # usual sign of a file that is not an event file at all.
    check_crcs(path, data, np.array(starts, dtype=np.int64), 8, "record length")
    complete = [s + 16 + n <= len(buffer) for s, n in zip(starts, lengths, strict=True)]
    truncated = position != len(buffer)
    if starts and not complete[-1]:
        starts, lengths = starts[:-1], lengths[:-1]
    starts_array, lengths_array = np.array(starts, dtype=np.int64), np.array(lengths)
    # Records with the same payload length are checked together (scalar events mostly share
    # a few lengths), so the byte loop in masked_crc32c runs over columns, not records.
    for length in np.unique(lengths_array):
        selected = starts_array[lengths_array == length] + 12
        check_crcs(path, data, selected, int(length), "record")
    payloads = [buffer[s + 12 : s + 12 + n] for s, n in zip(starts, lengths, strict=True)]
    return payloads, truncated


def scalar_value(value) -> float | None:
    """The number in a Summary.Value: simple_value (PyTorch) or a scalar tensor (TF 2)."""
    kind = value.WhichOneof("value")
    if kind == "simple_value":
        return value.simple_value
    if kind == "tensor":
        array = tensor_util.make_ndarray(value.tensor)
        if array.size == 1 and array.dtype.kind in "biuf":
            return float(array.reshape(()))
    return None  # images, histograms, text


def read_run_scalars(run_dir: Path) -> tuple[dict[str, tuple[np.ndarray, np.ndarray]], list[str]]:
    """Every scalar of a run as tag -> (steps, values) ordered by step, and notes on the files.

    Only event files directly in the run folder are read: SummaryWriter.add_hparams writes a
    subfolder that repeats the run's metrics.
    """
    files = sorted(p for p in run_dir.iterdir() if p.name.startswith(EVENT_FILE_PREFIX))
    if not files:
        raise LookupError(f"no {EVENT_FILE_PREFIX}* file")
    steps: dict[str, list[int]] = {}
    values: dict[str, list[float]] = {}
    notes = []
    for path in files:
        payloads, truncated = read_event_records(path)
        if truncated:
            notes.append(
                f"{path}: last record cut short (run killed mid-write?); "
                f"read the {len(payloads)} complete records before it"
            )
        for index, payload in enumerate(payloads):
            try:
                event = event_pb2.Event.FromString(payload)
            except DecodeError as error:
                raise CorruptEventFile(f"{path.name}: record {index} does not decode") from error
            for value in event.summary.value:
                number = scalar_value(value)
                if number is not None:
                    steps.setdefault(value.tag, []).append(event.step)
                    values.setdefault(value.tag, []).append(number)
    scalars = {}
    for tag, tag_steps in steps.items():
        # A stable sort keeps the logged order of equal steps (a resumed run's files in order).
        order = np.argsort(np.array(tag_steps), kind="stable")
        scalars[tag] = (np.array(tag_steps)[order], np.array(values[tag], dtype=np.float64)[order])
    return scalars, notes


def find_run_dirs(folders: Sequence[str], out_dir: Path) -> list[Path]:
    """Run folders below the given folders (a folder may itself be a run), out_dir excluded."""
    found = {}
    out_resolved = out_dir.resolve()
    for folder in folders:
        root = Path(folder)
        if not root.is_dir():
            raise SystemExit(f"error: runs folder {folder} does not exist or is not a folder")
        for here, subfolders, _ in os.walk(root):
            path = Path(here)
            if path.resolve() == out_resolved:
                subfolders.clear()
            elif RUN_NAME.match(path.name):
                subfolders.clear()  # a run's subfolders belong to it
                found.setdefault(path.resolve(), path)  # a folder given twice counts once
    if not found:
        raise SystemExit(
            f"error: no run folders named ENV__EXP__SEED__TIME in {', '.join(folders)}"
        )
    return sorted(found.values())


# ---------------------------------------------------------------------------------------
# Scores of runs


@dataclass
class ScoredRun:
    env_id: str
    algorithm: str
    seed: int
    run_dir: Path
    score: float
    source: str
    """the tag the score came from"""
    success_rate: float | None
    curve: tuple[np.ndarray, np.ndarray] | None
    """(steps, returns) of the training curve, for learning-curve plots"""


def run_score(scalars: dict, tag: str | None, last_n: int) -> tuple[float, str]:
    """A run's score and the tag it came from; LookupError with the reason when it has none."""
    candidates = [tag] if tag else [EVAL_TAG, TRAIN_TAG]
    for name in candidates:
        if name in scalars:
            values = scalars[name][1]
            # An evaluation is one block of episodes: all of it counts. Training values drift
            # as the agent learns: only the most recent ones describe the final policy.
            score = values.mean() if name.startswith("eval/") else values[-last_n:].mean()
            if not math.isfinite(score):
                raise LookupError(f"score from {name} is {score}")
            return float(score), name
    raise LookupError(f"no {' or '.join(candidates)} scalars")


def collect_runs(
    run_dirs: Sequence[Path], tag: str | None, last_n: int
) -> tuple[list[ScoredRun], list[dict], list[str]]:
    """Score every run; runs without a score are listed as skipped with the reason."""
    runs, skipped, notes = [], [], []
    curve_tag = tag if tag and not tag.startswith("eval/") else TRAIN_TAG
    for run_dir in run_dirs:
        name = RUN_NAME.match(run_dir.name)
        try:
            scalars, file_notes = read_run_scalars(run_dir)
            score, source = run_score(scalars, tag, last_n)
        except CorruptEventFile as error:
            skipped.append({"run_dir": str(run_dir), "reason": f"corrupt event file: {error}"})
            continue
        except OSError as error:
            skipped.append({"run_dir": str(run_dir), "reason": f"unreadable: {error}"})
            continue
        except LookupError as error:
            skipped.append({"run_dir": str(run_dir), "reason": str(error.args[0])})
            continue
        notes += file_notes
        success = scalars.get(SUCCESS_TAG)
        runs.append(
            ScoredRun(
                env_id=name["env_id"],
                algorithm=name["algorithm"],
                seed=int(name["seed"]),
                run_dir=run_dir,
                score=score,
                source=source,
                success_rate=None if success is None else float(success[1][-1]),
                curve=scalars.get(curve_tag),
            )
        )
    return runs, skipped, notes


def parse_references(
    random_flags: Sequence[str], expert_flags: Sequence[str], builtin: bool = True
) -> dict[str, tuple[float, float]]:
    """Built-in references (unless builtin is False) updated by ENV=VALUE flags."""
    references = {env: list(pair) for env, pair in BUILTIN_REFERENCES.items() if builtin}
    for flags, slot, flag in (
        (random_flags, 0, "--random-score"),
        (expert_flags, 1, "--expert-score"),
    ):
        for item in flags:
            env_id, _, text = item.partition("=")  # split at the first "=": values may be negative
            try:
                value = float(text)
            except ValueError:
                value = math.nan
            if not env_id or not math.isfinite(value):
                raise SystemExit(f"error: {flag} expects ENV=NUMBER, got {item!r}")
            references.setdefault(env_id, [None, None])[slot] = value
    for env_id, (random, expert) in references.items():
        if random is None or expert is None:
            missing = "--random-score" if random is None else "--expert-score"
            raise SystemExit(f"error: {env_id} has one reference score; give {missing} too")
        if random == expert:
            raise SystemExit(f"error: {env_id}: random and expert scores are equal ({random})")
    return {env_id: (random, expert) for env_id, (random, expert) in references.items()}


def normalise(scores: np.ndarray, reference: tuple[float, float]) -> np.ndarray:
    random, expert = reference
    return 100.0 * (scores - random) / (expert - random)


# ---------------------------------------------------------------------------------------
# Statistics. A bootstrap resample of n runs is described by counts: how often each run was
# drawn (they sum to n). Every statistic below is written on counts, so one call evaluates all
# reps as matrix arithmetic, and counts of one give the point estimate with the same code.


def resample_counts(rng: np.random.Generator, n: int, reps: int) -> np.ndarray:
    """(reps, n) counts of n draws with replacement from n runs (rliable's index draws)."""
    # Offsetting rep r's draws by r * n lets a single bincount count every rep at once.
    draws = rng.integers(0, n, size=(reps, n)) + n * np.arange(reps)[:, None]
    return np.bincount(draws.ravel(), minlength=reps * n).reshape(reps, n)


def bootstrap(
    statistic: Callable[[list[np.ndarray]], np.ndarray],
    sizes: Sequence[int],
    reps: int,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Point estimate and stratified percentile bootstrap interval of a statistic.

    statistic maps one (r, n_i) counts matrix per stratum to an array with r rows. Each
    stratum (a task, or one algorithm's runs on a task) is resampled independently. The
    interval is None when every stratum has a single run: resampling cannot vary anything.
    """
    point = statistic([np.ones((1, n), dtype=np.int64) for n in sizes])[0]
    if max(sizes) == 1:
        return point, None, None
    # Blocks of reps keep the working arrays in cache: about twice as fast as one block.
    draws = np.concatenate(
        [
            statistic([resample_counts(rng, n, min(REPS_BLOCK, reps - done)) for n in sizes])
            for done in range(0, reps, REPS_BLOCK)
        ]
    )
    tail = 100 * (1 - CONFIDENCE) / 2
    low, high = np.percentile(draws, [tail, 100 - tail], axis=0)
    return point, low, high


def weighted_mean(values: np.ndarray, weights: np.ndarray, total: int) -> np.ndarray:
    """sum(weights * values) / total over the runs axis: values (n, ...), weights (r, n, ...).

    Centred on the first value so that equal values give exactly that value in every rep
    (a zero-width interval), whatever order the floating-point sum takes.
    """
    reference = values[0]
    return reference + (weights * (values - reference)).sum(axis=1) / total


def positional_mean(values: np.ndarray, counts: np.ndarray, low: int, high: int) -> np.ndarray:
    """Mean of positions [low, high) of each sorted resample, from sorted values and counts.

    Copy k of the j-th smallest value sits at position cum_{j-1} + k of the sorted resample,
    so clipping the cumulative counts to [low, high) gives each value's weight without sorting
    any resample. IQM: positions [n/4, n - n/4) (scipy's trim_mean(0.25)); median: the middle.
    """
    cumulative = np.cumsum(counts, axis=1)
    weights = np.clip(cumulative, low, high) - np.clip(cumulative - counts, low, high)
    return weighted_mean(values, weights, high - low)


def iqm_of_sorted(values: np.ndarray, counts: np.ndarray) -> np.ndarray:
    cut = int(0.25 * len(values))  # trim_mean's int(proportiontocut * n)
    return positional_mean(values, counts, cut, len(values) - cut)


def summary_metrics(
    task_scores: Sequence[np.ndarray], counts: Sequence[np.ndarray], gamma: float | None
) -> np.ndarray:
    """IQM, mean, median and optimality gap of each resample: an (r, 4) array.

    rliable's definitions across tasks: IQM over all runs x tasks pooled; mean and
    optimality gap (mean of max(gamma - x, 0)) averaged per task, then over tasks; median of
    the per-task means. Within a single task the median is the median of its runs.
    """
    task_means = np.stack(
        [weighted_mean(x, c, len(x)) for x, c in zip(task_scores, counts, strict=True)], axis=1
    )
    pooled = np.concatenate(task_scores)
    order = np.argsort(pooled, kind="stable")
    pooled, pooled_counts = pooled[order], np.concatenate(counts, axis=1)[:, order]
    iqm = iqm_of_sorted(pooled, pooled_counts)
    if len(task_scores) == 1:
        n = len(pooled)
        median = positional_mean(pooled, pooled_counts, (n - 1) // 2, n // 2 + 1)
    else:
        median = np.median(task_means, axis=1)
    if gamma is None:
        gap = np.full(len(iqm), np.nan)
    else:
        gaps = [
            weighted_mean(np.maximum(gamma - x, 0.0), c, len(x))
            for x, c in zip(task_scores, counts, strict=True)
        ]
        gap = np.mean(gaps, axis=0)
    return np.stack([iqm, task_means.mean(axis=1), median, gap], axis=1)


def improvement_probability(
    x_tasks: Sequence[np.ndarray], y_tasks: Sequence[np.ndarray], counts: Sequence[np.ndarray]
) -> np.ndarray:
    """P(X > Y) + P(X = Y) / 2 per resample, averaged over tasks (rliable's Mann-Whitney U).

    counts holds X's strata then Y's. With counts a and b, the resampled U statistic is
    a @ C @ b, C the 1 / 0.5 / 0 comparison matrix of the original runs.
    """
    k = len(x_tasks)
    per_task = []
    for x, y, a, b in zip(x_tasks, y_tasks, counts[:k], counts[k:], strict=True):
        wins = (x[:, None] > y[None, :]) + 0.5 * (x[:, None] == y[None, :])
        per_task.append(((a @ wins) * b).sum(axis=1) / (len(x) * len(y)))
    return np.mean(per_task, axis=0)


def profile_fractions(
    task_scores: Sequence[np.ndarray], counts: Sequence[np.ndarray], taus: np.ndarray
) -> np.ndarray:
    """Fraction of runs scoring above each tau, per task then averaged: (r, len(taus))."""
    fractions = [
        c @ (x[:, None] > taus[None, :]) / len(x) for x, c in zip(task_scores, counts, strict=True)
    ]
    return np.mean(fractions, axis=0)


def curve_iqm(curves: np.ndarray, counts: Sequence[np.ndarray]) -> np.ndarray:
    """IQM across runs at every point of (n_runs, points) curves: an (r, points) array."""
    order = np.argsort(curves, axis=0, kind="stable")
    return iqm_of_sorted(np.take_along_axis(curves, order, axis=0), counts[0][:, order])


def rng_for(seed: int, *names: str) -> np.random.Generator:
    """A generator per estimate, so adding a run to one group leaves every other interval as is."""
    return np.random.default_rng([seed, *(zlib.crc32(name.encode()) for name in names)])


def number(x) -> float | None:
    return float(x) if x is not None and math.isfinite(x) else None


def estimate(point, low, high) -> dict:
    return {"point": number(point), "ci_low": number(low), "ci_high": number(high)}


def metric_intervals(
    task_scores: Sequence[np.ndarray], gamma: float | None, reps: int, rng: np.random.Generator
) -> tuple[dict, bool]:
    """The four metrics with intervals, and whether the interval is degenerate (one run each)."""
    sizes = [len(x) for x in task_scores]
    point, low, high = bootstrap(
        lambda counts: summary_metrics(task_scores, counts, gamma), sizes, reps, rng
    )
    degenerate = low is None
    metrics = {
        name: estimate(point[i], None if degenerate else low[i], None if degenerate else high[i])
        for i, name in enumerate(METRICS)
    }
    return metrics, degenerate


def analyse(
    runs: Sequence[ScoredRun], references: dict, reps: int, seed: int
) -> tuple[dict, list[str]]:
    """Everything stats.json holds (groups, aggregate, improvement, profile), and notes."""
    notes = []
    members: dict[tuple[str, str], list[ScoredRun]] = {}
    for run in sorted(runs, key=lambda r: (r.env_id, r.algorithm)):
        members.setdefault((run.env_id, run.algorithm), []).append(run)
    # Sorted scores: the statistics take each stratum's runs in ascending order.
    scores = {key: np.sort([run.score for run in group]) for key, group in members.items()}
    tasks = sorted({env_id for env_id, _ in scores})
    algorithms = sorted({algorithm for _, algorithm in scores})

    groups = []
    for (env_id, algorithm), x in scores.items():
        if len({run.source for run in members[env_id, algorithm]}) > 1:
            notes.append(f"{env_id} / {algorithm}: runs scored from different tags")
        reference = references.get(env_id)
        metrics, degenerate = metric_intervals(
            [x], None if reference is None else reference[1], reps, rng_for(seed, env_id, algorithm)
        )
        rates = [r.success_rate for r in members[env_id, algorithm] if r.success_rate is not None]
        groups.append(
            {
                "env_id": env_id,
                "algorithm": algorithm,
                "n_runs": len(x),
                "metrics": metrics,
                "degenerate_interval": degenerate,
                "scale": "raw",
                "success_rate": float(np.mean(rates)) if rates else None,
            }
        )

    for env_id in tasks:
        if env_id not in references:
            notes.append(
                f"{env_id} has no normalisation reference (add --random-score {env_id}=... "
                f"--expert-score {env_id}=...): raw scores only, left out of the aggregate"
            )
    normalised = {
        key: np.sort(normalise(x, references[key[0]]))
        for key, x in scores.items()
        if key[0] in references
    }
    aggregate, profile_inputs = [], {}
    for algorithm in algorithms:
        covered = [env_id for env_id, alg in normalised if alg == algorithm]
        if not covered:
            continue
        task_scores = [normalised[env_id, algorithm] for env_id in covered]
        profile_inputs[algorithm] = task_scores
        metrics, degenerate = metric_intervals(
            task_scores, 100.0, reps, rng_for(seed, "aggregate", algorithm)
        )
        aggregate.append(
            {
                "algorithm": algorithm,
                "n_runs": sum(len(x) for x in task_scores),
                "tasks": covered,
                "metrics": metrics,
                "degenerate_interval": degenerate,
                "scale": "normalized",
            }
        )
    if len({tuple(entry["tasks"]) for entry in aggregate}) > 1:
        notes.append(
            "the aggregate covers different tasks per algorithm: "
            + "; ".join(f"{e['algorithm']}: {', '.join(e['tasks'])}" for e in aggregate)
        )
    groups.sort(key=lambda entry: (entry["env_id"], -entry["metrics"]["iqm"]["point"]))
    aggregate.sort(key=lambda entry: -entry["metrics"]["iqm"]["point"])

    stats = {
        "groups": groups,
        "aggregate": aggregate,
        "probability_of_improvement": improvement_pairs(scores, algorithms, reps, seed),
        "performance_profile": performance_profile(profile_inputs, seed),
    }
    return stats, notes


def improvement_pairs(scores: dict, algorithms: list[str], reps: int, seed: int) -> list[dict]:
    """P(X > Y) for each pair of algorithms over the tasks both ran, X the likelier winner.

    Raw scores serve: the statistic only compares runs within a task, so it needs no
    normalisation and covers tasks without a reference too.
    """
    pairs = []
    for i, first in enumerate(algorithms):
        for second in algorithms[i + 1 :]:
            shared = [env for env, alg in scores if alg == first and (env, second) in scores]
            if not shared:
                continue
            x_tasks = [scores[env, first] for env in shared]
            y_tasks = [scores[env, second] for env in shared]
            point, low, high = bootstrap(
                lambda counts, xs=x_tasks, ys=y_tasks: improvement_probability(xs, ys, counts),
                [len(x) for x in x_tasks + y_tasks],
                reps,
                rng_for(seed, "improvement", first, second),
            )
            x, y = first, second
            if point < 0.5:  # report the pair the way round it is read: X beats Y
                x, y = second, first
                point = 1 - point
                low, high = (None, None) if low is None else (1 - high, 1 - low)
            pairs.append({"x": x, "y": y, "tasks": shared, **estimate(point, low, high)})
    return sorted(pairs, key=lambda pair: -pair["point"])


def performance_profile(task_scores_by_algorithm: dict, seed: int) -> dict | None:
    """Fraction of runs above each normalised threshold tau, with bootstrap bands."""
    if not task_scores_by_algorithm:
        return None
    everything = np.concatenate([np.concatenate(t) for t in task_scores_by_algorithm.values()])
    taus = np.linspace(min(0.0, everything.min()), max(100.0, everything.max()), PROFILE_POINTS)
    curves = []
    for algorithm, task_scores in task_scores_by_algorithm.items():
        point, low, high = bootstrap(
            lambda counts, ts=task_scores: profile_fractions(ts, counts, taus),
            [len(x) for x in task_scores],
            BAND_REPS,
            rng_for(seed, "profile", algorithm),
        )
        curves.append(
            {
                "algorithm": algorithm,
                "fraction": point.tolist(),
                "low": None if low is None else low.tolist(),
                "high": None if high is None else high.tolist(),
            }
        )
    return {"tau": taus.tolist(), "curves": curves}


def binned_curve(x: np.ndarray, y: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Mean of y in each bin of x; a bin without episodes holds the previous bin's level."""
    inside = x <= edges[-1]
    bins = len(edges) - 1
    index = np.clip(np.searchsorted(edges, x[inside], side="right") - 1, 0, bins - 1)
    sums = np.bincount(index, y[inside], minlength=bins)
    counts = np.bincount(index, minlength=bins)
    last_filled = np.maximum.accumulate(np.where(counts > 0, np.arange(bins), -1))
    last_filled[last_filled < 0] = np.argmax(counts > 0)  # before the first episode ends
    return sums[last_filled] / counts[last_filled]


def moving_average(y: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over up to `window` episodes (fewer at the start, so no point is lost)."""
    cumulative = np.concatenate([[0.0], np.cumsum(y)])
    ends = np.arange(1, len(y) + 1)
    starts = np.maximum(ends - window, 0)
    return (cumulative[ends] - cumulative[starts]) / (ends - starts)


def learning_curves(curves: list[tuple[np.ndarray, np.ndarray]], rng: np.random.Generator):
    """Curves of one algorithm on one task, against steps and against fraction of the run.

    Several seeds: each is binned onto a common grid (steps up to the shortest run, or 200
    points of the run's fraction) and the IQM across seeds is drawn with a bootstrap band.
    One seed: its 50-episode moving average. Each panel is (x, point, low, high).
    """
    fractions = [
        steps / steps[-1] if steps[-1] > 0 else np.zeros(len(steps)) for steps, _ in curves
    ]
    if len(curves) == 1:
        (steps, returns), fraction = curves[0], fractions[0]
        smooth = moving_average(returns, SMOOTH_EPISODES)
        return (steps, smooth, None, None), (fraction, smooth, None, None)
    panels = []
    for xs, edges in (
        (
            [steps for steps, _ in curves],
            np.linspace(0, min(s[-1] for s, _ in curves), STEP_POINTS + 1),
        ),
        (fractions, np.linspace(0.0, 1.0, FRACTION_POINTS + 1)),
    ):
        grid = np.stack([binned_curve(x, y, edges) for x, (_, y) in zip(xs, curves, strict=True)])
        point, low, high = bootstrap(
            lambda counts, g=grid: curve_iqm(g, counts), [len(grid)], BAND_REPS, rng
        )
        panels.append(((edges[:-1] + edges[1:]) / 2, point, low, high))
    return tuple(panels)


# ---------------------------------------------------------------------------------------
# Report: markdown on stdout, stats.json, scores.csv


def fmt(x: float | None) -> str:
    """Table figures with a fixed number of decimals per magnitude (stats.json keeps them all)."""
    if x is None:
        return "-"
    if x != 0 and abs(x) < 0.01:
        return f"{x:.2e}"
    return f"{x:.1f}" if abs(x) >= 10 else f"{x:.2f}" if abs(x) >= 1 else f"{x:.3f}"


def with_interval(entry: dict) -> str:
    if entry["point"] is None:
        return "-"
    if entry["ci_low"] is None:
        return f"{fmt(entry['point'])} [degenerate: 1 run]"
    return f"{fmt(entry['point'])} [{fmt(entry['ci_low'])}, {fmt(entry['ci_high'])}]"


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(row) + " |" for row in rows])


def metric_cells(entry: dict) -> list[str]:
    m = entry["metrics"]
    return [
        entry["algorithm"],
        str(entry["n_runs"]),
        with_interval(m["iqm"]),
        with_interval(m["mean"]),
        fmt(m["median"]["point"]),
        fmt(m["optimality_gap"]["point"]),
    ]


def report(stats: dict, references: dict, reps: int, seed: int) -> str:
    """The markdown report: a table per task, the aggregate, improvement, skipped runs, notes."""
    columns = ["algorithm", "runs", "IQM [95% CI]", "mean [95% CI]", "median", "optimality gap"]
    n_runs = sum(entry["n_runs"] for entry in stats["groups"])
    tasks = sorted({entry["env_id"] for entry in stats["groups"]})
    parts = [
        f"## eval_stats: {n_runs} runs on {len(tasks)} task{'s' if len(tasks) > 1 else ''} "
        f"(95% stratified percentile bootstrap, {reps} reps, seed {seed})"
    ]
    for env_id in tasks:
        entries = [e for e in stats["groups"] if e["env_id"] == env_id]
        reference = references.get(env_id)
        scale = (
            "no reference" if reference is None else f"random {reference[0]}, expert {reference[1]}"
        )
        logged = any(e["success_rate"] is not None for e in entries)
        rows = [metric_cells(e) + ([fmt(e["success_rate"])] if logged else []) for e in entries]
        parts.append(f"### {env_id}: raw score ({scale})")
        parts.append(markdown_table(columns + (["success rate"] if logged else []), rows))
    if stats["aggregate"]:
        parts.append("### aggregate: normalised score (0 = random, 100 = expert)")
        rows = [metric_cells(e) + [", ".join(e["tasks"])] for e in stats["aggregate"]]
        parts.append(markdown_table(columns + ["tasks"], rows))
    if stats["probability_of_improvement"]:
        parts.append("### probability of improvement, P(X > Y) over the tasks both ran")
        rows = [
            [p["x"], p["y"], with_interval(p), ", ".join(p["tasks"])]
            for p in stats["probability_of_improvement"]
        ]
        parts.append(markdown_table(["X", "Y", "P(X > Y) [95% CI]", "tasks"], rows))
    if stats["skipped"]:
        parts.append("### skipped runs")
        parts.append("\n".join(f"- {s['run_dir']}: {s['reason']}" for s in stats["skipped"]))
    if stats["notes"]:
        parts.append("### notes")
        parts.append("\n".join(f"- {note}" for note in stats["notes"]))
    return "\n\n".join(parts)


def write_scores_csv(runs: Sequence[ScoredRun], path: Path) -> None:
    with open(path, "w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["env_id", "algorithm", "seed", "run_dir", "score"])
        for run in sorted(runs, key=lambda r: (r.env_id, r.algorithm, r.seed, str(r.run_dir))):
            writer.writerow(
                [run.env_id, run.algorithm, run.seed, str(run.run_dir), repr(run.score)]
            )


# ---------------------------------------------------------------------------------------
# Plots. matplotlib's object API (Figure without pyplot) renders with the Agg backend: no
# display, no global state shared between figures.


def new_figure(panels: int, width: float, height: float):
    figure = Figure(figsize=(width, height), layout="constrained")
    return figure, figure.subplots(1, panels, squeeze=False)[0]


def save(figure: Figure, path: Path) -> Path:
    figure.savefig(path, dpi=110)
    return path


def algorithm_colors(algorithms: Sequence[str]) -> dict[str, tuple]:
    palette = matplotlib.colormaps["tab10"]
    return {name: palette(i % 10) for i, name in enumerate(sorted(algorithms))}


def draw_interval_rows(ax, labels, estimates, colors) -> None:
    """One row per estimate: a bar over the interval and a tick at the point; no bar if none."""
    for row, (entry, color) in enumerate(zip(estimates, colors, strict=True)):
        if entry["point"] is None:
            continue
        if entry["ci_low"] is not None:
            ax.barh(
                row,
                entry["ci_high"] - entry["ci_low"],
                left=entry["ci_low"],
                height=0.6,
                color=color,
                alpha=0.55,
            )
        ax.plot([entry["point"]] * 2, [row - 0.35, row + 0.35], color="black", lw=2)
    if all(entry["point"] is None for entry in estimates):
        ax.text(0.5, 0.5, "no reference", transform=ax.transAxes, ha="center", color="gray")
        ax.set_xticks([])
    ax.use_sticky_edges = False  # bars would pin the axis to the lowest interval's end
    ax.margins(x=0.08)
    ax.set_yticks(range(len(labels)), labels)
    ax.set_ylim(len(labels) - 0.5, -0.5)  # best (first) row on top
    ax.grid(axis="x", alpha=0.3)


def plot_intervals(entries: list[dict], title: str, path: Path, colors: dict) -> Path:
    """IQM, mean, median and optimality gap of each algorithm with its 95% interval."""
    figure, axes = new_figure(len(METRICS), 13, 1.4 + 0.45 * len(entries))
    labels = [e["algorithm"] + (" (1 run)" if e["degenerate_interval"] else "") for e in entries]
    for ax, metric in zip(axes, METRICS, strict=True):
        draw_interval_rows(
            ax,
            labels,
            [e["metrics"][metric] for e in entries],
            [colors[e["algorithm"]] for e in entries],
        )
        ax.set_title(
            METRIC_LABELS[metric] + (" (lower is better)" if metric == "optimality_gap" else "")
        )
        if ax is not axes[0]:
            ax.tick_params(labelleft=False)
    figure.suptitle(title)
    return save(figure, path)


def plot_improvement(pairs: list[dict], path: Path, colors: dict) -> Path:
    """P(X > Y) of each pair with its 95% interval; 0.5 is a coin toss."""
    figure, (ax,) = new_figure(1, 8, 1.4 + 0.45 * len(pairs))
    draw_interval_rows(
        ax, [f"{p['x']} > {p['y']}" for p in pairs], pairs, [colors[p["x"]] for p in pairs]
    )
    ax.axvline(0.5, color="gray", ls="--", lw=1)
    ax.set_xlim(0, 1)
    ax.set_xlabel("probability of improvement P(X > Y), 95% CI")
    return save(figure, path)


def draw_band(ax, x, point, low, high, color, label) -> None:
    ax.plot(x, point, color=color, label=label, lw=1.8)
    if low is not None:
        ax.fill_between(x, low, high, color=color, alpha=0.25, lw=0)


def plot_profile(profile: dict, path: Path, colors: dict) -> Path:
    """Fraction of runs scoring above each normalised threshold, with 95% bands."""
    figure, (ax,) = new_figure(1, 7, 4.5)
    for curve in profile["curves"]:
        name = curve["algorithm"]
        draw_band(
            ax, profile["tau"], curve["fraction"], curve["low"], curve["high"], colors[name], name
        )
    ax.set_xlabel("normalised score tau (0 = random, 100 = expert)")
    ax.set_ylabel("fraction of runs with score > tau")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title("performance profile over the aggregate's tasks (bands: 95% CI)")
    return save(figure, path)


def plot_learning_curves(env_id: str, panels_by_algorithm: dict, path: Path, colors: dict) -> Path:
    """Per algorithm: returns against environment steps and against the fraction of the run."""
    figure, axes = new_figure(2, 12, 4.2)
    for algorithm, (panels, n_runs) in panels_by_algorithm.items():
        shown = (
            f"IQM of {n_runs} seeds" if n_runs > 1 else f"1 seed, {SMOOTH_EPISODES}-episode mean"
        )
        label = f"{algorithm} ({shown})"
        for ax, panel in zip(axes, panels, strict=True):
            draw_band(ax, *panel, colors[algorithm], label)
    for ax, xlabel in zip(axes, ["environment steps", "fraction of the run"], strict=True):
        ax.set_xlabel(xlabel)
        ax.set_ylabel("episodic return")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    figure.suptitle(f"{env_id}: learning curves (bands: 95% bootstrap CI of the IQM)")
    return save(figure, path)


def file_safe(name: str) -> str:
    return re.sub(r"[^\w.-]", "_", name)


def write_plots(stats: dict, runs: Sequence[ScoredRun], out_dir: Path, seed: int) -> list[Path]:
    colors = algorithm_colors({run.algorithm for run in runs})
    written = []
    if stats["aggregate"]:
        title = (
            "aggregate over tasks, normalised score (100 = expert), 95% stratified bootstrap CIs"
        )
        written.append(
            plot_intervals(stats["aggregate"], title, out_dir / "interval_estimates.png", colors)
        )
    for env_id in sorted({run.env_id for run in runs}):
        entries = [e for e in stats["groups"] if e["env_id"] == env_id]
        path = out_dir / f"interval_estimates_{file_safe(env_id)}.png"
        written.append(
            plot_intervals(entries, f"{env_id}: raw score, 95% bootstrap CIs", path, colors)
        )
        panels = {}
        for algorithm in sorted({run.algorithm for run in runs if run.env_id == env_id}):
            curves = [
                run.curve
                for run in runs
                if (run.env_id, run.algorithm) == (env_id, algorithm) and run.curve is not None
            ]
            if curves:
                rng = rng_for(seed, "curve", env_id, algorithm)
                panels[algorithm] = (learning_curves(curves, rng), len(curves))
        if panels:
            path = out_dir / f"learning_curves_{file_safe(env_id)}.png"
            written.append(plot_learning_curves(env_id, panels, path, colors))
    if stats["performance_profile"]:
        written.append(
            plot_profile(stats["performance_profile"], out_dir / "performance_profile.png", colors)
        )
    if stats["probability_of_improvement"]:
        path = out_dir / "probability_of_improvement.png"
        written.append(plot_improvement(stats["probability_of_improvement"], path, colors))
    return written


def validate(args: Args) -> dict[str, tuple[float, float]]:
    """Check the flags; return the normalisation references."""
    if args.reps < 1:
        raise SystemExit(f"error: --reps must be at least 1, got {args.reps}")
    if args.last_n < 1:
        raise SystemExit(f"error: --last-n must be at least 1, got {args.last_n}")
    if args.seed < 0:
        raise SystemExit(f"error: --seed must be non-negative, got {args.seed}")
    if args.tag is not None and not args.tag:
        raise SystemExit("error: --tag must not be empty")
    # The built-in references are episodic returns: they do not apply to a --tag that scores
    # something else (a success rate, a loss), which needs references of its own from flags.
    returns = args.tag is None or args.tag.endswith("return")
    return parse_references(args.random_score, args.expert_score, builtin=returns)


if __name__ == "__main__":
    args = tyro.cli(Args)
    references = validate(args)
    out_dir = Path(args.out) if args.out else Path(args.runs_dirs[0]) / "_stats"
    run_dirs = find_run_dirs(args.runs_dirs, out_dir)
    runs, skipped, notes = collect_runs(run_dirs, args.tag, args.last_n)
    if not runs:
        for entry in skipped:
            print(f"skipped {entry['run_dir']}: {entry['reason']}")
        raise SystemExit(f"error: none of the {len(run_dirs)} run folders has a score (see stdout)")

    stats, analysis_notes = analyse(runs, references, args.reps, args.seed)
    stats["skipped"] = skipped
    stats["notes"] = notes + analysis_notes
    stats["settings"] = {
        "runs_dirs": list(args.runs_dirs),
        "tag": args.tag,
        "last_n": args.last_n,
        "reps": args.reps,
        "seed": args.seed,
        "confidence": CONFIDENCE,
        "references": {env_id: {"random": r, "expert": e} for env_id, (r, e) in references.items()},
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "stats.json").write_text(json.dumps(stats, indent=2) + "\n")
    write_scores_csv(runs, out_dir / "scores.csv")
    plots = write_plots(stats, runs, out_dir, args.seed) if args.plots else []

    print(report(stats, references, args.reps, args.seed))
    print(f"\nwrote {out_dir / 'stats.json'}, {out_dir / 'scores.csv'} and {len(plots)} plots")
