"""PPO for continuous actions: ppo.py with a Gaussian policy, on MuJoCo's Hopper by default.

A network gives each action dimension's mean, a state-independent parameter the log standard
deviation (CleanRL's); the env steps the sampled action clipped to its bounds, the log-probability
is of the unclipped one. Observations (angles, velocities) differ in scale by orders of
magnitude and rewards of 1-3 a step over 1,000 steps would swamp the critic, so observations
are normalised by a running mean and variance and rewards divided by the running std of the
discounted return (WindyGrid's one-hot states and +-100 rewards needed neither). The statistics
are Agent buffers, frozen while a batch is collected: `--save-model` keeps them, so a reloaded
agent evaluates as the run ended (CleanRL issue 400: without them, near random). Batches are
whole episodes, as many as come nearest `num_steps` steps (CleanRL's 2,048 a rollout), counted as
they are collected: an episode ends the batch where one more of the batch's mean length so far
would end further from `num_steps`. The last batch also takes what would be less than half a
batch after it, and starts no episode once the budget is spent.
"""

import errno
import math
import os
import pickle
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
    num_steps: int = 2048
    """about this many steps of whole episodes for each update (the episode count nearest it)"""
    num_envs: int = 1
    """environments stepped in parallel while collecting a batch"""
    learning_rate: float = 3e-4
    """the learning rate of the Adam optimizer (its start, with --anneal-lr)"""
    anneal_lr: bool = True
    """Toggle learning rate annealing (linear to 0 over the budget that ends the run)"""
    gamma: float = 0.99
    """the discount factor gamma"""
    gae_lambda: float = 0.95
    """the lambda for the general advantage estimation"""
    update_epochs: int = 10
    """the K epochs to update the policy"""
    num_minibatches: int = 32
    """the number of mini-batches"""
    norm_adv: bool = True
    """Toggles advantages normalization"""
    clip_coef: float = 0.2
    """the surrogate clipping coefficient"""
    clip_vloss: bool = True
    """clip the value loss as CleanRL does (off: on returns near 100 it holds V back)"""
    target_kl: float | None = None
    """the target KL divergence threshold: stop the update's epochs once approx_kl exceeds it"""
    hidden_size: int = 64
    """units in the hidden layer (the actor's, and the critic's own)"""
    max_grad_norm: float = 0.5
    """the maximum norm for the gradient clipping"""
    value_coef: float = 0.25
    """coefficient of the value function loss"""
    entropy_coef: float = 0.0
    """coefficient of the entropy bonus"""
    eval_episodes: int = 10
    """number of greedy evaluation episodes after training"""
    eval_interval: int = 0
    """run a short greedy evaluation every this many environment steps (0: only after training)"""
    interval_eval_episodes: int = 10
    """episodes in each of those short greedy evaluations"""
    save_model: bool = False
    """whether to save the network's state_dict (agent.pt) into the run folder"""
    load_model: str | None = None
    """path of a saved agent.pt to evaluate, instead of training"""
    save_dataset: str | None = None
    """write every training episode (with --load-model: the budget's sampled episodes of that fixed
    policy, as D4RL's "medium") to this new pickle, in the D4RL layout (offline RL data)"""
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
        "--num-envs must be <= --num-steps: each env runs a whole episode of the batch at least": (
            args.num_envs > args.num_steps
        ),
        # enough for batches of a thousand episodes; a SyncVectorEnv steps its envs one after
        # another, and a Hopper-v5 env takes 1.1 MB and 20 ms to make (100,000: 110 GB)
        "--num-envs must be <= 1024": args.num_envs > 1024,
        "--eval-interval must be >= 0": args.eval_interval < 0,
        "--learning-rate must be > 0": args.learning_rate <= 0,
        "--gamma must be in [0, 1]": not 0 <= args.gamma <= 1,
        "--gae-lambda must be in [0, 1]": not 0 <= args.gae_lambda <= 1,
        "--clip-coef must be > 0": args.clip_coef <= 0,
        "--target-kl must be > 0": args.target_kl is not None and args.target_kl <= 0,
        "--max-grad-norm must be > 0": args.max_grad_norm <= 0,
        "--value-coef must be >= 0": args.value_coef < 0,
        "--entropy-coef must be >= 0": args.entropy_coef < 0,
        f"--load-model {args.load_model} is a folder: name the agent.pt in it": (
            args.load_model is not None and os.path.isdir(args.load_model)
        ),
        f"--load-model: no such file {args.load_model}": (
            args.load_model is not None and not os.path.exists(args.load_model)
        ),
    }
    if args.save_dataset is not None:  # never overwrite data, never lose it at the end
        folder = os.path.dirname(os.path.abspath(args.save_dataset))
        checks[f"--save-dataset: {args.save_dataset} exists; name a new file"] = os.path.lexists(
            args.save_dataset
        )
        checks[f"--save-dataset: no such folder {folder}"] = not os.path.isdir(folder)
    if all(math.isfinite(v) for v in vars(args).values() if isinstance(v, float)):  # nan passes all
        problems += [message for message, bad in checks.items() if bad]
    if problems:
        raise SystemExit("error: " + "; ".join(problems))


def make_envs(env_id: str, num_envs: int) -> gym.vector.VectorEnv:
    vector_env = envs.make(env_id, num_envs, observations=gym.spaces.Box, actions=gym.spaces.Box)
    if not vector_env.single_action_space.is_bounded():  # actions are clipped to the bounds
        raise SystemExit(f"error: this script needs bounded Box actions; {env_id}'s are unbounded")
    return vector_env


class RunningMeanStd(nn.Module):
    """A running mean and variance, merged batch by batch (Chan et al.'s parallel formula).

    Buffers, not parameters: no gradient moves them, and they are saved with the weights."""

    def __init__(self, shape: tuple = ()):
        super().__init__()
        self.register_buffer("mean", torch.zeros(shape, dtype=torch.float64))
        self.register_buffer("var", torch.ones(shape, dtype=torch.float64))
        self.register_buffer("count", torch.tensor(1e-4, dtype=torch.float64))  # as Gymnasium's

    def update(self, batch: np.ndarray) -> None:
        batch = torch.as_tensor(batch, dtype=torch.float64)
        batch_mean, batch_var, batch_count = batch.mean(0), batch.var(0, correction=0), len(batch)
        delta, total = batch_mean - self.mean, self.count + batch_count
        squares = self.var * self.count + batch_var * batch_count
        self.var.copy_((squares + delta**2 * self.count * batch_count / total) / total)
        self.mean += delta * batch_count / total
        self.count += batch_count


def tanh_mlp(in_features: int, hidden_size: int, out_features: int, out_std: float):
    """CleanRL's network: two tanh layers, orthogonal weights (gain sqrt 2, the output's
    `out_std`), zero biases."""
    layers = [nn.Linear(in_features, hidden_size), nn.Linear(hidden_size, hidden_size)]
    layers.append(nn.Linear(hidden_size, out_features))
    for layer, gain in zip(layers, [math.sqrt(2), math.sqrt(2), out_std], strict=True):
        nn.init.orthogonal_(layer.weight, gain)
        nn.init.zeros_(layer.bias)
    return nn.Sequential(layers[0], nn.Tanh(), layers[1], nn.Tanh(), layers[2])


class Agent(nn.Module):
    def __init__(self, obs_space: gym.Space, action_space: gym.Space, hidden_size: int):
        super().__init__()
        obs_dim, action_dim = int(np.prod(obs_space.shape)), int(np.prod(action_space.shape))
        self.obs_rms = RunningMeanStd((obs_dim,))  # what the observations are normalised by
        self.return_rms = RunningMeanStd()  # the discounted return's spread, for the rewards
        self.actor_mean = tanh_mlp(obs_dim, hidden_size, action_dim, out_std=0.01)
        self.actor_logstd = nn.Parameter(torch.zeros(1, action_dim))  # the same in every state
        # The critic has a network of its own (CleanRL's choice): GAE bootstraps from V, so V
        # is in the reward's units, and in a shared trunk their scale would swamp the actor.
        self.critic = tanh_mlp(obs_dim, hidden_size, 1, out_std=1.0)

    def normalize(self, obs: torch.Tensor) -> torch.Tensor:
        obs = torch.as_tensor(obs, dtype=torch.float64, device=self.obs_rms.mean.device)
        obs = (obs.flatten(1) - self.obs_rms.mean) / torch.sqrt(self.obs_rms.var + 1e-8)
        return obs.clamp(-10.0, 10.0).float()

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The actions' means and log standard deviations, and V(s), at raw observations."""
        features = self.normalize(obs)
        mean = self.actor_mean(features)
        log_std = self.actor_logstd + torch.zeros_like(mean)  # not a view: no_grad holds for it
        return mean, log_std, self.critic(features).squeeze(-1)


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
    """The policy's own random stream: a child of `seed`. Seeded with `seed` itself, it would
    draw the env's `np_random` numbers: every action would be correlated with the wind it meets."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(1,)))


def numpy_actor(agent: Agent) -> dict:
    """The policy as NumPy arrays: a batch is collected with fixed weights and statistics, and
    a NumPy forward pass at one observation takes a tenth of torch's."""
    with torch.no_grad():
        linears = [module for module in agent.actor_mean if isinstance(module, nn.Linear)]
        return {
            "layers": [
                (m.weight.T.double().cpu().numpy(), m.bias.double().cpu().numpy()) for m in linears
            ],  # fmt: skip
            "obs_mean": agent.obs_rms.mean.cpu().numpy(),
            "obs_std": np.sqrt(agent.obs_rms.var.cpu().numpy() + 1e-8),
            "action_std": agent.actor_logstd.exp()[0].double().cpu().numpy(),
        }


def sample_actions(actor: dict, obs: np.ndarray, rng, greedy: bool = False) -> np.ndarray:
    """Actions at a batch of raw observations: the Gaussian's mean, plus noise unless greedy."""
    x = np.clip((obs.reshape(len(obs), -1) - actor["obs_mean"]) / actor["obs_std"], -10, 10)
    for i, (weight, bias) in enumerate(actor["layers"]):
        x = x @ weight + bias
        x = np.tanh(x) if i < len(actor["layers"]) - 1 else x
    return x if greedy else x + actor["action_std"] * rng.standard_normal(x.shape)


def collect_episodes(
    vector_env, agent, device, num_episodes: int, rng, greedy=False, max_steps=math.inf,
    num_steps=math.inf,
) -> dict:  # fmt: skip
    """Run `num_episodes` whole episodes from a reset, with the agent's policy sampled
    with `rng`, or greedy. Returns per-step arrays of shape (steps, num_envs): obs, actions,
    rewards, next_obs, terminations (a terminal state reached), dones (last step of an episode,
    terminated or truncated) and valid (a real sample), plus each episode's return, length,
    success and end step (the number of samples in the batch when it ended).
    Fewer where the batch reaches `max_steps` samples (the budget left) first, or comes nearest
    `num_steps` (leaving `num_steps / 2` of the budget at least): an env whose episode ends
    then starts no other, each finishes the one it is in.
    """
    action_space, num_envs = vector_env.single_action_space, vector_env.num_envs
    actor = numpy_actor(agent)  # the policy does not change while a batch is collected
    # Each env runs a share of the episodes fixed before any starts, and every episode started
    # is finished: keeping whichever episodes finish first would over-sample the short ones.
    remaining = num_episodes // num_envs + (np.arange(num_envs) < num_episodes % num_envs)
    active, samples = remaining > 0, 0
    lengths, episodes_ended = np.zeros(num_envs, dtype=int), 0  # lengths: of those under way
    # The step after an episode ends only restarts that env (Gymnasium's next-step
    # autoreset): its action is ignored, so it is no sample.
    fresh = np.ones(num_envs, dtype=bool)
    obs, _ = vector_env.reset()
    steps, successes = [], []
    while active.any():
        actions = sample_actions(actor, obs, rng, greedy)  # the log-probability is of these,
        stepped = np.clip(actions, action_space.low, action_space.high)  # the env gets these
        next_obs, rewards, terminations, truncations, infos = vector_env.step(stepped)
        valid = active & fresh
        ended = terminations | truncations
        dones = ended & valid
        samples += np.count_nonzero(valid)
        lengths += valid
        # next_obs is the real last observation of an episode: the reset comes a step later.
        steps.append((obs, actions, rewards, next_obs, terminations & valid, dones, valid))
        if "is_success" in infos:
            successes.append(infos["is_success"])
        if dones.any():  # envs done with their share idle till the end
            remaining -= dones
            lengths[dones], episodes_ended = 0, episodes_ended + np.count_nonzero(dones)
            mean_length = (samples - lengths.sum()) / episodes_ended  # of the ended ones
            # nor once the budget is spent, nor where one more of the mean length would end
            # further from num_steps than the batch is now (the episode count nearest it),
            # unless the budget left after it would be a batch of less than num_steps / 2
            nearest = samples + mean_length / 2 >= num_steps
            if samples >= max_steps or (nearest and max_steps - samples >= num_steps / 2):
                remaining[dones] = 0
            active = remaining > 0
        fresh = ~ended
        obs = next_obs
    keys = ("obs", "actions", "rewards", "next_obs", "terminations", "dones", "valid")
    batch = {
        key: np.array(column) for key, column in zip(keys, zip(*steps, strict=True), strict=True)
    }
    # Episode statistics: walk each env's valid steps in time order; dones split them.
    by_env = batch["valid"].T
    ends = np.flatnonzero(batch["dones"].T[by_env])
    starts = np.concatenate(([0], ends[:-1] + 1))
    batch["episode_returns"] = np.add.reduceat(batch["rewards"].T[by_env], starts)
    batch["episode_lengths"] = ends - starts + 1
    samples_so_far = batch["valid"].sum(axis=1).cumsum()
    # nonzero walks dones.T env by env, in time order: the episodes' order above
    batch["episode_end_steps"] = samples_so_far[np.nonzero(batch["dones"].T)[1]]
    has_success = len(successes) == len(steps)
    batch["episode_successes"] = np.array(successes).T[by_env][ends] if has_success else None
    return batch


def d4rl_trajectories(batch: dict, action_space: gym.spaces.Box) -> list[dict]:
    """The batch's episodes in D4RL's layout, one dict each, in `episode_returns`' order: raw
    `observations` and `next_observations`, `actions` as the env stepped them (clipped),
    `rewards`, `terminals` (a terminal state reached) and `timeouts` (cut by the time limit,
    which is no terminal state)."""
    by_env = batch["valid"].T  # each env's real samples in time order, as episode statistics
    columns = {
        "observations": batch["obs"],
        "next_observations": batch["next_obs"],
        "actions": np.clip(batch["actions"], action_space.low, action_space.high),
        "rewards": batch["rewards"],
        "terminals": batch["terminations"],
    }
    flat = {key: np.swapaxes(column, 0, 1)[by_env] for key, column in columns.items()}
    ends = np.flatnonzero(batch["dones"].T[by_env]) + 1
    trajectories = []
    for start, end in zip(np.concatenate(([0], ends[:-1])), ends, strict=True):
        episode = {key: column[start:end] for key, column in flat.items()}
        trajectory = {key: value.astype(np.float32) for key, value in episode.items()}
        trajectory["terminals"] = episode["terminals"].astype(bool)
        trajectory["timeouts"] = np.zeros(end - start, dtype=bool)
        trajectory["timeouts"][-1] = not trajectory["terminals"][-1]
        trajectories.append(trajectory)
    return trajectories


def save_dataset(trajectories: list[dict], path: str) -> None:
    """Pickle the trajectories to `path` whole or not at all (save_whole)."""
    size = sum(column.nbytes for trajectory in trajectories for column in trajectory.values())
    save_whole(path, lambda file: pickle.dump(trajectories, file, pickle.HIGHEST_PROTOCOL), size)


def generalized_advantages(
    rewards, values, next_values, terminations, dones, gamma: float, gae_lambda: float
) -> np.ndarray:
    """GAE(lambda): A_t = sum_k (gamma lambda)^k delta_{t+k} within the episode of step t.

    delta_t = r_t + gamma V(s_{t+1}) - V(s_t), with V(s_{t+1}) = 0 only past a terminal state:
    where a time limit cut the episode (`dones` but not `terminations`) it is V of the real
    last observation. `dones` ends the sum. Arrays are (steps, num_envs).
    """
    deltas = rewards + gamma * next_values * ~terminations - values
    advantages = np.zeros(rewards.shape)
    future = np.zeros(rewards.shape[1:])
    for t in reversed(range(len(rewards))):
        future = deltas[t] + gamma * gae_lambda * future * ~dones[t]
        advantages[t] = future
    return advantages


def scale_rewards(rewards, dones, valid, gamma: float, return_rms: RunningMeanStd) -> np.ndarray:
    """Rewards divided by the running std of the discounted return (CleanRL's NormalizeReward),
    clipped to +-10. The return so far, G_t = r_t + gamma G_(t-1) within each episode, of this
    batch's samples is merged into `return_rms` first. Arrays are (steps, num_envs)."""
    returns, so_far = np.zeros(rewards.shape), np.zeros(rewards.shape[1:])
    for t in range(len(rewards)):
        so_far = rewards[t] + gamma * so_far
        returns[t] = so_far
        so_far = so_far * ~dones[t]
    return_rms.update(returns[valid])
    return np.clip(rewards / np.sqrt(return_rms.var.item() + 1e-8), -10.0, 10.0)


def gaussian_log_prob(mean, log_std, actions) -> torch.Tensor:
    """log N(a; mean, std), summed over the action dimensions (Normal's, without its checks)."""
    z = (actions - mean) / log_std.exp()
    return (-0.5 * z**2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)


def gaussian_entropy(log_std) -> torch.Tensor:
    return (0.5 + 0.5 * math.log(2 * math.pi) + log_std).sum(-1)


def normalize(x: torch.Tensor) -> torch.Tensor:
    std, mean = torch.std_mean(x, correction=0)
    return (x - mean) / (std + 1e-8)


def clipped_surrogate(log_ratio: torch.Tensor, advantages: torch.Tensor, clip_coef: float):
    """PPO's policy loss, -mean(min(r A, clip(r, 1 - eps, 1 + eps) A)), and the clip fraction."""
    ratio = log_ratio.exp()
    clipped_ratio = ratio.clamp(1 - clip_coef, 1 + clip_coef)
    loss = -torch.min(ratio * advantages, clipped_ratio * advantages).mean()
    return loss, ((ratio - 1).abs() > clip_coef).float().mean()


def approx_kl(log_ratio: torch.Tensor) -> torch.Tensor:
    """KL(pi_old || pi) estimated from samples of pi_old: mean((r - 1) - log r), never < 0."""
    return ((log_ratio.exp() - 1) - log_ratio).mean()


def compute_loss(
    agent: Agent, obs, actions, old_log_probs, old_values, advantages, returns, args: Args
):
    """The loss on a minibatch of samples, and the scalars to log for it."""
    mean, log_std, values = agent(obs)
    log_probs = gaussian_log_prob(mean, log_std, actions)
    entropy = gaussian_entropy(log_std).mean()
    if args.norm_adv:  # per minibatch, as CleanRL and SB3
        advantages = normalize(advantages)
    log_ratio = log_probs - old_log_probs
    policy_loss, clipfrac = clipped_surrogate(log_ratio, advantages, args.clip_coef)
    value_loss = F.mse_loss(values, returns)
    if args.clip_vloss:  # the larger error of V and of V kept within clip_coef of the old V
        clipped_values = old_values + (values - old_values).clamp(-args.clip_coef, args.clip_coef)
        value_loss = torch.max((values - returns) ** 2, (clipped_values - returns) ** 2).mean()
    loss = policy_loss + args.value_coef * value_loss - args.entropy_coef * entropy
    losses = {
        "losses/policy_loss": policy_loss.item(),
        "losses/entropy": entropy.item(),
        "losses/value_loss": value_loss.item(),
        "losses/approx_kl": approx_kl(log_ratio.detach()).item(),
        "losses/clipfrac": clipfrac.item(),
    }
    return loss, losses


def evaluate(vector_env, agent, device, episodes: int, seed: int) -> dict:
    """The greedy policy's mean and std return, mean length and success rate (None where the env
    reports none) over `episodes` episodes, and `returns`, the first 10,000 returns, to log;
    1,000 episodes at a time with running sums, as envs.evaluate: memory stays flat."""
    vector_env.reset(seed=seed)  # every evaluation the same episodes, whatever came before
    sums, reports_success = np.zeros(4), True  # of returns, squared returns, lengths, successes
    logged, progress = [], envs.EvalProgress(vector_env, episodes)  # a line at least every 30 s
    for first in range(0, episodes, 1000):
        chunk = collect_episodes(progress, agent, device, min(1000, episodes - first), None, True)
        returns, successes = chunk["episode_returns"], chunk["episode_successes"]
        progress.add_episodes(returns)
        reports_success = reports_success and successes is not None
        successes = successes.sum() if reports_success else 0
        sums += [returns.sum(), (returns**2).sum(), chunk["episode_lengths"].sum(), successes]
        logged += returns[: max(0, 10_000 - first)].tolist()
    mean, mean_square, mean_length, success_rate = (sums / episodes).tolist()
    return {
        "mean_return": mean,
        "std_return": math.sqrt(max(mean_square - mean**2, 0.0)),
        "mean_length": mean_length,
        "success_rate": success_rate if reports_success else None,
        "returns": np.array(logged),
    }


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
    vector_env = make_envs(args.env_id, args.num_envs)
    eval_env = make_envs(args.env_id, args.num_envs)
    if args.capture_video:
        video_env = envs.make(args.env_id, render_mode="rgb_array")
        envs.check_can_record(video_env)
    obs_space, action_space = vector_env.single_observation_space, vector_env.single_action_space

    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)  # before the network: its initial weights are drawn from it
    torch.backends.cudnn.deterministic = args.torch_deterministic
    vector_env.reset(seed=args.seed)
    eval_seed = args.seed + 10_000  # evaluation never replays a training seed
    rng = sampling_rng(args.seed)
    agent = Agent(obs_space, action_space, args.hidden_size).to(device)
    if args.load_model is not None:
        try:  # weights_only: unpickling arbitrary objects could run arbitrary code
            state = torch.load(args.load_model, map_location=device, weights_only=True)
            agent.load_state_dict(state)  # strict: every weight of this network, of its shape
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

    def act(obs):  # the greedy policy at one observation, for the videos
        action = sample_actions(numpy_actor(agent), obs[None], None, greedy=True)[0]
        return np.clip(action, action_space.low, action_space.high)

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
    # TensorBoard's add_scalar takes about 50 us, as long as a few steps here, so scalars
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
    dataset = []  # with --save-dataset: it grows with the run, as the file it becomes
    # Ctrl-C, or a kill, stops the run at the end of this block with what was logged so far
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        # Training: the loop over updates, each on a batch of whole episodes.
        # fused: one kernel for all parameters; eps as CleanRL's (at 1e-8, 2 of 5 Hopper seeds
        # stuck near a return of 1,000)
        optimizer = torch.optim.Adam(
            agent.parameters(), lr=args.learning_rate, eps=1e-5, fused=True
        )
        recent_returns = deque(maxlen=100)  # for the progress line; memory stays flat
        progress, reported_progress, evaluations = 0.0, 0.0, 0
        started = last_print = time.perf_counter()
        while (args.load_model is None or args.save_dataset is not None) and progress < 1:
            # the last batch holds only the episodes left (no more than num_steps: each has a step),
            # and starts none once the steps left are spent: it overshoots by its last ones only
            num_episodes = min(args.num_steps, (args.total_episodes or math.inf) - episode)
            steps_left = (args.total_timesteps or math.inf) - global_step
            batch = collect_episodes(
                vector_env, agent, device, num_episodes, rng, max_steps=steps_left,
                num_steps=args.num_steps,
            )  # fmt: skip
            if args.save_dataset is not None:
                dataset += d4rl_trajectories(batch, action_space)
            if args.load_model is not None:  # a fixed policy's episodes, as data: no update
                episode += len(batch["episode_returns"])
                global_step += int(batch["valid"].sum())
                recent_returns.extend(batch["episode_returns"])
                progress = budget_spent(episode, global_step, args)
                if progress >= 1 or time.perf_counter() - last_print >= 30.0:
                    last_print = time.perf_counter()
                    print(
                        f"[{100 * min(progress, 1):3.0f}%] episode={episode} "
                        f"global_step={global_step} mean_return={np.mean(recent_returns):.2f}"
                    )
                continue
            if args.anneal_lr:  # linearly to 0 over the budget that ends the run first
                optimizer.param_groups[0]["lr"] = (1 - progress) * args.learning_rate
            valid = batch["valid"]
            rewards = scale_rewards(
                batch["rewards"], batch["dones"], valid, args.gamma, agent.return_rms
            )
            with torch.no_grad():  # pi_old and V_old: the network as it collected the batch
                means, log_stds, values = agent(batch["obs"].reshape(-1, *obs_space.shape))
                _, _, next_values = agent(batch["next_obs"].reshape(-1, *obs_space.shape))
            advantages = generalized_advantages(
                rewards, values.view(valid.shape).cpu().numpy(),
                next_values.view(valid.shape).cpu().numpy(), batch["terminations"], batch["dones"],
                args.gamma, args.gae_lambda,
            )[valid]  # fmt: skip
            obs = torch.as_tensor(batch["obs"][valid], device=device)
            actions = torch.as_tensor(batch["actions"][valid], dtype=torch.float32, device=device)
            is_sample = torch.as_tensor(valid.ravel(), device=device)
            old_log_probs = gaussian_log_prob(means[is_sample], log_stds[is_sample], actions)
            old_values = values[is_sample]
            advantages = torch.as_tensor(advantages, dtype=torch.float32, device=device)
            returns = advantages + old_values  # the critic's target: the lambda-return

            batch_size = len(returns)
            # Minibatches of sizes that differ by one at most: a minibatch of one sample would
            # normalise its advantage to 0 and train no policy. Only too small a batch has one.
            if args.norm_adv and batch_size < 2 * args.num_minibatches:
                raise SystemExit(
                    f"error: --num-minibatches {args.num_minibatches} leaves minibatches of 1 "
                    f"sample (batch size {batch_size}): its normalised advantage is 0, so it "
                    "would train no policy; use fewer or --no-norm-adv"
                )
            for _ in range(args.update_epochs):
                order = torch.randperm(batch_size, device=device)
                for mb in order.tensor_split(min(args.num_minibatches, batch_size)):
                    loss, losses = compute_loss(
                        agent, obs[mb], actions[mb], old_log_probs[mb], old_values[mb],
                        advantages[mb], returns[mb], args,
                    )  # fmt: skip

                    optimizer.zero_grad()
                    loss.backward()
                    nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
                    optimizer.step()
                if args.target_kl is not None and losses["losses/approx_kl"] > args.target_kl:
                    break  # the policy moved too far from the one that collected the batch

            return_var = returns.var(correction=0).item()  # how much of it the old critic explained
            unexplained = (returns - old_values).var(correction=0).item()
            if return_var:  # equal returns: the explained variance is undefined, so not logged
                losses["losses/explained_variance"] = 1 - unexplained / return_var
            losses["charts/learning_rate"] = optimizer.param_groups[0]["lr"]
            agent.obs_rms.update(batch["obs"][valid])  # after the update, which used the old ones

            end_steps = global_step + batch["episode_end_steps"]
            for i in np.argsort(end_steps, kind="stable"):  # each episode at the step it ended
                episode, step = episode + 1, end_steps[i]
                episode_return = batch["episode_returns"][i]
                recent_returns.append(episode_return)
                if logs_episode(episode):
                    scalars.append(("charts/episodic_return", episode_return, step))
                    scalars.append(("charts/episodic_length", batch["episode_lengths"][i], step))
            global_step += int(valid.sum())
            scalars += [(tag, value, global_step) for tag, value in losses.items()]

            progress = budget_spent(episode, global_step, args)
            report = math.floor(10 * progress) > math.floor(10 * reported_progress) or progress >= 1
            evaluate_now = args.eval_interval and global_step // args.eval_interval > evaluations
            if report or evaluate_now or time.perf_counter() - started >= 5.0:
                train_seconds += time.perf_counter() - started
                sps = int(global_step / train_seconds)
                scalars.append(("charts/SPS", sps, global_step))
                if evaluate_now:
                    evaluations = global_step // args.eval_interval
                    greedy = evaluate(
                        eval_env, agent, device, args.interval_eval_episodes, eval_seed
                    )
                    scalars.append(("charts/greedy_return", greedy["mean_return"], global_step))
                    scalars.append(("charts/train_seconds", train_seconds, global_step))
                if report or time.perf_counter() - last_print >= 30.0:
                    reported_progress, last_print = progress, time.perf_counter()
                    print(
                        f"[{100 * min(progress, 1):3.0f}%] episode={episode} "
                        f"global_step={global_step} mean_return={np.mean(recent_returns):.2f} "
                        f"entropy={losses['losses/entropy']:.3f} SPS={sps}"
                    )
                write_scalars()
                started = time.perf_counter()

        if args.save_dataset is not None:
            save_dataset(dataset, args.save_dataset)
            steps = sum(len(t["rewards"]) for t in dataset)
            print(f"dataset: {len(dataset)} episodes, {steps} steps in {args.save_dataset}")

        # Evaluation: the greedy policy, the mean action, with the statistics frozen.
        evaluation = evaluate(eval_env, agent, device, args.eval_episodes, eval_seed)
        for episode, episode_return in enumerate(evaluation["returns"]):
            scalars.append(("eval/episodic_return", episode_return, episode))
        summary = {"eval_mean_return": evaluation["mean_return"]}
        if evaluation["success_rate"] is not None:
            summary["eval_success_rate"] = evaluation["success_rate"]
            scalars.append(("eval/success_rate", summary["eval_success_rate"], global_step))
        print(
            f"greedy evaluation, {args.eval_episodes} episodes: mean return "
            f"{evaluation['mean_return']:.3f} (std {evaluation['std_return']:.3f}), "
            f"mean length {evaluation['mean_length']:.1f}"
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
        if args.save_dataset is not None and not os.path.exists(args.save_dataset):
            save_dataset(dataset, args.save_dataset)  # the episodes completed so far
            print(f"{args.save_dataset} keeps the {len(dataset)} episodes so far", file=sys.stderr)
        print(
            f"interrupted at global_step={global_step}: {run_dir} keeps the logs written so far",
            file=sys.stderr,
        )
        raise SystemExit(130) from None
    except SystemExit:  # an error line, say a full disk where the logs go: the data may still fit
        if args.save_dataset is not None and dataset and not os.path.exists(args.save_dataset):
            save_dataset(dataset, args.save_dataset)
            print(f"{args.save_dataset} keeps the {len(dataset)} episodes so far", file=sys.stderr)
        raise
    # The run is done, its files are whole and closed: a signal now only ends the process.
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    vector_env.close()
    eval_env.close()
    if args.track:
        wandb.finish()
    summary.update(train_seconds=train_seconds, env_steps=global_step)
    pairs = [f"{k}={v:.4f}" if isinstance(v, float) else f"{k}={v}" for k, v in summary.items()]
    print("summary", *pairs, f"run_dir={run_dir}")
