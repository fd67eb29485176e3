"""--capture-video and --track: MP4 files and TensorBoard videos, offline W&B runs, clear errors."""

import importlib
import os
import sys
from pathlib import Path

import envs

import gymnasium as gym
import imageio.v3 as iio
import numpy as np
import pytest
import torch
import tyro
from scripttools import (
    assert_user_error,
    read_scalars,
    run_in_process,
    run_tracked_in_process,
    wandb_history,
)
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

SCRIPTS = ["qlearning_tabular", "reinforce", "a2c", "ppo"]  # tests/test_dqn.py has dqn.py's
ALL_SCRIPTS = [*SCRIPTS, "dqn", "ppo_continuous_action", "td3_continuous_action",
               "sac_continuous_action"]  # fmt: skip
SHORT = {
    "qlearning_tabular": ["--total-episodes", "300"],
    "reinforce": ["--total-episodes", "100"],
    "a2c": ["--total-episodes", "100"],
    "ppo": ["--total-episodes", "100"],
}


def greedy_episode_lengths(name: str, run_dir: str, seed: int, episodes: int) -> list[int]:
    """Replay the saved greedy policy on a single env seeded like the recording."""
    if name == "qlearning_tabular":
        table = np.load(os.path.join(run_dir, "q_table.npy"))
        actions = table.argmax(axis=1)
    else:
        agent = importlib.import_module(name).Agent(gym.spaces.Discrete(100), 4, 128)
        agent.load_state_dict(torch.load(os.path.join(run_dir, "agent.pt")))
        actions = agent.action_probs(torch.arange(100)).argmax(dim=1).numpy()
    env, lengths = gym.make("WindyGrid-v0"), []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed if episode == 0 else None)
        length, done = 0, False
        while not done:
            obs, _, terminated, truncated, _ = env.step(int(actions[obs]))
            length, done = length + 1, terminated or truncated
        lengths.append(length)
    return lengths


@pytest.mark.parametrize("name", SCRIPTS)
def test_capture_video_writes_mp4s_and_tensorboard_videos_and_changes_no_number(name, tmp_path):
    flags = [*SHORT[name], "--eval-episodes", "5", "--seed", "4", "--save-model"]
    plain = run_in_process(f"{name}.py", *flags, "--runs-dir", str(tmp_path / "plain"))
    recorded = run_in_process(
        f"{name}.py", *flags, "--capture-video", "--video-episodes", "2",
        "--runs-dir", str(tmp_path / "recorded"),
    )  # fmt: skip
    run_dir = recorded.summary["run_dir"]
    videos = sorted(os.listdir(os.path.join(run_dir, "videos")))
    assert videos == ["greedy-episode-0.mp4", "greedy-episode-1.mp4"]
    lengths = greedy_episode_lengths(name, run_dir, 4 + 10_000, 2)
    for video, length in zip(videos, lengths, strict=True):
        frames = iio.imread(os.path.join(run_dir, "videos", video))
        assert frames.shape == (length + 1, 240, 240, 3)  # the reset frame, then every step
    events = EventAccumulator(run_dir, size_guidance={"images": 0})
    events.Reload()
    gifs = events.Images("eval/video")
    assert [gif.step for gif in gifs] == [0, 1] and gifs[0].encoded_image_string[:3] == b"GIF"
    # recording changes no logged number (but the clock's)
    timed = {"charts/SPS", "charts/train_seconds"}
    scalars = [read_scalars(r.summary["run_dir"]) for r in (recorded, plain)]
    assert [{k: v for k, v in logs.items() if k not in timed} for logs in scalars] == [
        {k: v for k, v in scalars[1].items() if k not in timed}
    ] * 2
    assert {k: v for k, v in recorded.summary.items() if k not in ("run_dir", "train_seconds")} == {
        k: v for k, v in plain.summary.items() if k not in ("run_dir", "train_seconds")
    }


def test_windygrid_frames_show_the_agent_and_where_the_wind_blew_it():
    always_windy = gym.make("WindyGrid-v0", render_mode="rgb_array", wind_prob=1.0)
    always_windy.reset(seed=0)
    start = always_windy.render()
    always_windy.step(1)  # down from (0, 0): blown left (clipped, stays) or right to (0, 1)
    frame = always_windy.render()
    cell = lambda image, row, col: image[row * 24 + 12, col * 24 + 12]  # noqa: E731
    agent_colour = cell(start, 0, 0)
    assert (cell(frame, 0, 1) == agent_colour).all() or (cell(frame, 0, 0) == agent_colour).all()
    intended = frame[24:48, 0:24]  # (1, 0), the cell the move meant to enter, is framed
    assert (intended[1, 12] == (250, 200, 0)).all()
    assert (cell(frame, 1, 3) == (220, 70, 30)).all() and (cell(frame, 9, 9) == (40, 170, 60)).all()


def test_make_vec_keeps_the_render_mode():
    vector_env = gym.make_vec("WindyGrid-v0", num_envs=3, render_mode="rgb_array")
    assert vector_env.render_mode == "rgb_array"
    vector_env.reset(seed=0)
    frames = vector_env.render()
    assert len(frames) == 3 and all(frame.shape == (240, 240, 3) for frame in frames)
    vector_env.step(np.array([1, 1, 3]))
    grid = envs.WindyGrid()
    single = [
        grid.frame(s, 0, a) for s, a in zip(vector_env.unwrapped.state, [1, 1, 3], strict=True)
    ]
    np.testing.assert_array_equal(np.stack(vector_env.render()), np.stack(single))
    with pytest.raises(ValueError, match="render_mode"):
        gym.make_vec("WindyGrid-v0", num_envs=2, render_mode="human")


@pytest.mark.parametrize("name", ALL_SCRIPTS)
def test_every_script_has_both_flags(name, capsys):
    with pytest.raises(SystemExit):
        tyro.cli(importlib.import_module(name).Args, args=["--help"])
    help_text = capsys.readouterr().out
    for flag in ["--capture-video", "--video-episodes", "--track", "--wandb-project-name",
                 "--wandb-entity"]:  # fmt: skip
        assert flag in help_text


@pytest.mark.parametrize("name", ALL_SCRIPTS)
def test_missing_packages_are_one_clear_line_before_any_run(name, tmp_path, monkeypatch):
    runs = tmp_path / "runs"
    monkeypatch.setitem(sys.modules, "wandb", None)  # as if not installed
    result = run_in_process(f"{name}.py", "--track", "--runs-dir", str(runs), check=False)
    assert_user_error(result, "--track needs wandb", "pip install wandb")
    monkeypatch.setitem(sys.modules, "moviepy", None)
    result = run_in_process(f"{name}.py", "--capture-video", "--runs-dir", str(runs), check=False)
    assert_user_error(result, "--capture-video", "moviepy")
    assert not runs.exists()


def test_a_classic_control_video_without_pygame_is_one_clear_line(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "pygame", None)
    result = run_in_process(
        "a2c.py", "--env-id", "CartPole-v1", "--capture-video", "--runs-dir", str(tmp_path),
        check=False,
    )  # fmt: skip
    assert_user_error(result, "--capture-video", "pygame")


TRACK_SHORT = {**SHORT, "qlearning_tabular": ["--total-episodes", "50"],
               "dqn": ["--total-timesteps", "600", "--learning-starts", "200"],
               "ppo_continuous_action": ["--env-id", "InvertedPendulum-v5", "--total-timesteps",
                                         "1000", "--num-steps", "500", "--update-epochs", "1",
                                         "--hidden-size", "8"],
               **dict.fromkeys(["td3_continuous_action", "sac_continuous_action"],
                               ["--env-id", "InvertedPendulum-v5", "--total-timesteps", "300",
                                "--learning-starts", "100", "--batch-size", "16",
                                "--hidden-sizes", "8", "8"])}  # fmt: skip


@pytest.mark.parametrize("name", ALL_SCRIPTS)
def test_track_offline_logs_the_run_once(name, tmp_path, monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "offline")
    result = run_tracked_in_process(
        f"{name}.py", *TRACK_SHORT[name], "--eval-episodes", "3", "--track",
        "--capture-video", "--video-episodes", "1", "--runs-dir", str(tmp_path),
    )  # fmt: skip
    run_dir = result.summary["run_dir"]
    # one event file in the whole run folder: W&B's folder holds no copy of it (a copy there
    # was found again by W&B's watcher and copied again, 39 levels deep), so TensorBoard
    # shows one run
    assert len(list(Path(run_dir).rglob("*tfevents*"))) == 1
    assert len(list(Path(tmp_path).rglob("*tfevents*"))) == 1
    (offline,) = [p for p in os.listdir(os.path.join(run_dir, "wandb")) if p.startswith("offline")]
    offline = os.path.join(run_dir, "wandb", offline)
    assert os.path.basename(run_dir) in Path(offline, "logs", "debug.log").read_text()
    history = wandb_history(offline)
    for tag, logged in read_scalars(run_dir).items():
        # each scalar once, as TensorBoard holds it; W&B keeps one row a step, so of episodes
        # that ended at the same step (in several envs at once) it keeps the last
        last_at_step = {step: value for step, value in logged}
        np.testing.assert_allclose(history[tag], list(last_at_step.values()), rtol=1e-6)
    assert os.listdir(os.path.join(offline, "files", "media", "videos", "eval"))  # the MP4
