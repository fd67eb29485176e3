"""Deep Q-learning (DQN, Mnih et al. 2015): Q-learning with a neural network for the table.

A network Q(s, .) regresses on the target r + gamma * max_a' Q_target(s', a'), with the target
r alone past a terminal state. Two tricks keep it stable: transitions go into a replay buffer
and are learned from in random minibatches, and the target comes from a copy of the network
that follows it only every `target_network_frequency` steps (or slowly, by Polyak averaging
with `tau`). Epsilon decays linearly with the run's progress from `start_e` to `end_e`, at
every step. Discrete observations are one-hot encoded, Box observations used as float vectors;
actions must be Discrete. Where the env exposes its transition model `P`, the greedy policy's
exact expected return is computed beside the optimum.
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
import zipfile
from collections import deque
from dataclasses import dataclass
from importlib.util import find_spec
from typing import Annotated, Literal

import envs

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro
from torch.utils.tensorboard import SummaryWriter


@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment"""
    seed: int = 1
    """seed of the experiment"""
    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=True`"""
    cuda: bool = True
    """if toggled, use CUDA when it is available"""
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
    """the id of the environment (Discrete actions; Discrete or Box observations)"""
    total_episodes: int | None = None
    """training episodes (the run ends with whichever budget runs out first)"""
    total_timesteps: int | None = 30_000
    """training environment steps (the run ends with whichever budget runs out first)"""
    learning_rate: float = 5e-4
    """the learning rate of the Adam optimizer"""
    buffer_size: int = 30_000
    """the replay memory buffer size"""
    gamma: float = 0.99
    """the discount factor gamma"""
    tau: float = 1.0
    """the target network update rate (1: a hard copy)"""
    target_network_frequency: int = 100
    """the timesteps it takes to update the target network"""
    # CleanRL's 128: at 64 the noise in Q flipped greedy actions whose values differ by a step
    batch_size: int = 128
    """the batch size of samples from the replay memory"""
    start_e: float = 1.0
    """the starting epsilon for exploration"""
    end_e: float = 0.05
    """the epsilon that exploration decays towards"""
    exploration_fraction: float = 0.5
    """the fraction of the run it takes from start_e to go end_e"""
    learning_starts: int = 1000
    """timestep to start learning"""
    train_frequency: int = 2
    """the frequency of training, in environment steps"""
    gradient_steps: int = 1
    """gradient steps at each training"""
    hidden_sizes: tuple[int, ...] = (128,)
    """units in each hidden layer of the Q-network"""
    loss: Literal["mse", "huber"] = "mse"
    """the TD loss: squared error (as CleanRL), or Huber (smooth L1, as SB3)"""
    max_grad_norm: float = 10.0
    """the maximum norm for the gradient clipping"""
    double_dqn: bool = True
    """if toggled, the online network picks the next action and the target network values it"""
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
    """whether to save the network's state_dict (q_network.pt) into the run folder"""
    load_model: str | None = None
    """path of a saved q_network.pt to evaluate, instead of training"""
    runs_dir: str = "runs"
    """the folder that holds the run folders"""


def check_args(args: Args) -> None:
    """One line for every flag value that would fail later, or fail silently."""
    counts_from_zero = ("--seed", "--eval-interval", "--learning-starts")  # other ints: from 1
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
        "--learning-rate must be > 0": args.learning_rate <= 0,
        "--gamma must be in [0, 1]": not 0 <= args.gamma <= 1,
        "--tau must be in (0, 1]": not 0 < args.tau <= 1,
        "need 0 <= --end-e <= --start-e <= 1": not 0 <= args.end_e <= args.start_e <= 1,
        "--exploration-fraction must be in (0, 1]": not 0 < args.exploration_fraction <= 1,
        f"--learning-starts must be >= 0, not {args.learning_starts}": args.learning_starts < 0,
        f"--learning-starts {args.learning_starts} is not below --total-timesteps "
        f"{args.total_timesteps}: the run would never train": (
            args.learning_starts >= (args.total_timesteps or math.inf)
        ),
        # minibatches are drawn with replacement: a batch larger than what is stored repeats it
        f"--batch-size {args.batch_size} is larger than --buffer-size {args.buffer_size}: "
        "every minibatch would repeat transitions": args.batch_size > args.buffer_size,
        f"--batch-size {args.batch_size} is larger than --learning-starts "
        f"{args.learning_starts}: the first minibatches would repeat transitions": (
            0 <= args.learning_starts < args.batch_size
        ),
        "--hidden-sizes needs at least one layer, each of at least 1 unit": (
            not args.hidden_sizes or min(args.hidden_sizes) < 1
        ),
        "--max-grad-norm must be > 0": args.max_grad_norm <= 0,
        f"--load-model {args.load_model} is a folder: name the q_network.pt in it": (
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
    spaces = {"observations": gym.spaces.Discrete | gym.spaces.Box, "actions": gym.spaces.Discrete}
    return envs.make(env_id, max_episode_steps=max_episode_steps, render_mode=render_mode, **spaces)


class QNetwork(nn.Module):
    def __init__(self, obs_space: gym.Space, num_actions: int, hidden_sizes: tuple[int, ...]):
        super().__init__()
        # A Discrete observation is one-hot encoded; a Box one is flattened to a float vector.
        self.num_states = obs_space.n if isinstance(obs_space, gym.spaces.Discrete) else None
        in_features = self.num_states or int(np.prod(obs_space.shape))
        layers = []
        for size in hidden_sizes:
            layers += [nn.Linear(in_features, size), nn.ReLU()]
            in_features = size
        self.network = nn.Sequential(*layers, nn.Linear(in_features, num_actions))

    def encode(self, obs: torch.Tensor) -> torch.Tensor:
        if self.num_states is not None:
            return F.one_hot(obs.long(), self.num_states).float()
        return obs.float().flatten(1)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.network(self.encode(obs))


def budget_spent(episodes: int, steps: int, args: Args) -> float:
    """The fraction of the run done, in whichever budget (episodes or steps) ends it first."""
    return max(
        episodes / (args.total_episodes or math.inf), steps / (args.total_timesteps or math.inf)
    )


def logs_episode(episode: int) -> bool:
    """Whether to log the `episode`-th episode: each up to 10,000, then every 10th up to 100,000,
    every 100th up to a million, ...: 9,000 points a decade, so a long run's log stays small."""
    return episode % 10 ** max(0, len(str(episode)) - 4) == 0


def sampling_rng(seed: int) -> np.random.Generator:
    """The replay buffer's own random stream: a child of `seed`, independent of the env's.

    Seeded with the same number, NumPy generators draw the same numbers as the env's
    `np_random`: the minibatches would be correlated with the wind the agent met.
    """
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(1,)))


class ReplayBuffer:
    """The last `buffer_size` transitions in preallocated NumPy arrays, overwritten in a ring."""

    def __init__(self, buffer_size: int, obs_space: gym.Space):
        self.obs = np.zeros((buffer_size, *obs_space.shape), dtype=obs_space.dtype)
        self.next_obs = np.zeros_like(self.obs)
        self.actions = np.zeros(buffer_size, dtype=np.int64)
        self.rewards = np.zeros(buffer_size, dtype=np.float32)
        # terminated, not done: a time-limit truncation must still bootstrap (see td_target)
        self.terminations = np.zeros(buffer_size, dtype=bool)
        self.position, self.size = 0, 0

    @staticmethod
    def transition_bytes(obs_space: gym.Space) -> int:
        """Two observations of the space's dtype, an int64 action, a float32 reward, a bool."""
        return 2 * obs_space.dtype.itemsize * int(np.prod(obs_space.shape)) + 13

    def add(self, obs, action: int, reward: float, next_obs, terminated: bool) -> None:
        i = self.position
        self.obs[i], self.actions[i], self.rewards[i] = obs, action, reward
        self.next_obs[i], self.terminations[i] = next_obs, terminated
        self.position = (i + 1) % len(self.obs)
        self.size = min(self.size + 1, len(self.obs))

    def sample(self, rng: np.random.Generator, num_batches: int, batch_size: int) -> dict:
        """`num_batches` minibatches drawn uniformly with replacement, as arrays of shape
        (num_batches, batch_size, ...): one fancy index per field, no Python loop per sample."""
        indices = rng.integers(self.size, size=(num_batches, batch_size))
        return {
            "obs": self.obs[indices],
            "actions": self.actions[indices],
            "rewards": self.rewards[indices],
            "next_obs": self.next_obs[indices],
            "terminations": self.terminations[indices],
        }


def epsilon_at(progress: float, args: Args) -> float:
    return max(
        args.end_e,
        args.start_e + (args.end_e - args.start_e) * progress / args.exploration_fraction,
    )


def td_target(rewards, next_values, terminations, gamma: float) -> torch.Tensor:
    # Past a terminal state nothing follows, so the target is r alone. A truncated step was
    # cut off by the time limit, not by the MDP, so it still bootstraps.
    return torch.where(terminations, rewards, rewards + gamma * next_values)


def dqn_update(q_network, target_network, optimizer, batch: dict, args: Args):
    """One gradient step on a minibatch of tensors; returns the TD loss and the mean Q(s, a)."""
    with torch.no_grad():  # the target is a regression label: no gradient flows into it
        next_q_values = target_network(batch["next_obs"])
        if args.double_dqn:  # the online net picks a', the target net values it
            next_actions = q_network(batch["next_obs"]).argmax(dim=1, keepdim=True)
            next_values = next_q_values.gather(1, next_actions).squeeze(1)
        else:
            next_values = next_q_values.max(dim=1).values
        targets = td_target(batch["rewards"], next_values, batch["terminations"], args.gamma)
    q_values = q_network(batch["obs"]).gather(1, batch["actions"][:, None]).squeeze(1)
    td_loss = (F.smooth_l1_loss if args.loss == "huber" else F.mse_loss)(q_values, targets)
    optimizer.zero_grad()
    td_loss.backward()
    nn.utils.clip_grad_norm_(q_network.parameters(), args.max_grad_norm)
    optimizer.step()
    return td_loss.detach(), q_values.detach().mean()


def update_target(target_network: QNetwork, q_network: QNetwork, tau: float) -> None:
    """Polyak averaging, target <- tau * online + (1 - tau) * target; tau = 1 copies exactly."""
    with torch.no_grad():
        for target, online in zip(target_network.parameters(), q_network.parameters(), strict=True):
            target.mul_(1.0 - tau).add_(online, alpha=tau)


def run_episode(
    env: gym.Env, q_network, target_network, optimizer, buffer, rng, episode, global_step, args
):
    """One training episode, cut where the step budget ends: epsilon-greedy steps into the
    replay buffer, each followed by the updates due. Returns the episode's return, length, the
    last update's TD loss and mean Q(s, a) (None before learning starts) and whether it ended
    (False: the step budget cut it)."""
    num_actions, device = env.action_space.n, next(q_network.parameters()).device
    last_step = args.total_timesteps or math.inf
    obs, _ = env.reset()  # one env, reset here: no vector-env autoreset step enters the buffer
    episode_return, length, losses, done = 0.0, 0, None, False
    while not done and global_step < last_step:
        global_step += 1
        epsilon = epsilon_at(budget_spent(episode, global_step, args), args)
        if random.random() < epsilon:
            action = random.randrange(num_actions)
        else:
            action = greedy_action(q_network, obs, device)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        buffer.add(obs, action, reward, next_obs, terminated)
        if global_step > args.learning_starts:
            if global_step % args.train_frequency == 0:
                # all of this training's minibatches in one draw, moved to torch at once
                sampled = buffer.sample(rng, args.gradient_steps, args.batch_size)
                sampled = {k: torch.as_tensor(v, device=device) for k, v in sampled.items()}
                for i in range(args.gradient_steps):
                    batch = {k: v[i] for k, v in sampled.items()}
                    losses = dqn_update(q_network, target_network, optimizer, batch, args)
            if global_step % args.target_network_frequency == 0:
                update_target(target_network, q_network, args.tau)
        episode_return, length = episode_return + reward, length + 1
        obs, done = next_obs, terminated or truncated
    return episode_return, length, losses, done


def greedy_action(q_network: QNetwork, obs, device: torch.device) -> int:
    with torch.inference_mode():
        return int(q_network(torch.as_tensor(obs, device=device)[None]).argmax())


def q_table_of(q_network: QNetwork, num_states: int, device: torch.device) -> np.ndarray:
    """The network read back as a table: Q(s, a) for every state of a Discrete space."""
    with torch.inference_mode():
        return q_network(torch.arange(num_states, device=device)).cpu().numpy()


def visited_states(buffer: ReplayBuffer, num_states: int) -> np.ndarray:
    """The states the agent acted from, as far as the replay buffer still holds them.

    Off them the network's values are extrapolation: nothing was ever learned there.
    """
    return np.bincount(buffer.obs[: buffer.size], minlength=num_states) > 0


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
    torch.set_num_threads(1)  # the networks are tiny: extra threads cost more than they give
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    env = make_env(args.env_id, args.max_episode_steps)
    eval_env = make_env(args.env_id, args.max_episode_steps)
    if args.capture_video:
        video_env = make_env(args.env_id, args.max_episode_steps, render_mode="rgb_array")
        envs.check_can_record(video_env)
    obs_space, num_actions = env.observation_space, env.action_space.n

    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)  # before the network: its initial weights are drawn from it
    torch.backends.cudnn.deterministic = args.torch_deterministic
    env.reset(seed=args.seed)
    env.action_space.seed(args.seed)
    rng = sampling_rng(args.seed)
    q_network = QNetwork(obs_space, num_actions, args.hidden_sizes).to(device)
    if args.load_model is not None:
        try:  # weights_only: unpickling arbitrary objects could run arbitrary code
            state = torch.load(args.load_model, map_location=device, weights_only=True)
            q_network.load_state_dict(state)  # strict: every weight of this network, its shape
        except Exception as error:  # foreign bytes fail in many ways: UnpicklingError, EOFError..
            detail = str(error).splitlines()  # load_state_dict's: a header, then what is wrong
            with open(args.load_model, "rb") as file:  # a zip, as torch.save writes, cut short
                cut = file.read(4) == b"PK\x03\x04" and not zipfile.is_zipfile(file)  # of its end
            reason = (
                "the file is truncated (cut off while it was written?)"
                if cut or isinstance(error, EOFError)  # EOFError: an empty file
                else detail[1].strip()
                if isinstance(error, RuntimeError) and len(detail) > 1
                else f"not a state dict saved with --save-model ({type(error).__name__})"
            )
            raise SystemExit(f"error: cannot load {args.load_model}: {reason}") from None
        if not all(weight.isfinite().all() for weight in state.values()):
            raise SystemExit(
                f"error: cannot load {args.load_model}: it holds NaN or infinite weights"
            )
    ruler = envs.exact_ruler(env)  # None where the env exposes no transition model

    def act(obs):  # the greedy policy, for the evaluations and the videos
        return greedy_action(q_network, obs, device)

    def q_value(obs, actions):  # the critic's ruler: its value of the greedy policy's actions
        with torch.inference_mode():
            obs, actions = (torch.as_tensor(x, device=device) for x in (obs, actions))
            return q_network(obs).gather(1, actions[:, None])[:, 0].cpu().numpy()

    def judge_critic(evaluation):  # the critic's ruler: (its estimate, the true value) or None
        if ruler:  # exact, from the model: no sampling
            return ruler.judge_critic(q_table_of(q_network, obs_space.n, device), args.gamma)
        return (evaluation["q_estimate"], evaluation["q_true"]) if evaluation["q_steps"] else None

    buffer = envs.allocate(  # before the run folder: a buffer past the memory is no run
        lambda: ReplayBuffer(args.buffer_size, obs_space),
        args.buffer_size * ReplayBuffer.transition_bytes(obs_space),
        f"--buffer-size {args.buffer_size}",
    )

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
        # The target network: a lagging copy of the Q-network that the TD targets are read from,
        # so a gradient step does not move its own target.
        target_network = QNetwork(obs_space, num_actions, args.hidden_sizes).to(device)
        target_network.load_state_dict(q_network.state_dict())
        # fused: one kernel for all parameters rather than one per tensor
        optimizer = torch.optim.Adam(q_network.parameters(), lr=args.learning_rate, fused=True)
        recent_returns = deque(maxlen=100)  # for the progress line; memory stays flat
        progress, reported_progress, evaluations = 0.0, 0.0, 0
        started = last_print = time.perf_counter()
        while args.load_model is None and progress < 1:
            episode_return, length, losses, ended = run_episode(
                env, q_network, target_network, optimizer, buffer, rng, episode, global_step, args
            )
            # for the logs: the epsilon of the episode's last step (it decays at every step)
            epsilon = epsilon_at(budget_spent(episode, global_step + length, args), args)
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
                if losses is not None:
                    scalars.append(("losses/td_loss", losses[0].item(), global_step))
                    scalars.append(("losses/q_values", losses[1].item(), global_step))

            progress = budget_spent(episode, global_step, args)
            report = math.floor(10 * progress) > math.floor(10 * reported_progress) or progress >= 1
            evaluate_now = args.eval_interval and global_step // args.eval_interval > evaluations
            if report or evaluate_now or time.perf_counter() - started >= 5.0:
                train_seconds += time.perf_counter() - started
                sps = int(global_step / train_seconds)
                scalars.append(("charts/SPS", sps, global_step))
                if ruler and (report or evaluate_now):  # a learning curve free of evaluation noise
                    greedy = q_table_of(q_network, obs_space.n, device).argmax(axis=1)
                    scalars.append(
                        ("charts/expected_return", ruler.expected_return(greedy), global_step)
                    )
                if evaluate_now:
                    evaluations = global_step // args.eval_interval
                    greedy = envs.evaluate(
                        eval_env, act, args.interval_eval_episodes, args.seed + 10_000, q_value,
                        args.gamma,
                    )  # fmt: skip
                    scalars.append(("charts/greedy_return", greedy["mean_return"], global_step))
                    if critic := judge_critic(greedy):  # its estimate beside what it predicts
                        scalars.append(("charts/q_estimate", critic[0], global_step))
                        scalars.append(("charts/q_true", critic[1], global_step))
                    scalars.append(("charts/train_seconds", train_seconds, global_step))
                if report or evaluate_now or time.perf_counter() - last_print >= 30.0:
                    reported_progress, last_print = progress, time.perf_counter()
                    mean_return = np.mean(recent_returns) if recent_returns else math.nan
                    greedy_text = (
                        f" greedy_return={greedy['mean_return']:.2f}" if evaluate_now else ""
                    )
                    print(
                        f"[{100 * min(progress, 1):3.0f}%] episode={episode} "
                        f"global_step={global_step} mean_return={mean_return:.2f} "
                        f"epsilon={epsilon:.3f}{greedy_text} SPS={sps}"
                    )
                write_scalars()
                started = time.perf_counter()

        if args.load_model is None and global_step <= args.learning_starts:  # episode budget
            write_scalars(close=True)
            raise SystemExit(
                f"error: the run never trained: its {episode} episodes ended at step "
                f"{global_step}, before --learning-starts {args.learning_starts}"
            )

        # Evaluation: the greedy policy, exactly where the env has a model (in milliseconds,
        # so it comes first), then sampled.
        if isinstance(obs_space, gym.spaces.Discrete):
            q_table = q_table_of(q_network, obs_space.n, device)
        if ruler:
            expected_return = ruler.expected_return(q_table.argmax(axis=1))
            scalars.append(("eval/expected_return", expected_return, global_step))
            scalars.append(("eval/optimal_return", ruler.optimum, global_step))
            print(
                f"exact expected return over {ruler.horizon} steps: greedy policy "
                f"{expected_return:.3f}, optimum {ruler.optimum:.3f}"
            )
        evaluation = envs.evaluate(
            eval_env, act, args.eval_episodes, args.seed + 10_000, q_value, args.gamma
        )
        for episode, episode_return in enumerate(evaluation["returns"]):
            scalars.append(("eval/episodic_return", episode_return, episode))
        summary = {"eval_mean_return": evaluation["mean_return"]}
        if evaluation["success_rate"] is not None:
            summary["eval_success_rate"] = evaluation["success_rate"]
            scalars.append(("eval/success_rate", summary["eval_success_rate"], global_step))
        if ruler:
            summary["eval_expected_return"] = expected_return
        critic = ""
        if judged := judge_critic(evaluation):
            scalars.append(("eval/q_estimate", judged[0], global_step))
            scalars.append(("eval/q_true", judged[1], global_step))
            steps = "exact, at the start" if ruler else f"over {evaluation['q_steps']} steps"
            critic = f"; the critic's Q {judged[0]:.2f} against a true {judged[1]:.2f} ({steps})"
        else:  # Pendulum-v1, 200 steps: at gamma 0.99 only a step 459+ steps before a cut is known
            critic = (
                "; the critic's ruler judged no step: every episode was cut by the time limit, "
                f"too soon for any step's true value to be known at gamma {args.gamma}"
            )
        print(
            f"greedy evaluation, {args.eval_episodes} episodes: mean return "
            f"{evaluation['mean_return']:.3f} (std {evaluation['std_return']:.3f}), "
            f"mean length {evaluation['mean_length']:.1f}{critic}"
        )
        write_scalars()

        if isinstance(env.unwrapped, envs.WindyGrid):
            grid = env.unwrapped
            # A saved network carries no record of the states it was trained on.
            visited = visited_states(buffer, grid.size**2) | (args.load_model is not None)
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
            model_path, state = os.path.join(run_dir, "q_network.pt"), q_network.state_dict()
            size = sum(weight.nbytes for weight in state.values())
            save_whole(model_path, lambda file: torch.save(state, file), size)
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
