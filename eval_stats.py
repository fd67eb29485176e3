"""Honest multi-seed reporting from RL run logs or score tables (Agarwal et al. 2021).

Per task and algorithm, and across tasks on normalised scores: the interquartile mean (IQM),
mean, median and optimality gap with 95% stratified percentile bootstrap intervals, the
probability of improvement between algorithms, performance profiles and learning curves.
rliable's definitions, computed with numpy (runs resampled within each task, from counts).

Inputs: folders, searched recursively (symlinks followed), and CSV score tables:
  CleanRL, this project  {env_id}__{exp_name}__{seed}__{time}/; re-evaluations (--load-model,
                         ...__{time}-eval/) are skipped unless --include-eval-runs
  Stable-Baselines3      {tensorboard_log}/{tb_log_name}_{n}/: env id = the tensorboard_log
                         folder's name (or --env-id), algorithm = tb_log_name, seed = n
  any other layout       --pattern, a regex with groups env_id, algorithm and seed over the
                         path below the folder given (--env-id / --algorithm can stand in)
  a score table          a .csv with columns env_id, algorithm, seed, score (as spreadsheets
                         save it too: UTF-8 or UTF-16, a byte-order mark, `;` or tabs and
                         a decimal comma, Excel's sep= line)

Tasks: an env id, and for an offline run the dataset it learnt from, as its text summary
`dataset` records it ("NAME sha256:FINGERPRINT", the content's fingerprint): runs on different
data never pool. Where an env's runs learnt from several datasets, each is a task of its own,
named `ENV [FILE]` (FILE the dataset's base name, with the fingerprint's first digits where two
share one; `ENV [no dataset record]` for runs that name none); where they share one, the task
is the env id and its table names the dataset. A score table's row names a task as the tables
print it; a row naming only an env id joins the env's one task, and is an error where it has
several.

Scores: --tag names the scalar (default eval/episodic_return; a run without it, killed or
partial, is left out as unfinished, or with --include-unfinished-runs scored from
charts/episodic_return, or an offline run's last charts/greedy_return, and marked in the
tables; whatever the tag, a run whose event file was cut short is unfinished too, scored from
the records before the cut); --score turns values into a number:
  last-eval  mean of the values logged at the tag's last step: the final evaluation
  mean       mean of all values
  last-n     mean of the last --last-n values (giving --last-n alone means --score last-n)
  max        the largest value
  auto       mean for eval/episodic_return (this project logs one block of evaluation
             episodes), last-n for charts/episodic_return, last-eval for any other tag

Normalised score = 100 * (score - random) / (expert - random), by env id whatever the tag
(built in: WindyGrid-v0, CartPole-v1, Hopper-v5; --random-score / --expert-score add more).
An env id's Gymnasium module prefix is dropped: envs:WindyGrid-v0 is the task WindyGrid-v0.

Diverged runs count as failures: a policy that outputs NaN is no better than a random one. A
run that logs charts/diverged (whatever else it logs), or whose score is NaN or infinite, is
scored at its task's random-policy reference (normalised score 0) and marked in the tables. A
task without a random reference cannot score it honestly: it is left out and named (give
--random-score and --expert-score to count it); --skip-diverged-runs leaves every diverged run
out, listed as skipped.

Output: stats.json, scores.csv and the plots in --out; by default _stats in the deepest folder
holding every input, or beside the run folder when that is a run: never inside a run. A call
into a folder that already holds eval_stats' results removes the files of theirs that it does
not write again (files named as eval_stats names its outputs, nothing else), so the folder
holds exactly this call's results.

    python eval_stats.py runs/                                  # this project
    python eval_stats.py runs/ --tag charts/expected_return     # exact return, last report
    python eval_stats.py sb3_logs/ --tag eval/mean_reward       # SB3 EvalCallback, final mean
    python eval_stats.py sb3_logs/ --tag rollout/ep_rew_mean    # SB3 without an evaluation
    python eval_stats.py cleanrl/runs/ --tag charts/episodic_return --last-n 20   # CleanRL
    python eval_stats.py scores.csv                             # a table of scores
"""

import csv
import io
import json
import math
import multiprocessing
import os
import re
import struct
import zlib
from collections import Counter
from collections.abc import Callable, Hashable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import crc32c
import matplotlib
import numpy as np
import tyro
from google.protobuf.message import DecodeError
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator
from tensorboard.compat.proto import event_pb2


@dataclass
class Args:
    inputs: Annotated[
        tuple[str, ...],
        tyro.conf.Positional,
        tyro.conf.arg(metavar="[FOLDER|CSV ...]", help_behavior_hint="(default: runs)"),
    ] = ("runs",)
    """folders searched (recursively, symlinks followed) for runs, and CSV score tables"""
    out: Annotated[str | None, tyro.conf.arg(metavar="FOLDER", help_behavior_hint="")] = None
    """folder for stats.json, scores.csv and the plots (default: see above)"""
    pattern: Annotated[str | None, tyro.conf.arg(metavar="REGEX", help_behavior_hint="")] = None
    """regex over each folder's path below the folder given, groups env_id, algorithm, seed"""
    env_id: Annotated[str | None, tyro.conf.arg(metavar="ENV", help_behavior_hint="")] = None
    """env id of every run, instead of the one its folder names"""
    algorithm: Annotated[str | None, tyro.conf.arg(metavar="NAME", help_behavior_hint="")] = None
    """algorithm of every run, instead of the one in its folder name"""
    tag: Annotated[str | None, tyro.conf.arg(metavar="TAG", help_behavior_hint="")] = None
    """TensorBoard scalar to score (see above)"""
    score: Literal["auto", "last-eval", "mean", "last-n", "max"] = "auto"
    """how a run's values of the tag become its score (see above)"""
    last_n: Annotated[
        int | None, tyro.conf.arg(metavar="INT", help_behavior_hint="(default: 100)")
    ] = None
    """values averaged by --score last-n; given, it means --score last-n (other --score: error)"""
    include_eval_runs: bool = False
    """also score re-evaluation runs (`...-eval` folders, written by --load-model)"""
    include_unfinished_runs: bool = False
    """also score unfinished runs (no eval/episodic_return, or a cut event file), marked"""
    skip_diverged_runs: bool = False
    """leave diverged runs out, listed as skipped, instead of scoring them at the random score"""
    reps: int = 50_000
    """bootstrap resamples per confidence interval"""
    seed: int = 1
    """seed of the bootstrap, in [0, 2**32 - 1]: same seed, same intervals"""
    random_score: Annotated[
        tuple[str, ...], tyro.conf.arg(metavar="ENV=VALUE ...", help_behavior_hint="")
    ] = ()
    """random-policy reference scores (override or add to the built-in ones, by env id)"""
    expert_score: Annotated[
        tuple[str, ...], tyro.conf.arg(metavar="ENV=VALUE ...", help_behavior_hint="")
    ] = ()
    """expert reference scores (override or add to the built-in ones, by env id)"""
    tau: Annotated[
        tuple[float, float] | None, tyro.conf.arg(metavar="LOW HIGH", help_behavior_hint="")
    ] = None
    """normalised-score range of the performance profile (default: the runs' range, padded)"""
    plots: bool = True
    """write the PNG plots (--no-plots skips them)"""


# Normalisation references (random, expert) in raw return, by env id. Normalised = 100 * (x -
# random) / (expert - random), so 0 is a uniform random policy and 100 the expert.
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
# The offline scripts' interval evaluations (a few greedy episodes every --eval-interval
# updates): their training has no episodes, so no charts/episodic_return.
GREEDY_TAG = "charts/greedy_return"
# An offline run's text summary `dataset`, written once at step 0: the --dataset value as given
# (a path or a Minari id) and 16 hex digits of the data's sha256, the same for the same content
# under any name. SummaryWriter.add_text stores it under the tag "dataset/text_summary".
DATASET_TEXT = "dataset"
DATASET_RECORD = re.compile(r"(?P<name>.+) sha256:(?P<fingerprint>[0-9a-f]{16})")
FINGERPRINT = re.compile(r"[0-9a-f]{16}")
# A task as the tables print it where its env has several: "Hopper-v5 [hopper-medium.pkl]".
TASK_NAME = re.compile(r"(?P<env_id>.+?) \[(?P<dataset>.+)\]")
NO_DATASET = "no dataset record"  # the bracket of runs that name no dataset, beside some that do
STEPS_AXIS, UPDATES_AXIS = "environment steps", "updates"
SUCCESS_TAG = "eval/success_rate"
# Logged (value 1.0, at the global step of the first non-finite loss or return) by a script
# whose training diverged, before it exits.
DIVERGED_TAG = "charts/diverged"
METRICS = ("iqm", "mean", "median", "optimality_gap")
METRIC_LABELS = {
    "iqm": "IQM",
    "mean": "mean",
    "median": "median",
    "optimality_gap": "optimality gap",
}
CONFIDENCE = 0.95
# Bands drawn in plots need fewer reps than the reported intervals: rliable uses 2,000 for
# profiles. Curve bands cost reps x seeds x points each, and 500 reps place a 2.5% quantile
# within about 0.7 percentage points of its level: finer than a plot shows.
BAND_REPS = 2_000
CURVE_REPS = 500
REPS_BLOCK = 2_500
SMOOTH_EPISODES = 50
LAST_N = 100
SEED_MAX = 2**32 - 1  # np.random.seed's range, which the scripts' --seed shares
CURVE_POINTS = 100
PROFILE_POINTS = 101
FEW_RUNS = 3
CSV_COLUMNS = ("env_id", "algorithm", "seed", "score")
EVENT_FILE_PREFIX = "events.out.tfevents."
RECORD_HEADER, RECORD_CRC = struct.Struct("<QI"), struct.Struct("<I")
# CleanRL's run folder; a --load-model re-evaluation adds "-eval" to it.
CLEANRL_NAME = re.compile(
    r"^(?P<env_id>.+?)__(?P<algorithm>.+)__(?P<seed>-?\d+)__(?P<time>\d+)(?P<eval>-eval)?$"
)
# SB3's `{tb_log_name}_{n}` below `tensorboard_log`; n counts runs of that name (1, 2, ...).
SB3_NAME = re.compile(r"^(?P<algorithm>.+)_(?P<seed>\d+)$")
# Gymnasium's "module:EnvId" imports module, then makes EnvId: the prefix names no other task.
MODULE_PREFIX = re.compile(r"^[A-Za-z_][\w.]*:")
# Every file eval_stats writes in --out (plot names come from file_safe): what a later call
# into the same folder may remove, and all it may remove.
OUTPUT_NAME = re.compile(
    r"stats\.json|scores\.csv|(?:interval_estimates(?:_[\w.-]+)?|learning_curves_[\w.-]+"
    r"|performance_profile|probability_of_improvement)\.png"
)


# ---------------------------------------------------------------------------------------
# Finding runs. A run folder is named after CleanRL's layout (its subfolders belong to it),
# or holds event files and is named after SB3's layout, or matches --pattern.


@dataclass
class RunFolder:
    path: Path
    env_id: str
    algorithm: str
    seed: int
    reevaluation: bool


def task_id(env_id: str) -> str:
    """The env id without a Gymnasium module prefix: envs:WindyGrid-v0 is WindyGrid-v0."""
    return MODULE_PREFIX.sub("", env_id, count=1)


def holds_event_files(folder: Path) -> bool:
    try:
        return any(name.startswith(EVENT_FILE_PREFIX) for name in os.listdir(folder))
    except OSError:
        return False


def outside_runs(folder: Path) -> Path:
    """The folder itself, or the parent of the outermost run folder that holds it."""
    for ancestor in [folder, *folder.parents]:
        if CLEANRL_NAME.match(ancestor.name) or holds_event_files(ancestor):
            folder = ancestor.parent
    return folder


def default_out(inputs: Sequence[str]) -> Path:
    folders = [
        os.path.abspath(p if os.path.isdir(p) else os.path.dirname(p) or ".") for p in inputs
    ]
    return outside_runs(Path(os.path.commonpath(folders))) / "_stats"


def earlier_outputs(out_dir: Path) -> list[Path]:
    """The files an earlier call wrote in out_dir, which this call replaces or removes: those
    named as eval_stats names its outputs. They are eval_stats' if its stats.json is, with
    eval_stats' keys; otherwise they are someone else's, and out_dir is refused."""
    named = []
    try:
        named = sorted(path for path in out_dir.iterdir() if OUTPUT_NAME.fullmatch(path.name))
        earlier = json.loads((out_dir / "stats.json").read_text()) if named else {}
    except (OSError, ValueError):  # no folder yet; or a stats.json that is not JSON
        earlier = {}
    if named and not (isinstance(earlier, dict) and {"groups", "settings"} <= earlier.keys()):
        raise SystemExit(
            f"error: --out {out_dir} holds {', '.join(path.name for path in named)}, which "
            "eval_stats did not write: choose a folder of its own"
        )
    return [path for path in named if path.is_file() and not path.is_symlink()]


def check_out(
    out_dir: Path, folders: Sequence[str] = (), tables: Sequence[Path] = ()
) -> list[Path]:
    """Refuse an --out that cannot be a statistics folder, before any work is done; return
    the files an earlier call wrote there."""
    existing = next(p for p in [out_dir, *out_dir.parents] if p.exists())
    if not existing.is_dir():
        raise SystemExit(f"error: --out {out_dir}: {existing} is a file, not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise SystemExit(f"error: --out {out_dir}: {existing} is not writable")
    if outside_runs(out_dir.absolute()) != out_dir.absolute():
        raise SystemExit(f"error: --out {out_dir} is inside a run folder: choose one beside it")
    for folder in folders:  # find_runs skips --out: it would find no runs there
        if os.path.realpath(folder) == os.path.realpath(out_dir):
            raise SystemExit(
                f"error: --out {out_dir} is the folder searched for runs: "
                f"choose one of its own, e.g. {Path(folder) / '_stats'}"
            )
    for table in tables:
        if os.path.realpath(table) == os.path.realpath(out_dir / "scores.csv"):
            raise SystemExit(
                f"error: --out {out_dir} would overwrite the score table {table} with its "
                "scores.csv: choose another --out"
            )
    return earlier_outputs(out_dir)


def compile_pattern(pattern: str, env_id: str | None, algorithm: str | None) -> re.Pattern:
    try:
        regex = re.compile(pattern)
    except re.error as error:
        raise SystemExit(f"error: --pattern is not a regular expression: {error}") from None
    given = {"env_id": env_id, "algorithm": algorithm, "seed": None}
    missing = [name for name, value in given.items() if not value and name not in regex.groupindex]
    if missing:
        groups = ", ".join(f"(?P<{name}>...)" for name in missing)
        raise SystemExit(
            f"error: --pattern has no named group {groups} (--env-id / --algorithm can stand in)"
        )
    return regex


def identify(path: Path, root: Path, pattern: re.Pattern | None) -> dict | None:
    """env_id, algorithm, seed (and whether a re-evaluation) from a folder's path, or None."""
    if pattern is not None:
        relative = path.relative_to(root).as_posix() if path != root else path.name
        match = pattern.fullmatch(relative)
        return None if match is None else {**match.groupdict(), "reevaluation": False}
    match = CLEANRL_NAME.match(path.name)
    if match:
        return {**match.groupdict(), "reevaluation": match["eval"] is not None}
    match = SB3_NAME.match(path.name)
    if match and holds_event_files(path):
        return {**match.groupdict(), "env_id": path.absolute().parent.name, "reevaluation": False}
    return None


def find_runs(
    folders: Sequence[str],
    out_dir: Path,
    pattern: re.Pattern | None = None,
    env_id: str | None = None,
    algorithm: str | None = None,
) -> list[RunFolder]:
    """Run folders below the given folders (a folder may itself be a run), out_dir excluded.

    Symlinked folders are followed; each real folder is visited once, so a link loop ends.
    """
    found: dict[str, RunFolder] = {}
    out_real = os.path.realpath(out_dir)
    for folder in folders:
        root = Path(folder)
        visited = set()
        for here, subfolders, _ in os.walk(root, followlinks=True):
            path, real = Path(here), os.path.realpath(here)
            if real in visited or real == out_real:
                subfolders.clear()
                continue
            visited.add(real)
            names = identify(path, root, pattern)
            if names is None:
                continue
            subfolders.clear()  # a run's subfolders belong to it (add_hparams writes one)
            try:
                seed = int(names["seed"])
            except ValueError:
                raise SystemExit(
                    f"error: --pattern: the seed of {path} is {names['seed']!r}, not an integer"
                ) from None
            found.setdefault(  # a folder given twice, or reached twice, counts once
                real,
                RunFolder(
                    path,
                    task_id(env_id or names["env_id"]),
                    algorithm or names["algorithm"],
                    seed,
                    names["reevaluation"],
                ),
            )
    if not found:
        layouts = "--pattern" if pattern else "ENV__EXP__SEED__TIME (CleanRL) or NAME_N (SB3)"
        raise SystemExit(f"error: no run folders matching {layouts} in {', '.join(folders)}")
    return sorted(found.values(), key=lambda run: str(run.path))


def split_inputs(inputs: Sequence[str]) -> tuple[list[str], list[Path]]:
    """Folders to search and CSV score tables; one error line for anything else."""
    folders, tables = [], []
    for item in inputs:
        path = Path(item)
        if path.is_dir():
            folders.append(item)
        elif path.is_file() and path.suffix.lower() == ".csv":
            tables.append(path)
        elif path.exists():
            raise SystemExit(f"error: {item} is neither a runs folder nor a .csv score table")
        else:
            raise SystemExit(f"error: {item} does not exist")
    return folders, tables


# ---------------------------------------------------------------------------------------
# Reading event files. TensorBoard's own loader checks each record's CRC-32C in pure Python
# and its accumulator keeps a reservoir sample; this reader checks every record with the
# crc32c package (C) and keeps every scalar. A TFRecord is: uint64 length, masked CRC-32C of
# the length, payload, masked CRC-32C of the payload.


class CorruptEventFile(ValueError):
    """An event file whose bytes fail a checksum or do not decode."""


def masked_crc32c(data: bytes) -> int:
    """TFRecord's masked CRC-32C (Castagnoli)."""
    crc = crc32c.crc32c(data)
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def read_event_records(path: Path) -> tuple[list[bytes], bool]:
    """Payloads of the complete records of an event file, and whether the last was cut short.

    A run killed mid-write leaves a partial last record, a machine that crashed perhaps zeros
    after the last complete one: either is dropped and reported, not an error. A checksum that
    fails anywhere else raises CorruptEventFile.
    """
    buffer = path.read_bytes()
    payloads, position = [], 0
    while len(buffer) - position >= 12:
        length, length_crc = RECORD_HEADER.unpack_from(buffer, position)
        # A garbage length is the usual sign of a file that is not an event file at all.
        if masked_crc32c(buffer[position : position + 8]) != length_crc:
            if not buffer[position:].strip(b"\0"):
                break  # zeros where a crash left allocated blocks unwritten: cut short too
            raise CorruptEventFile(
                f"{path.name}: the record length at byte {position} fails its checksum"
            )
        end = position + 12 + length
        if end + 4 > len(buffer):
            break
        payload = buffer[position + 12 : end]
        if masked_crc32c(payload) != RECORD_CRC.unpack_from(buffer, end)[0]:
            raise CorruptEventFile(f"{path.name}: the record at byte {position} fails its checksum")
        payloads.append(payload)
        position = end + 4
    return payloads, position != len(buffer)


def scalar_value(value) -> float | None:
    """The number in a Summary.Value: simple_value (PyTorch) or a scalar tensor (TF 2)."""
    kind = value.WhichOneof("value")
    if kind == "simple_value":
        return value.simple_value
    # A text summary (add_text) is a tensor of strings: never a number.
    if kind == "tensor" and value.metadata.plugin_data.plugin_name != "text":
        # Imported here: TensorBoard's TensorFlow stub takes 0.1 s to load, PyTorch logs need none.
        from tensorboard.util import tensor_util

        array = tensor_util.make_ndarray(value.tensor)
        if array.size == 1 and array.dtype.kind in "biuf":
            return float(array.reshape(()))
    return None  # images, histograms, text


def text_value(value) -> str | None:
    """The string of a text summary (SummaryWriter.add_text's tensor of one string), or None."""
    if value.metadata.plugin_data.plugin_name != "text" or len(value.tensor.string_val) != 1:
        return None
    return value.tensor.string_val[0].decode("utf-8", errors="replace")


@dataclass
class RunLog:
    scalars: dict[str, tuple[np.ndarray, np.ndarray]]
    """tag -> (steps, values), ordered by step"""
    texts: dict[str, list[str]]
    """tag (without add_text's "/text_summary") -> the texts logged under it, in order"""


def read_run(run_dir: Path, notes: list[str]) -> RunLog:
    """Every scalar and text summary of a run; notes on cut files.

    Only event files directly in the run folder are read: SummaryWriter.add_hparams writes a
    subfolder that repeats the run's metrics.
    """
    files = sorted(p for p in run_dir.iterdir() if p.name.startswith(EVENT_FILE_PREFIX))
    if not files:
        raise LookupError(f"no {EVENT_FILE_PREFIX}* file")
    steps: dict[str, list[int]] = {}
    values: dict[str, list[float]] = {}
    texts: dict[str, list[str]] = {}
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
                    continue
                text = text_value(value)
                if text is not None:
                    texts.setdefault(value.tag.removesuffix("/text_summary"), []).append(text)
    scalars = {}
    for tag, tag_steps in steps.items():
        # A stable sort keeps the logged order of equal steps (a resumed run's files in order).
        order = np.argsort(np.array(tag_steps), kind="stable")
        scalars[tag] = (np.array(tag_steps)[order], np.array(values[tag], dtype=np.float64)[order])
    return RunLog(scalars, texts)


def read_run_scalars(run_dir: Path, notes: list[str]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Every scalar of a run as tag -> (steps, values) ordered by step; notes on cut files."""
    return read_run(run_dir, notes).scalars


def dataset_record(texts: dict[str, list[str]]) -> tuple[str, str] | None:
    """(name, fingerprint) of the dataset an offline run learnt from, from its text summary
    `dataset`; None for a run without one (an online run, or an offline run older than the
    record; the Decision Transformer's older `NAME: SUMMARY` text is not one). LookupError for a
    run whose event files name two different datasets."""
    records = {}
    for text in texts.get(DATASET_TEXT, []):
        match = DATASET_RECORD.fullmatch(text)
        if match:
            records.setdefault(match["fingerprint"], match["name"])
    if len(records) > 1:
        named = ", ".join(f"{name} (sha256:{fp})" for fp, name in records.items())
        raise LookupError(f"its event files name {len(records)} datasets: {named}")
    return next(((name, fp) for fp, name in records.items()), None)


# ---------------------------------------------------------------------------------------
# Scores of runs


@dataclass
class ScoredRun:
    env_id: str
    algorithm: str
    seed: int
    origin: str
    """the run folder, or the score table and its line"""
    score: float
    tag: str
    """the tag the score came from"""
    success_rate: float | None = None
    curve: tuple[np.ndarray, np.ndarray] | None = None
    """(steps, values) of the learning curve"""
    curve_tag: str = TRAIN_TAG
    """the tag of its learning curve; "" for a score table's row, which has none"""
    unfinished: bool = False
    """it has no final evaluation, or its event file was cut short (killed, partial)"""
    diverged: bool = False
    """scored at its task's random score: its training diverged (NaN)"""
    dataset: str | None = None
    """the data an offline run learnt from, as it named it (--dataset); a score table's name"""
    fingerprint: str | None = None
    """16 hex digits of the data's sha256: the same content under any name has the same"""
    env_only: bool = False
    """a score table's row that names only its env id: it joins the env's one task"""
    task: str = ""
    """what it is grouped under: its env id, and its dataset where the env has several (set by
    name_tasks; until then the env id)"""

    def __post_init__(self):
        self.task = self.task or self.env_id


def run_score(
    scalars: dict, tag: str | None, score: str = "auto", last_n: int = LAST_N
) -> tuple[float, str]:
    """A run's score (NaN or infinite where it diverged) and the tag it came from; LookupError
    with the reason when it has none."""
    candidates = [tag] if tag else [EVAL_TAG, TRAIN_TAG, GREEDY_TAG]
    for name in candidates:
        if name not in scalars:
            continue
        steps, values = scalars[name]
        if score == "auto":
            # This project's evaluation is one block of episodes (step = episode index): all
            # of it counts. Training returns drift as the agent learns: only the latest count.
            # Other tags (SB3's eval/mean_reward, charts/expected_return, an offline run's
            # charts/greedy_return) log one value per evaluation: the last is the latest policy's.
            score = {EVAL_TAG: "mean", TRAIN_TAG: "last-n"}.get(name, "last-eval")
        if score == "mean":
            result = values.mean()
        elif score == "last-n":
            result = values[-last_n:].mean()
        elif score == "max":
            result = values.max()
        else:
            result = values[steps == steps[-1]].mean()
        return float(result), name
    raise LookupError(f"no {' or '.join(candidates)} scalars")


def collect_runs(
    folders: Sequence[RunFolder],
    tag: str | None = None,
    score: str = "auto",
    last_n: int = LAST_N,
    include_eval_runs: bool = False,
    include_unfinished_runs: bool = False,
    references: dict[str, tuple[float, float]] = BUILTIN_REFERENCES,
    skip_diverged_runs: bool = False,
) -> tuple[list[ScoredRun], list[dict], list[str]]:
    """Score every run; runs without a score are listed as skipped with the reason.

    Unfinished runs are skipped (`"unfinished": CAUSE`) unless include_unfinished_runs scores
    them from what they logged, marked: without --tag, a run without eval/episodic_return never
    reached its final evaluation (killed, or still going) and its training returns come from an
    earlier, weaker policy (an offline run's from its last interval evaluation,
    charts/greedy_return); whatever the tag, a run whose event file was cut short (killed
    mid-write) may lack the end of what it logged (8 of its 10 evaluation episodes).

    An offline run carries the dataset its text summary names (dataset, fingerprint), which
    name_tasks makes part of its task; its learning curve is charts/greedy_return against
    updates, where an online run's is charts/episodic_return against environment steps.

    A diverged run (it logs charts/diverged, or its score is NaN or infinite) is a failure,
    scored at its task's random score and marked; it is skipped (`"diverged": True`) where the
    task has no random score, or with skip_diverged_runs."""
    runs, skipped, notes, tags_seen = [], [], [], set()
    for folder in folders:
        if folder.reevaluation and not include_eval_runs:
            reason = (
                "a re-evaluation (--load-model), not a training run; --include-eval-runs counts it"
            )
            skipped.append({"run_dir": str(folder.path), "reason": reason})
            continue
        cuts = []  # a note for each of the run's event files that was cut short
        try:
            log = read_run(folder.path, cuts)
            scalars, record = log.scalars, dataset_record(log.texts)
            tags_seen |= set(scalars)
            if DIVERGED_TAG in scalars:  # whatever else it logs (NaN, returns of a policy)
                value, source = math.nan, DIVERGED_TAG
            else:
                value, source = run_score(scalars, tag, score, last_n)
        except CorruptEventFile as error:
            skipped.append({"run_dir": str(folder.path), "reason": f"corrupt event file: {error}"})
            continue
        except OSError as error:
            skipped.append({"run_dir": str(folder.path), "reason": f"unreadable: {error}"})
            continue
        except LookupError as error:
            skipped.append({"run_dir": str(folder.path), "reason": str(error.args[0])})
            continue
        finally:
            notes += cuts  # whatever becomes of the run
        diverged = not math.isfinite(value)
        if diverged:  # a policy that outputs NaN is no better than a random one
            divergence = (
                f"diverged at global_step={scalars[DIVERGED_TAG][0][0]} ({DIVERGED_TAG})"
                if source == DIVERGED_TAG
                else f"diverged: its score from {source} is {value}"
            )
            env_id = folder.env_id
            if env_id not in references:
                why = (
                    f"{env_id} has no random score to count it at (give --random-score "
                    f"{env_id}=X and --expert-score {env_id}=Y)"
                )
            elif skip_diverged_runs:
                why = "--skip-diverged-runs"
            else:
                why, value = None, references[env_id][0]
            if why:
                skipped.append(
                    {
                        "run_dir": str(folder.path),
                        "reason": f"{divergence}, left out: {why}",
                        "diverged": True,
                        "env_id": env_id,
                        "algorithm": folder.algorithm,
                        "fingerprint": record and record[1],  # its task, for its row's count
                    }
                )
                continue
        no_evaluation = not tag and source in (TRAIN_TAG, GREEDY_TAG)
        unfinished = not diverged and (no_evaluation or bool(cuts))
        if unfinished and not include_unfinished_runs:
            if no_evaluation:
                cause = f"no {EVAL_TAG}: killed or partial?"
                reason = f"unfinished: no {EVAL_TAG} (killed or partial?)"
            else:
                cause = "an event file cut short: killed mid-write?"
                reason = "unfinished: " + "; ".join(cuts)
            skipped.append({"run_dir": str(folder.path), "reason": reason, "unfinished": cause})
            continue
        success = None if diverged else scalars.get(SUCCESS_TAG)
        # The evaluation block is indexed by episode, not env step: curves come from training,
        # or for an offline run, which has no training episodes, its interval evaluations.
        if tag in (None, EVAL_TAG):
            curve_tag = TRAIN_TAG if record is None else GREEDY_TAG
        else:
            curve_tag = tag
        curve = scalars.get(curve_tag)
        if curve is not None:  # a diverged run's last returns may be NaN: its finite points
            finite = np.isfinite(curve[1])
            curve = (curve[0][finite], curve[1][finite]) if finite.any() else None
        runs.append(
            ScoredRun(
                env_id=folder.env_id,
                algorithm=folder.algorithm,
                seed=folder.seed,
                origin=str(folder.path),
                score=value,
                tag=source,
                success_rate=None if success is None else float(success[1][-1]),
                curve=curve,
                curve_tag=curve_tag,
                unfinished=unfinished,
                diverged=diverged,
                dataset=record and record[0],
                fingerprint=record and record[1],
            )
        )
    if tag and tags_seen and tag not in tags_seen:
        shown = ", ".join(sorted(tags_seen)[:12]) + (", ..." if len(tags_seen) > 12 else "")
        raise SystemExit(f"error: no run logs --tag {tag}; the runs log: {shown}")
    # Runs included for a cut file are named by its note; these lack the final evaluation.
    for source, scored_from in (
        (TRAIN_TAG, "their training returns"),
        (GREEDY_TAG, "their last interval evaluation (offline runs)"),
    ):
        included = [r.origin for r in runs if r.unfinished and not tag and r.tag == source]
        if included:
            notes.append(
                f"{len(included)} unfinished runs (no {EVAL_TAG}: killed or partial?) are scored "
                f"from {scored_from}, {source}, an earlier policy than a final evaluation: "
                + ", ".join(included)
            )
    return runs, skipped, notes


def table_text(path: Path) -> str:
    """A score table's text as spreadsheets save it: UTF-8 with or without a byte-order mark,
    or UTF-16 with one (Excel's "Unicode Text"); one error line for any other encoding."""
    try:
        data = path.read_bytes()
    except OSError as error:
        raise SystemExit(f"error: {path}: cannot read it ({error.strerror or error})") from None
    encoding = "utf-16" if data[:2] in (b"\xff\xfe", b"\xfe\xff") else "utf-8-sig"
    try:
        return data.decode(encoding)
    except UnicodeDecodeError as error:
        line = data.count(b"\n", 0, error.start) + 1
        raise SystemExit(
            f"error: {path}: not {encoding.removesuffix('-sig').upper()} text (byte "
            f"{data[error.start]:#04x} on line {line}): save it as CSV UTF-8"
        ) from None


def table_dialect(text: str) -> tuple[str, bool]:
    """The delimiter of a score table and whether a line precedes its header: Excel's `sep=;`
    line names it; otherwise it is the one of `,` `;` tab that splits the header into the most
    of CSV_COLUMNS (European Excel writes `;`, Unicode Text tabs), then into the most cells."""
    first = text.split("\n", 1)[0].strip()
    if re.fullmatch(r"sep=.", first):
        return first[-1], True

    def fit(delimiter):
        header = [cell.strip() for cell in next(csv.reader([first], delimiter=delimiter), [])]
        return len(set(header) & set(CSV_COLUMNS)), len(header)

    return max([",", ";", "\t"], key=fit), False


def read_score_table(path: Path, env_id: str | None, algorithm: str | None) -> list[ScoredRun]:
    """Runs from a CSV with columns env_id, algorithm, seed, score (constants may stand in).

    The env_id cell may name a task as the tables print it, `ENV [DATASET]`; columns dataset
    and fingerprint (as scores.csv writes them) name the data too. A row that names only an env
    id joins the env's one task (name_tasks).

    As spreadsheets save them too: a byte-order mark, CRLF line ends, `;` or tab delimiters
    (with either, a decimal comma: 1,5), Excel's `sep=` line, quoted or padded headers and
    empty rows (`;;;`) at the end.
    """
    text = table_text(path)
    delimiter, sep_line = table_dialect(text)
    source = io.StringIO(text, newline="")  # newline="": the csv module reads the line ends
    if sep_line:
        source.readline()
    reader = csv.reader(source, delimiter=delimiter)
    try:
        header = [cell.strip() for cell in next(reader, [])]
        rows = [(sep_line + reader.line_num, row) for row in reader if any(map(str.strip, row))]
    except csv.Error as error:
        raise SystemExit(f"error: {path}: cannot read it as a CSV table ({error})") from None
    given = {"env_id": env_id, "algorithm": algorithm}
    missing = [c for c in CSV_COLUMNS if c not in header and given.get(c) is None]
    if not rows:
        raise SystemExit(f"error: {path}: no rows (a header {','.join(CSV_COLUMNS)} and scores)")
    if missing:
        shown = ", ".join(header[:8]) + (", ..." if len(header) > 8 else "")
        raise SystemExit(
            f"error: {path}: no column {', '.join(missing)} (needs {', '.join(CSV_COLUMNS)}; "
            f"its header, split at {delimiter!r}: {shown})"
        )
    runs = []
    for line, row in rows:
        if any(cell.strip() for cell in row[len(header) :]):  # 1,5 in a table split at ","?
            raise SystemExit(
                f"error: {path} line {line}: {len(row)} cells under a header of {len(header)} "
                f"(split at {delimiter!r}; a decimal comma needs ';' or tabs)"
            )
        cells = dict(zip(header, (cell.strip() for cell in row), strict=False))
        values = {c: given.get(c) or cells.get(c, "") for c in CSV_COLUMNS}
        named = TASK_NAME.fullmatch(values["env_id"])  # "Hopper-v5 [hopper-medium.pkl]"
        values["env_id"] = task_id(named["env_id"] if named else values["env_id"])
        dataset = cells.get("dataset") or (named and named["dataset"]) or None
        fingerprint = cells.get("fingerprint") or None
        if fingerprint is not None and not FINGERPRINT.fullmatch(fingerprint):
            raise SystemExit(
                f"error: {path} line {line}: a fingerprint is 16 lowercase hex digits, got "
                f"{fingerprint!r}"
            )
        score_text = values["score"]
        if delimiter != "," and re.fullmatch(r"[-+]?\d*,\d+", score_text):
            score_text = score_text.replace(",", ".")  # the decimal comma of `;` and tabs
        try:
            seed, value = int(values["seed"]), float(score_text)
        except ValueError:
            value = math.nan
        if not (values["env_id"] and values["algorithm"] and math.isfinite(value)):
            raise SystemExit(
                f"error: {path} line {line}: needs an env_id, an algorithm, an integer seed "
                f"and a finite score, got {','.join(values.values())}"
            )
        origin = f"{path} line {line}"
        runs.append(
            ScoredRun(
                values["env_id"],
                values["algorithm"],
                seed,
                origin,
                value,
                cells.get("tag", ""),
                curve_tag="",
                # scores.csv's own marks: read back, it says what it held
                unfinished=cells.get("unfinished") == "1",
                diverged=cells.get("diverged") == "1",
                dataset=None if dataset == NO_DATASET else dataset,
                fingerprint=fingerprint,
                env_only=not (named or dataset or fingerprint),
            )
        )
    return runs


# ---------------------------------------------------------------------------------------
# Tasks: an env id, and the dataset an offline run learnt from. Two datasets are two tasks,
# however the runs are named; one content under two names is one.


def basename(name: str) -> str:
    """The last part of a dataset's path or Minari id: hopper-medium.pkl, medium-v0."""
    return re.split(r"[/\\]", name.rstrip("/\\"))[-1] or name


def dataset_labels(names: dict[str, set[str]]) -> dict[str, str]:
    """What a task name says of each of an env's datasets (fingerprint -> its names): the base
    name of the file or Minari id (of the first name, where one content has several), and
    where two contents share one, the first digits of the fingerprint that tell them apart."""
    bases = {fingerprint: min(map(basename, named)) for fingerprint, named in names.items()}
    labels = {}
    for fingerprint, base in bases.items():
        rivals = [other for other, other_base in bases.items() if other_base == base]
        if len(rivals) == 1:
            labels[fingerprint] = base
            continue
        digits = next(n for n in range(8, 17) if len({r[:n] for r in rivals}) == len(rivals))
        labels[fingerprint] = f"{base} sha256:{fingerprint[:digits]}"
    return labels


def describe_dataset(dataset: dict) -> str:
    """A dataset as the tables and notes show it, its names joined by = and its fingerprint:
    /data/hopper-medium.pkl (sha256:0123456789abcdef)."""
    shown = " = ".join(dataset["names"])
    return shown if dataset["sha256"] is None else f"{shown} (sha256:{dataset['sha256']})"


def task_label(run: ScoredRun, names: dict[str, set[str]], labels: dict[str, str]) -> str:
    """The bracket of a run's task where its env has several: its dataset's label, NO_DATASET,
    or for a score table's row without a fingerprint, the label of the dataset it names (as
    printed, by a name, or by a base name), or else the name itself. LookupError where the
    name fits two datasets."""
    if run.fingerprint:
        return labels[run.fingerprint]
    if run.dataset is None:
        return NO_DATASET
    matches = sorted(
        label
        for fingerprint, label in labels.items()
        if run.dataset in {label, *names[fingerprint], *map(basename, names[fingerprint])}
    )
    if len(matches) > 1:
        raise LookupError(matches)
    return matches[0] if matches else run.dataset  # a dataset no run here learnt from


def name_tasks(runs: Sequence[ScoredRun]) -> tuple[list[str], dict[str, dict | None]]:
    """Set each run's task from its env id and its dataset; return notes saying how, and each
    task's dataset ({"names": [...], "sha256": fingerprint or None}, or None).

    An env whose runs share one dataset (or name none) is one task, named by its env id.
    Otherwise each dataset is a task of its own, `ENV [LABEL]` (dataset_labels, task_label),
    and the runs that name none are `ENV [no dataset record]`. A score table's row that names
    only the env id joins the env's one task, and is an error where the env has several: it
    would be a guess.
    """
    notes, datasets = [], {}
    for env_id in sorted({run.env_id for run in runs}):
        of_env = [run for run in runs if run.env_id == env_id]
        names: dict[str, set[str]] = {}
        for run in of_env:
            if run.fingerprint:
                names.setdefault(run.fingerprint, set()).add(run.dataset or run.fingerprint)
        labels = dataset_labels(names)
        labelled, env_only = [], [run for run in of_env if run.env_only]
        for run in of_env:
            if run.env_only:
                continue
            try:
                labelled.append((run, task_label(run, names, labels)))
            except LookupError as error:
                raise SystemExit(
                    f"error: {run.origin}: dataset {run.dataset} could be "
                    + " or ".join(f"{env_id} [{label}]" for label in error.args[0])
                    + ": write the task it means as the tables print it"
                ) from None
        found = sorted({label for _, label in labelled}) or [NO_DATASET]
        if env_only and len(found) > 1:
            raise SystemExit(
                f"error: {env_only[0].origin}: {env_id} could be "
                + " or ".join(f"{env_id} [{label}]" for label in found)
                + ": write the task it means in its env_id cell, as the tables print it"
            )
        several = len(found) > 1
        task_of = {label: f"{env_id} [{label}]" if several else env_id for label in found}
        for run, label in labelled + [(run, found[0]) for run in env_only]:
            run.task = task_of[label]
        fingerprint_of = {label: fingerprint for fingerprint, label in labels.items()}
        for label, task in task_of.items():
            fingerprint = fingerprint_of.get(label)
            named = sorted(names[fingerprint]) if fingerprint else [label]
            datasets[task] = (
                None if label == NO_DATASET else {"names": named, "sha256": fingerprint}
            )

        # What was named, and how: a reader must be able to tell which data each row learnt from.
        if several:
            parts = [
                f"{task} is {describe_dataset(datasets[task])}"
                if datasets[task]
                else f"{task} holds the runs that name none (online runs, or older offline runs)"
                for task in task_of.values()
            ]
            notes.append(
                f"{env_id}: its runs learnt from different data, each dataset a task of its own "
                "(runs on different data never pool): " + "; ".join(parts)
            )
        elif datasets[env_id]:
            shown = describe_dataset(datasets[env_id])
            notes.append(f"{env_id}: every run learnt from one dataset, {shown}")
            if env_only:
                notes.append(
                    f"{len(env_only)} score-table row{'s' if len(env_only) > 1 else ''} naming "
                    f"only {env_id} joined its one task, on {shown}: "
                    + ", ".join(run.origin for run in env_only)
                )
        for fingerprint, named in names.items():
            if len(named) > 1:
                notes.append(
                    f"{task_of[labels[fingerprint]]}: one dataset under {len(named)} names (the "
                    f"same sha256:{fingerprint}), one task: {', '.join(sorted(named))}"
                )
    return notes, datasets


def duplicate_seed_notes(runs: Sequence[ScoredRun]) -> list[str]:
    """A warning for each group that holds a seed twice (a copy, or a re-evaluation)."""
    origins: dict[tuple[str, str, int], list[str]] = {}
    for run in runs:
        origins.setdefault((run.task, run.algorithm, run.seed), []).append(run.origin)
    return [
        f"warning: {task} / {algorithm} holds seed {seed} {len(where)} times: " + ", ".join(where)
        for (task, algorithm, seed), where in sorted(origins.items())
        if len(where) > 1
    ]


def parse_references(
    random_flags: Sequence[str], expert_flags: Sequence[str]
) -> dict[str, tuple[float, float]]:
    """Built-in references updated by ENV=VALUE flags."""
    references = {env: list(pair) for env, pair in BUILTIN_REFERENCES.items()}
    for flags, slot, flag in (
        (random_flags, 0, "--random-score"),
        (expert_flags, 1, "--expert-score"),
    ):
        for item in flags:
            env_id, _, text = item.partition("=")  # split at the first "=": values may be negative
            env_id = task_id(env_id)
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


def bootstrap_all(
    estimates: Sequence[tuple[Sequence[Hashable], Callable[[list[np.ndarray]], np.ndarray]]],
    sizes: dict[Hashable, int],
    reps: int,
    rngs: dict[Hashable, np.random.Generator],
) -> list[tuple[np.ndarray, np.ndarray | None, np.ndarray | None]]:
    """Point estimates and stratified percentile bootstrap intervals of several statistics.

    Each estimate names its strata (keys of sizes: one algorithm's runs on one task) and maps
    one (r, n_i) counts matrix per stratum to an array with r rows. A stratum's counts are
    drawn once per block of reps, from its own generator, and shared by every estimate over
    it (its group, its algorithm's aggregate, the pairs that hold it): each estimate is still
    resampled stratum by stratum, and adding a run to one group changes no other group's
    draws. The interval is None when every stratum of an estimate has a single run.
    """
    points = [
        statistic([np.ones((1, sizes[k]), np.int64) for k in keys])[0]
        for keys, statistic in estimates
    ]
    varying = [i for i, (keys, _) in enumerate(estimates) if max(sizes[k] for k in keys) > 1]
    needed = [k for k in sizes if any(k in estimates[i][0] for i in varying)]
    draws: dict[int, list[np.ndarray]] = {i: [] for i in varying}
    # Blocks of reps keep the working arrays in cache: about twice as fast as one block.
    for done in range(0, reps, REPS_BLOCK):
        block = {
            k: resample_counts(rngs[k], sizes[k], min(REPS_BLOCK, reps - done)) for k in needed
        }
        for i in varying:
            keys, statistic = estimates[i]
            draws[i].append(statistic([block[k] for k in keys]))
    results = []
    for i, point in enumerate(points):
        if i in draws:
            results.append((point, *percentile_interval(np.concatenate(draws[i]))))
        else:
            results.append((point, None, None))
    return results


def percentile_interval(draws: np.ndarray) -> np.ndarray:
    """The central CONFIDENCE interval of each column: np.percentile's linear method, from one
    sort, which is 2.5 times faster than its partitions at 50,000 reps."""
    tail = (1 - CONFIDENCE) / 2
    ordered = np.sort(draws, axis=0)
    position = np.array([tail, 1 - tail]) * (len(draws) - 1)
    below = np.floor(position).astype(int)
    above = np.minimum(below + 1, len(draws) - 1)
    weight = (position - below).reshape(-1, *[1] * (draws.ndim - 1))
    return ordered[below] + weight * (ordered[above] - ordered[below])


def bootstrap(
    statistic: Callable[[list[np.ndarray]], np.ndarray],
    sizes: Sequence[int],
    reps: int,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """One statistic over strata of the given sizes, all drawn from one generator."""
    strata = range(len(sizes))
    (result,) = bootstrap_all(
        [(strata, statistic)],
        dict(zip(strata, sizes, strict=True)),
        reps,
        dict.fromkeys(strata, rng),
    )
    return result


def weighted_mean(values: np.ndarray, weights: np.ndarray, total: int) -> np.ndarray:
    """sum(weights * values) / total over the runs axis: values (n, ...), weights (r, n, ...).

    Centred on the first value so that equal values give exactly that value in every rep
    (a zero-width interval), whatever order the floating-point sum takes.
    """
    reference = values[0]
    centred = values - reference
    # A matrix product (BLAS) for (r, n) weights: several times faster than multiply and sum.
    sums = (
        weights @ centred if weights.ndim == 2 else np.einsum("rn...,n...->r...", weights, centred)
    )
    return reference + sums / total


def positional_mean(
    values: np.ndarray, counts: np.ndarray, low: int, high: int, cumulative=None
) -> np.ndarray:
    """Mean of positions [low, high) of each sorted resample, from sorted values and counts.

    Copy k of the j-th smallest value sits at position cum_{j-1} + k of the sorted resample,
    so clipping the cumulative counts to [low, high) gives each value's weight without sorting
    any resample. IQM: positions [n/4, n - n/4) (scipy's trim_mean(0.25)); median: the middle.
    """
    if cumulative is None:
        cumulative = np.cumsum(counts, axis=1)
    weights = np.clip(cumulative, low, high) - np.clip(cumulative - counts, low, high)
    return weighted_mean(values, weights, high - low)


def iqm_of_sorted(values: np.ndarray, counts: np.ndarray, cumulative=None) -> np.ndarray:
    cut = int(0.25 * len(values))  # trim_mean's int(proportiontocut * n)
    return positional_mean(values, counts, cut, len(values) - cut, cumulative)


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
    if len(task_scores) == 1:  # already sorted
        pooled, pooled_counts = task_scores[0], counts[0]
    else:
        pooled = np.concatenate(task_scores)
        order = np.argsort(pooled, kind="stable")
        pooled, pooled_counts = pooled[order], np.concatenate(counts, axis=1)[:, order]
    cumulative = np.cumsum(pooled_counts, axis=1)
    iqm = iqm_of_sorted(pooled, pooled_counts, cumulative)
    if len(task_scores) == 1:
        n = len(pooled)
        median = positional_mean(pooled, pooled_counts, (n - 1) // 2, n // 2 + 1, cumulative)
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


def metric_entries(result: tuple) -> tuple[dict, bool]:
    """The four metrics as point and interval, and whether the interval is degenerate."""
    point, low, high = result
    degenerate = low is None
    metrics = {
        name: estimate(point[i], None if degenerate else low[i], None if degenerate else high[i])
        for i, name in enumerate(METRICS)
    }
    return metrics, degenerate


def analyse(
    runs: Sequence[ScoredRun],
    references: dict,
    reps: int,
    seed: int,
    tau: tuple[float, float] | None = None,
    skipped: Sequence[dict] = (),
) -> tuple[dict, list[str]]:
    """Everything stats.json holds (groups, aggregate, improvement, profile), and notes; a
    group's row counts the diverged runs that skipped holds for want of a random score.

    Groups are (task, algorithm): each run's task is named first (name_tasks, which sets
    run.task), so runs on different datasets never pool. References go by env id."""
    notes, datasets = name_tasks(runs)
    env_of = {run.task: run.env_id for run in runs}
    # A left-out run's task: the one of the scored runs from event files on its data.
    task_of = {(run.env_id, run.fingerprint): run.task for run in runs if run.curve_tag}
    left_out = Counter(
        (task_of.get((entry["env_id"], entry["fingerprint"]), entry["env_id"]), entry["algorithm"])
        for entry in skipped
        if entry.get("diverged") and entry["env_id"] not in references
    )
    members: dict[tuple[str, str], list[ScoredRun]] = {}
    for run in sorted(runs, key=lambda r: (r.task, r.algorithm)):
        members.setdefault((run.task, run.algorithm), []).append(run)
    # Sorted scores: the statistics take each stratum's runs in ascending order.
    scores = {key: np.sort([run.score for run in group]) for key, group in members.items()}
    algorithms = sorted({algorithm for _, algorithm in scores})
    # Normalising is affine: it keeps each stratum's order (or reverses it, if expert < random,
    # which the symmetric IQM and median do not mind), so the raw scores' counts serve.
    task_references = {
        task: references[env_id] for task, env_id in env_of.items() if env_id in references
    }
    normalised = {
        key: normalise(x, task_references[key[0]])
        for key, x in scores.items()
        if key[0] in task_references
    }
    aggregated = {
        algorithm: [task for task, alg in normalised if alg == algorithm]
        for algorithm in algorithms
        if any(alg == algorithm for _, alg in normalised)
    }
    pairs = [
        (first, second, [task for task, alg in scores if alg == first and (task, second) in scores])
        for i, first in enumerate(algorithms)
        for second in algorithms[i + 1 :]
    ]
    pairs = [pair for pair in pairs if pair[2]]

    # Every interval in one joint bootstrap: groups, then aggregates, then pairs.
    estimates = []
    for key, x in scores.items():
        gamma = task_references[key[0]][1] if key[0] in task_references else None
        estimates.append(([key], lambda c, x=x, g=gamma: summary_metrics([x], c, g)))
    for algorithm, covered in aggregated.items():
        task_scores = [normalised[task, algorithm] for task in covered]
        strata = [(task, algorithm) for task in covered]
        estimates.append((strata, lambda c, ts=task_scores: summary_metrics(ts, c, 100.0)))
    for first, second, shared in pairs:
        xs, ys = [scores[task, first] for task in shared], [scores[task, second] for task in shared]
        strata = [(task, first) for task in shared] + [(task, second) for task in shared]
        estimates.append((strata, lambda c, xs=xs, ys=ys: improvement_probability(xs, ys, c)))
    sizes = {key: len(x) for key, x in scores.items()}
    rngs = {key: rng_for(seed, *key) for key in scores}
    results = iter(bootstrap_all(estimates, sizes, reps, rngs))

    groups = []
    for (task, algorithm), x in scores.items():
        metrics, degenerate = metric_entries(next(results))
        group_runs = members[task, algorithm]
        n_diverged = sum(run.diverged for run in group_runs)
        rates = [r.success_rate for r in group_runs if r.success_rate is not None]
        if rates:  # where the others log a success rate, a diverged run's is 0
            rates += [0.0] * n_diverged
        groups.append(
            {
                "task": task,
                "env_id": env_of[task],
                "dataset": datasets[task],
                "algorithm": algorithm,
                "n_runs": len(x),
                "n_unfinished": sum(run.unfinished for run in group_runs),
                "n_diverged": n_diverged,
                "n_diverged_left_out": left_out[task, algorithm],
                "metrics": metrics,
                "degenerate_interval": degenerate,
                "scale": "raw",
                "success_rate": float(np.mean(rates)) if rates else None,
            }
        )
    aggregate = []
    for algorithm, covered in aggregated.items():
        metrics, degenerate = metric_entries(next(results))
        aggregate.append(
            {
                "algorithm": algorithm,
                "n_runs": sum(len(scores[task, algorithm]) for task in covered),
                "n_unfinished": sum(
                    run.unfinished for task in covered for run in members[task, algorithm]
                ),
                "n_diverged": sum(
                    run.diverged for task in covered for run in members[task, algorithm]
                ),
                "tasks": covered,
                "metrics": metrics,
                "degenerate_interval": degenerate,
                "scale": "normalized",
            }
        )
    improvement = [improvement_entry(pair, next(results)) for pair in pairs]

    few = [f"{task} / {algorithm}" for (task, algorithm), x in scores.items() if len(x) <= FEW_RUNS]
    if few:
        notes.append(
            f"{len(few)} group{'s have' if len(few) > 1 else ' has'} {FEW_RUNS} runs or fewer "
            f"({', '.join(few)}): the IQM trims "
            "nothing (it equals the mean) and a bootstrap interval cannot reach past the runs' "
            "own range; more seeds give intervals that mean something"
        )
    for env_id in sorted(set(env_of.values()) - set(references)):
        diverged = sum(n for (task, _), n in left_out.items() if env_of.get(task) == env_id)
        notes.append(
            f"{env_id} has no normalisation reference (add --random-score {env_id}=... "
            f"--expert-score {env_id}=...): raw scores only, left out of the aggregate"
            + (
                f"; {diverged} diverged run{'s' if diverged > 1 else ''} left out too (a "
                "diverged run counts at the random score)"
                if diverged
                else ""
            )
        )
    if len({tuple(entry["tasks"]) for entry in aggregate}) > 1:
        notes.append(
            "the aggregate covers different tasks per algorithm: "
            + "; ".join(f"{e['algorithm']}: {', '.join(e['tasks'])}" for e in aggregate)
        )
    groups.sort(key=lambda entry: (entry["task"], -entry["metrics"]["iqm"]["point"]))
    aggregate.sort(key=lambda entry: -entry["metrics"]["iqm"]["point"])
    profile_inputs = {
        algorithm: [normalised[task, algorithm] for task in covered]
        for algorithm, covered in aggregated.items()
    }
    stats = {
        "groups": groups,
        "aggregate": aggregate,
        "probability_of_improvement": sorted(improvement, key=lambda pair: -pair["point"]),
        "performance_profile": performance_profile(profile_inputs, seed, tau),
    }
    return stats, notes


def improvement_entry(pair: tuple[str, str, list[str]], result: tuple) -> dict:
    """P(X > Y) over the tasks both ran, turned so that X is the likelier winner.

    Raw scores serve: the statistic only compares runs within a task, so it needs no
    normalisation and covers tasks without a reference too.
    """
    (x, y, shared), (point, low, high) = pair, result
    if point < 0.5:  # report the pair the way round it is read: X beats Y
        x, y = y, x
        point = 1 - point
        low, high = (None, None) if low is None else (1 - high, 1 - low)
    return {"x": x, "y": y, "tasks": shared, **estimate(point, low, high)}


def performance_profile(
    task_scores_by_algorithm: dict, seed: int, tau: tuple[float, float] | None = None
) -> dict | None:
    """Fraction of runs above each normalised threshold tau, with bootstrap bands.

    The thresholds span tau, or else the runs' own range padded by 5% on each side (so runs
    that all sit near 100 get a readable profile, not a step at the edge of 0..100).
    """
    if not task_scores_by_algorithm:
        return None
    if tau is None:
        everything = np.concatenate([np.concatenate(t) for t in task_scores_by_algorithm.values()])
        low, high = everything.min(), everything.max()
        pad = 0.05 * (high - low) if high > low else 1.0
        tau = (low - pad, high + pad)
    taus = np.linspace(*tau, PROFILE_POINTS)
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
    """Mean of y in each bin of x; a bin without values holds the level before it: the
    previous bin's, or for the first bins the last value before the grid (else the first
    bin's that has values)."""
    before = x < edges[0]
    inside = ~before & (x <= edges[-1])
    bins = len(edges) - 1
    index = np.clip(np.searchsorted(edges, x[inside], side="right") - 1, 0, bins - 1)
    sums = np.bincount(index, y[inside], minlength=bins)
    counts = np.bincount(index, minlength=bins)
    filled = counts > 0
    # Level 0 is the one carried in from before the grid; bin i's mean is level i + 1.
    carried = y[before][-1] if before.any() else np.nan
    levels = np.concatenate([[carried], np.divide(sums, counts, out=sums, where=filled)])
    last_filled = np.maximum.accumulate(np.where(filled, np.arange(1, bins + 1), 0))
    if not before.any():
        last_filled[last_filled == 0] = np.argmax(filled) + 1  # before the first value
    return levels[last_filled]


def shared_span(xs: Sequence[np.ndarray]) -> tuple[float, float] | None:
    """The x range every run covers, from the latest first value to the earliest last one;
    None when a run ends before another's first value, and an IQM across them has no x."""
    low, high = max(x[0] for x in xs), min(x[-1] for x in xs)
    return (low, high) if low < high else None


def moving_average(y: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over up to `window` episodes (fewer at the start, so no point is lost)."""
    cumulative = np.concatenate([[0.0], np.cumsum(y)])
    ends = np.arange(1, len(y) + 1)
    starts = np.maximum(ends - window, 0)
    return (cumulative[ends] - cumulative[starts]) / (ends - starts)


def learning_curves(
    curves: list[tuple[np.ndarray, np.ndarray]],
    rng: np.random.Generator,
    smooth: bool = True,
    fraction: bool = True,
):
    """Curves of one algorithm on one task, against steps and (if fraction) against the
    fraction of the run: a second panel that differs from the first only if runs differ in
    length.

    Several seeds: each is binned onto a common grid (100 points over the span of steps, or
    of the run's fraction, that every seed covers: no seed's curve is extended before its
    first or past its last value) and the IQM across seeds is drawn with a bootstrap band.
    One seed, or seeds that share no span (one ends before another's first value): each
    seed's values, as a 50-value moving average if smooth (per-episode returns are noisy; a
    tag of evaluation means or exact returns is not). Each panel is a list of lines (x, point,
    low, high): one, or one per seed.
    """
    fractions = [
        steps / steps[-1] if steps[-1] > 0 else np.zeros(len(steps)) for steps, _ in curves
    ]
    panels = []
    for xs in ([steps for steps, _ in curves], fractions)[: 1 + fraction]:
        span = shared_span(xs) if len(curves) > 1 else None
        if span is None:
            panels.append(
                [
                    (x, moving_average(y, SMOOTH_EPISODES) if smooth else y, None, None)
                    for x, (_, y) in zip(xs, curves, strict=True)
                ]
            )
            continue
        edges = np.linspace(*span, CURVE_POINTS + 1)
        grid = np.stack([binned_curve(x, y, edges) for x, (_, y) in zip(xs, curves, strict=True)])
        point, low, high = bootstrap(
            lambda counts, g=grid: curve_iqm(g, counts), [len(grid)], CURVE_REPS, rng
        )
        panels.append([((edges[:-1] + edges[1:]) / 2, point, low, high)])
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


def run_marks(entry: dict) -> str:
    """What a row holds besides finished runs, for its runs cell and plot label: unfinished runs
    (--include-unfinished-runs), diverged ones (at the random score), and diverged ones left out
    for want of one: " (1 unfinished, 1 diverged)", or ""."""
    marks = [
        f"{entry[key]} {word}"
        for key, word in (("n_unfinished", "unfinished"), ("n_diverged", "diverged"))
        if entry.get(key)
    ]
    if entry.get("n_diverged_left_out"):
        marks.append(f"+{entry['n_diverged_left_out']} diverged, left out: no random score")
    return f" ({', '.join(marks)})" if marks else ""


def metric_cells(entry: dict) -> list[str]:
    m = entry["metrics"]
    return [
        entry["algorithm"],
        f"{entry['n_runs']}{run_marks(entry)}",
        with_interval(m["iqm"]),
        with_interval(m["mean"]),
        fmt(m["median"]["point"]),
        fmt(m["optimality_gap"]["point"]),
    ]


def report(stats: dict, references: dict, reps: int, seed: int) -> str:
    """The markdown report: a table per task, the aggregate, improvement, skipped runs, notes."""
    columns = ["algorithm", "runs", "IQM [95% CI]", "mean [95% CI]", "median", "optimality gap"]
    n_runs = sum(entry["n_runs"] for entry in stats["groups"])
    tasks = sorted({entry["task"] for entry in stats["groups"]})
    parts = [
        f"## eval_stats: {n_runs} runs on {len(tasks)} task{'s' if len(tasks) > 1 else ''} "
        f"(95% stratified percentile bootstrap, {reps} reps, seed {seed})"
    ]
    for task in tasks:
        entries = [e for e in stats["groups"] if e["task"] == task]
        reference = references.get(entries[0]["env_id"])
        scale = (
            "no reference" if reference is None else f"random {reference[0]}, expert {reference[1]}"
        )
        dataset = entries[0]["dataset"]
        learnt_from = f", dataset {describe_dataset(dataset)}" if dataset else ""
        logged = any(e["success_rate"] is not None for e in entries)
        rows = [metric_cells(e) + ([fmt(e["success_rate"])] if logged else []) for e in entries]
        parts.append(f"### {task}: raw score ({scale}){learnt_from}")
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
        lines = [
            f"- {s['run_dir']}: {s['reason']}" for s in stats["skipped"] if not s.get("unfinished")
        ]
        unfinished: dict[str, list[str]] = {}
        for s in stats["skipped"]:
            if s.get("unfinished"):
                unfinished.setdefault(s["unfinished"], []).append(s["run_dir"])
        # One line per cause however many runs: a sweep stopped early leaves many.
        for cause, run_dirs in unfinished.items():
            lines.append(
                f"- {len(run_dirs)} unfinished run{'s' if len(run_dirs) > 1 else ''} ({cause}), "
                "left out; --include-unfinished-runs scores them from what they logged, marked: "
                + ", ".join(run_dirs)
            )
        parts.append("\n".join(lines))
    if stats["notes"]:
        parts.append("### notes")
        parts.append("\n".join(f"- {note}" for note in stats["notes"]))
    return "\n\n".join(parts)


def write_whole(path: Path, write: Callable[[Path], object]) -> None:
    """Write `path` through `path.partial` beside it, then rename that over it: a call stopped
    midway (Ctrl-C, a full disk) leaves the earlier file whole, never part of one."""
    partial = path.with_name(path.name + ".partial")
    try:
        write(partial)
        os.replace(partial, path)
    finally:
        partial.unlink(missing_ok=True)


def write_scores_csv(runs: Sequence[ScoredRun], path: Path) -> None:
    """Every run's score, the tag it came from, whether it is unfinished or diverged (1 or 0)
    and the dataset it learnt from (its name and fingerprint, empty for a run that names none):
    itself a score table eval_stats reads, marks and tasks included (env_id is the task as the
    tables print it)."""

    def write(partial):
        with open(partial, "w", newline="") as file:
            writer = csv.writer(file)
            header = [*CSV_COLUMNS, "tag", "unfinished", "diverged", "dataset", "fingerprint"]
            writer.writerow([*header, "origin"])
            for run in sorted(runs, key=lambda r: (r.task, r.algorithm, r.seed, r.origin)):
                scored = [run.task, run.algorithm, run.seed, repr(run.score), run.tag]
                marks = [int(run.unfinished), int(run.diverged)]
                dataset = [run.dataset or "", run.fingerprint or ""]
                writer.writerow([*scored, *marks, *dataset, run.origin])

    write_whole(path, write)


# ---------------------------------------------------------------------------------------
# Plots. matplotlib's object API (Figure without pyplot) renders with the Agg backend: no
# display, no global state shared between figures.


def new_figure(
    panels: int, width: float, height: float, left: float = 0.8, right: float = 0.25
) -> tuple[Figure, list]:
    """A row of panels with fixed margins in inches (left: tick labels and a y label; room for
    two title lines on top): a layout engine would measure every text twice per figure."""
    figure = Figure(figsize=(width, height))
    figure.subplots_adjust(
        left=left / width,
        right=1 - right / width,
        top=1 - 0.7 / height,
        bottom=0.55 / height,
        wspace=0.08 if panels > 2 else 0.2,
    )
    axes = figure.subplots(1, panels, squeeze=False)[0]
    for ax in axes:  # every tick is a few artists to lay out and draw: a handful per axis
        ax.xaxis.set_major_locator(MaxNLocator(4))
        ax.yaxis.set_major_locator(MaxNLocator(4))
    return figure, axes


def label_room(labels: Sequence[str]) -> float:
    """Inches that y tick labels need at the default 10 pt font."""
    return 0.3 + 0.075 * max(len(label) for label in labels)


def save(figure: Figure, path: Path) -> Path:
    # zlib level 1: a third of the default's encoding time, for files about 20% larger.
    write_whole(
        path,
        lambda partial: figure.savefig(
            partial, format="png", dpi=100, pil_kwargs={"compress_level": 1}
        ),
    )
    return path


def algorithm_colors(algorithms: Sequence[str]) -> dict[str, tuple]:
    palette = matplotlib.colormaps["tab10"]
    return {name: palette(i % 10) for i, name in enumerate(sorted(algorithms))}


def draw_interval_rows(ax, labels, estimates, colors) -> None:
    """One row per estimate: a bar over the interval and a tick at the point; a dot marks a
    point without an interval. One artist per kind, not per row: drawing cost is per artist."""
    rows = [row for row, entry in enumerate(estimates) if entry["point"] is not None]
    banded = [row for row in rows if estimates[row]["ci_low"] is not None]
    lone = [row for row in rows if estimates[row]["ci_low"] is None]
    if banded:
        ax.barh(
            banded,
            [estimates[r]["ci_high"] - estimates[r]["ci_low"] for r in banded],
            left=[estimates[r]["ci_low"] for r in banded],
            height=0.6,
            color=[colors[r] for r in banded],
            alpha=0.55,
        )
    if rows:
        points = [estimates[r]["point"] for r in rows]
        ax.vlines(points, np.array(rows) - 0.35, np.array(rows) + 0.35, color="black", lw=2)
    if lone:  # a lone tick is easy to miss: mark it
        ax.scatter(
            [estimates[r]["point"] for r in lone],
            lone,
            s=64,
            c=[colors[r] for r in lone],
            edgecolors="black",
            zorder=3,
        )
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
    labels = [
        e["algorithm"] + (" (1 run)" if e["degenerate_interval"] else "") + run_marks(e)
        for e in entries
    ]
    figure, axes = new_figure(len(METRICS), 13, 1.5 + 0.45 * len(entries), left=label_room(labels))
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
            ax.set_yticks([])  # the first panel names the rows; ticks cost drawing time
    figure.suptitle(title)
    return save(figure, path)


def plot_improvement(pairs: list[dict], path: Path, colors: dict) -> Path:
    """P(X > Y) of each pair with its 95% interval, its value written beside it; 0.5 is a
    coin toss. With one run per algorithm there is no interval, only the point."""
    labels = [f"{p['x']} > {p['y']}" for p in pairs]
    figure, (ax,) = new_figure(1, 9, 1.5 + 0.45 * len(pairs), label_room(labels), right=1.9)
    draw_interval_rows(ax, labels, pairs, [colors[p["x"]] for p in pairs])
    for row, pair in enumerate(pairs):
        text = with_interval(pair) if pair["ci_low"] is not None else f"{fmt(pair['point'])}, 1 run"
        ax.annotate(text, (1.01, row), xycoords=("axes fraction", "data"), va="center", fontsize=8)
    ax.axvline(0.5, color="gray", ls="--", lw=1)
    ax.set_xlim(-0.02, 1.02)  # room for a point at 0 or 1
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
    ax.legend(loc="upper right")  # profiles fall from (low tau, 1) to (high tau, 0)
    bands = " (bands: 95% CI)" if any(c["low"] is not None for c in profile["curves"]) else ""
    ax.set_title(f"performance profile over the aggregate's tasks{bands}")
    return save(figure, path)


def plot_learning_curves(
    task: str, tag: str, panels_by_algorithm: dict, path: Path, colors: dict, steps: str
) -> Path:
    """Per algorithm: the tag against steps (environment steps, or an offline run's updates),
    and against the fraction of the run."""
    n_panels = len(next(iter(panels_by_algorithm.values()))[0])
    figure, axes = new_figure(n_panels, 6.5 * n_panels - 1, 4.2)
    smoothed = f", {SMOOTH_EPISODES}-episode mean" if tag == TRAIN_TAG else ""
    for algorithm, (panels, n_runs) in panels_by_algorithm.items():
        for ax, lines in zip(axes, panels, strict=True):
            if n_runs == 1:
                shown = f"1 seed{smoothed}"
            elif len(lines) > 1:  # seeds that share no span
                shown = f"{n_runs} seeds one by one{smoothed}: no step all reach"
            else:
                shown = f"IQM of {n_runs} seeds"
            for i, line in enumerate(lines):
                label = f"{algorithm} ({shown})" if i == 0 else "_nolegend_"
                draw_band(ax, *line, colors[algorithm], label)
    xlabels = [steps, "fraction of the run"][:n_panels]
    for ax, xlabel in zip(axes, xlabels, strict=True):
        ax.set_xlabel(xlabel)
        ax.set_ylabel(tag)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="lower right")
    banded = any(
        line[2] is not None
        for panels, _ in panels_by_algorithm.values()
        for lines in panels
        for line in lines
    )
    # On a line of its own: a task named with its dataset fills a one-panel figure's width.
    bands = "\n(bands: 95% bootstrap CI of the IQM)" if banded else ""
    figure.suptitle(f"{task}: learning curves{bands}")
    return save(figure, path)


def file_safe(name: str) -> str:
    return re.sub(r"[^\w.-]", "_", name)


def draw(job: tuple) -> Path:
    plot, args = job
    return plot(*args)


def unshared_curve_note(task: str, algorithm: str, runs: Sequence[ScoredRun], steps: str) -> str:
    """Why an algorithm's learning curve against steps shows its runs one by one: the run
    that ends first and the one that starts last."""
    ends = min(runs, key=lambda run: run.curve[0][-1])
    starts = max(runs, key=lambda run: run.curve[0][0])
    return (
        f"{task} / {algorithm}: no {steps.removesuffix('s')} is logged by all {len(runs)} runs "
        f"({ends.origin} ends at step {ends.curve[0][-1]}, {starts.origin} starts at step "
        f"{starts.curve[0][0]}), so its learning curve against steps draws each run on its own "
        "instead of their IQM"
    )


def plot_jobs(
    stats: dict,
    runs: Sequence[ScoredRun],
    out_dir: Path,
    seed: int,
    notes: list[str] | None = None,
) -> list[tuple]:
    """Every figure as (plot function, its arguments), drawn from arrays computed here; a
    learning curve whose runs share no steps adds a note saying so."""
    colors = algorithm_colors({run.algorithm for run in runs})
    jobs = []
    if stats["aggregate"]:
        title = (
            "aggregate over tasks, normalised score (100 = expert), 95% stratified bootstrap CIs"
        )
        jobs.append(
            (
                plot_intervals,
                (stats["aggregate"], title, out_dir / "interval_estimates.png", colors),
            )
        )
    for task in sorted({run.task for run in runs}):
        entries = [e for e in stats["groups"] if e["task"] == task]
        path = out_dir / f"interval_estimates_{file_safe(task)}.png"
        title = f"{task}: raw score, 95% bootstrap CIs"
        jobs.append((plot_intervals, (entries, title, path, colors)))
        of_task = [run for run in runs if run.task == task]
        with_curves = [run for run in of_task if run.curve is not None]
        # A task's runs are all offline (they name its dataset) or none: one kind of step.
        steps = UPDATES_AXIS if with_curves and with_curves[0].fingerprint else STEPS_AXIS
        # Drawn beside runs with curves, runs without one (an older offline run beside online
        # ones: no charts/episodic_return) would be missed without a word.
        without = [run for run in of_task if run.curve is None and run.curve_tag]
        if with_curves and without and notes is not None:
            tags = " or ".join(sorted({run.curve_tag for run in without}))
            notes.append(
                f"{task}: {len(without)} run{'s log' if len(without) > 1 else ' logs'} no {tags}, "
                "left out of its learning curves: " + ", ".join(run.origin for run in without)
            )
        fraction = len({run.curve[0][-1] for run in with_curves}) > 1  # runs differ in length
        panels = {}
        for algorithm in sorted({run.algorithm for run in with_curves}):
            members = [run for run in with_curves if run.algorithm == algorithm]
            rng = rng_for(seed, "curve", task, algorithm)
            smooth = with_curves[0].curve_tag == TRAIN_TAG
            shown = learning_curves([run.curve for run in members], rng, smooth, fraction)
            panels[algorithm] = (shown, len(members))
            if len(shown[0]) > 1 and notes is not None:
                notes.append(unshared_curve_note(task, algorithm, members, steps))
        if panels:
            path = out_dir / f"learning_curves_{file_safe(task)}.png"
            tag = with_curves[0].curve_tag
            jobs.append((plot_learning_curves, (task, tag, panels, path, colors, steps)))
    if stats["performance_profile"]:
        path = out_dir / "performance_profile.png"
        jobs.append((plot_profile, (stats["performance_profile"], path, colors)))
    if stats["probability_of_improvement"]:
        path = out_dir / "probability_of_improvement.png"
        jobs.append((plot_improvement, (stats["probability_of_improvement"], path, colors)))
    return jobs


def write_plots(jobs: Sequence[tuple]) -> list[Path]:
    # Each figure costs about a tenth of a second of Agg drawing, and they are independent:
    # drawn on every core at once. fork: the children inherit the imports and the arrays
    # (macOS has no sched_getaffinity, Windows no fork: there the figures are drawn in turn).
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1
    workers = min(len(jobs), cores)
    if workers < 2 or "fork" not in multiprocessing.get_all_start_methods():
        return [draw(job) for job in jobs]
    context = multiprocessing.get_context("fork")
    with ProcessPoolExecutor(workers, mp_context=context) as pool:
        return list(pool.map(draw, jobs))


def validate(args: Args) -> dict[str, tuple[float, float]]:
    """Check the flags; return the normalisation references."""
    if args.reps < 1:
        raise SystemExit(f"error: --reps must be at least 1, got {args.reps}")
    if args.last_n is not None and args.last_n < 1:
        raise SystemExit(f"error: --last-n must be at least 1, got {args.last_n}")
    if args.last_n is not None and args.score not in ("auto", "last-n"):
        raise SystemExit(
            f"error: --last-n {args.last_n} goes with --score last-n, not {args.score}"
        )
    if not 0 <= args.seed <= SEED_MAX:
        raise SystemExit(
            f"error: --seed must be non-negative and at most 2**32 - 1 (NumPy's range), "
            f"got {args.seed}"
        )
    for flag, value in (
        ("--tag", args.tag),
        ("--env-id", args.env_id and task_id(args.env_id)),  # "envs:" names no env
        ("--algorithm", args.algorithm),
    ):
        if value is not None and not value.strip():
            raise SystemExit(f"error: {flag} must not be empty")
    if not args.inputs:
        raise SystemExit("error: give at least one runs folder or .csv score table")
    if args.tau is not None and not (
        all(math.isfinite(t) for t in args.tau) and args.tau[0] < args.tau[1]
    ):
        raise SystemExit(f"error: --tau expects LOW HIGH, finite with LOW < HIGH, got {args.tau}")
    return parse_references(args.random_score, args.expert_score)


def resolve_score(score: str, last_n: int | None) -> tuple[str, int]:
    """--score and --last-n as used: --last-n given with --score auto means --score last-n."""
    if last_n is None:
        return score, LAST_N
    return "last-n", last_n  # validate refused any other --score


def write_outputs(
    out_dir: Path,
    stats: dict,
    runs: Sequence[ScoredRun],
    jobs: Sequence[tuple],
    earlier: Sequence[Path] = (),
) -> tuple[list[Path], list[Path]]:
    """stats.json, scores.csv and the plots; then the earlier call's files (check_out's) that
    this one did not write again are removed. Returns the plots and the removed files; an
    --out that refuses them is one error line."""
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        text = json.dumps(stats, indent=2) + "\n"
        write_whole(out_dir / "stats.json", lambda partial: partial.write_text(text))
        write_scores_csv(runs, out_dir / "scores.csv")
        plots = write_plots(jobs)
        # Removed after this call's files are written, so a failed call leaves the last results.
        written = {"stats.json", "scores.csv", *(path.name for path in plots)}
        stale = [path for path in earlier if path.name not in written]
        for path in stale:
            path.unlink(missing_ok=True)
    except OSError as error:
        raise SystemExit(f"error: --out {out_dir}: cannot write there ({error.strerror})") from None
    return plots, stale


if __name__ == "__main__":
    args = tyro.cli(Args, description=__doc__)
    references = validate(args)
    pattern = args.pattern and compile_pattern(args.pattern, args.env_id, args.algorithm)
    folders, tables = split_inputs(args.inputs)
    out_dir = Path(args.out) if args.out else default_out(args.inputs)
    earlier = check_out(out_dir, folders, tables)
    score, last_n = resolve_score(args.score, args.last_n)
    runs, skipped, notes = [], [], []
    if folders:
        run_folders = find_runs(folders, out_dir, pattern, args.env_id, args.algorithm)
        runs, skipped, notes = collect_runs(
            run_folders,
            args.tag,
            score,
            last_n,
            args.include_eval_runs,
            args.include_unfinished_runs,
            references,
            args.skip_diverged_runs,
        )
    for table in tables:
        runs += read_score_table(table, args.env_id, args.algorithm)
    if not runs:
        for entry in skipped:
            print(f"skipped {entry['run_dir']}: {entry['reason']}")
        unfinished = sum(bool(entry.get("unfinished")) for entry in skipped)
        raise SystemExit(
            f"error: none of the {len(skipped)} run folders has a score (see stdout)"
            + (
                f"; {unfinished} of them unfinished: --include-unfinished-runs scores them, marked"
                if unfinished
                else ""
            )
        )

    stats, analysis_notes = analyse(runs, references, args.reps, args.seed, args.tau, skipped)
    stats["skipped"] = skipped
    stats["notes"] = notes + duplicate_seed_notes(runs) + analysis_notes
    # Before stats.json is written: a learning curve whose runs share no steps adds a note.
    jobs = plot_jobs(stats, runs, out_dir, args.seed, stats["notes"]) if args.plots else []
    stats["settings"] = {
        "inputs": list(args.inputs),
        "tag": args.tag,
        "include_eval_runs": args.include_eval_runs,
        "include_unfinished_runs": args.include_unfinished_runs,
        "skip_diverged_runs": args.skip_diverged_runs,
        "score": score,
        "last_n": last_n,
        "reps": args.reps,
        "seed": args.seed,
        "confidence": CONFIDENCE,
        "references": {env_id: {"random": r, "expert": e} for env_id, (r, e) in references.items()},
    }
    plots, removed = write_outputs(out_dir, stats, runs, jobs, earlier)
    print(report(stats, references, args.reps, args.seed))
    print(f"\nwrote {out_dir / 'stats.json'}, {out_dir / 'scores.csv'} and {len(plots)} plots")
    if removed:
        names = ", ".join(path.name for path in removed)
        print(f"removed {len(removed)} files an earlier eval_stats call wrote there: {names}")
