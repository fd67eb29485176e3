"""Tabular Q-learning with an epsilon-greedy behaviour policy.

Q(s, a) <- Q(s, a) + alpha * (r + gamma * max_a' Q(s', a') - Q(s, a)), with the target r alone
past a terminal state. Epsilon decays exponentially with the run's progress from `start_e` to
`end_e`, once per episode. Works on any Gymnasium env with discrete observations and actions
(WindyGrid-v0 by default, FrozenLake-v1, CliffWalking-v1, Taxi-v4); where the env exposes its
transition model `P`, the greedy policy's exact expected return is computed beside the optimum.
"""

import errno
import math
import os
import random
import re
import shutil
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from importlib.util import find_spec
from typing import Annotated

import envs

import gymnasium as gym
import numpy as np
import tyro
from torch.utils.tensorboard import SummaryWriter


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
    total_episodes: int | None = 3000
    """training episodes (the run ends with whichever budget runs out first)"""
    total_timesteps: int | None = None
    """training environment steps (the run ends with whichever budget runs out first)"""
    learning_rate: float = 0.1
    """the step size alpha of the Q update"""
    gamma: float = 0.99
    """the discount factor gamma"""
    start_e: float = 1.0
    """the starting epsilon for exploration"""
    end_e: float = 0.05
    """the epsilon that exploration decays towards"""
    exploration_decay: float = 3.0
    """epsilon = end_e + (start_e - end_e) * exp(-exploration_decay * fraction of the run done)"""
    max_episode_steps: Annotated[
        int | None,
        tyro.conf.arg(help_behavior_hint="(default: the env's limit; 1000 where it has none)"),
    ] = None
    """episode cap"""
    eval_episodes: int = 200
    """number of greedy evaluation episodes after training"""
    eval_interval: int = 0
    """run a short greedy evaluation every this many environment steps (0: only after training)"""
    interval_eval_episodes: int = 10
    """episodes in each of those short greedy evaluations"""
    save_model: bool = False
    """whether to save the Q table (q_table.npy) into the run folder"""
    load_model: str | None = None
    """path of a saved q_table.npy to evaluate, instead of training"""
    runs_dir: str = "runs"
    """the folder that holds the run folders"""


def check_args(args: Args) -> None:
    """One line for every flag value that would fail later, or fail silently."""
    counts_from_zero = ("--seed", "--eval-interval")  # other ints: from 1
    problems = []
    for name, value in vars(args).items():
        flag = f"--{name.replace('_', '-')}"
        if isinstance(value, float) and not math.isfinite(value):
            problems.append(f"{flag} must be a finite number")
        elif type(value) is int and value < 1 and flag not in counts_from_zero:
            problems.append(f"{flag} must be at least 1")
    plain_name = re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]*", args.exp_name)
    checks = {
        "--seed must be in [0, 2**32 - 1]": not 0 <= args.seed < 2**32,
        "--track needs wandb: pip install wandb": args.track and not find_spec("wandb"),
        '--exp-name must be one plain folder name (letters, digits, . _ -, no "__")': (
            not plain_name or "__" in args.exp_name
        ),
        "set --total-episodes or --total-timesteps": not (
            args.total_episodes or args.total_timesteps
        ),
        "--eval-interval must be >= 0": args.eval_interval < 0,
        "--learning-rate must be in (0, 1]": not 0 < args.learning_rate <= 1,
        "--gamma must be in [0, 1]": not 0 <= args.gamma <= 1,
        "need 0 <= --end-e <= --start-e <= 1": not 0 <= args.end_e <= args.start_e <= 1,
        "--exploration-decay must be >= 0": args.exploration_decay < 0,
        f"--load-model {args.load_model} is a folder: name the q_table.npy in it": (
            args.load_model is not None and os.path.isdir(args.load_model)
        ),
        f"--load-model: no such file {args.load_model}": (
            args.load_model is not None and not os.path.exists(args.load_model)
        ),
    }
    if all(math.isfinite(v) for v in vars(args).values() if isinstance(v, float)):  # nan passes all
        problems += [message for message, bad in checks.items() if bad]
    if problems:
        raise SystemExit("error: " + "; ".join(problems))


def make_env(env_id: str, max_episode_steps: int | None, render_mode=None) -> gym.Env:
    spaces = {"observations": gym.spaces.Discrete, "actions": gym.spaces.Discrete}
    return envs.make(env_id, max_episode_steps=max_episode_steps, render_mode=render_mode, **spaces)


def load_q_table(path: str, num_states: int, num_actions: int) -> np.ndarray:
    """Load a Q table saved by `--save-model`; any other file is one error line."""
    try:
        table = np.load(path)  # allow_pickle stays off: unpickling could run arbitrary code
    except (OSError, ValueError, EOFError) as error:
        truncated = isinstance(error, EOFError) or "EOF" in str(error) or "fully" in str(error)
        problem = (  # NumPy's "EOF: reading array header", "(file seems not fully written?)"
            "the file is truncated (cut off while it was written?)"
            if truncated
            else "not a .npy file saved with --save-model"
        )
        raise SystemExit(f"error: cannot load {path}: {problem}") from None
    if not isinstance(table, np.ndarray):  # np.load opens any zip (an .npz, a torch .pt) too
        table.close()
        problem = "an archive, not a .npy Q table"
    elif not (np.issubdtype(table.dtype, np.floating) or np.issubdtype(table.dtype, np.integer)):
        problem = f"it holds {table.dtype} values, not numbers"
    elif table.shape != (num_states, num_actions):
        problem = f"it holds a {table.shape} table; this env needs ({num_states}, {num_actions})"
    elif not np.isfinite(table).all():
        problem = "it holds NaN or infinite values"
    else:
        return table.astype(float)
    raise SystemExit(f"error: cannot load {path}: {problem}")


def budget_spent(episodes: int, steps: int, args: Args) -> float:
    """The fraction of the run done, in whichever budget (episodes or steps) ends it first."""
    return max(
        episodes / (args.total_episodes or math.inf), steps / (args.total_timesteps or math.inf)
    )


def logs_episode(episode: int) -> bool:
    """Whether to log the `episode`-th episode: each up to 10,000, then every 10th up to 100,000,
    every 100th up to a million, ...: 9,000 points a decade, so a long run's log stays small."""
    return episode % 10 ** max(0, len(str(episode)) - 4) == 0


def epsilon_at(progress: float, args: Args) -> float:
    return args.end_e + (args.start_e - args.end_e) * math.exp(-args.exploration_decay * progress)


def q_learning_update(q_table, obs, action, reward, next_obs, terminated, learning_rate, gamma):
    """Apply one Q-learning update to `q_table` (a list of rows) and return the TD error."""
    # Past a terminal state nothing follows, so the target is r alone. A truncated step was
    # cut off by the time limit, not by the MDP, so it still bootstraps.
    target = reward if terminated else reward + gamma * max(q_table[next_obs])
    td_error = target - q_table[obs][action]
    q_table[obs][action] += learning_rate * td_error
    return td_error


def run_episode(env: gym.Env, q_table, epsilon: float, global_step: int, abs_td_errors, args):
    """One training episode, cut where the step budget ends: epsilon-greedy steps, each
    followed by its update. Appends each step's |TD error| to `abs_td_errors`; returns the
    episode's return, length, mean |TD error| and whether it ended (False: the budget cut
    it). (A function: CPython reads locals faster than the main block's globals.)"""
    num_actions, learning_rate, gamma = len(q_table[0]), args.learning_rate, args.gamma
    max_steps = (args.total_timesteps or sys.maxsize) - global_step  # an int: a faster compare
    obs, _ = env.reset()
    episode_return, length, total_abs_td, done = 0.0, 0, 0.0, False
    while not done and length < max_steps:
        if random.random() < epsilon:
            action = random.randrange(num_actions)
        else:
            q_values = q_table[obs]
            action = q_values.index(max(q_values))
        next_obs, reward, terminated, truncated, _ = env.step(action)
        td_error = q_learning_update(
            q_table, obs, action, reward, next_obs, terminated, learning_rate, gamma
        )
        abs_td_error = abs(td_error)
        abs_td_errors.append(abs_td_error)
        total_abs_td += abs_td_error
        episode_return, length = episode_return + reward, length + 1
        obs, done = next_obs, terminated or truncated
    return episode_return, length, total_abs_td / length, done


def greedy_action(q_table: np.ndarray, obs) -> int:
    return int(np.argmax(q_table[obs]))  # a row of the list table, or of the array


def visited_states(q_table: np.ndarray) -> np.ndarray:
    """The states whose Q values were ever updated: the agent acted from them.

    On WindyGrid every reward is non-zero, so an update leaves its row non-zero (barring an
    exact cancellation); a row of zeros is a state the agent never left.
    """
    return (q_table != 0).any(axis=1)


def write_error(path: str, error: OSError, size: int | None = None) -> SystemExit:
    """The one error line of a write to `path` that failed; for a full disk, the free space
    and, where `size` is known, the bytes the file needs."""
    line = f"error: cannot write {path}: {error.strerror or error}"
    if error.errno in (errno.ENOSPC, errno.EDQUOT):
        free = shutil.disk_usage(os.path.dirname(os.path.abspath(path))).free
        needs = f"it needs {size / 1e6:,.3f} MB, " if size else ""
        line += f" ({needs}{free / 1e6:,.3f} MB free)"
    return SystemExit(line)


def save_whole(path: str, write, size: int | None = None) -> None:
    """Write a file whole or not at all: `write(file)` fills a temporary file beside `path`,
    which replaces `path` once complete, so a kill or a full disk midway leaves no part of it.
    `size`, the bytes it needs, goes in the error line of a full disk."""
    partial = f"{path}.partial"
    try:
        with open(partial, "wb") as file:
            write(file)
            file.flush()
            os.fsync(file.fileno())  # some file systems report a full disk only here
        os.replace(partial, path)
    except BaseException as error:  # a signal too: what is left of the file goes
        if os.path.exists(partial):
            os.remove(partial)
        # torch's zip writer wraps the OSError of a full disk in a RuntimeError
        cause = error.__context__ if isinstance(error, RuntimeError) else error
        if isinstance(cause, OSError):
            raise write_error(path, cause, size) from None
        raise


if __name__ == "__main__":
    # Setup: flags, environments, seeds, the run folder and its logs.
    args = tyro.cli(Args)
    check_args(args)
    env = make_env(args.env_id, args.max_episode_steps)
    eval_env = make_env(args.env_id, args.max_episode_steps)
    if args.capture_video:
        video_env = make_env(args.env_id, args.max_episode_steps, render_mode="rgb_array")
        envs.check_can_record(video_env)
    num_states, num_actions = env.observation_space.n, env.action_space.n

    random.seed(args.seed)
    np.random.seed(args.seed)
    env.reset(seed=args.seed)
    env.action_space.seed(args.seed)
    # Python lists, not NumPy: the loop touches one entry at a time, and list indexing is
    # several times faster than NumPy scalar indexing.
    q_table = [[0.0] * num_actions for _ in range(num_states)]
    if args.load_model is not None:
        q_table = load_q_table(args.load_model, num_states, num_actions)
    ruler = envs.exact_ruler(env)  # None where the env exposes no transition model

    def act(obs):  # the greedy policy, for the evaluations and the videos
        return greedy_action(q_table, obs)

    # A re-evaluation of a saved model is no training run: CleanRL's "-eval" suffix says so.
    suffix, unix_time = "-eval" if args.load_model is not None else "", int(time.time())
    while True:  # never reuse another run's folder: if this second's is taken, the next one
        run_name = f"{args.env_id}__{args.exp_name}__{args.seed}__{unix_time}{suffix}"
        run_dir = os.path.join(args.runs_dir, run_name)
        try:
            os.makedirs(run_dir)
            break
        except FileExistsError:
            unix_time += 1
        except OSError as error:  # e.g. --runs-dir names a file
            raise SystemExit(f"error: cannot create {run_dir}: {error.strerror}") from None
    if args.track:
        import wandb

        # Not sync_tensorboard=True: it also copies each event file into the W&B folder inside
        # the run folder, where its watcher finds the copy again, and so on, level after level.
        wandb.tensorboard.patch(root_logdir=run_dir, save=False)
        wandb.init(
            project=args.wandb_project_name,
            entity=args.wandb_entity,
            config=vars(args),
            name=run_name,
            dir=run_dir,
            save_code=True,
        )
    # A write that fails in TensorBoard's writer thread (a full disk) is raised again at the
    # next add or flush, which make it one error line: the thread's traceback would bury it.
    threading.excepthook = lambda hook: (
        None if issubclass(hook.exc_type, OSError) else threading.__excepthook__(hook)
    )
    event_file = os.path.join(run_dir, "events.out.tfevents.*")
    try:
        writer = SummaryWriter(run_dir)
    except OSError as error:
        line = write_error(event_file, error)
        if not args.track:  # W&B writes there too; else it holds only the empty event file
            shutil.rmtree(run_dir)
        raise line from None
    print(f"logging to {run_dir} (tensorboard --logdir {args.runs_dir})", flush=True)
    writer.add_text(
        "hyperparameters",
        "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in vars(args).items()),
    )
    # TensorBoard's add_scalar takes about 50 us, as long as dozens of steps here, so scalars
    # wait in a list, written at each progress report and at least every 5 s of training;
    # signals wait for the end of the writes (raised inside TensorBoard's queue, Ctrl-C can
    # break or hang its writer thread).
    scalars = []  # (tag, value, step)

    def write_scalars(close=False):
        # A NaN or infinite loss or return: the run diverged, and stops with what it logged.
        diverged = next((scalar for scalar in scalars if not math.isfinite(scalar[1])), None)
        if diverged:
            scalars.append(("charts/diverged", 1.0, diverged[2]))
        with envs.signals_held():
            try:
                for scalar in scalars:
                    writer.add_scalar(*scalar)
                scalars.clear()
                writer.flush()  # waits for the writer thread: a write that failed there raises
                if close or diverged:
                    writer.close()
            except OSError as error:
                raise write_error(event_file, error) from None
        if diverged:
            tag, value, step = diverged
            raise SystemExit(f"error: training diverged at global_step={step}: {tag}={value}")

    episode, global_step, train_seconds, regret = 0, 0, 0.0, 0.0
    # Ctrl-C, or a kill, stops the run at the end of this block with what was logged so far
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        # Training: the loop over episodes; each step's update is in run_episode.
        # Memory stays flat however long the run: the last 2000 |TD errors| (for the summary,
        # beside the first 2000) and the last 100 returns (for the progress line).
        first_abs_td, abs_td_errors, recent_returns = [], deque(maxlen=2000), deque(maxlen=100)
        progress, reported_progress, evaluations = 0.0, 0.0, 0
        started = last_print = time.perf_counter()
        while args.load_model is None and progress < 1:
            epsilon = epsilon_at(progress, args)
            episode_return, length, mean_abs_td, ended = run_episode(
                env, q_table, epsilon, global_step, abs_td_errors, args
            )
            episode, global_step = episode + 1, global_step + length
            if ended:  # an episode the step budget cut short has no return to show
                recent_returns.append(episode_return)
            if ruler and ended:  # what the episodes so far fell short of the optimum
                regret += ruler.optimum - episode_return
            if logs_episode(episode):  # each episode at the step at which it ended
                if ended:
                    scalars.append(("charts/episodic_return", episode_return, global_step))
                    scalars.append(("charts/episodic_length", length, global_step))
                if ruler and ended:
                    scalars.append(("charts/regret", regret, global_step))
                scalars.append(("charts/epsilon", epsilon, global_step))
                scalars.append(("losses/td_error", mean_abs_td, global_step))
            if len(first_abs_td) < 2000:
                first_abs_td += list(abs_td_errors)[-length:][: 2000 - len(first_abs_td)]

            progress = budget_spent(episode, global_step, args)
            report = math.floor(10 * progress) > math.floor(10 * reported_progress) or progress >= 1
            evaluate_now = args.eval_interval and global_step // args.eval_interval > evaluations
            if report or evaluate_now or time.perf_counter() - started >= 5.0:
                train_seconds += time.perf_counter() - started
                sps = int(global_step / train_seconds)
                scalars.append(("charts/SPS", sps, global_step))
                if ruler and (report or evaluate_now):  # a learning curve free of evaluation noise
                    greedy = np.argmax(q_table, axis=1)
                    scalars.append(
                        ("charts/expected_return", ruler.expected_return(greedy), global_step)
                    )
                if evaluate_now:
                    evaluations = global_step // args.eval_interval
                    greedy = envs.evaluate(
                        eval_env, act, args.interval_eval_episodes, args.seed + 10_000
                    )
                    scalars.append(("charts/greedy_return", greedy["mean_return"], global_step))
                    scalars.append(("charts/train_seconds", train_seconds, global_step))
                if report or time.perf_counter() - last_print >= 30.0:
                    reported_progress, last_print = progress, time.perf_counter()
                    mean_return = np.mean(recent_returns) if recent_returns else math.nan
                    print(
                        f"[{100 * min(progress, 1):3.0f}%] episode={episode} "
                        f"global_step={global_step} mean_return={mean_return:.2f} "
                        f"epsilon={epsilon:.3f} SPS={sps}"
                    )
                write_scalars()
                started = time.perf_counter()
        if abs_td_errors:
            print(
                f"mean |TD error|: first {len(first_abs_td)} updates {np.mean(first_abs_td):.3f}, "
                f"last {len(abs_td_errors)} updates {np.mean(abs_td_errors):.3f}"
            )

        # Evaluation: the greedy policy, exactly where the env has a model (in milliseconds,
        # so it comes first), then sampled.
        q_table = np.array(q_table)
        if ruler:
            expected_return = ruler.expected_return(q_table.argmax(axis=1))
            scalars.append(("eval/expected_return", expected_return, global_step))
            scalars.append(("eval/optimal_return", ruler.optimum, global_step))
            print(
                f"exact expected return over {ruler.horizon} steps: greedy policy "
                f"{expected_return:.3f}, optimum {ruler.optimum:.3f}"
            )
        evaluation = envs.evaluate(eval_env, act, args.eval_episodes, args.seed + 10_000)
        for episode, episode_return in enumerate(evaluation["returns"]):
            scalars.append(("eval/episodic_return", episode_return, episode))
        summary = {"eval_mean_return": evaluation["mean_return"]}
        if evaluation["success_rate"] is not None:
            summary["eval_success_rate"] = evaluation["success_rate"]
            scalars.append(("eval/success_rate", summary["eval_success_rate"], global_step))
        if ruler:
            summary["eval_expected_return"] = expected_return
        print(
            f"greedy evaluation, {args.eval_episodes} episodes: mean return "
            f"{evaluation['mean_return']:.3f} (std {evaluation['std_return']:.3f}), "
            f"mean length {evaluation['mean_length']:.1f}"
        )
        write_scalars()

        if isinstance(env.unwrapped, envs.WindyGrid):
            grid = env.unwrapped
            visited = visited_states(q_table)
            print("greedy policy (?: never visited):")
            print(envs.policy_text(grid, q_table.argmax(axis=1), visited))
            figure = envs.value_heatmap(grid, q_table.max(axis=1), q_table.argmax(axis=1), visited)
            heatmap_path = os.path.join(run_dir, "value_heatmap.png")
            save_whole(heatmap_path, lambda file: figure.savefig(file, format="png", dpi=100))
            with envs.signals_held():
                writer.add_figure("eval/value_heatmap", figure, global_step)
        if args.capture_video:
            video_dir = os.path.join(run_dir, "videos")
            paths = envs.record_episodes(
                video_env, act, video_dir, args.video_episodes, args.seed + 10_000, writer
            )
            if args.track:
                wandb.log({"eval/video": [wandb.Video(path, format="mp4") for path in paths]})
            print(f"{len(paths)} videos in {video_dir}")
        if args.save_model:
            model_path = os.path.join(run_dir, "q_table.npy")
            save_whole(model_path, lambda file: np.save(file, q_table), q_table.nbytes)
            print(f"model saved to {model_path}")
        write_scalars(close=True)  # with the figure and the videos' GIFs

    except KeyboardInterrupt:
        write_scalars()
        print(
            f"interrupted at global_step={global_step}: {run_dir} keeps the logs written so far",
            file=sys.stderr,
        )
        raise SystemExit(130) from None
    # The run is done, its files are whole and closed: a signal now only ends the process.
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    env.close()
    eval_env.close()
    if args.track:
        wandb.finish()
    summary.update(train_seconds=train_seconds, env_steps=global_step)
    pairs = [f"{k}={v:.4f}" if isinstance(v, float) else f"{k}={v}" for k, v in summary.items()]
    print("summary", *pairs, f"run_dir={run_dir}")
