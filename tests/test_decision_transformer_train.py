"""decision_transformer_train.py: windows, padding, masks and returns-to-go on hand-built
trajectories; a tiny run learns, loads in decision_transformer_eval.py, repeats itself; bad
data is one line. And ppo_continuous_action.py --save-dataset, which makes such data."""

import errno
import os
import pickle
import re
import signal
import sys
import threading
import time
from pathlib import Path

import envs

import gymnasium as gym
import imageio.v3 as iio
import numpy as np
import pytest
import torch
from safetensors import SafetensorError
from scripttools import (
    assert_user_error,
    interrupt_script,
    read_scalars,
    run_in_process,
    run_tracked_in_process,
    wandb_history,
)
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from tensorboard.summary.writer.record_writer import RecordWriter
from transformers import DecisionTransformerModel
from transformers.utils import logging as transformers_logging

import decision_transformer_eval
from decision_transformer_train import (
    Args,
    action_mse,
    flatten_dataset,
    learning_rate_at,
    make_model,
    rate_text,
    resolve_precision,
    returns_to_go,
    sample_windows,
)
from ppo_continuous_action import d4rl_trajectories

SCRIPT = "decision_transformer_train.py"
# A tiny model and budget: the recipe's code paths at a fraction of the cost.
TINY = ["--hidden-size", "32", "--n-layer", "1", "--batch-size", "16", "--context", "5",
        "--learning-rate", "1e-3"]  # fmt: skip
TINY_EVAL = ["--eval-episodes", "2", "--max-episode-steps", "30", "--warmup-updates", "10"]


def numbered_trajectories(lengths, state_dim=2, act_dim=1):
    """Trajectories whose every value says where it is: state [trajectory, step], action and
    reward the global step index + 1, so a window's contents can be traced back."""
    trajectories, step = [], 0
    for i, length in enumerate(lengths):
        steps = np.arange(step, step + length, dtype=np.float32)
        trajectories.append(
            {
                "observations": np.stack([np.full(length, i), np.arange(length)], 1)[:, :state_dim],
                "actions": (steps + 1)[:, None].repeat(act_dim, 1),
                "rewards": steps + 1,
                "terminals": np.zeros(length, dtype=bool),
            }
        )
        step += length
    return trajectories


def test_returns_to_go_sum_the_rest_of_the_trajectory():
    np.testing.assert_array_equal(returns_to_go([1.0, 2.0, 3.0]), [6.0, 5.0, 3.0])
    np.testing.assert_array_equal(returns_to_go([-1.0]), [-1.0])


def test_flatten_normalises_states_scales_returns_and_caps_timesteps():
    trajectories = numbered_trajectories([3, 4])
    data = flatten_dataset(trajectories, return_scale=10.0, max_ep_len=3)
    states = np.concatenate([t["observations"] for t in trajectories])
    np.testing.assert_allclose(data["state_mean"], states.mean(0), rtol=1e-6)
    np.testing.assert_allclose(data["state_std"], states.std(0) + 1e-6, rtol=1e-6)
    np.testing.assert_allclose(data["states"].mean(0), 0, atol=1e-6)
    # rewards 1..7: trajectory 0 holds 1, 2, 3 and trajectory 1 holds 4, 5, 6, 7
    np.testing.assert_allclose(data["rtg"], np.array([6, 5, 3, 22, 18, 13, 7]) / 10.0)
    np.testing.assert_array_equal(data["timesteps"], [0, 1, 2, 0, 1, 2, 2])  # capped at 2
    np.testing.assert_array_equal(data["firsts"], [0, 3])
    np.testing.assert_array_equal(data["lengths"], [3, 4])


def test_windows_are_left_padded_masked_and_traceable():
    lengths, context = [3, 12, 7], 5
    trajectories = numbered_trajectories(lengths)
    data = flatten_dataset(trajectories, return_scale=1.0, max_ep_len=1000)
    batch = sample_windows(data, 2000, context, np.random.default_rng(0))
    mask = batch["attention_mask"].numpy().astype(bool)
    states = batch["states"].numpy() * data["state_std"] + data["state_mean"]
    assert batch["states"].shape == (2000, context, 2)
    assert batch["actions"].shape == (2000, context, 1) and batch["rtg"].shape == (2000, context)
    assert batch["timesteps"].dtype == torch.long
    for row in range(2000):
        real = mask[row].sum()
        # padding on the left only, and only where the trajectory ends before the window does
        assert real >= 1 and not mask[row, : context - real].any() and mask[row, -real:].all()
        for key in ("states", "actions", "rtg", "timesteps"):
            assert not batch[key][row, : context - real].any(), key
        trajectory = int(round(states[row, -1, 0]))
        first_step = int(round(states[row, -real, 1]))
        steps = first_step + np.arange(real)
        assert real == min(context, lengths[trajectory] - first_step)
        np.testing.assert_allclose(states[row, -real:, 1], steps, atol=1e-4)
        np.testing.assert_array_equal(batch["timesteps"][row, -real:], steps)
        rewards = trajectories[trajectory]["rewards"]
        np.testing.assert_allclose(batch["actions"][row, -real:, 0], rewards[steps])
        np.testing.assert_allclose(batch["rtg"][row, -real:], returns_to_go(rewards)[steps])
    # a trajectory is drawn in proportion to its length (3 : 12 : 7), its start uniformly
    drawn = np.bincount(np.round(states[:, -1, 0]).astype(int), minlength=3) / 2000
    np.testing.assert_allclose(drawn, np.array(lengths) / sum(lengths), atol=0.03)


def test_same_rng_same_windows():
    data = flatten_dataset(numbered_trajectories([30, 9]), 1.0, 1000)
    first = sample_windows(data, 8, 4, np.random.default_rng(3))
    second = sample_windows(data, 8, 4, np.random.default_rng(3))
    for key in first:
        torch.testing.assert_close(first[key], second[key])


@pytest.fixture(scope="module")
def tiny_model():
    transformers_logging.set_verbosity_error()
    torch.manual_seed(0)
    args = Args(hidden_size=32, n_layer=2, n_head=2, context=6)
    return make_model(state_dim=2, act_dim=1, args=args).eval()


def test_padding_changes_no_prediction_and_no_loss(tiny_model):
    """Under attention mask 0 the padded steps are invisible: the real steps' predictions
    equal those of the same steps alone, and padding values change no loss."""
    data = flatten_dataset(numbered_trajectories([3, 40]), 1000.0, 1000)
    batch = sample_windows(data, 64, 6, np.random.default_rng(1))
    mask = batch["attention_mask"].bool()
    padded_rows = np.flatnonzero(~mask.all(1))
    assert padded_rows.size, "the test needs windows that end with their trajectory"
    with torch.no_grad():
        predicted = tiny_model(
            states=batch["states"], actions=batch["actions"],
            returns_to_go=batch["rtg"].unsqueeze(-1), timesteps=batch["timesteps"],
            attention_mask=batch["attention_mask"],
        ).action_preds  # fmt: skip
        for row in padded_rows[:5]:
            real = int(mask[row].sum())
            alone = tiny_model(
                states=batch["states"][row, -real:][None],
                actions=batch["actions"][row, -real:][None],
                returns_to_go=batch["rtg"][row, -real:][None, :, None],
                timesteps=batch["timesteps"][row, -real:][None],
            ).action_preds[0]
            torch.testing.assert_close(predicted[row, -real:], alone, atol=1e-5, rtol=1e-5)
        loss = action_mse(tiny_model, batch)
        noisy = {k: v.clone() for k, v in batch.items()}
        for key in ("states", "actions", "rtg"):
            noisy[key][~mask] = 7.0
        torch.testing.assert_close(action_mse(tiny_model, noisy), loss)


def test_learning_rate_warms_up_linearly_then_stays():
    args = Args(learning_rate=1e-3, warmup_updates=4)
    rates = [learning_rate_at(update, args) for update in range(6)]
    np.testing.assert_allclose(rates, [2.5e-4, 5e-4, 7.5e-4, 1e-3, 1e-3, 1e-3])


@pytest.fixture(scope="module")
def hopper_data(tmp_path_factory):
    """A small D4RL-format Hopper pickle, written by ppo_continuous_action.py --save-dataset."""
    root = tmp_path_factory.mktemp("dt_train")
    path = str(root / "hopper.pkl")
    result = run_in_process(
        "ppo_continuous_action.py", "--total-timesteps", "3000", "--eval-episodes", "1",
        "--save-dataset", path, "--runs-dir", str(root / "runs"),
    )  # fmt: skip
    return {"root": root, "path": path, "ppo": result}


def test_save_dataset_writes_the_training_episodes(hopper_data):
    with open(hopper_data["path"], "rb") as f:
        trajectories = pickle.load(f)
    logged = read_scalars(hopper_data["ppo"].summary["run_dir"])["charts/episodic_return"]
    assert len(trajectories) == len(logged)
    returns = [t["rewards"].sum() for t in trajectories]
    # the logged returns are in order of the step at which each episode ended
    np.testing.assert_allclose(sorted(returns), sorted(v for _, v in logged), rtol=1e-4)
    assert sum(len(t["rewards"]) for t in trajectories) == hopper_data["ppo"].summary["env_steps"]
    env = gym.make("Hopper-v5")
    for t in trajectories:
        length = len(t["rewards"])
        assert t["observations"].shape == t["next_observations"].shape == (length, 11)
        assert t["actions"].shape == (length, 3) and t["observations"].dtype == np.float32
        # raw observations (not normalised), each the last one's next, actions as stepped
        np.testing.assert_array_equal(t["observations"][1:], t["next_observations"][:-1])
        assert np.all(np.abs(t["actions"]) <= env.action_space.high)
        # Hopper's short first episodes fall over: a terminal state, no time-limit cut
        assert t["terminals"].dtype == bool and t["terminals"][-1] and not t["terminals"][:-1].any()
        assert not t["timeouts"].any()
    # what the Decision Transformer scripts read
    envs.check_dataset(trajectories, hopper_data["path"], (11,), (3,))  # both DT scripts' check


def test_d4rl_trajectories_split_envs_and_mark_time_limits():
    """Two envs, hand-built: env 0 ends one episode by a time limit and one by termination;
    env 1 idles (invalid steps) after its episode; the autoreset step is no sample."""
    obs = np.arange(2 * 5 * 1, dtype=np.float64).reshape(5, 2, 1)
    valid = np.array([[1, 1], [1, 1], [0, 0], [1, 0], [1, 0]], dtype=bool)
    dones = np.array([[0, 0], [1, 1], [0, 0], [0, 0], [1, 0]], dtype=bool)
    terminations = np.array([[0, 0], [0, 1], [0, 0], [0, 0], [1, 0]], dtype=bool)
    batch = {
        "obs": obs, "next_obs": obs + 100, "actions": obs * 10, "rewards": obs[..., 0] + 0.5,
        "valid": valid, "dones": dones, "terminations": terminations,
    }  # fmt: skip
    space = gym.spaces.Box(-25.0, 25.0, (1,))
    trajectories = d4rl_trajectories(batch, space)
    np.testing.assert_array_equal([t["observations"][:, 0] for t in trajectories][0], [0, 2])
    np.testing.assert_array_equal(trajectories[1]["observations"][:, 0], [6, 8])
    np.testing.assert_array_equal(trajectories[2]["observations"][:, 0], [1, 3])
    np.testing.assert_array_equal(trajectories[1]["actions"][:, 0], [25, 25])  # clipped
    np.testing.assert_array_equal(trajectories[0]["next_observations"][:, 0], [100, 102])
    assert [t["terminals"].tolist() for t in trajectories] == [[0, 0], [0, 1], [0, 1]]
    assert [t["timeouts"].tolist() for t in trajectories] == [[0, 1], [0, 0], [0, 0]]


def test_save_dataset_refusals(hopper_data, tmp_path):
    exists = run_in_process("ppo_continuous_action.py", "--save-dataset", hopper_data["path"],
                            check=False)  # fmt: skip
    assert_user_error(exists, "exists")
    folder = run_in_process("ppo_continuous_action.py", "--save-dataset",
                            str(tmp_path / "no" / "x.pkl"), check=False)  # fmt: skip
    assert_user_error(folder, "no such folder")


def learnable_trajectories(lengths, seed=0):
    """Hopper-shaped trajectories whose actions are a function of the state, tanh(s[:3])."""
    rng = np.random.default_rng(seed)
    trajectories = []
    for length in lengths:
        obs = rng.normal(size=(length, 11)).astype(np.float32)
        trajectories.append(
            {"observations": obs, "actions": np.tanh(obs[:, :3]),
             "rewards": rng.uniform(0, 3, length).astype(np.float32),
             "terminals": np.arange(length) == length - 1}
        )  # fmt: skip
    return trajectories


@pytest.fixture(scope="module")
def trained(hopper_data):
    runs = hopper_data["root"] / "dt_runs"
    path = write(hopper_data["root"], learnable_trajectories([40, 25, 60, 8]), "learnable.pkl")
    args = ["--dataset", path, "--runs-dir", str(runs), *TINY, *TINY_EVAL]
    first = run_in_process(SCRIPT, *args, "--total-updates", "150", "--eval-interval", "100")
    return {"args": args, "first": first, "dataset": path}


def test_the_loss_falls_and_every_tag_is_logged(trained):
    scalars = read_scalars(trained["first"].summary["run_dir"])
    # logged every 100 updates and at each tenth of the budget, where progress is printed
    logged_at = [15, 30, 45, 60, 75, 90, 100, 105, 120, 135, 150]
    assert [step for step, _ in scalars["losses/action_mse"]] == logged_at
    assert [step for step, _ in scalars["charts/learning_rate"]] == logged_at
    losses = [value for _, value in scalars["losses/action_mse"]]
    assert losses[-1] < 0.5 * losses[0], losses
    for target in ("3600", "1800"):
        assert [step for step, _ in scalars[f"charts/eval_return_{target}"]] == [100, 150]
    assert len(scalars["eval/episodic_return"]) == len(scalars["eval/normalized_score"]) == 2
    assert sorted(step for step, _ in scalars["sweep/return_mean"]) == [1800, 3600]
    summary = trained["first"].summary
    assert summary["updates"] == 150 and summary["final_action_mse"] == pytest.approx(
        losses[-1], abs=1e-4
    )
    episode_returns = [value for _, value in scalars["eval/episodic_return"]]
    assert summary["eval_return_3600"] == pytest.approx(np.mean(episode_returns), rel=1e-5)


def test_same_seed_same_numbers(trained):
    again = run_in_process(SCRIPT, *trained["args"], "--total-updates", "150",
                           "--eval-interval", "100")  # fmt: skip
    first, second = trained["first"].summary, again.summary
    for key in first:
        if key not in ("train_seconds", "run_dir"):
            assert first[key] == second[key], key
    assert first["run_dir"] != second["run_dir"]


def test_the_trained_folder_loads_in_the_evaluation_script(trained, hopper_data):
    run_dir = trained["first"].summary["run_dir"]
    model_dir = os.path.join(run_dir, "model")
    result = run_in_process(
        "decision_transformer_eval.py", "--model", model_dir, "--dataset", hopper_data["path"],
        "--low-min-length", "5", "--horizon", "30", "--closed-loop", "--episodes", "2",
        "--max-episode-steps", "30", "--runs-dir", str(hopper_data["root"] / "eval_runs"),
    )  # fmt: skip
    assert result.summary["eval_mean_return"] > 0
    # it fed the model as it was trained: K 5, return scale 1000, the saved state statistics
    model = decision_transformer_eval.load_model(model_dir)
    with open(trained["dataset"], "rb") as f:  # trained on this one, evaluated on PPO's
        data = flatten_dataset(pickle.load(f), 1000.0, 1000)
    np.testing.assert_allclose(model.config.state_mean, data["state_mean"], rtol=1e-6)
    np.testing.assert_allclose(model.config.state_std, data["state_std"], rtol=1e-6)
    assert model.config.context == 5 and model.config.return_scale == 1000.0
    assert "context 5," in result.stdout
    assert not list(Path(run_dir).glob("*.partial"))  # saved into model.partial, renamed


def write(tmp_path, trajectories, name="data.pkl"):
    path = tmp_path / name
    with open(path, "wb") as f:
        pickle.dump(trajectories, f)
    return str(path)


def good_trajectory(length=30):
    rng = np.random.default_rng(0)
    return {
        "observations": rng.normal(size=(length, 11)).astype(np.float32),
        "actions": rng.uniform(-1, 1, size=(length, 3)).astype(np.float32),
        "rewards": rng.normal(size=length).astype(np.float32),
    }


def broken(**changes):
    trajectory = good_trajectory()
    trajectory.update(changes)
    return [good_trajectory(), trajectory]


@pytest.mark.parametrize(
    ("trajectories", "message"),
    [
        ([], "non-empty list"),
        ({"observations": 1}, "non-empty list"),
        ([good_trajectory(), {"observations": np.zeros((3, 11))}], "trajectory 1 is no dict"),
        (broken(rewards=np.full(30, np.nan)), "trajectory 1's rewards at step 0 hold nan"),
        (broken(observations=np.full((30, 11), np.inf)), "observations at step 0 hold inf (NaN"),
        (broken(actions=np.zeros((29, 3))), "trajectory 1's actions have shape (29, 3), not"),
        (broken(observations=np.zeros((30, 12))), "observations have shape (30, 12), not (30, 11)"),
        (broken(rewards=np.array(["a"] * 30)), "not numbers"),
        (
            [{**good_trajectory(), "observations": np.zeros((30, 5))}],
            "Hopper-v5's observations are",
        ),
        ([{"observations": 5.0, "actions": 1.0, "rewards": 2.0}], "rewards have shape (), not"),
    ],
    ids=[
        "empty",
        "not-a-list",
        "not-a-dict",
        "nan",
        "inf",
        "short-actions",
        "state-size",
        "strings",
        "wrong-env",
        "scalars",
    ],  # fmt: skip
)
def test_bad_data_is_one_error_line_and_writes_nothing(tmp_path, trajectories, message):
    path = write(tmp_path, trajectories)
    result = run_in_process(SCRIPT, "--dataset", path, "--runs-dir", str(tmp_path / "runs"),
                            check=False)  # fmt: skip
    assert_user_error(result, message)
    assert not (tmp_path / "runs").exists()


def test_unreadable_or_missing_data_is_one_error_line(tmp_path):
    (tmp_path / "text.pkl").write_text("not a pickle")
    for dataset, message in [
        (str(tmp_path / "text.pkl"), "cannot read --dataset"),
        (str(tmp_path / "missing.pkl"), "no such file"),
    ]:
        assert_user_error(run_in_process(SCRIPT, "--dataset", dataset, check=False), message)


def test_unreachable_hub_dataset_is_one_error_line(monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr("huggingface_hub.constants.HF_HUB_OFFLINE", True)
    result = run_in_process(SCRIPT, "--dataset", "data/no-such-file.pkl", check=False)
    assert_user_error(result, "is no local file", "pass a local pickle")


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--total-updates", "0"], "--total-updates must be at least 1"),
        (["--learning-rate", "nan"], "--learning-rate must be finite"),
        (["--target-return", "inf"], "--target-return must be finite"),
        (["--dropout", "1"], "--dropout must be in [0, 1)"),
        (["--hidden-size", "30", "--n-head", "4"], "multiple of --n-head"),
        (["--seed", "-1"], "--seed must be in"),
        (["--exp-name", "a/b"], "--exp-name must be one plain folder name"),
        (["--eval-interval", "-5"], "--eval-interval must be >= 0"),
        (["--env-id", "Walker2d-v5"], "--env-id must be a Hopper version"),
        (["--threads", "0"], "--threads must be at least 1"),
    ],
)
def test_bad_arguments_are_one_error_line(argv, message):
    assert_user_error(run_in_process(SCRIPT, *argv, check=False), message)


def test_an_interrupt_keeps_the_logs_and_the_model(trained, tmp_path, sig=signal.SIGTERM):
    args = ["--dataset", trained["dataset"], "--runs-dir", str(tmp_path), *TINY, *TINY_EVAL]
    result = interrupt_script(SCRIPT, *args, "--total-updates", "1000", sig=sig, wait_for="[")
    assert result.returncode == 130, result.stderr
    (run_dir,) = tmp_path.iterdir()
    assert result.stderr.strip() == (
        f"interrupted at update={result.stderr.split('update=')[1].split(':')[0]}: {run_dir} "
        f"keeps the logs written so far, and the model at that update in {run_dir / 'model'}"
    )
    assert read_scalars(run_dir)["losses/action_mse"]  # the first tenth's was written
    model = decision_transformer_eval.load_model(str(run_dir / "model"))
    assert model.config.context == 5


def test_a_diverging_run_stops_with_one_line_keeps_its_logs_and_is_marked(trained, tmp_path):
    args = ["--dataset", trained["dataset"], "--runs-dir", str(tmp_path), *TINY, *TINY_EVAL]
    flags = ["--total-updates", "20", "--learning-rate", "1e10"]
    result = run_in_process(SCRIPT, *args, *flags, check=False)
    assert_user_error(result, "error: training diverged at update=", "losses/action_mse=nan")
    (run_dir,) = tmp_path.iterdir()
    (step, value), *_ = read_scalars(run_dir)["charts/diverged"]  # closed and readable
    assert value == 1.0 and f"update={step}:" in result.stderr
    assert not (run_dir / "model").exists()


def test_missing_wandb_or_moviepy_is_one_line_before_any_run(trained, tmp_path, monkeypatch):
    runs = tmp_path / "runs"
    args = ["--dataset", trained["dataset"], "--runs-dir", str(runs)]
    monkeypatch.setitem(sys.modules, "wandb", None)  # as if not installed
    assert_user_error(run_in_process(SCRIPT, *args, "--track", check=False), "pip install wandb")
    monkeypatch.setitem(sys.modules, "moviepy", None)
    result = run_in_process(SCRIPT, *args, "--capture-video", check=False)
    assert_user_error(result, "--capture-video", "moviepy")
    assert not runs.exists()


def test_track_and_capture_video_log_the_run_once(trained, tmp_path, monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "offline")
    result = run_tracked_in_process(
        SCRIPT, "--dataset", trained["dataset"], "--runs-dir", str(tmp_path), *TINY,
        "--eval-episodes", "2", "--warmup-updates", "10", "--total-updates", "20",
        "--track", "--capture-video", "--video-episodes", "1",
        "--max-episode-steps", "5",  # a 480x480 frame rendered in software takes 0.1 s
    )  # fmt: skip
    run_dir = Path(result.summary["run_dir"])
    assert len(list(tmp_path.rglob("*tfevents*"))) == 1
    (offline,) = (run_dir / "wandb").glob("offline-*")
    history = wandb_history(str(offline))
    for tag, logged in read_scalars(run_dir).items():
        last_at_step = {step: value for step, value in logged}
        np.testing.assert_allclose(history[tag], list(last_at_step.values()), rtol=1e-6)
    (video,) = (run_dir / "videos").glob("*.mp4")
    frames = iio.imread(video)
    assert frames.ndim == 4 and len(frames) >= 2  # the reset frame, then one per step
    assert list((offline / "files" / "media" / "videos" / "eval").iterdir())


def test_an_interrupted_ppo_run_keeps_the_episodes_so_far(tmp_path):
    path = tmp_path / "partial.pkl"
    result = interrupt_script(
        "ppo_continuous_action.py", "--total-timesteps", "40000", "--save-dataset", str(path),
        "--runs-dir", str(tmp_path / "runs"), wait_for="[ 10%]",
    )  # fmt: skip
    assert result.returncode == 130, result.stderr
    with open(path, "rb") as f:
        trajectories = pickle.load(f)
    assert f"{path} keeps the {len(trajectories)} episodes so far" in result.stderr
    envs.check_dataset(trajectories, str(path), (11,), (3,))
    steps = int(result.stderr.split("global_step=")[1].split(":")[0])
    assert sum(len(t["rewards"]) for t in trajectories) >= steps  # the batch in hand too
    assert not os.path.exists(f"{path}.partial")


def test_a_hub_dataset_comes_from_the_cache_without_the_network(trained, tmp_path, monkeypatch):
    """The default --dataset is a file of a Hub dataset: laid out in a cache as a download
    leaves it, it is read from there, and no request is made (the Hub is out of reach)."""
    commit = "0123456789abcdef0123456789abcdef01234567"
    folder = tmp_path / "cache" / "datasets--edbeeching--decision_transformer_gym_replay"
    (folder / "refs").mkdir(parents=True)
    (folder / "refs" / "main").write_text(commit)
    target = folder / "snapshots" / commit / Args.dataset
    target.parent.mkdir(parents=True)
    target.write_bytes(Path(trained["dataset"]).read_bytes())
    monkeypatch.setattr("huggingface_hub.constants.HF_HUB_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr("huggingface_hub.get_hf_file_metadata", None)  # any request would fail
    result = run_in_process(SCRIPT, "--runs-dir", str(tmp_path / "runs"), *TINY, *TINY_EVAL,
                            "--total-updates", "10", "--eval-episodes", "1")  # fmt: skip
    assert result.summary["updates"] == 10
    assert f"dataset {Args.dataset}: 4 trajectories, 133 steps" in result.stdout


def hyperparameters_text(run_dir) -> str:
    accumulator = EventAccumulator(str(run_dir), size_guidance={"tensors": 0})
    accumulator.Reload()
    (event,) = accumulator.Tensors("hyperparameters/text_summary")
    return event.tensor_proto.string_val[0].decode()


@pytest.mark.parametrize(
    ("capabilities", "precision", "reason"),
    [
        ({"avx2": True, "avx512_f": True}, "fp32", "auto: this CPU has no native bf16"),
        ({"avx2": True, "amx_bf16": True, "avx512_bf16": True}, "bf16", "AMX-BF16, AVX512-BF16"),
        ({"avx512_bf16": True}, "bf16", "auto: this CPU has native bf16 (AVX512-BF16)"),
    ],
    ids=["avx2", "amx", "avx512-bf16"],
)
def test_auto_precision_is_bf16_only_with_native_bf16(monkeypatch, capabilities, precision, reason):
    monkeypatch.setattr(torch.cpu, "get_capabilities", lambda: capabilities)
    chosen, why = resolve_precision("auto", torch.device("cpu"))
    assert chosen == precision and reason in why, why
    # asked for, it is given, with a word where it will be slow
    assert resolve_precision("fp32", torch.device("cpu")) == ("fp32", "--precision fp32")
    chosen, why = resolve_precision("bf16", torch.device("cpu"))
    assert chosen == "bf16" and ("slow" in why) == (precision == "fp32"), why


def test_the_run_says_its_precision_and_why(trained, tmp_path, monkeypatch):
    monkeypatch.setattr(torch.cpu, "get_capabilities", lambda: {"avx2": True})
    result = run_in_process(SCRIPT, "--dataset", trained["dataset"], "--runs-dir", str(tmp_path),
                            *TINY, *TINY_EVAL, "--total-updates", "2", "--eval-episodes", "1",
                            "--no-save-model")  # fmt: skip
    line = result.stdout.splitlines()[1]  # the first after the run folder's
    assert "precision fp32 (auto: this CPU has no native bf16 (AMX-BF16" in line
    text = hyperparameters_text(result.summary["run_dir"])
    assert "|precision|fp32 (auto: this CPU has no native bf16" in text


def test_rate_text_reads_at_every_speed():
    assert rate_text(187, 100.0) == "updates/s=1.9"
    assert rate_text(1234, 10.0) == "updates/s=123"
    assert rate_text(90, 574.0) == "s/update=6.4"  # was SPS=0
    assert rate_text(1, 0.5) == "updates/s=2.0"


def test_a_slow_run_prints_a_readable_rate_and_logs_as_a_fast_one(trained, tmp_path, monkeypatch):
    """A clock running 100,000 times fast makes every update take a minute or more: each one
    prints a line (30 s passed), in seconds per update where an integer of updates per second
    printed 0; the logged steps stay those of a fast run (each tenth of the budget)."""
    real = time.perf_counter
    monkeypatch.setattr(time, "perf_counter", lambda: 100_000 * real())
    result = run_in_process(SCRIPT, "--dataset", trained["dataset"], "--runs-dir", str(tmp_path),
                            *TINY, *TINY_EVAL, "--total-updates", "20", "--eval-episodes", "1",
                            "--no-save-model")  # fmt: skip
    monkeypatch.undo()
    progress = [line for line in result.stdout.splitlines() if line.startswith("[")]
    assert [int(line.split("update=")[1].split()[0]) for line in progress] == list(range(1, 21))
    seconds = [float(re.search(r" s/update=(\d+\.?\d*)$", line)[1]) for line in progress]
    assert all(value >= 30 for value in seconds), progress
    scalars = read_scalars(result.summary["run_dir"])
    assert [step for step, _ in scalars["losses/action_mse"]] == list(range(2, 21, 2))
    step, sps = scalars["charts/SPS"][-1]
    assert step == 20 and 1 / sps == pytest.approx(seconds[-1], rel=0.05)


def broken_save(exception):
    """A save_pretrained that writes the config, then fails as a kill or a full disk would."""

    def save_pretrained(self, folder, **kwargs):
        os.makedirs(folder, exist_ok=True)
        self.config.save_pretrained(folder)
        (Path(folder) / "model.safetensors").write_bytes(b"half a file")
        raise exception

    return save_pretrained


def test_an_interrupt_inside_the_save_leaves_no_model_folder(trained, tmp_path, monkeypatch):
    monkeypatch.setattr(DecisionTransformerModel, "save_pretrained",
                        broken_save(KeyboardInterrupt()))  # fmt: skip
    result = run_in_process(SCRIPT, "--dataset", trained["dataset"], "--runs-dir", str(tmp_path),
                            *TINY, *TINY_EVAL, "--total-updates", "2", "--eval-episodes", "1",
                            check=False)  # fmt: skip
    assert result.returncode == 130, result.stderr
    (run_dir,) = tmp_path.iterdir()
    assert result.stderr.strip() == (
        f"interrupted at update=2: {run_dir} keeps the logs written so far"
    )  # the save was tried again at the interrupt, and cut off again: no model
    assert [path.name for path in run_dir.iterdir()] == [
        path.name for path in run_dir.glob("events.out.tfevents.*")
    ]
    assert read_scalars(run_dir)["losses/action_mse"]


@pytest.mark.parametrize(
    "full",
    [
        OSError(errno.ENOSPC, os.strerror(errno.ENOSPC)),
        # what safetensors raised on a real full tmpfs: its Rust I/O error, no OSError
        SafetensorError(
            "Error while serializing: I/O error: No space left on device (os error 28)"
        ),
    ],
    ids=["OSError", "SafetensorError"],
)
def test_a_full_disk_at_the_save_is_one_line_and_no_folder(trained, tmp_path, monkeypatch, full):
    monkeypatch.setattr(DecisionTransformerModel, "save_pretrained", broken_save(full))
    result = run_in_process(SCRIPT, "--dataset", trained["dataset"], "--runs-dir", str(tmp_path),
                            *TINY, *TINY_EVAL, "--total-updates", "2", "--eval-episodes", "1",
                            check=False)  # fmt: skip
    (run_dir,) = tmp_path.iterdir()
    assert_user_error(result, f"cannot write {run_dir / 'model'}: No space left on device (it "
                      "needs ", "MB free)")  # fmt: skip
    assert not (run_dir / "model").exists() and not (run_dir / "model.partial").exists()
    assert read_scalars(run_dir)["losses/action_mse"]  # what was written reads


def test_a_full_disk_under_the_event_file_is_one_line(trained, tmp_path, monkeypatch):
    """The disk fills after 30 records: the next one is written in part, then ENOSPC in
    TensorBoard's writer thread. One line names the event file; the records before read."""
    monkeypatch.setattr(threading, "excepthook", threading.excepthook)  # the script sets its own
    write, records = RecordWriter.write, []

    def write_until_full(self, data):
        if len(records) >= 30:
            self._writer.write(b"\x20\x00\x00")
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        records.append(data)
        write(self, data)

    monkeypatch.setattr(RecordWriter, "write", write_until_full)
    result = run_in_process(SCRIPT, "--dataset", trained["dataset"], "--runs-dir", str(tmp_path),
                            *TINY, *TINY_EVAL, "--total-updates", "200", "--eval-interval", "0",
                            "--eval-episodes", "1", check=False)  # fmt: skip
    monkeypatch.undo()
    (run_dir,) = tmp_path.iterdir()
    (event_file,) = run_dir.glob("events.out.tfevents.*")
    assert_user_error(result, f"cannot write {event_file}: No space left on device (it needs ",
                      "MB free)")  # fmt: skip
    assert "Exception in thread" not in result.stderr
    assert not (run_dir / "model").exists()
    logged = read_scalars(run_dir)["losses/action_mse"]
    assert 1 <= len(logged) < 20
