import dataclasses
import errno
import json
import os
import pickle
import re
import select
import shutil
import signal
import struct
import subprocess
import sys
import threading
from pathlib import Path

import envs

import gymnasium as gym
import imageio.v3 as iio
import numpy as np
import pytest
import torch
import tyro
from huggingface_hub import constants as hub_constants
from matplotlib.figure import Figure
from scripttools import (
    ROOT,
    assert_user_error,
    read_scalars,
    run_in_process,
    run_tracked_in_process,
)
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from transformers import DecisionTransformerConfig, DecisionTransformerModel, GPT2Config, GPT2Model
from transformers.utils import logging as transformers_logging

from decision_transformer_eval import (
    Args,
    action_metrics,
    bootstrap_ci,
    check_args,
    check_can_record,
    dataset_summary,
    iqm,
    is_local_path,
    load_dataset,
    load_model,
    make_envs,
    open_loop_predict,
    padded_window_action,
    plot_open_loop,
    plot_returns,
    predict_actions,
    predict_actions_loop,
    returns_to_go,
    rollout,
    select_trajectories,
    state_stats,
    trajectory_inputs,
)

SCRIPT = "decision_transformer_eval.py"
HUB_MODEL = "edbeeching/decision-transformer-gym-hopper-medium"
HUB_DATASET = ("edbeeching/decision_transformer_gym_replay", "data/hopper-medium-v2.pkl")
# Lengths of the test trajectories: three longer than the 150-step low-trajectory threshold,
# one shorter than the context K = 20.
LENGTHS = [200, 170, 160, 60, 12]


def hopper_trajectories(lengths, seed=0):
    """D4RL-format trajectories of seeded Hopper-v5 rollouts with random actions. Without the
    unhealthy termination an episode lasts as long as asked."""
    env = gym.make("Hopper-v5", terminate_when_unhealthy=False)
    env.action_space.seed(seed)
    trajectories = []
    for i, length in enumerate(lengths):
        obs, _ = env.reset(seed=seed + i)
        rows = {"observations": [], "next_observations": [], "actions": [], "rewards": []}
        for _ in range(length):
            action = env.action_space.sample()
            next_obs, reward, *_ = env.step(action)
            for key, value in zip(rows, (obs, next_obs, action, reward), strict=True):
                rows[key].append(value)
            obs = next_obs
        traj = {k: np.asarray(v, dtype=np.float32) for k, v in rows.items()}
        traj["terminals"] = np.zeros(length, dtype=bool)
        trajectories.append(traj)
    env.close()
    return trajectories


def check_dataset(trajectories, state_dim, act_dim):
    """The script's check of its data: envs' own, against the model's sizes."""
    envs.check_dataset(trajectories, "data.pkl", (state_dim,), (act_dim,), shapes_of="the model")


@pytest.fixture(scope="module")
def local(tmp_path_factory):
    """A tiny DecisionTransformerModel folder and a small D4RL-format pickle."""
    root = tmp_path_factory.mktemp("dt")
    transformers_logging.set_verbosity_error()
    torch.manual_seed(0)
    config = DecisionTransformerConfig(
        state_dim=11, act_dim=3, hidden_size=32, n_layer=2, n_head=2, max_ep_len=1000
    )
    DecisionTransformerModel(config).save_pretrained(root / "model")
    trajectories = hopper_trajectories(LENGTHS)
    with open(root / "hopper.pkl", "wb") as f:
        pickle.dump(trajectories, f)
    return {"root": root, "model": str(root / "model"), "dataset": str(root / "hopper.pkl")}


@pytest.fixture(scope="module")
def model(local):
    # One thread: the tiny model gains nothing from two, and loses much when cores are shared.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield load_model(local["model"]).eval()
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def trajectories(local):
    return load_dataset(local["dataset"], repo_id="unused")


def test_dataset_statistics(trajectories):
    summary = dataset_summary(trajectories)
    returns = [t["rewards"].sum() for t in trajectories]
    assert summary["trajectories"] == len(LENGTHS)
    assert summary["transitions"] == sum(LENGTHS)
    assert summary["length_mean"] == pytest.approx(np.mean(LENGTHS))
    assert summary["length_max"] == max(LENGTHS)
    assert summary["return_mean"] == pytest.approx(np.mean(returns), rel=1e-5)
    assert summary["return_max"] == pytest.approx(np.max(returns), rel=1e-5)
    mean, std = state_stats(trajectories)
    states = np.concatenate([t["observations"] for t in trajectories]).astype(np.float64)
    assert mean.shape == std.shape == (11,)
    np.testing.assert_allclose(mean, states.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(std, states.std(0) + 1e-6, rtol=1e-5)


def test_returns_to_go_and_normalisation(trajectories):
    np.testing.assert_allclose(returns_to_go([1.0, 2.0, 3.0]), [6.0, 5.0, 3.0])
    mean, std = state_stats(trajectories)
    traj = trajectories[0]
    states, actions, rtg, steps = trajectory_inputs(
        traj, mean, std, return_scale=1000.0, horizon=120, max_ep_len=100
    )
    assert states.shape == (120, 11) and actions.shape == (120, 3) and rtg.shape == (120,)
    np.testing.assert_allclose(states, (traj["observations"][:120] - mean) / std, rtol=1e-6)
    np.testing.assert_array_equal(actions, traj["actions"][:120])
    # Returns-to-go count the rewards to the end of the trajectory, past the horizon.
    assert rtg[0] == pytest.approx(traj["rewards"].sum() / 1000.0, rel=1e-5)
    assert rtg[119] == pytest.approx(traj["rewards"][119:].sum() / 1000.0, rel=1e-5)
    # Timesteps are absolute episode steps, clipped to the model's max_ep_len - 1.
    assert steps[0] == 0 and steps[50] == 50 and steps[119] == 99
    short = trajectory_inputs(trajectories[-1], mean, std, 1000.0, 120, 1000)
    assert len(short[0]) == LENGTHS[-1]


def random_batch(model, batch, length, seed=0):
    g = torch.Generator().manual_seed(seed)
    cfg = model.config
    return (
        torch.randn(batch, length, cfg.state_dim, generator=g),
        torch.rand(batch, length, cfg.act_dim, generator=g) * 2 - 1,
        torch.rand(batch, length, generator=g) * 3,
        torch.randint(0, cfg.max_ep_len, (batch, length), generator=g),
    )


@pytest.mark.parametrize("architecture", ["tiny", "checkpoint"])
def test_pruned_forward_equals_model_forward(model, architecture):
    if architecture == "checkpoint":
        # edbeeching/decision-transformer-gym-hopper-medium's shape, random weights.
        torch.manual_seed(1)
        config = DecisionTransformerConfig(
            state_dim=11, act_dim=3, hidden_size=128, n_layer=3, n_head=1, max_ep_len=1000
        )
        model = DecisionTransformerModel(config).eval()
        assert sum(p.numel() for p in model.parameters()) == 858_767  # the SPEC's 0.86M
    states, actions, rtg, steps = random_batch(model, batch=5, length=20)
    with torch.no_grad():
        reference = model(
            states=states, actions=actions, returns_to_go=rtg.unsqueeze(-1), timesteps=steps
        ).action_preds
    every = predict_actions(model, states, actions, rtg, steps, last_only=False)
    last = predict_actions(model, states, actions, rtg, steps)
    assert every.shape == (5, 20, 3) and last.shape == (5, 3)
    torch.testing.assert_close(every, reference, atol=1e-5, rtol=0)
    torch.testing.assert_close(last, reference[:, -1], atol=1e-5, rtol=0)
    one = predict_actions(model, states[:, :1], actions[:, :1], rtg[:, :1], steps[:, :1])
    torch.testing.assert_close(one, reference[:, 0], atol=1e-5, rtol=0)


@pytest.mark.parametrize("context", [20, 5])
def test_batched_open_loop_equals_one_window_at_a_time(model, trajectories, context):
    mean, std = state_stats(trajectories)
    # The 12-step trajectory is shorter than K = 20: every one of its windows is padded.
    inputs = [trajectory_inputs(trajectories[i], mean, std, 1000.0, 50, 1000) for i in (0, 1, 4)]
    batched = open_loop_predict(model, inputs, context)
    assert [p.shape for p in batched] == [(50, 3), (50, 3), (12, 3)]
    for pred, x in zip(batched, inputs, strict=True):
        loop = predict_actions_loop(model, *map(torch.as_tensor, x), context).numpy()
        np.testing.assert_allclose(pred, loop, atol=1e-5, rtol=0)


def test_select_best_and_low_trajectories():
    returns = [50.0, 300.0, 10.0, 120.0, 90.0]
    lengths = [400, 1000, 100, 151, 150]
    # Trajectory 2 has the lowest return but only 100 steps; 4 has exactly 150, not more.
    assert select_trajectories(returns, lengths, 150) == (1, 0)
    assert select_trajectories(returns, lengths, 50) == (1, 2)
    with pytest.raises(SystemExit, match="no trajectory is longer than"):
        select_trajectories(returns, lengths, 1000)


def test_action_metrics():
    recorded = np.stack([np.linspace(-1, 1, 50), np.sin(np.arange(50)), np.zeros(50)], 1)
    pred = recorded.copy()
    pred[:, 0] = -recorded[:, 0]
    mae, corr = action_metrics(pred, recorded)
    assert mae == pytest.approx(np.abs(2 * recorded[:, 0]).mean() / 3)
    assert corr[0] == pytest.approx(-1.0) and corr[1] == pytest.approx(1.0)
    assert np.isnan(corr[2])  # a constant joint has no correlation


def test_iqm_and_bootstrap_interval():
    # The SPEC's worked example: 8 runs near 320, 2 failed near 40.
    rng = np.random.default_rng(0)
    scores = np.concatenate([rng.normal(320, 25, 8), rng.normal(40, 15, 2)])
    assert iqm(scores) == pytest.approx(scipy_trim_mean(scores))
    assert iqm(np.arange(8.0)) == pytest.approx(3.5)
    low, high = bootstrap_ci(scores, np.mean, np.random.default_rng(1))
    assert low < scores.mean() < high
    again = bootstrap_ci(scores, np.mean, np.random.default_rng(1))
    assert again == (low, high)


def scipy_trim_mean(x):
    x = np.sort(x)
    cut = int(0.25 * len(x))
    return x[cut : len(x) - cut].mean()


def test_closed_loop_rtg_bookkeeping(model, trajectories):
    mean, std = state_stats(trajectories)
    envs = make_envs("Hopper-v5", episodes=2, max_episode_steps=25)
    out = rollout(model, envs, 3600.0, mean, std, 1000.0, context=20, seed=7, max_steps=25)
    envs.close()
    lengths, rewards, rtg = out["lengths"], out["rewards"], out["rtg"]
    assert lengths.shape == (2,) and np.all((lengths >= 1) & (lengths <= 25))
    for i, n in enumerate(lengths):
        np.testing.assert_allclose(out["returns"][i], rewards[i, :n].sum())
        assert np.all(rewards[i, n:] == 0)
        # The return-to-go starts at target / scale and loses each reward / scale.
        expected = 3.6 - np.concatenate([[0.0], np.cumsum(rewards[i, :n])]) / 1000.0
        np.testing.assert_allclose(rtg[i, : n + 1], expected, atol=1e-5)

    # The same episodes again, step by step with the left-padded one-forward-per-step loop:
    # same seeds, same actions, same rewards.
    env = gym.make("Hopper-v5", max_episode_steps=25)
    for i, n in enumerate(lengths):
        obs, _ = env.reset(seed=7 + i)
        hist = {"s": [], "a": [], "r": [3.6]}
        for t in range(n):
            hist["s"].append((obs - mean) / std)
            hist["a"].append(np.zeros(3, dtype=np.float32))
            action = padded_window_action(
                model,
                torch.as_tensor(np.array(hist["s"], dtype=np.float32)),
                torch.as_tensor(np.array(hist["a"])),
                torch.as_tensor(np.array(hist["r"], dtype=np.float32)),
                torch.arange(t + 1),
                context=20,
            ).numpy()
            hist["a"][-1] = action
            obs, reward, terminated, truncated, _ = env.step(action)
            assert reward == pytest.approx(rewards[i, t], abs=1e-4)
            hist["r"].append(hist["r"][-1] - reward / 1000.0)
        assert terminated or truncated
    env.close()


def test_load_errors(local, trajectories, tmp_path):
    with pytest.raises(SystemExit, match="error: model folder not found"):
        load_model(str(tmp_path / "no-such-model"))
    with pytest.raises(SystemExit, match="error: --dataset: no such file"):
        load_dataset(str(tmp_path / "missing.pkl"), repo_id="unused")
    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit, match="is incomplete: it has no config.json and no model"):
        load_model(str(tmp_path / "empty"))
    # Another architecture's folder would load with random weights where names differ.
    GPT2Model(GPT2Config(n_layer=1, n_embd=16, n_head=2, vocab_size=4)).save_pretrained(
        tmp_path / "gpt2"
    )
    with pytest.raises(SystemExit, match="not a DecisionTransformerModel checkpoint"):
        load_model(str(tmp_path / "gpt2"))
    (tmp_path / "dict.pkl").write_bytes(pickle.dumps({"observations": 1}))
    with pytest.raises(SystemExit, match="list of trajectory dicts"):
        load_dataset(str(tmp_path / "dict.pkl"), repo_id="unused")
    check_dataset(trajectories, 11, 3)
    # A HalfCheetah-sized dataset (17-dim states, 6-dim actions) against the hopper model.
    wrong = [
        {"observations": np.zeros((5, 17)), "actions": np.zeros((5, 6)), "rewards": np.ones(5)}
    ]
    with pytest.raises(
        SystemExit, match=r"observations have shape \(5, 17\), not \(5, 11\): the model's"
    ):
        check_dataset(wrong, 11, 3)
    with pytest.raises(SystemExit, match="trajectory 0 is no dict of observations"):
        check_dataset([{"observations": np.zeros((5, 11))}], 11, 3)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        (
            "rewards",
            np.nan,
            "trajectory 2's rewards at step 7 hold nan (NaN or infinite; 1 more not finite)",
        ),
        (
            "observations",
            np.inf,
            "trajectory 2's observations at step 7 hold inf (NaN or infinite; 21 more not finite)",
        ),
        (
            "actions",
            -np.inf,
            "trajectory 2's actions at step 7 hold -inf (NaN or infinite; 5 more not finite)",
        ),
    ],
    ids=["nan-rewards", "inf-observations", "inf-actions"],
)
def test_non_finite_data_is_one_error_line(trajectories, field, value, message):
    bad = [dict(t) for t in trajectories]
    bad[2][field] = bad[2][field].copy()
    bad[2][field][7:9] = value  # two bad steps: the first is named
    with pytest.raises(SystemExit) as exit_info:
        check_dataset(bad, 11, 3)
    text = str(exit_info.value)
    assert text == f"error: --dataset data.pkl: {message}"
    strings = [dict(t) for t in trajectories]
    strings[0]["rewards"] = np.array(["a"] * LENGTHS[0], dtype=object)
    with pytest.raises(
        SystemExit,
        match=r"^error: --dataset data.pkl: trajectory 0's rewards are not numbers \(object val",
    ):
        check_dataset(strings, 11, 3)


def test_refused_data_leaves_no_run_folder(local, trajectories, tmp_path):
    # Found only after the run folder was made, these ended in a traceback (nan: matplotlib's)
    # or in one line, each leaving a run folder behind.
    bad = [dict(t) for t in trajectories]
    bad[1]["rewards"] = np.where(np.arange(LENGTHS[1]) == 3, np.nan, bad[1]["rewards"])
    with open(tmp_path / "nan.pkl", "wb") as f:
        pickle.dump(bad, f)
    runs = tmp_path / "runs"
    for flags, fragment in [
        (["--dataset", str(tmp_path / "nan.pkl")], "trajectory 1's rewards at step 3 hold nan"),
        (["--dataset", local["dataset"], "--low-min-length", "500"],
         "no trajectory is longer than --low-min-length 500 steps (longest: 200)"),
    ]:  # fmt: skip
        result = run_in_process(
            SCRIPT, "--model", local["model"], *flags, "--runs-dir", str(runs), check=False
        )
        assert_user_error(result, fragment)
        assert not runs.exists()


def test_an_escaping_exp_name_writes_nothing(local, tmp_path):
    runs = tmp_path / "a" / "b"
    result = run_in_process(
        SCRIPT, *("--model", local["model"], "--dataset", local["dataset"]),
        *("--exp-name", "../../escape", "--runs-dir", str(runs)), check=False,
    )  # fmt: skip
    assert_user_error(result, "--exp-name must be one plain folder name")
    assert not os.listdir(tmp_path)


EXP_NAME = '--exp-name must be one plain folder name (letters, digits, . _ -, no "__")'
BAD_ARGS = [
    (["--seed", "-1"], "--seed must be in [0, 2**32 - 1]"),
    (["--seed", "4294967296"], "--seed must be in [0, 2**32 - 1]"),
    (["--exp-name", "../../escape"], EXP_NAME),
    (["--exp-name", "a/b"], EXP_NAME),
    (["--exp-name", "x__1__2"], EXP_NAME),
    (["--exp-name", ""], EXP_NAME),
    (["--exp-name", ".hidden"], EXP_NAME),
    (["--exp-name", "dt run"], EXP_NAME),
    (["--env-id", "Hopper-v99"], "--env-id Hopper-v99 is not a registered Gymnasium environment"),
    (["--return-scale", "nan"], "--return-scale must be a finite number"),
    (["--target-return", "3600", "inf"], "--target-return must be a finite number"),
    (["--return-scale", "0"], "--return-scale must be > 0"),
    (["--target-return"], "--target-return needs at least one value"),
    (["--context", "0"], "--context must be at least 1"),
    (["--episodes", "0", "--horizon", "0"], "--horizon must be at least 1; --episodes"),
    (["--max-episode-steps", "0"], "--max-episode-steps must be at least 1"),
    (["--env-id", "CartPole-v1"], "--env-id must be a Hopper version, got CartPole-v1"),
    (["--closed-loop", "--capture-video", "--video-episodes", "0"], "--video-episodes must be"),
    (["--capture-video"], "--capture-video records closed-loop episodes: add --closed-loop"),
    (["--threads", "0"], "--threads must be at least 1"),
]


@pytest.mark.parametrize(("argv", "message"), BAD_ARGS)
def test_bad_arguments_are_one_error_line(argv, message):
    with pytest.raises(SystemExit) as exit_info:
        check_args(tyro.cli(Args, args=argv))
    text = str(exit_info.value)
    assert text.startswith("error: ") and "\n" not in text and message in text


def test_good_arguments_pass():
    for argv in [[], ["--seed", "4294967295"], ["--seed", "0"], ["--exp-name", "dt-v2.1_b"],
                 ["--env-id", "Hopper-v4"]]:  # fmt: skip
        check_args(tyro.cli(Args, args=argv))


def test_what_counts_as_a_local_path(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "here").mkdir()
    for name in ["path/to/saved_model", "./model", "~/model", "/abs/model", "here", "a/b/"]:
        assert is_local_path(name, "model"), name
    for name in [HUB_MODEL, "gpt2", "owner/name"]:
        assert not is_local_path(name, "model"), name
    # A file inside a Hub dataset repository may hold slashes: only path-like starts are local.
    assert not is_local_path(HUB_DATASET[1], "dataset")
    assert is_local_path("./data/x.pkl", "dataset") and is_local_path("here", "dataset")


def test_missing_local_model_folder_is_one_error_line(tmp_path, monkeypatch):
    # The README's own example, run where no such folder exists: not a Hub id to validate.
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit, match="^error: model folder not found: path/to/saved_model;"):
        load_model("path/to/saved_model")


def test_missing_dataset_is_one_error_line(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr("decision_transformer_eval.hub_constants.HF_HUB_OFFLINE", True)
    with pytest.raises(SystemExit) as exit_info:
        load_dataset("path/to/x.pkl", "owner/data", cache_dir=str(tmp_path / "cache"))
    text = str(exit_info.value)
    assert text.startswith("error: could not fetch 'path/to/x.pkl'") and "\n" not in text
    assert "there is no local file path/to/x.pkl" in text and "--dataset FILE.pkl" in text


def test_help_prints_each_default_once_and_cuda_as_cleanrl(capsys):
    with pytest.raises(SystemExit):
        tyro.cli(Args, args=["--help"])
    text = capsys.readouterr().out
    assert text.count("(default:") == len(dataclasses.fields(Args))
    assert "(default: the Hub's own)" in text
    # CleanRL's convention: on by default, used only where CUDA is present.
    assert Args().cuda is True and "if toggled, use CUDA when it is available" in text


def test_plots_written(tmp_path):
    recorded = np.random.default_rng(0).uniform(-1, 1, (120, 3))
    plot_open_loop(recorded * 0.8, recorded, 0, "test", tmp_path / "joint.png")
    plot_returns(np.arange(100.0), {"best": 99.0, "closed loop": 50.0}, tmp_path / "returns.png")
    for name in ("joint.png", "returns.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def hub_offline(monkeypatch):
    """HF_HUB_OFFLINE=1, as a fresh process reads it: huggingface_hub reads its environment
    once, at its import, so in this process its constant is set too."""
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr(hub_constants, "HF_HUB_OFFLINE", True)


def test_offline_with_empty_cache_is_one_clear_error(tmp_path, monkeypatch):
    hub_offline(monkeypatch)
    cache = str(tmp_path / "cache")
    result = run_in_process(SCRIPT, "--cache-dir", cache, check=False)
    assert_user_error(
        result, f"could not load model '{HUB_MODEL}'", "HF_HUB_OFFLINE", cache, "--model FOLDER"
    )


def test_unreachable_hub_is_one_clear_error(local, tmp_path, monkeypatch):
    # Nothing listens on port 9. The one probe request is refused at once and names the reason;
    # without it the Hub client would retry with backoff for about 20 s, logging each retry.
    # HF_ENDPOINT as a fresh process reads it, at huggingface_hub's import: in its constants.
    endpoint = "http://127.0.0.1:9"
    monkeypatch.setenv("HF_ENDPOINT", endpoint)
    monkeypatch.setattr(hub_constants, "ENDPOINT", endpoint)
    template = endpoint + "/{repo_id}/resolve/{revision}/{filename}"
    monkeypatch.setattr(hub_constants, "HUGGINGFACE_CO_URL_TEMPLATE", template)
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    monkeypatch.setattr(hub_constants, "HF_HUB_OFFLINE", False)
    cache = str(tmp_path / "cache")
    result = run_in_process(SCRIPT, "--model", local["model"], "--cache-dir", cache, check=False)
    assert_user_error(
        result, "could not fetch 'data/hopper-medium-v2.pkl'", "ConnectError", "--dataset FILE.pkl"
    )


def fill_hub_cache(cache, repo_type, repo_id, files):
    """Lay files out as the Hugging Face cache does after a download."""
    commit = "0123456789abcdef0123456789abcdef01234567"
    folder = cache / f"{repo_type}s--{repo_id.replace('/', '--')}"
    (folder / "refs").mkdir(parents=True)
    (folder / "refs" / "main").write_text(commit)
    for name, source in files.items():
        target = folder / "snapshots" / commit / name
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(source, target)


def test_end_to_end_offline_from_filled_cache(local, tmp_path, monkeypatch):
    # The default Hub names, served by HF_HUB_OFFLINE=1 from a cache laid out as a download
    # leaves it: the same loading code as with the real checkpoint and data.
    cache = tmp_path / "cache"
    model_dir = local["root"] / "model"
    fill_hub_cache(cache, "model", HUB_MODEL, {p.name: p for p in model_dir.iterdir()})
    fill_hub_cache(cache, "dataset", HUB_DATASET[0], {HUB_DATASET[1]: local["dataset"]})
    hub_offline(monkeypatch)
    result = run_in_process(
        SCRIPT,
        *("--cache-dir", str(cache), "--runs-dir", str(tmp_path / "runs")),
        *("--all-trajectories", "--closed-loop", "--episodes", "2", "--max-episode-steps", "30"),
        *("--target-return", "3600", "1800"),
    )
    summary = result.summary
    assert list(summary) == [
        "best_return",
        "best_mae",
        "best_corr",
        "low_return",
        "low_mae",
        "low_corr",
        "open_loop_seconds",
        "eval_mean_return",
        "eval_normalized_score",
        "closed_loop_seconds",
        "run_dir",
    ]
    returns = [t["rewards"].sum() for t in load_dataset(local["dataset"], "unused")]
    assert summary["best_return"] == pytest.approx(max(returns), abs=1e-3)
    assert 0 <= summary["best_mae"] <= 2 and -1 <= summary["low_corr"] <= 1
    assert summary["eval_normalized_score"] == pytest.approx(
        envs.normalized_score("Hopper-v5", summary["eval_mean_return"]), abs=1e-3
    )
    run_dir = summary["run_dir"]
    assert os.path.basename(run_dir).startswith("Hopper-v5__decision_transformer_eval__1__")
    for png in ("open_loop_best_joint0.png", "dataset_returns.png"):
        assert os.path.getsize(os.path.join(run_dir, png)) > 1000
    assert any(f.startswith("events.out.tfevents") for f in os.listdir(run_dir))
    scalars = read_scalars(run_dir)
    assert [step for step, _ in scalars["eval/episodic_return"]] == [0, 1]
    assert [step for step, _ in scalars["eval/normalized_score"]] == [0, 1]
    assert np.mean([v for _, v in scalars["eval/episodic_return"]]) == pytest.approx(
        summary["eval_mean_return"], abs=1e-3
    )
    assert sorted(step for step, _ in scalars["sweep/return_mean"]) == [1800, 3600]
    assert scalars["dataset/trajectories"] == [(0, len(LENGTHS))]
    assert scalars["open_loop/best_mae"][0][1] == pytest.approx(summary["best_mae"], abs=1e-4)
    assert "open_loop/all_mae_mean" in scalars
    events = EventAccumulator(run_dir, size_guidance={"images": 0, "tensors": 0})
    events.Reload()
    assert {"open_loop/best_trajectory", "dataset/returns"} <= set(events.Tags()["images"])
    assert {"dataset_statistics/text_summary", "hyperparameters/text_summary"} <= set(
        events.Tags()["tensors"]
    )


def wandb_records(path):
    """The records of an offline W&B run's `.wandb` file: after a 7-byte header, LevelDB-log
    chunks (crc32c, length, type: 1 full, 2 first, 3 middle, 4 last) in 32 KiB blocks, each
    record a `Record` protobuf."""
    from wandb.proto.wandb_internal_pb2 import Record

    data, block, pos, parts = Path(path).read_bytes(), 32768, 7, []
    assert data[:4] == b":W&B"
    while pos + 7 <= len(data):
        if block - pos % block < 7:  # a block's tail too short for a header is padding
            pos += block - pos % block
            continue
        _, length, kind = struct.unpack("<IHB", data[pos : pos + 7])
        parts.append(data[pos + 7 : pos + 7 + length])
        pos += 7 + length
        if kind in (1, 4):
            record = Record()
            record.ParseFromString(b"".join(parts))
            parts = []
            yield record


def wandb_history(path, key: str) -> list[float]:
    """Values of `key` in the history rows of an offline W&B run (its summary records repeat
    the latest value of each key: those are not counted)."""
    return [
        json.loads(item.value_json)
        for record in wandb_records(path)
        if record.WhichOneof("record_type") == "history"
        for item in record.history.item
        if (item.key or "/".join(item.nested_key)) == key
    ]


def test_capture_video_and_track_change_no_logged_number(local, tmp_path, monkeypatch):
    # Episodes of 4 steps: a 480x480 frame rendered in software takes about 0.1 s.
    flags = [
        *("--model", local["model"], "--dataset", local["dataset"], "--seed", "3"),
        *("--closed-loop", "--episodes", "3", "--max-episode-steps", "4"),
        *("--target-return", "3600", "1800"),
    ]
    plain = run_in_process(SCRIPT, *flags, "--runs-dir", str(tmp_path / "plain"))
    monkeypatch.setenv("WANDB_MODE", "offline")  # no network here: written for a later sync
    recorded = run_tracked_in_process(
        SCRIPT, *flags, "--capture-video", "--video-episodes", "2", "--track",
        "--runs-dir", str(tmp_path / "recorded"),
    )  # fmt: skip
    run_dir = recorded.summary["run_dir"]
    # The first two logged episodes of the first target, each reset frame then every step.
    lengths = [int(v) for _, v in read_scalars(run_dir)["eval/episodic_length"]]
    videos = sorted(os.listdir(os.path.join(run_dir, "videos")))
    assert videos == ["closed-loop-0-episode-0.mp4", "closed-loop-1-episode-0.mp4"]
    for video, length in zip(videos, lengths[:2], strict=True):
        frames = iio.imread(os.path.join(run_dir, "videos", video))
        assert frames.shape == (length + 1, 480, 480, 3) and frames.std() > 0
    events = EventAccumulator(run_dir, size_guidance={"images": 0})
    events.Reload()
    gifs = events.Images("eval/video")
    assert [gif.step for gif in gifs] == [0, 1] and gifs[0].encoded_image_string[:3] == b"GIF"
    assert (gifs[0].width, gifs[0].height) == (240, 240)
    # Every number the same as without recording and tracking, but the clock's.
    timed = {"open_loop/seconds", "charts/SPS", "open_loop_seconds", "closed_loop_seconds"}
    scalars = [read_scalars(r.summary["run_dir"]) for r in (plain, recorded)]
    assert scalars[0].keys() == scalars[1].keys()
    for tag in scalars[0].keys() - timed:
        assert scalars[0][tag] == scalars[1][tag], tag
    for key in plain.summary.keys() - timed - {"run_dir"}:
        assert plain.summary[key] == recorded.summary[key], key

    (offline,) = Path(run_dir, "wandb").glob("offline-run-*")
    assert os.path.basename(run_dir) in (offline / "logs" / "debug.log").read_text()
    (records,) = offline.glob("*.wandb")
    # W&B reads the run's one event file and keeps no copy of it: with sync_tensorboard=True
    # it copied each event file into its own folder inside the run folder, where its watcher
    # found the copy and copied that too, every scalar logged once per copy.
    assert [p.name for p in Path(run_dir).rglob("*tfevents*")] == [
        p.name for p in Path(run_dir).glob("events.out.tfevents.*")
    ]
    assert len(list(Path(run_dir).rglob("*tfevents*"))) == 1
    (watched,) = [r.tbrecord for r in wandb_records(records) if r.HasField("tbrecord")]
    assert watched.log_dir == run_dir and not watched.save
    for tag, values in scalars[1].items():  # each scalar once, none lost
        synced = np.sort(np.float32(wandb_history(records, tag)))
        np.testing.assert_array_equal(synced, np.sort(np.float32([v for _, v in values])), tag)
    assert len(os.listdir(offline / "files" / "media" / "videos" / "eval")) == 2  # the MP4s


def test_capture_video_and_track_missing_pieces_are_one_line(tmp_path, monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "no-such-backend")
    with pytest.raises(SystemExit, match="^error: --capture-video: MuJoCo cannot render") as info:
        check_can_record()
    assert "no-such-backend" in str(info.value) and "unset it" in str(info.value)
    monkeypatch.setitem(sys.modules, "moviepy", None)  # as if not installed
    with pytest.raises(SystemExit, match="^error: --capture-video needs moviepy"):
        check_can_record()
    monkeypatch.setitem(sys.modules, "wandb", None)  # as if not installed
    runs = tmp_path / "runs"
    result = run_in_process(SCRIPT, "--track", "--runs-dir", str(runs), check=False)
    assert_user_error(result, "--track needs wandb", "pip install wandb")
    assert not runs.exists()


def test_a_failed_wandb_start_leaves_no_run_folder(local, tmp_path, monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "no-such-mode")  # W&B refuses its settings at wandb.init
    runs = tmp_path / "runs"
    result = run_tracked_in_process(
        SCRIPT, *("--model", local["model"], "--dataset", local["dataset"]),
        *("--track", "--runs-dir", str(runs)), check=False,
    )  # fmt: skip
    assert_user_error(result, "error: --track: W&B did not start:")
    assert not os.listdir(runs)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_an_interrupt_keeps_the_logs_and_says_where(local, tmp_path, sig):
    runs = tmp_path / "runs"
    # 100 target returns: seconds of closed loop left when the first one is done
    targets = [str(target) for target in range(100, 10_100, 100)]
    process = subprocess.Popen(
        [sys.executable, SCRIPT, "--model", local["model"], "--dataset", local["dataset"],
         "--closed-loop", "--episodes", "2", "--target-return", *targets,
         "--runs-dir", str(runs)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env=dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1"),
    )  # fmt: skip
    for line in process.stdout:
        if line.startswith("closed loop, target 100:"):  # the open loop is logged
            break
    process.send_signal(sig)
    stdout, stderr = process.communicate(timeout=120)
    assert process.returncode == 130, stderr  # one convention: SIGTERM too
    (run_dir,) = runs.iterdir()
    assert re.fullmatch(
        rf"interrupted at the closed loop, target return \d+: {re.escape(str(run_dir))} keeps "
        "the logs written so far",
        stderr.strip(),
    ), stderr
    assert "summary" not in stdout and not (run_dir / "dataset_returns.png").exists()
    # What was logged before the signal is on disk: the writer was flushed.
    scalars = read_scalars(run_dir)
    assert scalars["dataset/trajectories"] == [(0, len(LENGTHS))]
    assert "open_loop/best_mae" in scalars and "open_loop/seconds" in scalars


def test_a_signal_another_thread_takes_waits_for_the_end_of_the_block():
    held = envs.signals_held
    """A SIGINT sent to the process inside signals_held is raised after the block. From torch's
    import on, the kernel can give it to another thread (blocked with pthread_sigmask in this
    one, it went there, and Python raised it here inside the block all the same)."""
    idle = threading.Event()
    threading.Thread(target=idle.wait).start()  # a thread to take the signal, as torch's do
    read, write = os.pipe()
    os.set_blocking(write, False)
    wakeup = signal.set_wakeup_fd(write)  # Python writes to it once its handler is called
    handler = signal.signal(signal.SIGINT, signal.default_int_handler)
    ended = False
    try:
        with pytest.raises(KeyboardInterrupt), held():
            os.kill(os.getpid(), signal.SIGINT)
            select.select([read], [], [])  # the signal has come, whichever thread took it
            ended = True
    finally:
        signal.set_wakeup_fd(wakeup)
        signal.signal(signal.SIGINT, handler)
        idle.set()
        os.close(read)
        os.close(write)
    assert ended


def cut_short(path, keep):
    data = Path(path).read_bytes()
    Path(path).write_bytes(data[: keep(len(data))])


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (lambda d: (d / "model.safetensors").unlink(), "incomplete: it has no model.safetensors"),
        (lambda d: (d / "config.json").unlink(), "is incomplete: it has no config.json"),
        (lambda d: cut_short(d / "config.json", lambda n: n // 2), "truncated: its config.json"),
        (lambda d: cut_short(d / "model.safetensors", lambda n: n - 100),
         "truncated: its model.safetensors holds"),
        (lambda d: cut_short(d / "model.safetensors", lambda n: 20), "and no whole header"),
    ],
    ids=["no-weights", "no-config", "config-cut", "weights-cut", "header-cut"],
)  # fmt: skip
def test_a_cut_off_model_folder_is_one_line(local, tmp_path, damage, message):
    folder = tmp_path / "model"
    shutil.copytree(local["model"], folder)
    damage(folder)
    result = run_in_process(SCRIPT, "--model", str(folder), "--dataset", local["dataset"],
                            "--runs-dir", str(tmp_path / "runs"), check=False)  # fmt: skip
    assert_user_error(result, f"error: model folder {folder} ", message)
    assert not (tmp_path / "runs").exists()


def test_a_killed_save_is_named_as_such(local, tmp_path):
    shutil.copytree(local["model"], tmp_path / "model.partial")
    with pytest.raises(SystemExit, match=r"model.partial is an incomplete save"):
        load_model(str(tmp_path / "model"))


def test_low_says_when_it_is_the_best_trajectory(local, tmp_path):
    returns = [t["rewards"].sum() for t in load_dataset(local["dataset"], "unused")]
    assert np.argmax(returns) == 0  # the 200-step one: the only one longer than 180 steps
    common = ["--model", local["model"], "--dataset", local["dataset"], "--horizon", "20",
              "--runs-dir", str(tmp_path)]  # fmt: skip
    alone = run_in_process(SCRIPT, *common, "--low-min-length", "180")
    assert alone.summary["low_return"] == alone.summary["best_return"]
    assert (
        "open loop low: the same trajectory as best: none longer than --low-min-length 180 "
        "steps has a lower return" in alone.stdout
    )
    others = run_in_process(SCRIPT, *common)  # three longer than 150 steps
    assert others.summary["low_return"] < others.summary["best_return"]
    assert "the same trajectory as best" not in others.stdout


def test_a_full_disk_is_one_line_and_leaves_no_partial_file(local, tmp_path, monkeypatch):
    """The disk fills while the first plot is written: one line names it, no part of it
    stays, and the event file written so far reads."""
    monkeypatch.setattr(threading, "excepthook", threading.excepthook)  # the script sets its own

    def savefig_until_full(self, path, **kwargs):
        Path(path).write_bytes(b"\x89PNG half")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(Figure, "savefig", savefig_until_full)
    result = run_in_process(SCRIPT, "--model", local["model"], "--dataset", local["dataset"],
                            "--horizon", "20", "--runs-dir", str(tmp_path),
                            check=False)  # fmt: skip
    (run_dir,) = tmp_path.iterdir()
    png = run_dir / "open_loop_best_joint0.png"
    assert_user_error(result, f"cannot write {png}: No space left on device (it needs ", "MB free)")
    assert sorted(p.name for p in run_dir.iterdir() if "tfevents" not in p.name) == []
    assert read_scalars(run_dir)["open_loop/best_mae"]
