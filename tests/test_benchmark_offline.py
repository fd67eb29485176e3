"""benchmark.py for the offline scripts: a --scripts entry with flags of its own (BC under its
own name), --datasets, the datasets' reference rows, and one sweep's table end to end."""

import pickle

import envs

import numpy as np
from scripttools import assert_user_error, run_script

BC = "td3_bc.py --alpha 0 --exp-name bc"
TINY = "--total-updates 20 --hidden-sizes 8 --batch-size 8 --eval-interval 0 --eval-episodes 1"


def tiny_dataset(path, seed=0, episodes=4, steps=10):
    rng = np.random.default_rng(seed)
    trajectories = [
        {
            "observations": rng.normal(size=(steps, 11)).astype(np.float32),
            "next_observations": rng.normal(size=(steps, 11)).astype(np.float32),
            "actions": rng.uniform(-1, 1, (steps, 3)).astype(np.float32),
            "rewards": np.full(steps, float(i + 1), np.float32),  # returns 10, 20, 30, 40
            "terminals": np.arange(steps) == steps - 1,
        }
        for i in range(episodes)
    ]
    path.write_bytes(pickle.dumps(trajectories))
    return str(path)


def test_entries_with_flags_and_datasets_expand_to_one_run_each(tmp_path):
    first, second = tiny_dataset(tmp_path / "a.pkl"), tiny_dataset(tmp_path / "b.pkl", seed=1)
    result = run_script(
        "benchmark.py", "--dry-run", "--scripts", BC, "iql.py", "--env-ids", "Hopper-v5",
        "--datasets", first, second, "--seeds", "3", "--runs-dir", str(tmp_path / "runs"),
        check=False,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    lines = result.stdout.strip().splitlines()
    assert len(lines) == 4  # 2 datasets x 2 entries x 1 seed
    assert lines[0] == (
        f"python td3_bc.py --alpha 0 --exp-name bc --env-id Hopper-v5 --seed 3 --dataset {first} "
        f"--runs-dir {tmp_path / 'runs'}"
    )
    assert lines[3].startswith(f"python iql.py --env-id Hopper-v5 --seed 3 --dataset {second}")


def test_offline_sweeps_refuse_what_would_pool_or_fail(tmp_path):
    data = tiny_dataset(tmp_path / "a.pkl")
    cases = [
        (["--scripts", "td3_bc.py", "td3_bc.py --alpha 0"],
         "more than one entry runs as td3_bc: their runs would pool in one row"),
        (["--scripts", "ppo.py", "--datasets", data],
         "--datasets: ppo.py reads no --dataset (an online script)"),
        (["--scripts", "iql.py", "--datasets", data, f"--extra-args=--dataset {data}"],
         "--extra-args must not set --dataset"),
        (["--scripts", "iql.py --seed 3"], "'iql.py --seed 3' must not set --seed"),
        (["--scripts", "iql.py --no-such-flag"], "iql.py has no --no-such-flag"),
    ]  # fmt: skip
    for flags, message in cases:
        result = run_script("benchmark.py", *flags, "--runs-dir", str(tmp_path), check=False)
        assert_user_error(result, message)
    unreadable = run_script(
        "benchmark.py", "--scripts", "iql.py", "--env-ids", "Hopper-v5", "--datasets",
        str(tmp_path / "none.pkl"), "--runs-dir", str(tmp_path / "runs"), check=False,
    )  # fmt: skip
    assert_user_error(unreadable, "--dataset: no such file")
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())


def test_an_offline_sweep_ends_with_the_verdict_beside_the_data(tmp_path):
    data = tiny_dataset(tmp_path / "data.pkl")
    result = run_script(
        "benchmark.py", "--scripts", BC, "td3_bc.py", "--env-ids", "Hopper-v5", "--datasets",
        data, "--seeds", "0", f"--extra-args={TINY}", "--runs-dir", str(tmp_path / "runs"),
        "--stats-reps", "100", check=False,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr
    returns = envs.dataset_returns(envs.load_dataset(data))
    assert list(returns) == [10, 20, 30, 40]
    table = result.stdout[result.stdout.rindex("| env | algorithm |") :]
    rows = {
        cells[1]: cells
        for line in table.splitlines()[2:]
        if line.startswith("|")
        for cells in [[c.strip() for c in line.strip("|").split("|")]]
    }
    assert set(rows) == {"bc", "td3_bc", "dataset mean episode", "dataset best episode"}
    assert rows["dataset mean episode"][3] == "25.00" and rows["dataset best episode"][3] == "40.00"
    assert rows["bc"][2] == rows["td3_bc"][2] == "1"
    # no exact ruler and no success rate offline: those columns go
    assert "exact expected return" not in table and "success rate" not in table
    assert "probability of improvement" in result.stdout  # eval_stats' report comes first
    assert f"dataset {data} (sha256:{envs.dataset_fingerprint(envs.load_dataset(data))})" in (
        result.stdout
    )
