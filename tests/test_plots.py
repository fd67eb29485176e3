"""benchmarks/plot_learning_curves.py and benchmarks/plot_dt_conditioning.py on tiny run folders."""

import re

import pytest
from scripttools import run_in_process
from torch.utils.tensorboard import SummaryWriter

CURVES = "benchmarks/plot_learning_curves.py"
CONDITIONING = "benchmarks/plot_dt_conditioning.py"


def write_run(folder, scalars, dataset=None):
    """A run folder holding tag -> [(step, value)] scalars; an offline run's record of its
    dataset ("NAME sha256:FINGERPRINT") where given."""
    writer = SummaryWriter(str(folder))
    if dataset is not None:
        writer.add_text("dataset", dataset)
    for tag, points in scalars.items():
        for step, value in points:
            writer.add_scalar(tag, value, step)
    writer.close()


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    for seed in range(3):  # this project's layout; a return of step / 10 + seed
        points = [(step, step / 10 + seed) for step in range(0, 1001, 20)]
        write_run(
            root / f"ours/Hopper-v5__ppo_continuous_action__{seed}__100",
            {"charts/episodic_return": points},
        )
    write_run(
        root / "ours/CartPole-v1__ppo_continuous_action__0__100",
        {"charts/episodic_return": [(0, 1.0), (10, 2.0)]},
    )
    write_run(root / "ours/Hopper-v5__ppo_continuous_action__9__100", {"losses/x": [(0, 1.0)]})
    for n in (1, 2):  # Stable-Baselines3's tensorboard_log layout
        write_run(
            root / f"sb3/Hopper-v5/PPO_{n}",
            {"rollout/ep_rew_mean": [(step, 50.0) for step in range(0, 801, 100)]},
        )
    for seed, scale in ((1, 0.9), (2, 1.1)):  # conditioning sweeps: step = the target
        write_run(
            root / f"dt/Hopper-v5__decision_transformer_eval__{seed}__100",
            {"sweep/return_mean": [(t, scale * t) for t in (450, 900, 1800)]},
        )
    return root


def test_learning_curves_draw_each_input_with_its_own_tag(runs, tmp_path):
    out = tmp_path / "curves.png"
    result = run_in_process(
        CURVES,
        str(runs / "ours"),
        f"{runs / 'sb3/Hopper-v5'}=rollout/ep_rew_mean",
        "--env-id",
        "Hopper-v5",
        "--out",
        str(out),
        check=False,
    )
    assert result.returncode == 0, result.stderr
    assert out.stat().st_size > 10_000
    ours = re.search(
        r"ppo_continuous_action: charts/episodic_return, 3 runs, steps up to 1,000, "
        r"last point ([\d.]+)",
        result.stdout,
    )
    assert ours and float(ours.group(1)) == 101.0  # 100, 101 and 102 at step 1000: their IQM
    assert "PPO: rollout/ep_rew_mean, 2 runs, steps up to 800, last point 50.0" in result.stdout
    assert "CartPole" not in result.stdout  # another env's run is not drawn
    assert re.search(r"__9__100: left out \(no charts/episodic_return scalars\)", result.stdout)


def test_offline_runs_are_never_drawn_on_an_axis_of_environment_steps(tmp_path):
    """Online runs' steps are environment steps, offline runs' updates: one axis holds one."""
    runs = tmp_path / "runs"
    online = {"charts/greedy_return": [(step, 100.0) for step in range(0, 50001, 10000)]}
    offline = {"charts/greedy_return": [(step, 500.0) for step in range(1000, 5001, 1000)]}
    datasets = {"medium": "0123456789abcdef", "replay": "fedcba9876543210"}
    for seed in range(2):  # ppo's interval evaluations at env steps; td3_bc's at updates
        write_run(runs / f"Hopper-v5__ppo_continuous_action__{seed}__1", online)
        for name, fingerprint in datasets.items():  # td3_bc on two datasets: two curves
            record = f"/data/hopper-{name}.pkl sha256:{fingerprint}"
            write_run(runs / name / f"Hopper-v5__td3_bc__{seed}__1", offline, record)
    out = ["--tag", "charts/greedy_return", "--out", str(tmp_path / "curves.png")]
    mixed = run_in_process(CURVES, str(runs), *out, check=False)
    assert mixed.returncode == 0, mixed.stderr
    assert "ppo_continuous_action: charts/greedy_return, 2 runs, steps up to 50,000" in mixed.stdout
    assert "td3_bc:" not in mixed.stdout
    assert (
        "note: left out 4 offline runs (td3_bc): their steps are updates, the others' environment "
        "steps, and a picture has one x axis; --algorithms td3_bc draws them in one of their own"
    ) in mixed.stdout
    offline = run_in_process(CURVES, str(runs), *out, "--algorithms", "td3_bc", check=False)
    assert offline.returncode == 0, offline.stderr
    for name in datasets:
        assert (
            f"td3_bc [hopper-{name}.pkl]: charts/greedy_return, 2 runs, updates up to 5,000"
        ) in offline.stdout
    assert "left out" not in offline.stdout


def png_size(path):
    """(width, height) in pixels, from a PNG's IHDR chunk."""
    header = path.read_bytes()[16:24]
    return int.from_bytes(header[:4], "big"), int.from_bytes(header[4:], "big")


def test_panels_draw_each_algorithm_of_one_dataset_beside_its_own_truth(tmp_path):
    """--dataset keeps one dataset's runs (by file name or fingerprint); --panels gives each
    algorithm a panel holding its tags, as the four-critics picture draws them."""
    runs = tmp_path / "runs"
    datasets = {"medium": "0123456789abcdef", "replay": "fedcba9876543210"}
    for seed in range(2):
        for name, fingerprint in datasets.items():
            for algorithm, estimate in (("td3_bc", 0.5), ("cql", 0.1), ("iql", 1.0)):
                truth = 200.0 if name == "medium" else 300.0
                scalars = {  # the estimate a fixed fraction of the truth, + seed
                    "charts/q_estimate": [(s, estimate * truth + seed) for s in (1000, 2000)],
                    "charts/q_true": [(s, truth + seed) for s in (1000, 2000)],
                }
                record = f"/data/hopper-{name}.pkl sha256:{fingerprint}"
                write_run(runs / name / f"Hopper-v5__{algorithm}__{seed}__1", scalars, record)
    tags = [f"{runs}=charts/q_estimate", f"{runs}=charts/q_true"]
    out = tmp_path / "critics.png"
    for dataset in ("hopper-replay.pkl", "fedcba98"):
        result = run_in_process(
            CURVES, *tags, "--dataset", dataset, "--panels", "--algorithms", "td3_bc", "cql",
            "--out", str(out), check=False,
        )  # fmt: skip
        assert result.returncode == 0, result.stderr
        lines = [line for line in result.stdout.splitlines() if " runs, updates up to " in line]
        assert sorted(lines) == [  # the IQM of 300 and 301 (x0.1, x0.5 for the estimates)
            "cql charts/q_estimate: charts/q_estimate, 2 runs, updates up to 2,000, "
            "last point 30.5",
            "cql charts/q_true: charts/q_true, 2 runs, updates up to 2,000, last point 300.5",
            "td3_bc charts/q_estimate: charts/q_estimate, 2 runs, updates up to 2,000, "
            "last point 150.5",
            "td3_bc charts/q_true: charts/q_true, 2 runs, updates up to 2,000, last point 300.5",
        ]
        assert png_size(out) == (int((0.6 + 3.2 * 2) * 100), 460)  # two panels
        out.unlink()
    one = run_in_process(
        CURVES, *tags, "--dataset", "hopper-medium.pkl", "--out", str(out), check=False
    )  # without --panels: the three algorithms' six curves on one axis
    assert one.returncode == 0, one.stderr
    assert png_size(out) == (750, 460) and one.stdout.count(" runs, updates up to ") == 6
    none = run_in_process(CURVES, *tags, "--dataset", "expert.pkl", "--out", str(out), check=False)
    assert none.returncode == 1 and none.stderr.startswith("error: no Hopper-v5 runs of dataset")


def test_learning_curves_without_matching_runs_is_one_error_line(runs, tmp_path):
    result = run_in_process(
        CURVES,
        str(runs / "ours"),
        "--env-id",
        "Walker2d-v5",
        "--out",
        str(tmp_path / "x.png"),
        check=False,
    )
    assert result.returncode == 1
    assert result.stderr.startswith("error: no Walker2d-v5 runs") and result.stderr.count("\n") == 1
    assert not (tmp_path / "x.png").exists()


def test_max_steps_draws_the_first_part_of_the_longer_runs(runs, tmp_path):
    result = run_in_process(
        CURVES,
        str(runs / "ours"),
        f"{runs / 'sb3/Hopper-v5'}=rollout/ep_rew_mean",
        "--max-steps",
        "500",
        "--out",
        str(tmp_path / "curves.png"),
        check=False,
    )
    assert result.returncode == 0, result.stderr
    ours = "ppo_continuous_action: charts/episodic_return, 3 runs, steps up to 500, last point 51.0"
    assert ours in result.stdout  # 50, 51 and 52 at step 500: their IQM
    assert "PPO: rollout/ep_rew_mean, 2 runs, steps up to 500, last point 50.0" in result.stdout
    result = run_in_process(CURVES, str(runs / "ours"), "--max-steps", "0", check=False)
    assert result.returncode == 1 and result.stderr == "error: --max-steps must be at least 1\n"


def test_conditioning_from_run_folders_and_recorded_points(runs, tmp_path):
    out = tmp_path / "dt.png"
    result = run_in_process(
        CONDITIONING,
        str(runs / "dt"),
        "--points",
        "3600=2399.1",
        "450=411.8",
        "--label",
        "recorded",
        "--reference",
        "median episode=1045.2",
        "--out",
        str(out),
        check=False,
    )
    assert result.returncode == 0, result.stderr
    assert out.stat().st_size > 10_000
    assert "__1__100: 450 -> 405.0, 900 -> 810.0, 1800 -> 1620.0" in result.stdout
    assert "__2__100: 450 -> 495.0, 900 -> 990.0, 1800 -> 1980.0" in result.stdout
    assert "recorded: 450 -> 411.8, 3600 -> 2399.1" in result.stdout


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--points", "3600:2399"], "error: --points '3600:2399': expected NAME=NUMBER"),
        (["--points", "1=2", "--reference", "=5"], "error: --reference '=5': expected NAME=NUMBER"),
        ([], "error: nothing to draw"),
    ],
)
def test_conditioning_mistakes_are_one_error_line(argv, message, tmp_path):
    result = run_in_process(CONDITIONING, *argv, "--out", str(tmp_path / "x.png"), check=False)
    assert result.returncode == 1
    assert result.stderr.startswith(message) and result.stderr.count("\n") == 1


def test_learning_curves_take_reference_lines_and_refuse_a_bad_one(runs, tmp_path):
    out = tmp_path / "curves.png"
    good = run_in_process(CURVES, str(runs / "ours"), "--reference", "data mean=42.5",
                          "--xlabel", "updates", "--out", str(out), check=False)  # fmt: skip
    assert good.returncode == 0, good.stderr
    assert out.stat().st_size > 0
    bad = run_in_process(CURVES, str(runs / "ours"), "--reference", "mean:42",
                         "--out", str(tmp_path / "bad.png"), check=False)  # fmt: skip
    assert bad.returncode == 1
    assert bad.stderr.strip() == "error: --reference 'mean:42': expected NAME=VALUE"
    assert not (tmp_path / "bad.png").exists()
