"""Tests for eval_stats.py: the definitions against scipy and a reference bootstrap loop, the
SPEC's worked example, interval coverage, event-file reading, and the CLI end to end (outputs
and every bad-input case). Event files are written here with SummaryWriter."""

import csv
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import scipy.stats
from scripttools import assert_user_error, run_in_process, run_script
from tensorboard.compat.proto import event_pb2, summary_pb2
from tensorboard.compat.tensorflow_stub.pywrap_tensorflow import masked_crc32c as tb_masked_crc
from tensorboard.summary.writer.event_file_writer import EventFileWriter
from tensorboard.util import tensor_util
from torch.utils.tensorboard import SummaryWriter

import eval_stats as es


def write_run(
    root, env_id, algorithm, seed, eval_returns=(), train_returns=(), success=None, diverged_at=None
):
    """A run folder as the project's scripts write it; returns its path. A run that diverged
    logs a NaN loss and charts/diverged at that step (and, stopped there, no evaluation)."""
    run_dir = Path(root) / f"{env_id}__{algorithm}__{seed}__{1700000000 + seed}"
    writer = SummaryWriter(str(run_dir))
    for episode, value in enumerate(train_returns):
        writer.add_scalar("charts/episodic_return", value, 10 * (episode + 1))
    for episode, value in enumerate(eval_returns):
        writer.add_scalar("eval/episodic_return", value, episode)
    if success is not None:
        writer.add_scalar("eval/success_rate", success, 0)
    if diverged_at is not None:
        writer.add_scalar("losses/qf1_loss", float("nan"), diverged_at)
        writer.add_scalar("charts/diverged", 1.0, diverged_at)
    writer.add_scalar("charts/SPS", 1234.0, 10)
    writer.close()
    return run_dir


def event_file(run_dir: Path) -> Path:
    (path,) = run_dir.glob("events.out.tfevents.*")
    return path


def run_cli(*args):
    """The CLI as a user runs it: a process of its own (it draws its plots in forked workers)."""
    return run_script("eval_stats.py", *map(str, args), check=False)


def cli_in_process(*args):
    """The CLI in this process (no interpreter start-up): returncode, stdout, stderr."""
    return run_in_process("eval_stats.py", *map(str, args), check=False)


def reference_metrics(matrix: np.ndarray, gamma: float) -> np.ndarray:
    """rliable's metrics on a (runs, tasks) matrix, written the obvious way."""
    median = np.median(matrix[:, 0]) if matrix.shape[1] == 1 else np.median(matrix.mean(axis=0))
    return np.array(
        [
            scipy.stats.trim_mean(matrix, 0.25, axis=None),
            matrix.mean(axis=0).mean(),
            median,
            gamma - np.mean(np.minimum(matrix, gamma)),
        ]
    )


def ones(sizes):
    return [np.ones((1, n), dtype=np.int64) for n in sizes]


# --- definitions ------------------------------------------------------------------------


@pytest.mark.parametrize("runs, tasks", [(1, 1), (2, 1), (7, 1), (10, 1), (8, 4), (5, 3)])
def test_point_estimates_match_scipy_and_rliable(runs, tasks):
    matrix = np.random.default_rng(runs * 10 + tasks).normal(60, 30, (runs, tasks))
    columns = [np.sort(matrix[:, t]) for t in range(tasks)]
    ours = es.summary_metrics(columns, ones([runs] * tasks), 100.0)[0]
    np.testing.assert_allclose(ours, reference_metrics(matrix, 100.0), rtol=1e-12)
    assert ours[0] == pytest.approx(scipy.stats.trim_mean(matrix.ravel(), 0.25), rel=1e-12)


def test_vectorised_metrics_equal_a_loop_over_the_same_resamples():
    rng = np.random.default_rng(3)
    columns = [np.sort(rng.normal(50, 20, 9)) for _ in range(3)]
    counts = [es.resample_counts(rng, 9, 200) for _ in columns]
    ours = es.summary_metrics(columns, counts, 100.0)
    for rep in range(200):
        resampled = np.stack(
            [np.repeat(x, c[rep]) for x, c in zip(columns, counts, strict=True)], axis=1
        )
        np.testing.assert_allclose(ours[rep], reference_metrics(resampled, 100.0), rtol=1e-10)
    assert all((c.sum(axis=1) == 9).all() for c in counts)


def test_interval_matches_reference_stratified_bootstrap_within_monte_carlo_error():
    """The same percentile interval as rliable's loop: resample runs within each task."""
    runs, tasks, reps = 8, 4, 2000
    matrix = np.random.default_rng(5).gamma(2.0, 25.0, (runs, tasks))
    rng = np.random.default_rng(6)
    loop = []
    for _ in range(reps):
        rows = rng.integers(0, runs, size=(runs, tasks))  # rliable: np.random.choice per cell
        loop.append(reference_metrics(np.take_along_axis(matrix, rows, axis=0), 100.0))
    ref_low, ref_high = np.percentile(loop, [2.5, 97.5], axis=0)
    columns = [np.sort(matrix[:, t]) for t in range(tasks)]
    point, low, high = es.bootstrap(
        lambda c: es.summary_metrics(columns, c, 100.0), [runs] * tasks, reps, es.rng_for(1, "x")
    )
    np.testing.assert_allclose(point, reference_metrics(matrix, 100.0), rtol=1e-12)
    tolerance = 0.1 * (ref_high - ref_low)  # about 5 Monte-Carlo standard errors at 2,000 reps
    assert (np.abs(low - ref_low) < tolerance).all() and (np.abs(high - ref_high) < tolerance).all()


def test_interval_coverage_on_a_known_distribution():
    """95% intervals of the mean and IQM of N(10, 2) samples cover 10 about 95% of the time."""
    rng = np.random.default_rng(7)
    trials, covered = 200, np.zeros(2)
    for _ in range(trials):
        x = np.sort(rng.normal(10.0, 2.0, 30))
        _, low, high = es.bootstrap(
            lambda c, x=x: es.summary_metrics([x], c, None), [30], 1000, rng
        )
        covered += (low[:2] <= 10.0) & (high[:2] >= 10.0)
    rate = covered / trials
    assert ((rate >= 0.88) & (rate <= 0.99)).all(), rate


def test_spec_worked_example():
    """SPEC: 8 seeds from N(320, 25) and 2 failed from N(40, 15), numpy default_rng(0)."""
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(320, 25, 8), rng.normal(40, 15, 2)])
    point, low, high = es.bootstrap(
        lambda c: es.summary_metrics([np.sort(x)], c, None), [10], 20_000, es.rng_for(1, "spec")
    )
    iqm, mean, median, _ = point
    assert round(mean, 1) == 268.1
    assert round(median, 1) == 322.9
    # The IQM here is trim_mean(x, 0.25) = 322.35, as rliable defines it: the mean of the
    # middle 6 of 10 sorted runs. SPEC's 322.9 is the mean of the values between the 25th and
    # 75th np.percentile (the middle 4), another definition that this script does not follow.
    assert iqm == pytest.approx(scipy.stats.trim_mean(x, 0.25), rel=1e-12)
    assert round(iqm, 2) == 322.35
    q1, q3 = np.percentile(x, [25, 75])
    assert round(x[(x >= q1) & (x <= q3)].mean(), 1) == 322.9
    # SPEC's interval (179.2, 331.9) is x[rng.integers(0, 10, (10000, 10))].mean(1) with
    # default_rng(0); other draws agree within Monte-Carlo error (about 0.4 and 0.1 here).
    assert abs(low[1] - 179.2) < 2.0 and abs(high[1] - 331.9) < 1.0


def test_probability_of_improvement_matches_mann_whitney():
    rng = np.random.default_rng(8)
    xs = [np.sort(rng.integers(0, 6, 7).astype(float)) for _ in range(3)]  # ties on purpose
    ys = [np.sort(rng.integers(0, 6, 5).astype(float)) for _ in range(3)]
    ours = es.improvement_probability(xs, ys, ones([7, 7, 7, 5, 5, 5]))[0]
    expected = np.mean(
        [
            scipy.stats.mannwhitneyu(x, y, alternative="greater")[0] / 35
            for x, y in zip(xs, ys, strict=True)
        ]
    )
    assert ours == pytest.approx(expected, rel=1e-12)
    same = [np.array([1.0, 2.0, 3.0])]
    assert es.improvement_probability(same, same, ones([3, 3]))[0] == 0.5


def test_performance_profile_is_the_fraction_above_tau_averaged_over_tasks():
    tasks = [np.array([10.0, 50.0, 90.0]), np.array([20.0, 60.0, 70.0, 80.0])]
    taus = np.array([0.0, 50.0, 75.0, 100.0])
    fractions = es.profile_fractions(tasks, ones([3, 4]), taus)[0]
    np.testing.assert_allclose(fractions, [1.0, (1 / 3 + 3 / 4) / 2, (1 / 3 + 1 / 4) / 2, 0.0])


def test_one_run_is_degenerate_and_equal_scores_give_a_zero_width_interval():
    statistic = lambda c: es.summary_metrics([np.array([42.0])], c, 100.0)  # noqa: E731
    point, low, high = es.bootstrap(statistic, [1], 100, np.random.default_rng(0))
    assert low is None and high is None and point[0] == 42.0
    equal = np.full(7, 0.1)  # 0.1 does not sum exactly: the result must still be exact
    point, low, high = es.bootstrap(
        lambda c: es.summary_metrics([equal, equal[:5]], c, 100.0), [7, 5], 500, es.rng_for(0)
    )
    assert (low == point).all() and (high == point).all() and point[1] == 0.1


def test_curve_helpers():
    edges = np.array([0.0, 10.0, 20.0, 30.0, 40.0])
    binned = es.binned_curve(
        np.array([12.0, 15.0, 35.0, 45.0]), np.array([1.0, 3.0, 5.0, 9.0]), edges
    )
    np.testing.assert_allclose(binned, [2.0, 2.0, 2.0, 5.0])  # empty bins hold the level
    y = np.random.default_rng(9).normal(size=120)
    smooth = es.moving_average(y, 50)
    np.testing.assert_allclose(smooth[49:], np.convolve(y, np.ones(50) / 50, mode="valid"))
    assert smooth[0] == y[0]
    curves = np.random.default_rng(10).normal(size=(6, 4))
    np.testing.assert_allclose(
        es.curve_iqm(curves, ones([6]))[0], scipy.stats.trim_mean(curves, 0.25, axis=0)
    )


# --- scores and normalisation ----------------------------------------------------------


def test_normalisation_and_references():
    refs = es.parse_references([], [])
    np.testing.assert_allclose(
        es.normalise(np.array([-94.58, 80.21]), refs["WindyGrid-v0"]), [0, 100]
    )
    assert refs["Hopper-v5"] == (-20.272305, 3234.3) and refs["CartPole-v1"][1] == 500.0
    refs = es.parse_references(["WindyGrid-v0=-100", "New-v0=-5"], ["New-v0=5"])
    assert refs["WindyGrid-v0"] == (-100.0, 80.21) and refs["New-v0"] == (-5.0, 5.0)
    # References go by env id whatever the tag (SB3's eval/mean_reward is a return too).
    assert "CartPole-v1" in es.validate(es.Args(tag="eval/mean_reward"))
    for random, expert, message in [
        (["New-v0=1"], [], "give --expert-score too"),
        (["New-v0"], [], "ENV=NUMBER"),
        (["=3"], [], "ENV=NUMBER"),
        ([], ["WindyGrid-v0=abc"], "ENV=NUMBER"),
        (["New-v0=2"], ["New-v0=2"], "equal"),
    ]:
        with pytest.raises(SystemExit, match=message):
            es.parse_references(random, expert)


def test_run_score_sources_and_modes():
    train = (np.arange(150), np.concatenate([np.zeros(50), np.full(100, 7.0)]))
    evaluation = (np.arange(4), np.array([1.0, 2.0, 3.0, 4.0]))
    # SB3's EvalCallback: one mean per evaluation, at the env step it ran.
    sb3 = (np.array([500, 1000, 1500]), np.array([20.0, 90.0, 60.0]))
    # Values logged at one step form one evaluation: the last is the mean of the last block.
    blocks = (np.array([10, 10, 20, 20, 20]), np.array([1.0, 2.0, 4.0, 5.0, 9.0]))
    scalars = {
        "charts/episodic_return": train,
        "eval/episodic_return": evaluation,
        "eval/mean_reward": sb3,
        "custom": blocks,
    }
    only_train = {"charts/episodic_return": train}
    assert es.run_score(only_train, None) == (7.0, "charts/episodic_return")  # the fallback
    assert es.run_score(scalars, None) == (2.5, "eval/episodic_return")
    assert es.run_score(scalars, "charts/episodic_return", last_n=120)[0] == 100 * 7.0 / 120
    assert es.run_score(scalars, "eval/mean_reward") == (60.0, "eval/mean_reward")
    for score, expected in [("last-eval", 6.0), ("mean", 21 / 5), ("last-n", 7.0), ("max", 9.0)]:
        assert es.run_score(scalars, "custom", score, last_n=2)[0] == expected, score
    assert es.run_score(scalars, "eval/episodic_return", "last-eval")[0] == 4.0
    with pytest.raises(LookupError, match="no eval/other"):
        es.run_score(scalars, "eval/other")
    # A NaN score is returned, not skipped: collect_runs counts the run as diverged.
    nan = es.run_score({"eval/episodic_return": (np.arange(1), np.array([np.nan]))}, None)
    assert np.isnan(nan[0]) and nan[1] == "eval/episodic_return"


# --- event files ------------------------------------------------------------------------


def test_crc_matches_tensorboard():
    rng = np.random.default_rng(11)
    for length in (0, 1, 8, 13, 1000):
        data = rng.bytes(length)
        assert es.masked_crc32c(data) == tb_masked_crc(data)


def test_reads_every_scalar(tmp_path):
    values = np.random.default_rng(12).normal(0, 100, 3000).astype(np.float32)
    run = write_run(
        tmp_path, "CartPole-v1", "a2c", 0, eval_returns=[1.5, 2.5], train_returns=values
    )
    notes = []
    scalars = es.read_run_scalars(run, notes)
    steps, read = scalars["charts/episodic_return"]
    assert notes == [] and len(read) == 3000 and (steps == 10 * np.arange(1, 3001)).all()
    np.testing.assert_array_equal(read, values)  # float32 round trip, exact
    np.testing.assert_array_equal(scalars["eval/episodic_return"][1], [1.5, 2.5])


def test_reads_tensor_scalars_written_by_other_libraries(tmp_path):
    run_dir = tmp_path / "Other-v0__tf_agent__0__1700000000"
    writer = EventFileWriter(str(run_dir))
    for step, value in enumerate([3.0, 4.0, 8.0]):
        tensor = tensor_util.make_tensor_proto(np.float32(value))
        summary = summary_pb2.Summary(value=[summary_pb2.Summary.Value(tag="ret", tensor=tensor)])
        writer.add_event(event_pb2.Event(step=step, wall_time=0.0, summary=summary))
    writer.close()
    scalars = es.read_run_scalars(run_dir, [])
    assert es.run_score(scalars, "ret", "last-n", 2) == (6.0, "ret")


def test_truncated_last_record_is_read_up_to_the_cut(tmp_path):
    run = write_run(tmp_path, "CartPole-v1", "a2c", 0, train_returns=np.arange(40.0))
    path = event_file(run)
    whole = path.read_bytes()
    last = 16 + len(es.read_event_records(path)[0][-1])  # the charts/SPS record
    # Cut inside the last record's payload CRC, its payload, its header; then into the one before.
    for cut, returns_left in [(1, 40), (last // 2, 40), (last - 5, 40), (last + 2, 39)]:
        path.write_bytes(whole[:-cut])
        notes = []
        scalars = es.read_run_scalars(run, notes)
        assert len(notes) == 1 and "cut short" in notes[0]
        assert "charts/SPS" not in scalars
        np.testing.assert_array_equal(scalars["charts/episodic_return"][1], np.arange(returns_left))


def test_corrupt_event_files_raise_a_clear_error(tmp_path):
    run = write_run(tmp_path, "CartPole-v1", "a2c", 0, train_returns=np.arange(40.0))
    path = event_file(run)
    payload = bytearray(path.read_bytes())
    for position in (len(payload) // 2, 3):  # inside a record; inside the first length field
        damaged = bytearray(payload)
        damaged[position] ^= 0xFF
        path.write_bytes(bytes(damaged))
        with pytest.raises(es.CorruptEventFile, match="fails its checksum"):
            es.read_run_scalars(run, [])
    path.write_bytes(np.random.default_rng(13).bytes(500))
    with pytest.raises(es.CorruptEventFile, match=str(path.name)):
        es.read_run_scalars(run, [])


def identities(found):
    return sorted((f.env_id, f.algorithm, f.seed, f.reevaluation) for f in found)


def test_cleanrl_discovery_skips_the_output_and_counts_a_folder_once(tmp_path):
    with pytest.raises(SystemExit, match="no run folders matching ENV__EXP__SEED__TIME"):
        es.find_runs([str(tmp_path)], tmp_path / "_stats")
    run = write_run(tmp_path / "sweep", "CartPole-v1", "a2c", 0, eval_returns=[1.0])
    write_run(tmp_path / "_stats", "CartPole-v1", "a2c", 1, eval_returns=[1.0])  # the output
    (tmp_path / "notes").mkdir()
    found = es.find_runs([str(tmp_path), str(tmp_path / "sweep")], tmp_path / "_stats")
    assert [f.path for f in found] == [run]
    assert identities(found) == [("CartPole-v1", "a2c", 0, False)]
    # A --load-model re-evaluation is found and marked; collect_runs skips it, naming it.
    reevaluation = run.with_name(run.name + "-eval")
    shutil.copytree(run, reevaluation)
    found = es.find_runs([str(tmp_path / "sweep")], tmp_path / "_stats")
    assert identities(found)[1] == ("CartPole-v1", "a2c", 0, True)
    runs, skipped, _ = es.collect_runs(found)
    assert [r.origin for r in runs] == [str(run)]
    assert skipped[0]["run_dir"] == str(reevaluation) and "re-evaluation" in skipped[0]["reason"]
    runs, skipped, _ = es.collect_runs(found, include_eval_runs=True)
    assert len(runs) == 2 and not skipped
    (warning,) = es.duplicate_seed_notes(runs)
    assert "CartPole-v1 / a2c holds seed 0 2 times" in warning and str(reevaluation) in warning


def write_sb3_run(root, name, values, step=1000):
    """A folder as SB3's tensorboard_log writes it: {tb_log_name}_{n}/events..."""
    writer = SummaryWriter(str(root / name))
    for index, value in enumerate(values):
        writer.add_scalar("eval/mean_reward", value, step * (index + 1))
    writer.close()
    return root / name


def test_sb3_layout_pattern_and_constants(tmp_path):
    logs = tmp_path / "sb3" / "CartPole-v1"
    for n in (1, 2):
        write_sb3_run(logs, f"PPO_{n}", [10.0, 20.0 * n])
    write_sb3_run(tmp_path / "sb3" / "Acrobot-v1", "A2C_1", [-300.0])
    (tmp_path / "sb3" / "CartPole-v1" / "README_1").mkdir()  # no event files: not a run
    found = es.find_runs([str(tmp_path / "sb3")], tmp_path / "_stats")
    assert identities(found) == [
        ("Acrobot-v1", "A2C", 1, False),
        ("CartPole-v1", "PPO", 1, False),
        ("CartPole-v1", "PPO", 2, False),
    ]
    runs, _, _ = es.collect_runs(found, tag="eval/mean_reward")
    assert sorted(r.score for r in runs) == [-300.0, 20.0, 40.0]  # the last evaluation
    # Constants stand in for names: the folder given is one run of one thing.
    found = es.find_runs([str(logs / "PPO_2")], tmp_path / "_stats", env_id="X-v0", algorithm="y")
    assert identities(found) == [("X-v0", "y", 2, False)]
    # A layout of one's own: relative to the folder given.
    for seed in (3, 4):
        write_sb3_run(tmp_path / "mine" / "Pong-v5" / "dqn", f"seed{seed}", [1.0])
    pattern = es.compile_pattern(
        r"(?P<env_id>[^/]+)/(?P<algorithm>[^/]+)/seed(?P<seed>\d+)", None, None
    )
    found = es.find_runs([str(tmp_path / "mine")], tmp_path / "_stats", pattern)
    assert identities(found) == [("Pong-v5", "dqn", 3, False), ("Pong-v5", "dqn", 4, False)]
    pattern = es.compile_pattern(r"[^/]+/dqn/seed(?P<seed>\d+)", "Pong-v5", "dqn")
    found = es.find_runs([str(tmp_path / "mine")], tmp_path / "_stats", pattern, "Pong-v5", "dqn")
    assert identities(found) == [("Pong-v5", "dqn", 3, False), ("Pong-v5", "dqn", 4, False)]
    with pytest.raises(SystemExit, match="no run folders matching --pattern"):
        es.find_runs([str(tmp_path / "sb3")], tmp_path / "_stats", pattern)


def test_symlinks_are_followed_without_looping(tmp_path):
    real = write_run(tmp_path / "elsewhere", "CartPole-v1", "a2c", 3, eval_returns=[1.0])
    (tmp_path / "runs").mkdir()
    (tmp_path / "runs" / "linked").symlink_to(real.parent)  # a link to a folder of runs
    (tmp_path / "runs" / "loop").symlink_to(tmp_path / "runs")  # a link to its own parent
    found = es.find_runs([str(tmp_path / "runs")], tmp_path / "_stats")
    assert identities(found) == [("CartPole-v1", "a2c", 3, False)]


@pytest.mark.parametrize(
    "pattern, constants, message",
    [
        (r"(?P<env_id>[^/]+)/(?P<algorithm>[^/]+)", {}, r"no named group \(\?P<seed>"),
        (r"(?P<seed>\d+)", {"env_id": "X-v0"}, r"no named group \(\?P<algorithm>"),
        (r"(?P<seed>\d+", {}, "--pattern is not a regular expression"),
    ],
)
def test_bad_patterns(pattern, constants, message):
    with pytest.raises(SystemExit, match=message):
        es.compile_pattern(pattern, constants.get("env_id"), constants.get("algorithm"))


def test_pattern_seed_that_is_not_a_number(tmp_path):
    write_sb3_run(tmp_path, "seedX", [1.0])
    pattern = es.compile_pattern(r"seed(?P<seed>\w+)", "X-v0", "a")
    with pytest.raises(SystemExit, match="the seed of .*seedX is 'X', not an integer"):
        es.find_runs([str(tmp_path)], tmp_path / "_stats", pattern)


def test_default_out_is_never_inside_a_run(tmp_path):
    run = write_run(tmp_path / "runs", "CartPole-v1", "a2c", 0, eval_returns=[1.0])
    other = write_run(tmp_path / "runs" / "sweep", "CartPole-v1", "a2c", 1, eval_returns=[1.0])
    assert es.default_out([str(tmp_path / "runs")]) == tmp_path / "runs" / "_stats"
    assert es.default_out([str(run)]) == tmp_path / "runs" / "_stats"  # beside the run
    assert es.default_out([str(run), str(other)]) == tmp_path / "runs" / "_stats"
    assert es.default_out([str(run / "x" / "y")]) == tmp_path / "runs" / "_stats"
    write_sb3_run(tmp_path / "sb3" / "CartPole-v1", "PPO_1", [1.0])
    assert es.default_out([str(tmp_path / "sb3/CartPole-v1/PPO_1")]) == (
        tmp_path / "sb3" / "CartPole-v1" / "_stats"
    )
    (tmp_path / "tables").mkdir()
    table = tmp_path / "tables" / "scores.csv"
    assert es.default_out([str(table)]) == tmp_path / "tables" / "_stats"
    es.check_out(tmp_path / "new" / "deeper")  # not there yet: fine, made when written


def test_bad_out_folders(tmp_path):
    run = write_run(tmp_path, "CartPole-v1", "a2c", 0, eval_returns=[1.0])
    (tmp_path / "a_file").write_text("x")
    for out, message in [
        (tmp_path / "a_file", "a_file is a file, not a folder"),
        (tmp_path / "a_file" / "stats", "a_file is a file, not a folder"),
        (run / "stats", "is inside a run folder"),
    ]:
        with pytest.raises(SystemExit, match=message):
            es.check_out(out)


# --- the command line, end to end ---------------------------------------------------------

# (env, algorithm) -> per-seed eval returns (two episodes each, exact in float32)
EVAL_SCORES = {
    ("WindyGrid-v0", "a2c"): [60.0, 70.0, 75.0, 80.0],
    ("WindyGrid-v0", "reinforce"): [40.0, 50.0, 55.0, 65.0],
    ("CartPole-v1", "a2c"): [500.0, 500.0, 500.0],
    ("CartPole-v1", "reinforce"): [100.0, 200.0, 300.0],
    ("Hopper-v5", "decision_transformer_eval"): [1600.0],
    ("Custom-v0", "a2c"): [1.0, 2.0],
    ("Other-v0", "a2c"): [5.0, 6.0],
}


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory):
    """One CLI run over a folder holding every kind of input, its outputs parsed."""
    root = tmp_path_factory.mktemp("cli") / "runs"
    rng = np.random.default_rng(14)
    for (env_id, algorithm), scores in EVAL_SCORES.items():
        for seed, score in enumerate(scores):
            curve = rng.normal(score, 5.0, 60) if env_id == "WindyGrid-v0" else ()
            success = 1.0 if env_id == "WindyGrid-v0" else None
            write_run(root, env_id, algorithm, seed, [score - 1, score + 1], curve, success)
    # Scored from its last 100 training returns: 50 zeros, then 100 at 30.
    for seed in range(3):
        write_run(root, "WindyGrid-v0", "qlearning_tabular", seed, (), [0.0] * 50 + [30.0] * 100)
    write_run(root, "CartPole-v1", "untagged", 0)  # only charts/SPS
    corrupt = write_run(root, "CartPole-v1", "broken", 0, [3.0, 4.0])
    damaged = bytearray(event_file(corrupt).read_bytes())
    damaged[-10] ^= 0xFF
    event_file(corrupt).write_bytes(bytes(damaged))
    truncated = write_run(root, "Custom-v0", "a2c", 7, [8.0, 8.0])
    event_file(truncated).write_bytes(event_file(truncated).read_bytes()[:-3])  # drops SPS
    # Killed before anything but SPS was logged, and cut: skipped, the cut still noted.
    killed = write_run(root, "Custom-v0", "killed", 0)
    event_file(killed).write_bytes(event_file(killed).read_bytes()[:-3])
    # A --load-model re-evaluation, and a copy of a run: the same seed twice in a group.
    shutil.copytree(root / "Custom-v0__a2c__0__1700000000", root / "Custom-v0__a2c__0__1-eval")
    shutil.copytree(root / "Other-v0__a2c__0__1700000000", root / "Other-v0__a2c__0__1800000000")
    (root / "_stats").mkdir()  # a previous output folder: never read as runs
    shutil.copytree(root / "Other-v0__a2c__0__1700000000", root / "_stats" / "Other-v0__a2c__9__1")

    # --include-unfinished-runs: the Q-learning runs, without an evaluation, are scored and marked.
    result = run_cli(
        root, "--reps", 400, "--random-score", "Custom-v0=-10", "--expert-score", "Custom-v0=90",
        "--include-unfinished-runs",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    out = root / "_stats"
    with open(out / "scores.csv") as file:
        rows = list(csv.DictReader(file))
    return {
        "root": root,
        "out": out,
        "stdout": result.stdout,
        "stats": json.loads((out / "stats.json").read_text()),
        "rows": rows,
    }


def group(stats, env_id, algorithm):
    (entry,) = [g for g in stats["groups"] if (g["env_id"], g["algorithm"]) == (env_id, algorithm)]
    return entry


def test_cli_json_shape_and_values(cli_run):
    stats = cli_run["stats"]
    for entry in stats["groups"] + stats["aggregate"]:
        assert set(entry["metrics"]) == {"iqm", "mean", "median", "optimality_gap"}
        for metric in entry["metrics"].values():
            assert set(metric) == {"point", "ci_low", "ci_high"}
    assert {"env_id", "algorithm", "n_runs", "metrics"} <= set(stats["groups"][0])
    assert {"algorithm", "n_runs", "metrics"} <= set(stats["aggregate"][0])
    a2c = group(stats, "WindyGrid-v0", "a2c")
    x = np.array(EVAL_SCORES["WindyGrid-v0", "a2c"])
    assert a2c["n_runs"] == 4 and a2c["success_rate"] == 1.0
    assert a2c["metrics"]["iqm"]["point"] == pytest.approx(scipy.stats.trim_mean(x, 0.25))
    assert a2c["metrics"]["optimality_gap"]["point"] == pytest.approx(np.mean(80.21 - x))
    low, high = a2c["metrics"]["mean"]["ci_low"], a2c["metrics"]["mean"]["ci_high"]
    assert 60.0 <= low < x.mean() < high <= 80.0
    qlearning = group(stats, "WindyGrid-v0", "qlearning_tabular")
    assert qlearning["metrics"]["mean"]["point"] == pytest.approx(30.0)
    # Groups of a task come sorted by IQM, best first.
    windy = [g["algorithm"] for g in stats["groups"] if g["env_id"] == "WindyGrid-v0"]
    assert windy == ["a2c", "reinforce", "qlearning_tabular"]


def test_cli_bad_inputs_are_reported_not_fatal(cli_run):
    stats, stdout = cli_run["stats"], cli_run["stdout"]
    # All-equal scores: a zero-width interval.
    equal = group(stats, "CartPole-v1", "a2c")["metrics"]["iqm"]
    assert equal == {"point": 500.0, "ci_low": 500.0, "ci_high": 500.0}
    # One seed: the point estimate, the interval marked degenerate.
    single = group(stats, "Hopper-v5", "decision_transformer_eval")
    assert single["degenerate_interval"] and single["metrics"]["iqm"]["ci_low"] is None
    assert single["metrics"]["iqm"]["point"] == 1600.0 and "degenerate" in stdout
    # Runs without the tag and a corrupt file are skipped with the reason.
    reasons = {Path(s["run_dir"]).name.split("__")[1]: s["reason"] for s in stats["skipped"]}
    assert set(reasons) == {"untagged", "broken", "killed", "a2c"}
    assert "no eval/episodic_return or charts/episodic_return" in reasons["untagged"]
    assert "corrupt event file" in reasons["broken"] and "fails its checksum" in reasons["broken"]
    assert "### skipped runs" in stdout and "broken" in stdout
    # The truncated file is read, with a note, and the run marked unfinished (it is included
    # here); the output folder is not read as runs.
    assert group(stats, "Custom-v0", "a2c")["n_runs"] == 3
    assert group(stats, "Custom-v0", "a2c")["n_unfinished"] == 1
    cut = [note for note in stats["notes"] if "cut short" in note]
    assert len(cut) == 2 and any("Custom-v0__killed__0" in note for note in cut)
    # The re-evaluation is skipped by name; the copied run is a warning naming both folders.
    assert "Custom-v0__a2c__0__1-eval: a re-evaluation (--load-model)" in stdout
    (warning,) = [note for note in stats["notes"] if note.startswith("warning:")]
    assert "Other-v0 / a2c holds seed 0 2 times" in warning and "1800000000" in warning
    assert group(stats, "Other-v0", "a2c")["n_runs"] == 3  # 2 runs and the copy, not _stats'
    # Unfinished runs, scored from training returns, are named and marked in the table; so are
    # groups of 3 runs or fewer.
    (fallback,) = [note for note in stats["notes"] if "scored from" in note]
    assert fallback.startswith("3 unfinished runs (no eval/episodic_return")
    assert all(f"qlearning_tabular__{seed}" in fallback for seed in range(3))
    assert group(stats, "WindyGrid-v0", "qlearning_tabular")["n_unfinished"] == 3
    assert group(stats, "WindyGrid-v0", "a2c")["n_unfinished"] == 0
    assert "| qlearning_tabular | 3 (3 unfinished) |" in stdout and "| a2c | 4 |" in stdout
    assert stats["settings"]["include_unfinished_runs"] is True
    (few,) = [note for note in stats["notes"] if "3 runs or fewer" in note]
    assert "Hopper-v5 / decision_transformer_eval" in few and "WindyGrid-v0 / a2c" not in few


def test_cli_normalised_aggregate(cli_run):
    stats = cli_run["stats"]
    by_algorithm = {entry["algorithm"]: entry for entry in stats["aggregate"]}
    a2c = by_algorithm["a2c"]
    # Other-v0 has no reference: left out, with a note; Custom-v0's came from the flags.
    assert a2c["tasks"] == ["CartPole-v1", "Custom-v0", "WindyGrid-v0"]
    assert any("Other-v0 has no normalisation reference" in n for n in stats["notes"])
    windy = es.normalise(np.array(EVAL_SCORES["WindyGrid-v0", "a2c"]), (-94.58, 80.21))
    cartpole = es.normalise(np.full(3, 500.0), es.BUILTIN_REFERENCES["CartPole-v1"])
    custom = es.normalise(np.array([1.0, 2.0, 8.0]), (-10.0, 90.0))
    pooled = np.concatenate([windy, cartpole, custom])
    assert a2c["n_runs"] == 10
    assert a2c["metrics"]["iqm"]["point"] == pytest.approx(scipy.stats.trim_mean(pooled, 0.25))
    means = [windy.mean(), cartpole.mean(), custom.mean()]
    assert a2c["metrics"]["mean"]["point"] == pytest.approx(np.mean(means))
    assert a2c["metrics"]["median"]["point"] == pytest.approx(np.median(means))
    gap = np.mean([np.maximum(100 - t, 0).mean() for t in (windy, cartpole, custom)])
    assert a2c["metrics"]["optimality_gap"]["point"] == pytest.approx(gap)
    hopper = by_algorithm["decision_transformer_eval"]
    assert hopper["metrics"]["iqm"]["point"] == pytest.approx(
        100 * (1600 + 20.272305) / (3234.3 + 20.272305)
    )
    pairs = {(p["x"], p["y"]): p for p in stats["probability_of_improvement"]}
    # WindyGrid: a2c's 60 loses to reinforce's 65 only (15 of 16 pairs); CartPole: 500 wins all.
    improvement = pairs["a2c", "reinforce"]
    assert improvement["point"] == pytest.approx((15 / 16 + 1) / 2)
    assert improvement["tasks"] == ["CartPole-v1", "WindyGrid-v0"]
    assert 0.5 <= improvement["ci_low"] <= improvement["point"] <= improvement["ci_high"] <= 1


def test_cli_csv_table_and_plots(cli_run):
    rows, stdout, out = cli_run["rows"], cli_run["stdout"], cli_run["out"]
    header = "env_id,algorithm,seed,score,tag,unfinished,diverged,dataset,fingerprint,origin"
    assert ",".join(rows[0]) == header
    scored = sum(len(s) for s in EVAL_SCORES.values()) + 3 + 1 + 1  # qlearning, truncated, copy
    assert len(rows) == scored
    hopper = [r for r in rows if r["env_id"] == "Hopper-v5"]
    assert float(hopper[0]["score"]) == 1600.0 and Path(hopper[0]["origin"]).is_dir()
    tags = {(r["algorithm"], r["tag"]) for r in rows if r["env_id"] == "WindyGrid-v0"}
    assert ("qlearning_tabular", "charts/episodic_return") in tags
    assert ("a2c", "eval/episodic_return") in tags
    windy = stdout[stdout.index("### WindyGrid-v0") :].split("###")[1]
    assert windy.index("| a2c |") < windy.index("| reinforce |") < windy.index("| qlearning")
    assert "success rate" in windy and "### aggregate" in stdout
    for name in [
        "interval_estimates.png",
        "interval_estimates_WindyGrid-v0.png",
        "performance_profile.png",
        "probability_of_improvement.png",
        "learning_curves_WindyGrid-v0.png",
    ]:
        assert (out / name).stat().st_size > 10_000, name


def test_cli_errors_are_one_clear_line(tmp_path):
    missing = cli_in_process(tmp_path / "missing")
    assert_user_error(missing, "does not exist", str(tmp_path / "missing"))
    write_run(tmp_path / "runs", "CartPole-v1", "untagged", 0)
    result = cli_in_process(tmp_path / "runs")  # every run skipped: reasons on stdout, the error
    assert_user_error(result, "none of the 1 run folders has a score")
    assert "untagged__0" in result.stdout and "no eval/episodic_return" in result.stdout
    assert not (tmp_path / "runs" / "_stats").exists()  # nothing written on an error


def test_cli_bad_inputs_table(tmp_path):
    runs = tmp_path / "runs"
    write_run(runs, "CartPole-v1", "a2c", 0, eval_returns=[1.0])
    (tmp_path / "notes.txt").write_text("x")
    tables = {
        "no_seed.csv": "env_id,algorithm,score\nCartPole-v1,a2c,1.0\n",
        "words.csv": "env_id,algorithm,seed,score\nCartPole-v1,a2c,0,1.0\nCartPole-v1,a2c,1,abc\n",
        "empty.csv": "",
    }
    for name, text in tables.items():
        (tmp_path / name).write_text(text)
    cases = [
        ([tmp_path / "notes.txt"], "notes.txt is neither a runs folder nor a .csv score table"),
        ([runs, "--out", tmp_path / "notes.txt"], "notes.txt is a file, not a folder"),
        ([runs, "--out", "/proc/eval_stats_out"], "--out /proc/eval_stats_out: cannot write"),
        ([runs, "--pattern", "(?P<env_id>.+)"], "no named group (?P<algorithm>...), (?P<seed>"),
        ([runs, "--tag", "eval/mean_reward"], "no run logs --tag eval/mean_reward"),
        ([tmp_path / "no_seed.csv"], "no_seed.csv: no column seed"),
        ([tmp_path / "words.csv"], "words.csv line 3: needs an env_id"),
        ([tmp_path / "empty.csv"], "empty.csv: no rows"),
    ]
    for args, message in cases:
        assert_user_error(cli_in_process(*args, "--no-plots", "--reps", 10), message)


def test_help_reads_well():
    result = run_cli("--help")
    assert result.returncode == 0
    assert "[FOLDER|CSV ...]" in result.stdout and "--random-score ENV=VALUE" in result.stdout
    assert "[[STR" not in result.stdout and "(default: )" not in result.stdout
    assert "never inside a run" in result.stdout  # the --out rule
    assert "no better than a random one" in result.stdout  # the diverged-run rule
    assert "--skip-diverged-runs" in result.stdout


def test_score_tables_round_trip(cli_run):
    """scores.csv is itself a score table: read back, it gives the same statistics."""
    runs = es.read_score_table(cli_run["out"] / "scores.csv", None, None)
    assert len(runs) == len(cli_run["rows"])
    stats, _ = es.analyse(runs, es.parse_references([], []), 400, 1)
    for entry in stats["groups"]:
        original = group(cli_run["stats"], entry["env_id"], entry["algorithm"])
        assert entry["metrics"]["iqm"]["point"] == original["metrics"]["iqm"]["point"]
    # Constants stand in for missing columns.
    table = cli_run["out"].parent.parent / "one.csv"
    table.write_text("seed,score\n0,1.5\n1,2.5\n")
    runs = es.read_score_table(table, "CartPole-v1", "ppo")
    assert [(r.env_id, r.algorithm, r.seed, r.score) for r in runs] == [
        ("CartPole-v1", "ppo", 0, 1.5),
        ("CartPole-v1", "ppo", 1, 2.5),
    ]


def captured_plots(monkeypatch, stats, runs, tmp_path):
    """write_plots' figures, by file name, without rendering them."""
    figures = {}
    monkeypatch.setattr(es, "save", lambda figure, path: figures.setdefault(path.name, figure))
    for job in es.plot_jobs(stats, runs, tmp_path, seed=1):
        es.draw(job)
    return figures


def test_expected_return_curves_and_plot_labels(tmp_path, monkeypatch):
    """--tag charts/expected_return: scored from the last report, drawn under its own name."""
    for seed in range(2):
        writer = SummaryWriter(str(tmp_path / f"WindyGrid-v0__a2c__{seed}__{seed}"))
        for step, value in enumerate([-90.0, -20.0, 40.0 + seed]):
            writer.add_scalar("charts/expected_return", value, 1000 * step)
        writer.close()
    writer = SummaryWriter(str(tmp_path / "WindyGrid-v0__reinforce__0__0"))
    writer.add_scalar("charts/expected_return", 10.0, 0)
    writer.close()
    found = es.find_runs([str(tmp_path)], tmp_path / "_stats")
    runs, _, _ = es.collect_runs(found, tag="charts/expected_return")
    assert sorted(r.score for r in runs) == [10.0, 40.0, 41.0]
    stats, _ = es.analyse(runs, es.parse_references([], []), 200, 1)
    figures = captured_plots(monkeypatch, stats, runs, tmp_path)
    curves = figures["learning_curves_WindyGrid-v0.png"]
    assert curves.axes[0].get_ylabel() == "charts/expected_return"
    labels = [line.get_label() for line in curves.axes[0].get_lines()]
    assert labels == ["a2c (IQM of 2 seeds)", "reinforce (1 seed)"]
    assert "bands" in curves._suptitle.get_text()
    assert [ax.get_xlabel() for ax in curves.axes] == ["environment steps", "fraction of the run"]
    # Runs of one length: the fraction-of-run panel would repeat the first; it is left out.
    a2c = [r for r in runs if r.algorithm == "a2c"]
    stats, _ = es.analyse(a2c, es.parse_references([], []), 200, 1)
    figures = captured_plots(monkeypatch, stats, a2c, tmp_path)
    assert len(figures["learning_curves_WindyGrid-v0.png"].axes) == 1


def test_plots_with_one_run_per_algorithm(tmp_path, monkeypatch):
    runs = [
        es.ScoredRun("CartPole-v1", name, 0, "x", score, "eval/mean_reward")
        for name, score in (("ppo", 500.0), ("a2c", 480.0))
    ]
    stats, notes = es.analyse(runs, es.parse_references([], []), 200, 1)
    assert "2 groups have 3 runs or fewer" in notes[0]
    figures = captured_plots(monkeypatch, stats, runs, tmp_path)
    profile = figures["performance_profile.png"].axes[0]
    assert "bands" not in profile.get_title()
    # All runs near 100: the thresholds span the runs, not 0..100.
    taus = stats["performance_profile"]["tau"]
    assert 90 < taus[0] < 96 and 100 <= taus[-1] < 102
    (improvement,) = figures["probability_of_improvement.png"].axes
    assert [text.get_text() for text in improvement.texts] == ["1.00, 1 run"]
    stats, _ = es.analyse(runs, es.parse_references([], []), 200, 1, tau=(0.0, 150.0))
    assert stats["performance_profile"]["tau"][::50] == [0.0, 75.0, 150.0]


@pytest.mark.parametrize(
    "flags, message",
    [
        ({"reps": 0}, "--reps must be at least 1, got 0"),
        ({"last_n": 0}, "--last-n must be at least 1"),
        ({"seed": -1}, "--seed must be non-negative"),
        ({"tag": ""}, "--tag must not be empty"),
        ({"random_score": ("X-v0=1",)}, "X-v0 has one reference score"),
        ({"env_id": " "}, "--env-id must not be empty"),
        ({"inputs": ()}, "give at least one runs folder"),
        ({"tau": (50.0, 10.0)}, "--tau expects LOW HIGH"),
        ({"tau": (0.0, float("nan"))}, "--tau expects LOW HIGH"),
        ({"tau": (float("-inf"), 10.0)}, "--tau expects LOW HIGH, finite"),
        ({"random_score": ("X-v0=inf",), "expert_score": ("X-v0=1",)}, "ENV=NUMBER"),
        ({"seed": 2**32}, r"--seed must be non-negative and at most 2\*\*32 - 1"),
        ({"last_n": 5, "score": "mean"}, "--last-n 5 goes with --score last-n, not mean"),
        ({"env_id": "envs:"}, "--env-id must not be empty"),
    ],
)
def test_flag_validation(flags, message):
    with pytest.raises(SystemExit, match=message):
        es.validate(es.Args(**flags))


def test_seed_range_edges_and_last_n_means_last_n():
    for seed in (0, 2**32 - 1):  # NumPy's whole range is accepted and seeds the bootstrap
        es.validate(es.Args(seed=seed))
        assert es.rng_for(seed, "x").integers(10) in range(10)
    assert es.resolve_score("auto", None) == ("auto", 100)  # --last-n not given
    assert es.resolve_score("mean", None) == ("mean", 100)
    assert es.resolve_score("auto", 5) == ("last-n", 5)  # --last-n 5 alone: --score last-n
    assert es.resolve_score("last-n", 5) == ("last-n", 5)
    es.validate(es.Args(last_n=5, score="last-n"))


def test_cli_last_n_alone_scores_the_last_n_values(tmp_path):
    writer = SummaryWriter(str(tmp_path / "runs" / "WindyGrid-v0__a2c__0__1"))
    for episode in range(10):  # evaluation returns 1..10: auto scores their mean, 5.5
        writer.add_scalar("eval/episodic_return", episode + 1.0, episode)
    writer.close()
    result = cli_in_process(tmp_path / "runs", "--last-n", 3, "--no-plots", "--reps", 10)
    assert result.returncode == 0, result.stderr
    stats = json.loads((tmp_path / "runs" / "_stats" / "stats.json").read_text())
    assert stats["settings"]["score"] == "last-n" and stats["settings"]["last_n"] == 3
    assert group(stats, "WindyGrid-v0", "a2c")["metrics"]["mean"]["point"] == 9.0  # 8, 9, 10
    result = cli_in_process(tmp_path / "runs", "--no-plots", "--reps", 10)
    stats = json.loads((tmp_path / "runs" / "_stats" / "stats.json").read_text())
    assert stats["settings"]["score"] == "auto" and stats["settings"]["last_n"] == 100
    assert group(stats, "WindyGrid-v0", "a2c")["metrics"]["mean"]["point"] == 5.5
    result = cli_in_process(tmp_path / "runs", "--last-n", 3, "--score", "max", "--no-plots")
    assert_user_error(result, "--last-n 3 goes with --score last-n, not max")


def test_a_module_prefix_names_the_same_task(tmp_path):
    """gymnasium.make("envs:WindyGrid-v0") makes WindyGrid-v0: one env, one task, its
    references, from folder names, --env-id, score tables and reference flags alike."""
    write_run(tmp_path / "plain", "WindyGrid-v0", "a2c", 0, eval_returns=[60.0])
    write_run(tmp_path / "prefixed", "envs:WindyGrid-v0", "a2c", 1, eval_returns=[70.0])
    found = es.find_runs([str(tmp_path / "plain"), str(tmp_path / "prefixed")], tmp_path / "o")
    assert identities(found) == [
        ("WindyGrid-v0", "a2c", 0, False),
        ("WindyGrid-v0", "a2c", 1, False),
    ]
    found = es.find_runs([str(tmp_path / "plain")], tmp_path / "o", env_id="envs:WindyGrid-v0")
    assert identities(found) == [("WindyGrid-v0", "a2c", 0, False)]
    table = tmp_path / "table.csv"
    table.write_text("env_id,algorithm,seed,score\nmy.pkg.envs:WindyGrid-v0,ppo,0,50.0\n")
    assert es.read_score_table(table, None, None)[0].env_id == "WindyGrid-v0"
    refs = es.parse_references(["envs:New-v0=-5"], ["New-v0=5"])
    assert refs["New-v0"] == (-5.0, 5.0) and "envs:New-v0" not in refs
    assert es.task_id("ALE/Pong-v5") == "ALE/Pong-v5"  # a namespace is part of the id
    result = cli_in_process(
        tmp_path / "plain", "--env-id", "envs:WindyGrid-v0", "--no-plots", "--reps", 10
    )
    assert result.returncode == 0, result.stderr
    assert "### WindyGrid-v0: raw score (random -94.58, expert 80.21)" in result.stdout
    assert "no normalisation reference" not in result.stdout and "### aggregate" in result.stdout


def write_curve_run(root, algorithm, seed, steps, value):
    """A run that logs charts/expected_return = value at the given steps."""
    writer = SummaryWriter(str(root / f"WindyGrid-v0__{algorithm}__{seed}__{seed}"))
    for step in steps:
        writer.add_scalar("charts/expected_return", value, step)
    writer.close()


@pytest.mark.filterwarnings("error::RuntimeWarning")
def test_learning_curves_of_runs_of_different_lengths(tmp_path, monkeypatch):
    """One run ends before another's first report (a2c --total-episodes 500 beside a full
    run): each run is drawn on its own against steps, their IQM against the fraction of the
    run, and a note says why; runs that overlap get their IQM over the steps all of them log."""
    write_curve_run(tmp_path, "a2c", 0, range(1000, 5001, 1000), 1.0)  # ends at 5000
    write_curve_run(tmp_path, "a2c", 1, range(6000, 30001, 6000), 3.0)  # starts at 6000
    write_curve_run(tmp_path, "ppo", 0, range(0, 10001, 1000), 1.0)
    write_curve_run(tmp_path, "ppo", 1, range(2000, 20001, 2000), 3.0)
    found = es.find_runs([str(tmp_path)], tmp_path / "_stats")
    runs, _, _ = es.collect_runs(found, tag="charts/expected_return")
    stats, _ = es.analyse(runs, es.parse_references([], []), 200, 1)
    figures, notes = {}, []
    monkeypatch.setattr(es, "save", lambda figure, path: figures.setdefault(path.name, figure))
    for job in es.plot_jobs(stats, runs, tmp_path, 1, notes):
        es.draw(job)
    (note,) = notes
    assert note.startswith("WindyGrid-v0 / a2c: no environment step is logged by all 2 runs")
    assert "a2c__0__0 ends at step 5000" in note and "a2c__1__1 starts at step 6000" in note
    steps_ax, fraction_ax = figures["learning_curves_WindyGrid-v0.png"].axes
    colors = es.algorithm_colors(["a2c", "ppo"])
    a2c = [line for line in steps_ax.get_lines() if line.get_color() == colors["a2c"]]
    assert [list(line.get_xdata()) for line in a2c] == [
        list(range(1000, 5001, 1000)),
        list(range(6000, 30001, 6000)),
    ]
    assert a2c[0].get_label() == "a2c (2 seeds one by one: no step all reach)"
    # The overlapping runs: their IQM (here the mean, 2.0) only where both have reported.
    (ppo,) = [line for line in steps_ax.get_lines() if line.get_color() == colors["ppo"]]
    x = ppo.get_xdata()
    assert 2000 < x[0] < x[-1] < 10000 and (ppo.get_ydata() == 2.0).all()
    assert ppo.get_label() == "ppo (IQM of 2 seeds)"
    iqms = fraction_ax.get_lines()  # one per algorithm: the runs share fractions
    assert len(iqms) == 2 and all(np.isfinite(line.get_ydata()).all() for line in iqms)


def test_binned_curve_carries_the_level_from_before_the_grid():
    edges = np.array([2000.0, 2500.0, 3000.0, 3500.0])
    x, y = np.array([0.0, 1000.0, 3000.0]), np.array([1.0, 5.0, 9.0])
    np.testing.assert_array_equal(es.binned_curve(x, y, edges), [5.0, 5.0, 9.0])
    assert es.shared_span([np.array([0, 10]), np.array([5, 20])]) == (5, 10)
    assert es.shared_span([np.array([0, 10]), np.array([10, 20])]) is None


def earlier_call(out_dir, *names):
    """A folder as an earlier eval_stats call left it: its stats.json and its other files."""
    out_dir.mkdir(parents=True)
    (out_dir / "stats.json").write_text(json.dumps({"groups": [], "settings": {}}))
    for name in names:
        (out_dir / name).write_bytes(b"\x89PNG old")


def test_out_holds_exactly_this_calls_results(tmp_path):
    runs = tmp_path / "runs"
    write_run(runs, "CartPole-v1", "a2c", 0, eval_returns=[100.0])
    out = tmp_path / "out"
    old_plots = ["learning_curves_Old-v0.png", "interval_estimates_Old-v0.png"]
    earlier_call(out, *old_plots, "performance_profile.png")
    # Not eval_stats' outputs, though beside them: left alone.
    (out / "notes.md").write_text("mine")
    (out / "interval_estimates.png.bak").write_text("mine")
    (out / "learning_curves_dir.png").mkdir()
    result = cli_in_process(runs, "--out", out, "--no-plots", "--reps", 10)
    assert result.returncode == 0, result.stderr
    assert sorted(path.name for path in out.iterdir()) == [
        "interval_estimates.png.bak",
        "learning_curves_dir.png",
        "notes.md",
        "scores.csv",
        "stats.json",
    ]
    assert result.stdout.strip().splitlines()[-1] == (
        "removed 3 files an earlier eval_stats call wrote there: interval_estimates_Old-v0.png, "
        "learning_curves_Old-v0.png, performance_profile.png"
    )
    assert json.loads((out / "stats.json").read_text())["groups"][0]["env_id"] == "CartPole-v1"
    result = cli_in_process(runs, "--out", out, "--no-plots", "--reps", 10)  # nothing stale now
    assert result.returncode == 0 and "removed" not in result.stdout


def test_out_that_is_not_an_eval_stats_folder_is_refused(tmp_path):
    runs = tmp_path / "runs"
    write_run(runs, "CartPole-v1", "a2c", 0, eval_returns=[100.0])
    mine = tmp_path / "mine"  # e.g. --out . where rliable's figures or another stats.json lie
    mine.mkdir()
    (mine / "performance_profile.png").write_bytes(b"mine")
    (mine / "stats.json").write_text('{"mine": 1}')
    table = tmp_path / "tables" / "scores.csv"
    table.parent.mkdir()
    table.write_text("env_id,algorithm,seed,score\nCartPole-v1,a2c,0,1.0\n")
    for args, message in [
        ([runs, "--out", mine], "performance_profile.png, stats.json, which eval_stats did not"),
        ([runs, "--out", runs], "--out " + str(runs) + " is the folder searched for runs"),
        ([table, "--out", table.parent], "would overwrite the score table"),
    ]:
        assert_user_error(cli_in_process(*args, "--no-plots", "--reps", 10), message)
    assert sorted(path.name for path in mine.iterdir()) == ["performance_profile.png", "stats.json"]
    assert (mine / "stats.json").read_text() == '{"mine": 1}'
    assert table.read_text().endswith("CartPole-v1,a2c,0,1.0\n")


def test_stable_baselines3_runs_score_their_final_evaluation(tmp_path):
    """A real client: SB3's PPO with tensorboard_log and an EvalCallback, scored by the
    README's command; each run's score is the final evaluation's mean as SB3 logged it."""
    import gymnasium as gym
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import EvalCallback
    from stable_baselines3.common.monitor import Monitor

    logged, threads = {}, torch.get_num_threads()
    torch.set_num_threads(1)  # tiny networks: threads only contend
    for seed in range(2):
        model = PPO(
            "MlpPolicy",
            "CartPole-v1",
            n_steps=128,
            batch_size=64,
            n_epochs=1,
            seed=seed,
            device="cpu",
            tensorboard_log=str(tmp_path / "sb3_logs" / "CartPole-v1"),
        )
        evaluation = EvalCallback(
            Monitor(gym.make("CartPole-v1")),
            eval_freq=200,
            n_eval_episodes=2,
            log_path=str(tmp_path / f"evaluations_{seed}"),
            verbose=0,
        )
        model.learn(600, callback=evaluation, tb_log_name="PPO")
        logged[seed + 1] = evaluation.last_mean_reward  # SB3 counts runs PPO_1, PPO_2, ...
        assert len(evaluation.evaluations_results) == 3  # the score must pick the last
    torch.set_num_threads(threads)
    result = cli_in_process(tmp_path / "sb3_logs", "--tag", "eval/mean_reward", "--reps", 200,
                            "--no-plots")  # fmt: skip
    assert result.returncode == 0, result.stderr
    with open(tmp_path / "sb3_logs" / "_stats" / "scores.csv") as file:
        rows = list(csv.DictReader(file))
    assert {(r["env_id"], r["algorithm"], r["tag"]) for r in rows} == {
        ("CartPole-v1", "PPO", "eval/mean_reward")
    }
    scores = {int(r["seed"]): float(r["score"]) for r in rows}
    assert scores == pytest.approx(logged, rel=1e-6)  # TensorBoard keeps float32
    assert "### aggregate" in result.stdout  # CartPole's references apply to SB3's tag too


def test_percentile_interval_is_numpys():
    draws = np.random.default_rng(15).normal(size=(4001, 3))
    for data in (draws, draws[:, 0], draws[:7]):
        np.testing.assert_allclose(
            es.percentile_interval(data), np.percentile(data, [2.5, 97.5], axis=0), rtol=1e-12
        )


# --- unfinished runs, spreadsheets, files cut short -------------------------------------


def test_unfinished_runs_are_left_out_unless_asked_and_marked_when_included(tmp_path, monkeypatch):
    runs = tmp_path / "runs"
    for seed in range(3):  # finished: a final evaluation
        write_run(runs, "WindyGrid-v0", "a2c", seed, [50.0 + seed], [10.0] * 5)
    for seed in range(3, 5):  # killed before it: training returns only
        write_run(runs, "WindyGrid-v0", "a2c", seed, (), [10.0] * 5)
    result = cli_in_process(runs, "--no-plots", "--reps", 10)
    assert result.returncode == 0, result.stderr
    stats = json.loads((runs / "_stats" / "stats.json").read_text())
    a2c = group(stats, "WindyGrid-v0", "a2c")
    assert a2c["n_runs"] == 3 and a2c["n_unfinished"] == 0
    assert a2c["metrics"]["mean"]["point"] == 51.0
    assert [s["unfinished"] for s in stats["skipped"]] == [
        "no eval/episodic_return: killed or partial?"
    ] * 2
    (line,) = [line for line in result.stdout.splitlines() if "unfinished run" in line]
    assert line.startswith("- 2 unfinished runs (no eval/episodic_return: killed or partial?)")
    assert "--include-unfinished-runs" in line and "a2c__3__" in line and "a2c__4__" in line
    assert "| a2c | 3 |" in result.stdout

    result = cli_in_process(runs, "--no-plots", "--reps", 10, "--include-unfinished-runs")
    stats = json.loads((runs / "_stats" / "stats.json").read_text())
    a2c = group(stats, "WindyGrid-v0", "a2c")
    assert a2c["n_runs"] == 5 and a2c["n_unfinished"] == 2 and not stats["skipped"]
    assert a2c["metrics"]["mean"]["point"] == pytest.approx((50 + 51 + 52 + 10 + 10) / 5)
    assert "| a2c | 5 (2 unfinished) |" in result.stdout
    found = es.find_runs([str(runs)], runs / "_stats")
    scored, _, _ = es.collect_runs(found, include_unfinished_runs=True)
    stats, _ = es.analyse(scored, es.parse_references([], []), 10, 1)
    figures = captured_plots(monkeypatch, stats, scored, tmp_path)
    labels = [
        t.get_text()
        for t in figures["interval_estimates_WindyGrid-v0.png"].axes[0].get_yticklabels()
    ]
    assert labels == ["a2c (2 unfinished)"]

    killed = tmp_path / "killed"
    write_run(killed, "WindyGrid-v0", "a2c", 0, (), [10.0] * 5)
    result = cli_in_process(killed, "--no-plots", "--reps", 10)
    assert_user_error(
        result,
        "none of the 1 run folders has a score (see stdout); 1 of them unfinished: "
        "--include-unfinished-runs scores them, marked",
    )


TABLE = [("CartPole-v1", "a2c", 0, 1.5), ("CartPole-v1", "a2c", 1, 2.0)]
SPREADSHEET_TABLES = {
    "plain": b"env_id,algorithm,seed,score\nCartPole-v1,a2c,0,1.5\nCartPole-v1,a2c,1,2\n",
    # Excel's "CSV UTF-8": a byte-order mark, CRLF, empty lines at the end
    "utf-8 bom, crlf": b"\xef\xbb\xbfenv_id,algorithm,seed,score\r\n"
    b"CartPole-v1,a2c,0,1.5\r\nCartPole-v1,a2c,1,2\r\n\r\n\r\n",
    # European Excel: `;` and a decimal comma, quoted headers, formatted empty rows
    "semicolon": b'\xef\xbb\xbf"env_id";"algorithm";"seed";"score"\r\n'
    b"CartPole-v1;a2c;0;1,5\r\nCartPole-v1;a2c;1;2\r\n;;;\r\n;;;\r\n",
    "sep= line": b"sep=;\r\nenv_id;algorithm;seed;score\r\nCartPole-v1;a2c;0;1,5\r\n"
    b"CartPole-v1;a2c;1;2,0\r\n",
    # Excel's "Unicode Text": UTF-16 with a byte-order mark, tabs
    "utf-16 tabs": "env_id\talgorithm\tseed\tscore\r\nCartPole-v1\ta2c\t0\t1,5\r\n"
    "CartPole-v1\ta2c\t1\t2\r\n".encode("utf-16"),
    "padded, trailing comma": b" env_id , Algorithm ,seed,score,\n"
    b"CartPole-v1,a2c,0,1.5,\nCartPole-v1,a2c,1,2,\n",
}


@pytest.mark.parametrize("name", SPREADSHEET_TABLES)
def test_score_tables_as_spreadsheets_save_them(tmp_path, name):
    table = tmp_path / "scores.csv"
    table.write_bytes(SPREADSHEET_TABLES[name])
    if name.startswith("padded"):  # a header is matched as written, spaces aside
        with pytest.raises(SystemExit, match="no column algorithm .*its header, split at ','"):
            es.read_score_table(table, None, None)
        runs = es.read_score_table(table, None, "a2c")
    else:
        runs = es.read_score_table(table, None, None)
    assert [(r.env_id, r.algorithm, r.seed, r.score) for r in runs] == TABLE
    first_line = 3 if name == "sep= line" else 2
    assert [r.origin for r in runs] == [f"{table} line {first_line + i}" for i in range(2)]


def test_score_tables_spreadsheets_get_wrong_are_one_clear_line(tmp_path):
    cases = {
        # the bug report: "no column env_id" for a table saved with a byte-order mark
        "bom.csv": (b"\xef\xbb\xbfenv_id,algorithm,seed,score\r\nCartPole-v1,a2c,0,1.5\r\n", None),
        "latin1.csv": (
            "env_id,algorithm,seed,score\nCartPole-v1,réinforce,0,1.5\n".encode("latin-1"),
            "latin1.csv: not UTF-8 text (byte 0xe9 on line 2): save it as CSV UTF-8",
        ),
        "decimal_comma.csv": (
            b"env_id,algorithm,seed,score\nCartPole-v1,a2c,0,1,5\n",
            "decimal_comma.csv line 2: 5 cells under a header of 4 (split at ','; a decimal "
            "comma needs ';' or tabs)",
        ),
        "blank_line_then_bad.csv": (
            b"env_id,algorithm,seed,score\n\nCartPole-v1,a2c,0,x\n",
            "blank_line_then_bad.csv line 3: needs an env_id",  # the line a spreadsheet shows
        ),
    }
    for name, (content, message) in cases.items():
        (tmp_path / name).write_bytes(content)
        result = cli_in_process(
            tmp_path / name, "--no-plots", "--reps", 10, "--out", tmp_path / "o"
        )
        if message is None:
            assert result.returncode == 0, result.stderr
            assert "| a2c | 1 |" in result.stdout
        else:
            assert_user_error(result, message)


def test_zeros_after_the_last_record_are_a_cut_not_corruption(tmp_path):
    """A machine that crashed may leave allocated but unwritten blocks: zeros."""
    run = write_run(tmp_path, "CartPole-v1", "a2c", 0, [5.0, 7.0])
    path = event_file(run)
    path.write_bytes(path.read_bytes() + bytes(4096))
    notes = []
    assert es.read_run_scalars(run, notes)["eval/episodic_return"][1].tolist() == [5.0, 7.0]
    assert len(notes) == 1 and "cut short" in notes[0]
    path.write_bytes(path.read_bytes()[:-4096] + bytes(100) + b"x")  # not only zeros: corrupt
    with pytest.raises(es.CorruptEventFile, match="fails its checksum"):
        es.read_run_scalars(run, [])


def test_outputs_are_written_whole_or_not_at_all(tmp_path):
    path = tmp_path / "stats.json"
    path.write_text("earlier, whole")

    def stopped(partial):
        partial.write_text("half of")
        raise KeyboardInterrupt  # Ctrl-C in the middle of the write

    with pytest.raises(KeyboardInterrupt):
        es.write_whole(path, stopped)
    assert path.read_text() == "earlier, whole" and os.listdir(tmp_path) == ["stats.json"]
    es.write_whole(path, lambda partial: partial.write_text("new"))
    assert path.read_text() == "new" and os.listdir(tmp_path) == ["stats.json"]


# --- diverged runs, and event files cut short ---------------------------------------------

WINDY_RANDOM = es.BUILTIN_REFERENCES["WindyGrid-v0"][0]  # -94.58


def test_a_diverged_run_is_a_failure_at_the_random_score(tmp_path, monkeypatch):
    runs = tmp_path / "runs"
    for seed, score in enumerate([60.0, 70.0, 75.0, 80.0]):
        write_run(runs, "WindyGrid-v0", "a2c", seed, [score], [10.0] * 6, success=1.0)
    # Its training returns turned NaN: charts/diverged, and no evaluation.
    diverged = write_run(
        runs, "WindyGrid-v0", "a2c", 4, (), [10.0] * 3 + [float("nan")] * 3, diverged_at=40
    )
    result = cli_in_process(runs, "--no-plots", "--reps", 10)
    assert result.returncode == 0, result.stderr
    stats = json.loads((runs / "_stats" / "stats.json").read_text())
    a2c = group(stats, "WindyGrid-v0", "a2c")
    # By hand: sorted -94.58, 60, 70, 75, 80; the IQM is the mean of the middle three.
    assert a2c["n_runs"] == 5 and a2c["n_diverged"] == 1 and a2c["n_unfinished"] == 0
    assert a2c["metrics"]["iqm"]["point"] == pytest.approx((60 + 70 + 75) / 3)
    assert a2c["metrics"]["mean"]["point"] == pytest.approx((285 + WINDY_RANDOM) / 5)
    assert a2c["success_rate"] == pytest.approx(0.8)  # the diverged run failed
    (aggregate,) = stats["aggregate"]
    assert aggregate["n_diverged"] == 1
    normalised = es.normalise(np.array([60.0, 70.0, 75.0]), es.BUILTIN_REFERENCES["WindyGrid-v0"])
    assert aggregate["metrics"]["iqm"]["point"] == pytest.approx(normalised.mean())
    assert result.stdout.count("| a2c | 5 (1 diverged) |") == 2  # the task's table, the aggregate
    assert not stats["skipped"]
    with open(runs / "_stats" / "scores.csv") as file:
        rows = {row["origin"]: row for row in csv.DictReader(file)}
    row = rows[str(diverged)]
    assert float(row["score"]) == WINDY_RANDOM and row["tag"] == "charts/diverged"
    assert row["diverged"] == "1" and [r["diverged"] for r in rows.values()].count("0") == 4
    read_back = es.read_score_table(runs / "_stats" / "scores.csv", None, None)
    assert sum(run.diverged for run in read_back) == 1  # the mark survives a round trip

    # Its curve keeps the finite returns, and the IQM band over the seeds stays a number.
    found = es.find_runs([str(runs)], runs / "_stats")
    scored, _, _ = es.collect_runs(found)
    (failed,) = [run for run in scored if run.diverged]
    assert failed.curve[0].tolist() == [10, 20, 30] and failed.curve[1].tolist() == [10.0] * 3
    ((x, point, low, high),) = es.learning_curves(
        [run.curve for run in scored], np.random.default_rng(0), fraction=False
    )[0]
    assert x[-1] <= 30 and (point == 10.0).all() and (low == 10.0).all() and (high == 10.0).all()
    stats, _ = es.analyse(scored, es.parse_references([], []), 10, 1)
    figures = captured_plots(monkeypatch, stats, scored, tmp_path)
    (label,) = figures["interval_estimates_WindyGrid-v0.png"].axes[0].get_yticklabels()
    assert label.get_text() == "a2c (1 diverged)"

    # Left out on request: listed under skipped runs, with the reason.
    result = cli_in_process(runs, "--no-plots", "--reps", 10, "--skip-diverged-runs")
    assert result.returncode == 0, result.stderr
    stats = json.loads((runs / "_stats" / "stats.json").read_text())
    a2c = group(stats, "WindyGrid-v0", "a2c")
    assert a2c["n_runs"] == 4 and a2c["n_diverged"] == 0
    assert a2c["metrics"]["mean"]["point"] == pytest.approx(285 / 4)
    (skipped,) = stats["skipped"]
    assert skipped["diverged"] and skipped["run_dir"] == str(diverged)
    line = f"- {diverged}: diverged at global_step=40 (charts/diverged), left out: "
    assert line + "--skip-diverged-runs" in result.stdout.split("### skipped runs")[1]
    assert "| a2c | 4 |" in result.stdout and stats["settings"]["skip_diverged_runs"] is True


def test_a_diverged_run_without_a_random_score_is_left_out_and_named(tmp_path):
    runs = tmp_path / "runs"
    for seed, score in enumerate([-300.0, -200.0, -250.0, -150.0]):
        write_run(runs, "Pendulum-v1", "td3", seed, [score])
    diverged = write_run(runs, "Pendulum-v1", "td3", 4, diverged_at=1200)
    result = cli_in_process(runs, "--no-plots", "--reps", 10)
    assert result.returncode == 0, result.stderr
    stats = json.loads((runs / "_stats" / "stats.json").read_text())
    td3 = group(stats, "Pendulum-v1", "td3")
    assert td3["n_runs"] == 4 and td3["n_diverged"] == 0 and td3["n_diverged_left_out"] == 1
    assert td3["metrics"]["mean"]["point"] == -225.0
    assert "| td3 | 4 (+1 diverged, left out: no random score) |" in result.stdout
    (skipped,) = stats["skipped"]
    assert skipped["run_dir"] == str(diverged) and skipped["reason"] == (
        "diverged at global_step=1200 (charts/diverged), left out: Pendulum-v1 has no random "
        "score to count it at (give --random-score Pendulum-v1=X and --expert-score "
        "Pendulum-v1=Y)"
    )
    (note,) = [note for note in stats["notes"] if note.startswith("Pendulum-v1 has no")]
    assert note.endswith(
        "; 1 diverged run left out too (a diverged run counts at the random score)"
    )
    # Given a random score, it counts at it.
    references = ["--random-score", "Pendulum-v1=-1200", "--expert-score", "Pendulum-v1=-150"]
    result = cli_in_process(runs, "--no-plots", "--reps", 10, *references)
    stats = json.loads((runs / "_stats" / "stats.json").read_text())
    td3 = group(stats, "Pendulum-v1", "td3")
    assert td3["n_runs"] == 5 and td3["n_diverged"] == 1 and td3["n_diverged_left_out"] == 0
    assert td3["metrics"]["mean"]["point"] == pytest.approx((-900 - 1200) / 5)
    assert "| td3 | 5 (1 diverged) |" in result.stdout and not stats["skipped"]


def test_a_nan_score_without_the_tag_is_a_diverged_run(tmp_path):
    """Another project's run that logs no charts/diverged: its score from the tag is NaN."""
    write_run(tmp_path, "CartPole-v1", "ppo", 0, [float("nan"), 200.0])
    write_run(tmp_path, "Other-v0", "ppo", 0, [float("inf")])
    found = es.find_runs([str(tmp_path)], tmp_path / "_stats")
    for tag in (None, "eval/episodic_return"):
        runs, skipped, _ = es.collect_runs(found, tag)
        (run,) = runs
        assert run.diverged and run.score == es.BUILTIN_REFERENCES["CartPole-v1"][0]
        assert run.tag == "eval/episodic_return" and not run.unfinished
        (other,) = skipped
        assert other["diverged"] and other["reason"].startswith(
            "diverged: its score from eval/episodic_return is inf, left out: Other-v0 has no "
            "random score"
        )


def test_a_cut_event_file_is_an_unfinished_run(tmp_path):
    runs = tmp_path / "runs"
    for seed, score in enumerate([50.0, 60.0, 70.0]):
        write_run(runs, "WindyGrid-v0", "a2c", seed, [score])
    write_run(runs, "WindyGrid-v0", "a2c", 3, diverged_at=40)
    # Killed while it wrote its evaluation: cut inside the 10th episode's record.
    cut = write_run(runs, "WindyGrid-v0", "a2c", 4, np.arange(1.0, 11.0))
    path = event_file(cut)
    last = 16 + len(es.read_event_records(path)[0][-1])  # the charts/SPS record
    path.write_bytes(path.read_bytes()[: -last - 2])
    result = cli_in_process(runs, "--no-plots", "--reps", 10)
    assert result.returncode == 0, result.stderr
    stats = json.loads((runs / "_stats" / "stats.json").read_text())
    a2c = group(stats, "WindyGrid-v0", "a2c")
    assert a2c["n_runs"] == 4 and a2c["n_unfinished"] == 0 and a2c["n_diverged"] == 1
    (skipped,) = stats["skipped"]
    assert skipped["unfinished"] == "an event file cut short: killed mid-write?"
    assert skipped["reason"].startswith(f"unfinished: {path}: last record cut short")
    assert (
        "- 1 unfinished run (an event file cut short: killed mid-write?), left out; "
        f"--include-unfinished-runs scores them from what they logged, marked: {cut}"
    ) in result.stdout
    assert any(note.startswith(f"{path}: last record cut short") for note in stats["notes"])
    # Included: scored from the 9 evaluation episodes before the cut, and marked.
    result = cli_in_process(runs, "--no-plots", "--reps", 10, "--include-unfinished-runs")
    stats = json.loads((runs / "_stats" / "stats.json").read_text())
    a2c = group(stats, "WindyGrid-v0", "a2c")
    assert a2c["n_runs"] == 5 and a2c["n_unfinished"] == 1 and not stats["skipped"]
    assert a2c["metrics"]["mean"]["point"] == pytest.approx((180 + WINDY_RANDOM + 5.0) / 5)
    assert "| a2c | 5 (1 unfinished, 1 diverged) |" in result.stdout
    with open(runs / "_stats" / "scores.csv") as file:
        (row,) = [row for row in csv.DictReader(file) if row["origin"] == str(cut)]
    assert float(row["score"]) == 5.0 and row["unfinished"] == "1"
    # Whatever the tag.
    found = es.find_runs([str(runs)], runs / "_stats")
    _, skipped, _ = es.collect_runs(found, tag="eval/episodic_return")
    assert [entry["run_dir"] for entry in skipped] == [str(cut)]
    scored, _, _ = es.collect_runs(found, tag="eval/episodic_return", include_unfinished_runs=True)
    assert [run.unfinished for run in scored].count(True) == 1


# --- offline runs: the dataset is part of the task ------------------------------------------

MEDIUM, REPLAY = "0123456789abcdef", "fedcba9876543210"  # fingerprints of two contents


def write_offline_run(root, algorithm, seed, dataset, eval_returns=(), greedy_returns=()):
    """A run folder as the offline scripts write it: the dataset record at step 0 (dataset =
    (name, fingerprint), or None for a run older than the record), its interval evaluations
    (charts/greedy_return every 1,000 updates) and, finished, its final evaluation."""
    run_dir = Path(root) / f"Hopper-v5__{algorithm}__{seed}__{1700000000 + seed}"
    writer = SummaryWriter(str(run_dir))
    if dataset is not None:
        writer.add_text("dataset", f"{dataset[0]} sha256:{dataset[1]}")
    for index, value in enumerate(greedy_returns):
        writer.add_scalar("charts/greedy_return", value, 1000 * (index + 1))
    for episode, value in enumerate(eval_returns):
        writer.add_scalar("eval/episodic_return", value, episode)
    writer.close()
    return run_dir


def test_the_dataset_record_is_read_from_the_text_summary(tmp_path):
    run = write_offline_run(tmp_path, "td3_bc", 0, ("/data/hopper-medium.pkl", MEDIUM), [900.0])
    log = es.read_run(run, [])
    assert es.dataset_record(log.texts) == ("/data/hopper-medium.pkl", MEDIUM)
    assert log.scalars["eval/episodic_return"][1].tolist() == [900.0]
    assert es.dataset_record({}) is None  # an online run
    # The Decision Transformer's older text is no record; two contents in one run are refused.
    assert es.dataset_record({"dataset": ["/data/x.pkl: 2 trajectories"]}) is None
    with pytest.raises(LookupError, match="its event files name 2 datasets"):
        es.dataset_record({"dataset": [f"a.pkl sha256:{MEDIUM}", f"a.pkl sha256:{REPLAY}"]})
    # Task labels: the base name; two contents under one base name: the fingerprints' digits.
    labels = es.dataset_labels(
        {MEDIUM: {"/data/hopper-medium.pkl", "/copy/m.pkl"}, REPLAY: {"mujoco/hopper/medium-v0"}}
    )
    assert labels == {MEDIUM: "hopper-medium.pkl", REPLAY: "medium-v0"}
    twins = es.dataset_labels({MEDIUM: {"/a/hopper.pkl"}, "0123456700000000": {"/b/hopper.pkl"}})
    assert twins == {
        MEDIUM: "hopper.pkl sha256:012345678",  # 8 digits would not tell them apart
        "0123456700000000": "hopper.pkl sha256:012345670",
    }


@pytest.fixture(scope="module")
def offline_runs(tmp_path_factory):
    """td3_bc on two datasets (one of them under two names), an online run of the same env."""
    root = tmp_path_factory.mktemp("offline") / "runs"
    for seed, score in enumerate([900.0, 910.0]):
        write_offline_run(root / "medium", "td3_bc", seed, ("/data/hopper-medium.pkl", MEDIUM),
                          [score], [800.0, 850.0])  # fmt: skip
    # The same content copied under another name: the same task.
    write_offline_run(root / "copy", "td3_bc", 2, ("/copy/medium-copy.pkl", MEDIUM), [920.0],
                      [800.0, 860.0])  # fmt: skip
    for seed, score in enumerate([1000.0, 1100.0, 1200.0]):
        write_offline_run(root / "replay", "td3_bc", seed, ("/data/hopper-replay.pkl", REPLAY),
                          [score], [700.0, 750.0])  # fmt: skip
    write_run(root / "online", "Hopper-v5", "ppo_continuous_action", 0, [1500.0], [10.0] * 3)
    return root


def test_runs_on_two_datasets_are_two_tasks(offline_runs, tmp_path):
    out = tmp_path / "out"
    result = cli_in_process(offline_runs, "--no-plots", "--reps", 10, "--out", out)
    assert result.returncode == 0, result.stderr
    stats = json.loads((out / "stats.json").read_text())
    rows = {(g["task"], g["algorithm"]): g for g in stats["groups"]}
    medium, replay = "Hopper-v5 [hopper-medium.pkl]", "Hopper-v5 [hopper-replay.pkl]"
    assert set(rows) == {
        (medium, "td3_bc"),
        (replay, "td3_bc"),
        ("Hopper-v5 [no dataset record]", "ppo_continuous_action"),
    }
    assert rows[medium, "td3_bc"]["n_runs"] == 3  # two names, one content: pooled
    assert rows[medium, "td3_bc"]["metrics"]["mean"]["point"] == pytest.approx(910.0)
    assert rows[medium, "td3_bc"]["dataset"] == {
        "names": ["/copy/medium-copy.pkl", "/data/hopper-medium.pkl"],
        "sha256": MEDIUM,
    }
    assert rows[replay, "td3_bc"]["n_runs"] == 3 and rows[replay, "td3_bc"]["env_id"] == "Hopper-v5"
    (aggregate,) = [entry for entry in stats["aggregate"] if entry["algorithm"] == "td3_bc"]
    assert aggregate["tasks"] == [medium, replay] and aggregate["n_runs"] == 6
    assert (
        f"### {medium}: raw score (random -20.272305, expert 3234.3), dataset "
        f"/copy/medium-copy.pkl = /data/hopper-medium.pkl (sha256:{MEDIUM})"
    ) in result.stdout
    (split,) = [note for note in stats["notes"] if "different data" in note]
    assert split.startswith("Hopper-v5: its runs learnt from different data, each dataset a task")
    assert f"{replay} is /data/hopper-replay.pkl (sha256:{REPLAY})" in split
    assert any(note.startswith(f"{medium}: one dataset under 2 names") for note in stats["notes"])
    with open(out / "scores.csv") as file:
        written = list(csv.DictReader(file))
    assert {(r["env_id"], r["dataset"], r["fingerprint"]) for r in written} == {
        (medium, "/data/hopper-medium.pkl", MEDIUM),
        (medium, "/copy/medium-copy.pkl", MEDIUM),
        (replay, "/data/hopper-replay.pkl", REPLAY),
        ("Hopper-v5 [no dataset record]", "", ""),
    }
    # scores.csv read back makes the same tasks.
    runs = es.read_score_table(out / "scores.csv", None, None)
    again, _ = es.analyse(runs, es.parse_references([], []), 10, 1)
    assert [(g["task"], g["n_runs"]) for g in again["groups"]] == [
        (g["task"], g["n_runs"]) for g in stats["groups"]
    ]


def test_a_score_table_row_joins_the_task_it_names_and_never_guesses(offline_runs, tmp_path):
    reference = tmp_path / "ref.csv"
    reference.write_text("env_id,algorithm,seed,score\nHopper-v5,dataset mean,0,849.4\n")
    out = ["--no-plots", "--reps", 10, "--out", tmp_path / "out"]
    guess = cli_in_process(offline_runs, reference, *out)
    assert_user_error(
        guess,
        f"error: {reference} line 2: Hopper-v5 could be Hopper-v5 [hopper-medium.pkl] or "
        "Hopper-v5 [hopper-replay.pkl] or Hopper-v5 [no dataset record]: write the task",
    )
    # Named as the tables print it, it joins that task.
    reference.write_text(
        "env_id,algorithm,seed,score\nHopper-v5 [hopper-medium.pkl],dataset mean,0,849.4\n"
    )
    result = cli_in_process(offline_runs, reference, *out)
    assert result.returncode == 0, result.stderr
    stats = json.loads((tmp_path / "out" / "stats.json").read_text())
    (mean,) = [g for g in stats["groups"] if g["algorithm"] == "dataset mean"]
    assert mean["task"] == "Hopper-v5 [hopper-medium.pkl]" and mean["dataset"]["sha256"] == MEDIUM
    # An env whose runs share one dataset keeps its id as the task; its table names the data,
    # and a row naming only the env id joins it (the offline page's ref_medium.csv).
    reference.write_text("env_id,algorithm,seed,score\nHopper-v5,dataset mean,0,849.4\n")
    result = cli_in_process(offline_runs / "medium", reference, *out)
    assert result.returncode == 0, result.stderr
    assert (
        "### Hopper-v5: raw score (random -20.272305, expert 3234.3), dataset "
        f"/data/hopper-medium.pkl (sha256:{MEDIUM})"
    ) in result.stdout
    assert "| td3_bc | 2 |" in result.stdout and "| dataset mean | 1 |" in result.stdout
    assert "- 1 score-table row naming only Hopper-v5 joined its one task, on /data/hopper" in (
        result.stdout
    )


def test_an_interrupted_offline_run_is_unfinished(tmp_path):
    """Killed before its final evaluation: interval evaluations, no eval/episodic_return."""
    runs = tmp_path / "runs"
    medium = ("/data/hopper-medium.pkl", MEDIUM)
    for seed, score in enumerate([900.0, 910.0]):
        write_offline_run(runs, "td3_bc", seed, medium, [score], [800.0, 850.0])
    killed = write_offline_run(runs, "td3_bc", 2, medium, (), [600.0, 700.0])
    result = cli_in_process(runs, "--no-plots", "--reps", 10)
    assert result.returncode == 0, result.stderr
    assert "| td3_bc | 2 |" in result.stdout
    assert (
        "- 1 unfinished run (no eval/episodic_return: killed or partial?), left out; "
        f"--include-unfinished-runs scores them from what they logged, marked: {killed}"
    ) in result.stdout
    result = cli_in_process(runs, "--no-plots", "--reps", 10, "--include-unfinished-runs")
    assert result.returncode == 0, result.stderr
    stats = json.loads((runs / "_stats" / "stats.json").read_text())
    (td3_bc,) = stats["groups"]
    assert td3_bc["n_runs"] == 3 and td3_bc["n_unfinished"] == 1 and not stats["skipped"]
    assert td3_bc["metrics"]["mean"]["point"] == pytest.approx((900 + 910 + 700) / 3)
    assert "| td3_bc | 3 (1 unfinished) |" in result.stdout
    (note,) = [note for note in stats["notes"] if "unfinished" in note]
    assert note.startswith("1 unfinished runs (no eval/episodic_return: killed or partial?) are")
    assert "last interval evaluation (offline runs), charts/greedy_return" in note
    with open(runs / "_stats" / "scores.csv") as file:
        (row,) = [row for row in csv.DictReader(file) if row["origin"] == str(killed)]
    assert (row["tag"], row["unfinished"], row["score"]) == ("charts/greedy_return", "1", "700.0")


def test_offline_learning_curves_are_drawn_against_updates(offline_runs, tmp_path, monkeypatch):
    # An offline run older than the record beside the online one: not drawn, and said so.
    older = write_offline_run(tmp_path / "older", "iql", 0, None, [500.0], [400.0])
    found = es.find_runs([str(offline_runs), str(tmp_path / "older")], tmp_path / "_stats")
    runs, _, _ = es.collect_runs(found)
    stats, _ = es.analyse(runs, es.parse_references([], []), 10, 1)
    notes = []
    figures = {}
    monkeypatch.setattr(es, "save", lambda figure, path: figures.setdefault(path.name, figure))
    for job in es.plot_jobs(stats, runs, tmp_path, 1, notes):
        es.draw(job)
    medium = figures["learning_curves_Hopper-v5__hopper-medium.pkl_.png"]
    assert medium.axes[0].get_xlabel() == "updates"
    assert medium.axes[0].get_ylabel() == "charts/greedy_return"
    (line,) = medium.axes[0].get_lines()
    assert line.get_label() == "td3_bc (IQM of 3 seeds)" and line.get_xdata()[-1] <= 2000
    online = figures["learning_curves_Hopper-v5__no_dataset_record_.png"]
    assert online.axes[0].get_xlabel() == "environment steps"
    assert notes == [
        "Hopper-v5 [no dataset record]: 1 run logs no charts/episodic_return, left out of its "
        f"learning curves: {older}"
    ]
