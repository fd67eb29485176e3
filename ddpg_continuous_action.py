"""DDPG (Lillicrap et al. 2016) as TD3's paper re-tuned it: dqn.py for continuous actions.

No argmax over a continuous action: a deterministic actor mu(s) is trained to climb the
critic, maximising Q(s, mu(s)) through it, and explores with Gaussian noise on its action. Its
one critic learns Q(s, a) from r + gamma Q_target(s', mu_target(s')), and every step updates
the critic, the actor and the targets. The actor's climb finds the critic's errors and the
targets carry them on: DDPG overestimates, the bias td3_continuous_action.py's three fixes
aim at and the critic's ruler (`charts/q_estimate` beside `charts/q_true`) measures. The
replay buffer and Polyak targets are DQN's.
"""

import copy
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
from typing import Annotated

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
    env_id: str = "Hopper-v5"
    """the id of the environment (bounded Box actions, Box observations)"""
    total_episodes: int | None = None
    """training episodes (the run ends with whichever budget runs out first)"""
    total_timesteps: int | None = 1_000_000
    """training environment steps (the run ends with whichever budget runs out first)"""
    learning_rate: float = 1e-3
    """the learning rate of the Adam optimizer"""
    buffer_size: int = 1_000_000
    """the replay memory buffer size"""
    gamma: float = 0.99
    """the discount factor gamma"""
    tau: float = 0.005
    """the target network update rate (1: a hard copy)"""
    batch_size: int = 256
    """the batch size of samples from the replay memory"""
    exploration_noise: float = 0.1
    """the std of the Gaussian noise on the actor's action while training, times the scale"""
    learning_starts: int = 1000
    """timestep to start learning (HalfCheetah and Ant: 10000, as the TD3 paper)"""
    hidden_sizes: tuple[int, ...] = (256, 256)
    """units in each hidden layer of the actor and of the critic"""
    max_episode_steps: Annotated[
        int | None,
        tyro.conf.arg(help_behavior_hint="(default: the env's limit; 1000 where it has none)"),
    ] = None
    """episode cap"""
    eval_episodes: int = 10
    """number of greedy evaluation episodes after training"""
    eval_interval: int = 0
    """run a short greedy evaluation every this many environment steps (0: only after training)"""
    interval_eval_episodes: int = 10
    """episodes in each of those short greedy evaluations"""
    save_model: bool = False
    """whether to save the actor's and the critic's state_dict (agent.pt) into the run folder"""
    load_model: str | None = None
    """path of a saved agent.pt to evaluate, instead of training"""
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
        "--exploration-noise must be >= 0": args.exploration_noise < 0,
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
        f"--load-model {args.load_model} is a folder: name the agent.pt in it": (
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
    spaces = {"observations": gym.spaces.Box, "actions": gym.spaces.Box}
    env = envs.make(env_id, max_episode_steps=max_episode_steps, render_mode=render_mode, **spaces)
    if not env.action_space.is_bounded():  # the actor's tanh is scaled to the bounds
        raise SystemExit(f"error: this script needs bounded Box actions; {env_id}'s are unbounded")
    return env


class Actor(nn.Module):
    """mu(s): the network's tanh output scaled from [-1, 1] to the action bounds."""

    def __init__(self, obs_space: gym.Space, action_space: gym.Space, hidden_sizes):
        super().__init__()
        in_features = int(np.prod(obs_space.shape))
        layers = []
        for size in hidden_sizes:
            layers += [nn.Linear(in_features, size), nn.ReLU()]
            in_features = size
        self.network = nn.Sequential(*layers, nn.Linear(in_features, action_space.shape[0]))
        high, low = (
            torch.as_tensor(b, dtype=torch.float32) for b in (action_space.high, action_space.low)
        )
        self.register_buffer("action_scale", (high - low) / 2)
        self.register_buffer("action_bias", (high + low) / 2)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.network(obs.float())) * self.action_scale + self.action_bias


class Critic(nn.Module):
    """Q(s, a): the observation and the action in, one value out."""

    def __init__(self, obs_space: gym.Space, action_space: gym.Space, hidden_sizes):
        super().__init__()
        in_features = int(np.prod(obs_space.shape)) + action_space.shape[0]
        layers = []
        for size in hidden_sizes:
            layers += [nn.Linear(in_features, size), nn.ReLU()]
            in_features = size
        self.network = nn.Sequential(*layers, nn.Linear(in_features, 1))

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.network(torch.cat([obs.float(), actions], dim=-1)).squeeze(-1)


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

    def __init__(self, buffer_size: int, obs_space: gym.Space, action_space: gym.Space):
        self.obs = np.zeros((buffer_size, *obs_space.shape), dtype=np.float32)
        self.next_obs = np.zeros_like(self.obs)
        self.actions = np.zeros((buffer_size, *action_space.shape), dtype=np.float32)
        self.rewards = np.zeros(buffer_size, dtype=np.float32)
        # terminated, not done: a time-limit truncation must still bootstrap (see td_target)
        self.terminations = np.zeros(buffer_size, dtype=bool)
        self.position, self.size = 0, 0

    @staticmethod
    def transition_bytes(obs_space: gym.Space, action_space: gym.Space) -> int:
        """float32 observations twice, float32 actions and reward, a bool termination."""
        return 8 * int(np.prod(obs_space.shape)) + 4 * int(np.prod(action_space.shape)) + 5

    def add(self, obs, action: np.ndarray, reward: float, next_obs, terminated: bool) -> None:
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


def td_target(rewards, next_values, terminations, gamma: float) -> torch.Tensor:
    # Past a terminal state nothing follows, so the target is r alone. A truncated step was
    # cut off by the time limit, not by the MDP, so it still bootstraps.
    return torch.where(terminations, rewards, rewards + gamma * next_values)


def ddpg_update(agent, target_agent, optimizers: dict, batch: dict, args: Args) -> dict:
    """One critic step and one actor step on a minibatch of tensors, then the targets' Polyak
    step; returns the losses and the mean Q(s, a)."""
    with torch.no_grad():  # the target is a regression label: no gradient flows into it
        next_actions = target_agent["actor"](batch["next_obs"])
        next_values = target_agent["critic"](batch["next_obs"], next_actions)
        targets = td_target(batch["rewards"], next_values, batch["terminations"], args.gamma)
    q_values = agent["critic"](batch["obs"], batch["actions"])
    qf_loss = F.mse_loss(q_values, targets)
    optimizers["critic"].zero_grad()
    qf_loss.backward()
    optimizers["critic"].step()
    losses = {"losses/qf1_values": q_values.detach().mean(), "losses/qf1_loss": qf_loss.detach()}
    agent["critic"].requires_grad_(False)  # the actor's loss moves the actor alone
    actor_loss = -agent["critic"](batch["obs"], agent["actor"](batch["obs"])).mean()
    optimizers["actor"].zero_grad()
    actor_loss.backward()
    optimizers["actor"].step()
    agent["critic"].requires_grad_(True)
    losses["losses/actor_loss"] = actor_loss.detach()
    update_target(target_agent, agent, args.tau)
    return losses


def update_target(target_network: nn.Module, network: nn.Module, tau: float) -> None:
    """Polyak averaging, target <- tau * online + (1 - tau) * target; tau = 1 copies exactly.
    One fused lerp over every tensor: no Python loop per parameter."""
    with torch.no_grad():
        torch._foreach_lerp_(list(target_network.parameters()), list(network.parameters()), tau)


def run_episode(env: gym.Env, agent, target_agent, optimizers, buffer, rng, global_step, args):
    """One training episode, cut where the step budget ends: uniform random actions until
    learning starts, then the actor's plus Gaussian noise, into the replay buffer, each step
    followed by its update. Returns the episode's return, length, the last update's losses
    (None before learning starts) and whether it ended (False: the step budget cut it)."""
    actor, device = agent["actor"], next(agent.parameters()).device
    noise_std = args.exploration_noise * actor.action_scale.cpu().numpy()
    low, high = env.action_space.low, env.action_space.high
    last_step = args.total_timesteps or math.inf
    obs, _ = env.reset()  # one env, reset here: no vector-env autoreset step enters the buffer
    episode_return, length, losses, done = 0.0, 0, None, False
    while not done and global_step < last_step:
        global_step += 1
        if global_step <= args.learning_starts:
            action = env.action_space.sample()
        else:
            action = greedy_action(actor, obs, device) + rng.normal(0.0, noise_std)
            action = np.clip(action, low, high)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        buffer.add(obs, action, reward, next_obs, terminated)
        if global_step > args.learning_starts:
            sampled = buffer.sample(rng, 1, args.batch_size)
            batch = {k: torch.as_tensor(v[0], device=device) for k, v in sampled.items()}
            losses = ddpg_update(agent, target_agent, optimizers, batch, args)
        episode_return, length = episode_return + reward, length + 1
        obs, done = next_obs, terminated or truncated
    return episode_return, length, losses, done


def greedy_action(actor: Actor, obs, device: torch.device) -> np.ndarray:
    with torch.inference_mode():
        return actor(torch.as_tensor(obs, device=device)[None])[0].cpu().numpy()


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
    if args.capture_video:  # MuJoCo reads it when first imported: render off-screen, no display
        os.environ.setdefault("MUJOCO_GL", "egl")
    env = make_env(args.env_id, args.max_episode_steps)
    eval_env = make_env(args.env_id, args.max_episode_steps)
    if args.capture_video:
        video_env = make_env(args.env_id, args.max_episode_steps, render_mode="rgb_array")
        envs.check_can_record(video_env)
    obs_space, action_space = env.observation_space, env.action_space

    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)  # before the network: its initial weights are drawn from it
    torch.backends.cudnn.deterministic = args.torch_deterministic
    env.reset(seed=args.seed)
    env.action_space.seed(args.seed)
    rng = sampling_rng(args.seed)
    agent = nn.ModuleDict(
        {
            "actor": Actor(obs_space, action_space, args.hidden_sizes),
            "critic": Critic(obs_space, action_space, args.hidden_sizes),
        }
    ).to(device)
    if args.load_model is not None:
        try:  # weights_only: unpickling arbitrary objects could run arbitrary code
            state = torch.load(args.load_model, map_location=device, weights_only=True)
            agent.load_state_dict(state)  # strict: every weight of this network, its shape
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

    def act(obs):  # the greedy policy, for the evaluations and the videos
        return greedy_action(agent["actor"], obs, device)

    def q_value(obs, actions):  # the critic's ruler: its value of the greedy policy's actions
        with torch.inference_mode():
            obs, actions = (torch.as_tensor(x, device=device) for x in (obs, actions))
            return agent["critic"](obs, actions).cpu().numpy()

    buffer = envs.allocate(  # before the run folder: a buffer past the memory is no run
        lambda: ReplayBuffer(args.buffer_size, obs_space, action_space),
        args.buffer_size * ReplayBuffer.transition_bytes(obs_space, action_space),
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

    episode, global_step, train_seconds = 0, 0, 0.0
    # Ctrl-C, or a kill, stops the run at the end of this block with what was logged so far
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        # Training: the loop over episodes; each step's update is in run_episode.
        # The target networks: lagging copies of the networks that the TD targets are read
        # from, so a gradient step does not move its own target.
        target_agent = copy.deepcopy(agent)
        # fused: one kernel for all parameters rather than one per tensor
        optimizers = {
            name: torch.optim.Adam(agent[name].parameters(), lr=args.learning_rate, fused=True)
            for name in ("actor", "critic")
        }
        recent_returns = deque(maxlen=100)  # for the progress line; memory stays flat
        progress, reported_progress, evaluations = 0.0, 0.0, 0
        started = last_print = time.perf_counter()
        while args.load_model is None and progress < 1:
            episode_return, length, losses, ended = run_episode(
                env, agent, target_agent, optimizers, buffer, rng, global_step, args
            )
            episode, global_step = episode + 1, global_step + length
            if ended:  # an episode the step budget cut short has no return to show
                recent_returns.append(episode_return)
            if logs_episode(episode):  # each episode at the step at which it ended
                if ended:
                    scalars.append(("charts/episodic_return", episode_return, global_step))
                    scalars.append(("charts/episodic_length", length, global_step))
                if losses is not None:
                    scalars += [(tag, value.item(), global_step) for tag, value in losses.items()]

            progress = budget_spent(episode, global_step, args)
            report = math.floor(10 * progress) > math.floor(10 * reported_progress) or progress >= 1
            evaluate_now = args.eval_interval and global_step // args.eval_interval > evaluations
            if report or evaluate_now or time.perf_counter() - started >= 5.0:
                train_seconds += time.perf_counter() - started
                sps = int(global_step / train_seconds)
                scalars.append(("charts/SPS", sps, global_step))
                if evaluate_now:
                    evaluations = global_step // args.eval_interval
                    greedy = envs.evaluate(
                        eval_env, act, args.interval_eval_episodes, args.seed + 10_000, q_value,
                        args.gamma,
                    )  # fmt: skip
                    scalars.append(("charts/greedy_return", greedy["mean_return"], global_step))
                    if greedy["q_steps"]:  # the critic's estimate beside the return it predicts
                        scalars.append(("charts/q_estimate", greedy["q_estimate"], global_step))
                        scalars.append(("charts/q_true", greedy["q_true"], global_step))
                    scalars.append(("charts/train_seconds", train_seconds, global_step))
                if report or evaluate_now or time.perf_counter() - last_print >= 30.0:
                    reported_progress, last_print = progress, time.perf_counter()
                    mean_return = np.mean(recent_returns) if recent_returns else math.nan
                    greedy_text = (
                        f" greedy_return={greedy['mean_return']:.2f}" if evaluate_now else ""
                    )
                    loss = (
                        f"qf_loss={losses['losses/qf1_loss'].item():.3f}"
                        if losses
                        else f"no update yet (learning starts after step {args.learning_starts})"
                    )
                    print(
                        f"[{100 * min(progress, 1):3.0f}%] episode={episode} "
                        f"global_step={global_step} mean_return={mean_return:.2f} {loss}"
                        f"{greedy_text} SPS={sps}"
                    )
                write_scalars()
                started = time.perf_counter()

        if args.load_model is None and global_step <= args.learning_starts:  # episode budget
            write_scalars(close=True)
            raise SystemExit(
                f"error: the run never trained: its {episode} episodes ended at step "
                f"{global_step}, before --learning-starts {args.learning_starts}"
            )

        # Evaluation: the greedy policy, the actor's action without noise.
        evaluation = envs.evaluate(
            eval_env, act, args.eval_episodes, args.seed + 10_000, q_value, args.gamma
        )
        for episode, episode_return in enumerate(evaluation["returns"]):
            scalars.append(("eval/episodic_return", episode_return, episode))
        summary = {"eval_mean_return": evaluation["mean_return"]}
        if evaluation["success_rate"] is not None:
            summary["eval_success_rate"] = evaluation["success_rate"]
            scalars.append(("eval/success_rate", summary["eval_success_rate"], global_step))
        critic = ""
        if evaluation["q_steps"]:
            scalars.append(("eval/q_estimate", evaluation["q_estimate"], global_step))
            scalars.append(("eval/q_true", evaluation["q_true"], global_step))
            critic = (
                f"; the critic's Q {evaluation['q_estimate']:.2f} against a true "
                f"{evaluation['q_true']:.2f} over {evaluation['q_steps']} steps"
            )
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

        if args.capture_video:
            video_dir = os.path.join(run_dir, "videos")
            paths = envs.record_episodes(
                video_env, act, video_dir, args.video_episodes, args.seed + 10_000, writer
            )
            if args.track:
                wandb.log({"eval/video": [wandb.Video(path, format="mp4") for path in paths]})
            print(f"{len(paths)} videos in {video_dir}")
        if args.save_model:
            model_path, state = os.path.join(run_dir, "agent.pt"), agent.state_dict()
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
