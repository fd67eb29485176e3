"""Tabular Q-learning with an epsilon-greedy behaviour policy.

Q(s, a) <- Q(s, a) + alpha * (r + gamma * max_a' Q(s', a') - Q(s, a)), with the target r alone
past a terminal state. Epsilon decays exponentially per episode from `start_e` to `end_e`.
Works on any Gymnasium env with discrete observations and actions (WindyGrid-v0 by default,
FrozenLake-v1, CliffWalking-v1, Taxi-v4); where the env exposes its transition model `P`,
the greedy policy's exact expected return is computed beside the optimum.
"""

import io
import math
import os
import random
import time
from collections import deque
from dataclasses import dataclass
from typing import Annotated

import gymnasium as gym
import numpy as np
import tyro
from matplotlib.figure import Figure
from PIL import Image
from tensorboard.compat.proto.summary_pb2 import Summary
from torch.utils.tensorboard import SummaryWriter

import envs


@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment"""
    seed: int = 1
    """seed of the experiment"""
    track: bool = False
    """if toggled, this experiment will be tracked with Weights and Biases"""
    wandb_project_name: str = "single-file-rl"
    """the wandb's project name"""
    wandb_entity: str | None = None
    """the entity (team) of wandb's project"""
    capture_video: bool = False
    """whether to capture videos of greedy episodes (check out the `videos` folder of the run)"""
    video_episodes: int = 3
    """how many greedy episodes to record with --capture-video"""
    env_id: str = "WindyGrid-v0"
    """the id of the environment (discrete observations and actions)"""
    total_episodes: int = 3000
    """number of training episodes"""
    learning_rate: float = 0.1
    """the step size alpha of the Q update"""
    gamma: float = 0.99
    """the discount factor gamma"""
    start_e: float = 1.0
    """the starting epsilon for exploration"""
    end_e: float = 0.05
    """the epsilon that exploration decays towards"""
    exploration_decay: float = 3.0
    """epsilon = end_e + (start_e - end_e) * exp(-exploration_decay * episode / total_episodes)"""
    max_episode_steps: Annotated[
        int | None,
        tyro.conf.arg(help_behavior_hint="(default: the env's limit; 1000 where it has none)"),
    ] = None
    """episode cap"""
    eval_episodes: int = 200
    """number of greedy evaluation episodes after training"""
    save_model: bool = False
    """whether to save the Q table (q_table.npy) into the run folder"""
    load_model: str | None = None
    """path of a saved q_table.npy to evaluate, instead of training"""
    runs_dir: str = "runs"
    """the folder that holds the run folders"""


def check_args(args: Args) -> None:
    # nan passes every range check below (each comparison is False), so refuse it first
    not_finite = [
        f"--{name.replace('_', '-')} must be a finite number"
        for name, value in vars(args).items()
        if isinstance(value, float) and not math.isfinite(value)
    ]
    if not_finite:
        raise SystemExit("error: " + "; ".join(not_finite))
    problems = [
        message
        for bad, message in [
            (args.seed < 0, "--seed must be >= 0"),
            (args.total_episodes < 1, "--total-episodes must be at least 1"),
            (not 0 < args.learning_rate <= 1, "--learning-rate must be in (0, 1]"),
            (not 0 <= args.gamma <= 1, "--gamma must be in [0, 1]"),
            (not 0 <= args.end_e <= args.start_e <= 1, "need 0 <= --end-e <= --start-e <= 1"),
            (args.exploration_decay < 0, "--exploration-decay must be >= 0"),
            (args.eval_episodes < 1, "--eval-episodes must be at least 1"),
            (args.video_episodes < 1, "--video-episodes must be at least 1"),
            (
                args.max_episode_steps is not None and args.max_episode_steps < 1,
                "--max-episode-steps must be at least 1",
            ),
            (
                args.load_model is not None and not os.path.isfile(str(args.load_model)),
                f"--load-model: no such file {args.load_model}",
            ),
        ]
        if bad
    ]
    if problems:
        raise SystemExit("error: " + "; ".join(problems))


def make_env(env_id: str, max_episode_steps: int | None, render_mode: str | None = None) -> gym.Env:
    spec = gym.spec(env_id) if env_id in gym.registry else None
    if max_episode_steps is None and spec is not None and spec.max_episode_steps is None:
        max_episode_steps = 1000  # a greedy policy may circle forever without a cap
    env = envs.make(env_id, max_episode_steps=max_episode_steps, render_mode=render_mode)
    if not (
        isinstance(env.observation_space, gym.spaces.Discrete)
        and isinstance(env.action_space, gym.spaces.Discrete)
    ):
        raise SystemExit(
            f"error: tabular Q-learning needs Discrete observations and actions; {env_id} has "
            f"{env.observation_space} observations and {env.action_space} actions"
        )
    return env


def load_q_table(path: str, num_states: int, num_actions: int) -> np.ndarray:
    """Load a Q table saved by `--save-model`; any other file is one error line."""
    try:
        table = np.load(path)  # allow_pickle stays off: unpickling could run arbitrary code
    except (OSError, ValueError, EOFError):
        raise SystemExit(
            f"error: cannot load {path}: not a .npy file saved with --save-model"
        ) from None
    if not isinstance(table, np.ndarray):  # np.load opens any zip (an .npz, a torch .pt) too
        table.close()
        raise SystemExit(f"error: cannot load {path}: an archive, not a .npy Q table")
    if not np.issubdtype(table.dtype, np.floating) and not np.issubdtype(table.dtype, np.integer):
        raise SystemExit(f"error: cannot load {path}: it holds {table.dtype} values, not numbers")
    if table.shape != (num_states, num_actions):
        raise SystemExit(
            f"error: cannot load {path}: it holds a {table.shape} table; this env needs "
            f"({num_states}, {num_actions})"
        )
    return table.astype(float)


def epsilon_at(episode: int, args: Args) -> float:
    fraction = episode / args.total_episodes
    return args.end_e + (args.start_e - args.end_e) * math.exp(-args.exploration_decay * fraction)


def q_learning_update(q_table, obs, action, reward, next_obs, terminated, learning_rate, gamma):
    """Apply one Q-learning update to `q_table` (a list of rows) and return the TD error."""
    # Past a terminal state nothing follows, so the target is r alone. A truncated step was
    # cut off by the time limit, not by the MDP, so it still bootstraps.
    target = reward if terminated else reward + gamma * max(q_table[next_obs])
    td_error = target - q_table[obs][action]
    q_table[obs][action] += learning_rate * td_error
    return td_error


def run_episode(env: gym.Env, q_table, epsilon: float, args: Args, abs_td_errors: list) -> float:
    """One training episode: epsilon-greedy steps, each followed by its Q update.

    Appends every step's |TD error| to `abs_td_errors`; returns the episode's return. (A
    function, not inline in the main block: CPython reads locals faster than globals.)
    """
    num_actions, learning_rate, gamma = len(q_table[0]), args.learning_rate, args.gamma
    obs, _ = env.reset()
    episode_return, done = 0.0, False
    while not done:
        if random.random() < epsilon:
            action = random.randrange(num_actions)
        else:
            q_values = q_table[obs]
            action = q_values.index(max(q_values))
        next_obs, reward, terminated, truncated, _ = env.step(action)
        td_error = q_learning_update(
            q_table, obs, action, reward, next_obs, terminated, learning_rate, gamma
        )
        abs_td_errors.append(abs(td_error))
        episode_return += reward
        obs, done = next_obs, terminated or truncated
    return episode_return


def exact_expected_return(env: gym.Env, horizon: int, policy: np.ndarray | None = None) -> float:
    """Expected undiscounted return from the start distribution within `horizon` steps.

    `policy[s, a]` holds action probabilities; None gives the optimum. Computed by backward
    induction on the env's transition model `P`, so it carries no sampling noise.
    """
    model = env.unwrapped.P
    num_states, num_actions = len(model), len(model[0])
    expected_reward = np.zeros((num_states, num_actions))
    continuation = np.zeros((num_states, num_actions, num_states))  # P(s' | s, a), s' not terminal
    for s, actions in model.items():
        for a, outcomes in actions.items():
            for prob, next_state, reward, terminated in outcomes:
                expected_reward[s, a] += prob * reward
                if not terminated:
                    continuation[s, a, next_state] += prob
    values = np.zeros(num_states)
    for _ in range(horizon):
        q_values = expected_reward + continuation @ values
        values = q_values.max(axis=1) if policy is None else (q_values * policy).sum(axis=1)
    return float(env.unwrapped.initial_state_distrib @ values)


def evaluate(env: gym.Env, q_table: np.ndarray, episodes: int, seed: int):
    """Run the greedy policy; return episodic returns, lengths and successes (None if unknown)."""
    returns, lengths, successes = [], [], []
    for episode in range(episodes):
        obs, info = env.reset(seed=seed if episode == 0 else None)
        episode_return, length, done = 0.0, 0, False
        while not done:
            obs, reward, terminated, truncated, info = env.step(int(q_table[obs].argmax()))
            episode_return, length, done = (
                episode_return + reward,
                length + 1,
                terminated or truncated,
            )
        returns.append(episode_return)
        lengths.append(length)
        successes.append(info.get("is_success"))
    has_success = all(s is not None for s in successes)
    return np.array(returns), np.array(lengths), np.array(successes) if has_success else None


def check_can_record(env: gym.Env) -> None:
    """Before any training: stop with one line where no video could be recorded."""
    try:
        import moviepy  # noqa: F401  (Gymnasium's RecordVideo writes its MP4 files with it)

        env.reset()
        env.render()  # classic-control envs need pygame, MuJoCo ones a working GL backend
    except (ImportError, gym.error.DependencyNotInstalled) as error:
        raise SystemExit(f"error: --capture-video: {error}") from None


def record_videos(env: gym.Env, act, video_dir: str, episodes: int, seed: int) -> list:
    """Record `episodes` episodes of `act(obs) -> action`; return (MP4 path, frames) of each.

    Gymnasium's RecordVideo writes the MP4 files; the frames, rendered once more, go to
    TensorBoard. `env` (made with render_mode="rgb_array") serves nothing else, so recording
    changes no logged number.
    """
    env = gym.wrappers.RecordVideo(
        env, video_dir, episode_trigger=lambda _: True, name_prefix="greedy", disable_logger=True
    )
    videos = []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed if episode == 0 else None)
        frames, done = [env.render()], False
        while not done:
            obs, _, terminated, truncated, _ = env.step(act(obs))
            frames.append(env.render())
            done = terminated or truncated
        videos.append((os.path.join(video_dir, f"greedy-episode-{episode}.mp4"), np.stack(frames)))
    env.close()
    return videos


def add_video(writer: SummaryWriter, tag: str, frames: np.ndarray, step: int, fps: float) -> None:
    """Add frames to TensorBoard as an animated GIF, the form in which it shows videos.

    torch's own add_video needs moviepy 1 (moviepy.editor); Gymnasium's RecordVideo, moviepy 2.
    """
    # a fast palette per frame: PIL's default adaptive one takes twice as long
    images = [Image.fromarray(frame).quantize(method=Image.Quantize.FASTOCTREE) for frame in frames]
    gif = io.BytesIO()
    images[0].save(
        gif, format="GIF", save_all=True, append_images=images[1:], duration=1000 / fps, loop=0
    )
    image = Summary.Image(height=frames.shape[1], width=frames.shape[2], colorspace=3,
                          encoded_image_string=gif.getvalue())  # fmt: skip
    writer._get_file_writer().add_summary(
        Summary(value=[Summary.Value(tag=tag, image=image)]), step
    )


def visited_states(q_table: np.ndarray) -> np.ndarray:
    """The states whose Q values were ever updated: the agent acted from them.

    On WindyGrid every reward is non-zero, so an update leaves its row non-zero (barring an
    exact cancellation); a row of zeros is a state the agent never left.
    """
    return (q_table != 0).any(axis=1)


def value_heatmap(grid: envs.WindyGrid, q_table: np.ndarray) -> Figure:
    """V(s) = max_a Q(s, a) as a heatmap, the greedy action in every visited open cell."""
    visited = visited_states(q_table)
    blank = (grid.terminal | ~visited).reshape(grid.size, grid.size)
    values = np.ma.masked_array(q_table.max(axis=1).reshape(blank.shape), mask=blank)
    fig = Figure(figsize=(6, 5.2))
    ax = fig.subplots()
    image = ax.imshow(values, cmap="viridis")  # terminal and unvisited cells have no value
    fig.colorbar(image, ax=ax, label="V(s) = max_a Q(s, a)")
    for s, action in enumerate(q_table.argmax(axis=1)):
        mark = "G" if s == grid.goal_state else "#" if s in grid.lava_states else "↑↓←→"[action]
        mark = mark if visited[s] or grid.terminal[s] else "?"
        colour = "white" if visited[s] and not grid.terminal[s] else "black"
        ax.text(s % grid.size, s // grid.size, mark, ha="center", va="center", color=colour)
    ax.set_title("Greedy policy and state values (?: never visited)")
    ax.set_xticks(range(grid.size))
    ax.set_yticks(range(grid.size))
    return fig


if __name__ == "__main__":
    args = tyro.cli(Args)
    check_args(args)
    if args.track:
        try:
            import wandb
        except ImportError:
            raise SystemExit("error: --track needs wandb: pip install wandb") from None
    env = make_env(args.env_id, args.max_episode_steps)
    eval_env = make_env(args.env_id, args.max_episode_steps)
    if args.capture_video:
        video_env = make_env(args.env_id, args.max_episode_steps, render_mode="rgb_array")
        check_can_record(video_env)
    num_states, num_actions = env.observation_space.n, env.action_space.n
    if args.load_model is not None:
        saved_table = load_q_table(args.load_model, num_states, num_actions)
    has_model = hasattr(env.unwrapped, "P")
    if has_model:
        horizon = env.spec.max_episode_steps
        optimum = exact_expected_return(env, horizon)

    random.seed(args.seed)
    np.random.seed(args.seed)
    env.reset(seed=args.seed)
    env.action_space.seed(args.seed)

    unix_time = int(time.time())
    # A re-evaluation of a saved model is no training run: CleanRL's "-eval" suffix says so.
    suffix = "-eval" if args.load_model is not None else ""
    while True:  # never reuse another run's folder
        run_dir = os.path.join(
            args.runs_dir, f"{args.env_id}__{args.exp_name}__{args.seed}__{unix_time}{suffix}"
        )
        try:
            os.makedirs(run_dir)
            break
        except FileExistsError:
            unix_time += 1
        except OSError as error:  # e.g. --runs-dir names a file
            raise SystemExit(f"error: cannot create {run_dir}: {error.strerror}") from None
    if args.track:
        wandb.init(
            project=args.wandb_project_name,
            entity=args.wandb_entity,
            sync_tensorboard=True,  # before the SummaryWriter: every scalar goes to W&B too
            config=vars(args),
            name=os.path.basename(run_dir),
            dir=run_dir,
            save_code=True,
        )
    writer = SummaryWriter(run_dir)
    writer.add_text(
        "hyperparameters",
        "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in vars(args).items()),
    )

    # Python lists, not NumPy: the loop touches one entry at a time, and list indexing is
    # several times faster than NumPy scalar indexing.
    q_table = [[0.0] * num_actions for _ in range(num_states)]
    abs_td_errors = []
    global_step, train_seconds, regret = 0, 0.0, 0.0
    if args.load_model is None:
        # TensorBoard's pure-Python writer costs about 25 us a scalar, as much as ten env
        # steps, so episode scalars are buffered and written outside the timed loop: at each
        # progress report, and at least every few seconds, so that a killed run keeps all
        # but its last seconds.
        pending_logs, recent_returns = [], deque(maxlen=100)
        report_every = max(1, args.total_episodes // 10)
        started = time.perf_counter()
        for episode in range(args.total_episodes):
            epsilon = epsilon_at(episode, args)
            episode_start = len(abs_td_errors)
            episode_return = run_episode(env, q_table, epsilon, args, abs_td_errors)
            length = len(abs_td_errors) - episode_start
            global_step += length
            mean_abs_td = sum(abs_td_errors[episode_start:]) / length
            pending_logs.append((global_step, episode_return, length, epsilon, mean_abs_td))
            recent_returns.append(episode_return)

            report = (episode + 1) % report_every == 0 or episode + 1 == args.total_episodes
            if report or time.perf_counter() - started >= 5.0:
                train_seconds += time.perf_counter() - started
                for step, episode_return, length, epsilon, mean_abs_td in pending_logs:
                    writer.add_scalar("charts/episodic_return", episode_return, step)
                    writer.add_scalar("charts/episodic_length", length, step)
                    writer.add_scalar("charts/epsilon", epsilon, step)
                    writer.add_scalar("losses/td_error", mean_abs_td, step)
                    if has_model:  # what the episodes so far fell short of the optimum
                        regret += optimum - episode_return
                        writer.add_scalar("charts/regret", regret, step)
                writer.add_scalar("charts/SPS", int(global_step / train_seconds), global_step)
                if has_model and report:  # a learning curve free of evaluation noise
                    greedy_table = np.eye(num_actions)[np.argmax(q_table, axis=1)]
                    expected_return = exact_expected_return(env, horizon, greedy_table)
                    writer.add_scalar("charts/expected_return", expected_return, global_step)
                if report:
                    print(
                        f"episode={episode + 1}/{args.total_episodes} global_step={global_step} "
                        f"mean_return={np.mean(recent_returns):.2f} epsilon={epsilon:.3f} "
                        f"SPS={int(global_step / train_seconds)}"
                    )
                pending_logs.clear()
                writer.flush()  # the writer's thread would otherwise compete with the timed loop
                started = time.perf_counter()
        window = min(2000, len(abs_td_errors))
        print(
            f"mean |TD error|: first {window} updates {np.mean(abs_td_errors[:window]):.3f}, "
            f"last {window} updates {np.mean(abs_td_errors[-window:]):.3f}"
        )
        q_table = np.array(q_table)
    else:
        q_table = saved_table
    returns, lengths, successes = evaluate(
        eval_env, q_table, args.eval_episodes, args.seed + 10_000
    )
    for episode, episode_return in enumerate(returns):
        writer.add_scalar("eval/episodic_return", episode_return, episode)
    summary = {"eval_mean_return": float(np.mean(returns))}
    if successes is not None:
        summary["eval_success_rate"] = float(np.mean(successes))
        writer.add_scalar("eval/success_rate", summary["eval_success_rate"], global_step)
    if has_model:
        greedy_table = np.eye(num_actions)[q_table.argmax(axis=1)]
        summary["eval_expected_return"] = exact_expected_return(env, horizon, greedy_table)
        writer.add_scalar("eval/expected_return", summary["eval_expected_return"], global_step)
        writer.add_scalar("eval/optimal_return", optimum, global_step)
        print(
            f"exact expected return over {horizon} steps: greedy policy "
            f"{summary['eval_expected_return']:.3f}, optimum {optimum:.3f}"
        )
    print(
        f"greedy evaluation, {len(returns)} episodes: mean return {np.mean(returns):.3f} "
        f"(std {np.std(returns):.3f}), mean length {np.mean(lengths):.1f}"
    )

    if isinstance(env.unwrapped, envs.WindyGrid):
        grid = env.unwrapped
        visited = visited_states(q_table)
        arrows = {
            s: envs.ARROWS[a] if visited[s] else "?" for s, a in enumerate(q_table.argmax(axis=1))
        }
        for s in [grid.goal_state, *grid.lava_states]:
            del arrows[s]
        print("greedy policy (?: never visited):\n" + envs.grid_text(grid, arrows))
        figure = value_heatmap(grid, q_table)
        figure.savefig(os.path.join(run_dir, "value_heatmap.png"), dpi=100)
        writer.add_figure("eval/value_heatmap", figure, global_step)
    if args.capture_video:
        videos = record_videos(
            video_env, lambda obs: int(q_table[obs].argmax()),
            os.path.join(run_dir, "videos"), args.video_episodes, args.seed + 10_000,
        )  # fmt: skip
        fps = video_env.metadata.get("render_fps", 30)
        for episode, (_, frames) in enumerate(videos):
            add_video(writer, "eval/video", frames, episode, fps)
        if args.track:
            wandb.log({"eval/video": [wandb.Video(path, format="mp4") for path, _ in videos]})
        print(f"{len(videos)} videos in {os.path.join(run_dir, 'videos')}")
    if args.save_model:
        np.save(os.path.join(run_dir, "q_table.npy"), q_table)
        print(f"model saved to {os.path.join(run_dir, 'q_table.npy')}")

    env.close()
    eval_env.close()
    writer.close()
    if args.track:
        wandb.finish()
    summary.update(train_seconds=train_seconds, env_steps=global_step)
    print(
        "summary "
        + " ".join(
            f"{k}={v:.4f}" if isinstance(v, float) else f"{k}={v}" for k, v in summary.items()
        )
        + f" run_dir={run_dir}"
    )
