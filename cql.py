"""CQL, conservative Q-learning (Kumar et al. 2020): SAC on a fixed dataset, its critics pushed
down wherever the data did not act.

Offline, SAC's critics are never corrected where the data has no action: an error that values
such an action high stays, and the actor climbs to it. CQL adds to each critic's TD loss
cql_alpha times a penalty, a soft maximum of Q over all actions less Q at the data's action:
temperature * logsumexp_i ((Q(s, a_i) - log p(a_i)) / temperature) - Q(s, a_data), over
cql_n_actions samples a_i of each of three kinds per state: uniform in the action box, drawn
from pi(.|s) and from pi(.|s'). Subtracting each sample's log-density (the uniform's -log of
the box's volume, the policy's log pi) makes the sum an importance-sampled estimate of the log
of the integral of exp Q(s, a) over the actions, plus a constant (CQL(H)). Minimising it
lowers Q where the critic is high but the data did not act, and raises it at the data's
actions. The tanh-Gaussian actor, its log-probabilities and the tuned entropy are
sac_continuous_action.py's; what SAC's loop loses offline: the env, the replay buffer and
exploration, the entropy bonus in the critics' target (CORL's backup_entropy off), the delayed
actor. `--cql-alpha 0` is SAC on the fixed data. CORL's hopper settings otherwise, but for:
no Lagrange variant (alpha' tuned to hold the penalty at a target gap; off in those configs),
raw rewards (CORL scales them for hopper-medium only), SAC's log-std bounds and its alpha loss
through exp(log alpha), and the critics stepped before the actor (CORL computes all three
losses first). Each update costs 13.49 GFLOP, 25.7x IQL's (the count above cql_update).
Born from iql.py, its nearer neighbour (283 changed lines; 522 against
sac_continuous_action.py, whose online loop is replaced): the dataset, the normaliser, the
evaluation and the conventions are the same lines.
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
    env_id: str = "Hopper-v5"
    """the id of the environment the data came from, to evaluate in (bounded Box actions)"""
    dataset: str = "mujoco/hopper/medium-v0"
    """a D4RL-layout pickle (e.g. --save-dataset's), a Minari dataset folder, or a Minari id"""
    total_updates: int = 1_000_000
    """gradient updates of the critics (the paper's and CORL's budget)"""
    policy_lr: float = 3e-5
    """the learning rate of the actor's (and alpha's) Adam optimizer"""
    q_lr: float = 3e-4
    """the learning rate of the critics' Adam optimizer"""
    cql_alpha: float = 10.0
    """the weight of the conservative penalty in each critic's loss (0: SAC on the fixed data)"""
    cql_n_actions: int = 10
    """sampled actions per state of each kind (uniform, pi(.|s), pi(.|s')) in the penalty"""
    cql_temp: float = 1.0
    """the temperature of the penalty's logsumexp over the samples (towards 0: their max)"""
    alpha: float = 1.0
    """the entropy coefficient, without --autotune (with it alpha starts at 1, as CORL's)"""
    autotune: bool = True
    """if toggled, alpha is tuned so the policy's entropy stays near -dim(A)"""
    gamma: float = 0.99
    """the discount factor gamma"""
    tau: float = 0.005
    """the target network update rate (1: a hard copy)"""
    batch_size: int = 256
    """the batch size of samples from the dataset"""
    hidden_sizes: tuple[int, ...] = (256, 256, 256)
    """units in each hidden layer of the actor and of each critic (CORL's: three of 256 each)"""
    max_episode_steps: Annotated[
        int | None,
        tyro.conf.arg(help_behavior_hint="(default: the env's limit; 1000 where it has none)"),
    ] = None
    """episode cap"""
    eval_episodes: int = 10
    """number of greedy evaluation episodes after training"""
    eval_interval: int = 5000
    """run a short greedy evaluation every this many updates (0: only after training)"""
    interval_eval_episodes: int = 10
    """episodes in each of those short greedy evaluations"""
    save_model: bool = False
    """whether to save the networks' state_dict (agent.pt) into the run folder"""
    load_model: str | None = None
    """path of a saved agent.pt to evaluate, instead of training (no --dataset needed)"""
    precision: Literal["auto", "bf16", "fp32"] = "auto"
    """bf16 autocast of the updates' matmuls or plain fp32; auto: bf16 where bf16 is native"""
    runs_dir: str = "runs"
    """the folder that holds the run folders"""


LOG_EVERY = 1000  # updates between logged losses (the last update's)
# CPU features that multiply bf16 matrices in hardware (torch.cpu.get_capabilities() names):
# without one, oneDNN emulates bf16 and autocast is slower than fp32, 12x on an AVX2-only EPYC.
NATIVE_BF16 = {"amx_bf16": "AMX-BF16", "avx512_bf16": "AVX512-BF16", "bf16": "Arm BF16"}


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
        "--eval-interval must be >= 0": args.eval_interval < 0,
        "--policy-lr and --q-lr must be > 0": min(args.policy_lr, args.q_lr) <= 0,
        "--gamma must be in [0, 1]": not 0 <= args.gamma <= 1,
        "--tau must be in (0, 1]": not 0 < args.tau <= 1,
        "--cql-alpha must be >= 0 (0: no penalty)": args.cql_alpha < 0,
        "--cql-temp must be > 0": args.cql_temp <= 0,
        "--alpha must be >= 0 (0: no entropy term)": args.alpha < 0,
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


LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0  # CleanRL's bounds of the Gaussian's log std


class Actor(nn.Module):
    """pi(a|s): a Gaussian's mean and log std, its samples squashed by tanh into the bounds.
    The last layer starts near zero (CORL's: Xavier with gain 0.01, bias 0)."""

    def __init__(self, obs_space: gym.Space, action_space: gym.Space, hidden_sizes):
        super().__init__()
        in_features = int(np.prod(obs_space.shape))
        layers = []
        for size in hidden_sizes:
            layers += [nn.Linear(in_features, size), nn.ReLU()]
            in_features = size
        self.network = nn.Sequential(*layers, nn.Linear(in_features, 2 * action_space.shape[0]))
        nn.init.xavier_uniform_(self.network[-1].weight, gain=1e-2)
        nn.init.zeros_(self.network[-1].bias)
        high, low = (
            torch.as_tensor(b, dtype=torch.float32) for b in (action_space.high, action_space.low)
        )
        self.register_buffer("action_scale", (high - low) / 2)
        self.register_buffer("action_bias", (high + low) / 2)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The Gaussian's mean and log std, the latter squashed smoothly into its bounds."""
        hidden = self.network[:-1](obs.float())
        mean, log_std = in_fp32(self.network[-1], hidden).chunk(2, dim=-1)
        return mean, LOG_STD_MIN + (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(log_std) + 1) / 2

    def sample(self, obs: torch.Tensor, samples: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
        """`samples` actions per state, (samples, batch, act), and their log pi, (samples,
        batch): one Gaussian a state, however many draws from it."""
        mean, log_std = self(obs)
        noise = torch.randn(samples, *mean.shape, device=mean.device)
        return squashed_gaussian(mean, log_std, noise, self.action_scale, self.action_bias)


def squashed_gaussian(mean, log_std, noise, scale, bias) -> tuple[torch.Tensor, torch.Tensor]:
    """The action a = tanh(u) * scale + bias at u = mean + std * noise (reparameterised: the
    gradient flows through the sample), and log pi(a|s): the Gaussian's log density at u less
    log |da/du| = log(1 - tanh(u)^2) + log(scale), the first as 2 (log 2 - u - softplus(-2u)),
    exact where tanh(u) rounds to +-1 (CleanRL's log(1 - tanh^2 + 1e-6) is off there)."""
    u = mean + log_std.exp() * noise
    log_prob = -0.5 * noise**2 - log_std - 0.5 * math.log(2 * math.pi)
    log_prob = log_prob - 2 * (math.log(2) - u - F.softplus(-2 * u)) - torch.log(scale)
    return torch.tanh(u) * scale + bias, log_prob.sum(-1)


class TwinCritic(nn.Module):
    """Two Q(s, a) networks as one: each layer's weights stacked (2, in, out), so both critics
    take one batched matmul (baddbmm) a layer instead of two small ones. Initialised as CORL's:
    orthogonal weights, gain sqrt(2) in the hidden layers and 0.01 in the last, biases 0."""

    def __init__(self, obs_space: gym.Space, action_space: gym.Space, hidden_sizes):
        super().__init__()
        sizes = [int(np.prod(obs_space.shape)) + action_space.shape[0], *hidden_sizes, 1]
        self.weights, self.biases = nn.ParameterList(), nn.ParameterList()
        for i, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
            gain = 0.01 if i == len(sizes) - 2 else math.sqrt(2)  # the last layer's output is Q
            weight = [nn.init.orthogonal_(torch.empty(fan_in, fan_out), gain) for _ in range(2)]
            self.weights.append(nn.Parameter(torch.stack(weight)))
            self.biases.append(nn.Parameter(torch.zeros(2, 1, fan_out)))

    def forward(self, obs: torch.Tensor, actions: torch.Tensor, critics: int = 2) -> torch.Tensor:
        """Q_1(s, a) and Q_2(s, a) as a (2, batch) tensor; (1, batch) with critics=1."""
        x = torch.cat([obs.float(), actions], dim=-1).expand(critics, -1, -1)
        last = len(self.weights) - 1
        for i, (weight, bias) in enumerate(zip(self.weights, self.biases, strict=True)):
            if i == last:  # the values themselves in fp32
                x = in_fp32(torch.baddbmm, bias[:critics], x, weight[:critics])
            else:
                x = F.relu(torch.baddbmm(bias[:critics], x, weight[:critics]))
        return x.squeeze(-1)


def in_fp32(function, *inputs: torch.Tensor) -> torch.Tensor:
    """function(*inputs) in fp32 under bf16 autocast, for a network's output layer: bf16 keeps
    8 significant bits, so a Q of 300 would move in steps of 2 and finer TD errors be lost."""
    with torch.autocast(inputs[0].device.type, enabled=False):
        return function(*(x.float() for x in inputs))


def native_bf16(device: torch.device) -> str | None:
    """What multiplies bf16 matrices in hardware on this device, or None where nothing does."""
    if device.type == "cuda":
        return torch.cuda.get_device_name(device) if torch.cuda.is_bf16_supported() else None
    capabilities = torch.cpu.get_capabilities()
    found = [name for feature, name in NATIVE_BF16.items() if capabilities.get(feature)]
    return ", ".join(found) or None


def resolve_precision(precision: str, device: torch.device) -> tuple[str, str]:
    """The precision to train in, and why, as printed and logged: auto is bf16 only where bf16
    matmuls are native; elsewhere bf16 autocast is emulated, far slower than fp32."""
    native = native_bf16(device)
    where = "this GPU" if device.type == "cuda" else "this CPU"
    if precision != "auto":
        slow = "" if precision == "fp32" or native else f"; {where} has no native bf16: slow"
        return precision, f"--precision {precision}{slow}"
    if native:
        return "bf16", f"auto: {where} has native bf16 ({native})"
    return "fp32", f"auto: {where} has no native bf16 ({', '.join(NATIVE_BF16.values())})"


def sampling_rng(seed: int) -> np.random.Generator:
    """The minibatches' own random stream: a child of `seed`, independent of the env's.

    Seeded with the same number, NumPy generators draw the same numbers as the env's
    `np_random`: the minibatches would be correlated with the wind the agent met.
    """
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(1,)))


class Normalizer(nn.Module):
    """(obs - mean) / std with the dataset's mean and std (+1e-3, CORL's): buffers, so that
    agent.pt keeps them and a reloaded policy sees what it was trained on. The rewards stay
    raw (CORL scales them, as iql.py does, for hopper-medium only): Q is in the env's units."""

    def __init__(self, obs_space: gym.Space):
        super().__init__()
        self.register_buffer("mean", torch.zeros(obs_space.shape))
        self.register_buffer("std", torch.ones(obs_space.shape))

    def fit(self, obs: np.ndarray) -> None:
        self.mean.copy_(torch.as_tensor(obs.mean(axis=0)))
        self.std.copy_(torch.as_tensor(obs.std(axis=0) + 1e-3))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return (obs - self.mean) / self.std


def sample(data: dict, rng: np.random.Generator, batch_size: int) -> dict:
    """A minibatch of the dataset's transitions, drawn uniformly with replacement."""
    indices = torch.as_tensor(rng.integers(len(data["rewards"]), size=batch_size))
    return {key: column[indices] for key, column in data.items()}


def td_target(rewards, next_values, terminations, gamma: float) -> torch.Tensor:
    # Past a terminal state nothing follows, so the target is r alone. A truncated step was
    # cut off by the time limit, not by the MDP, so it still bootstraps.
    return torch.where(terminations, rewards, rewards + gamma * next_values)


def cql_penalty(q_data, q_sampled, log_densities, temperature: float) -> torch.Tensor:
    """Each critic's conservative term, averaged over the batch: temperature * logsumexp over
    the samples a_i of (Q(s, a_i) - log p(a_i)) / temperature, less Q(s, a_data). q_data is
    (critics, batch), q_sampled (critics, samples, batch), log_densities (samples, batch).
    exp(Q - log p) = exp(Q) / p: the sum over samples estimates the integral of exp Q over
    the actions (times the number of samples, a constant that moves no gradient)."""
    weighted = (q_sampled - log_densities) / temperature
    return (temperature * torch.logsumexp(weighted, dim=1) - q_data).mean(dim=-1)


def penalty_samples(actor: Actor, obs, next_obs, n: int) -> tuple:
    """The penalty's 3n actions a state, (3n, batch, act), all to be valued at s, and their
    log-densities, (3n, batch): n uniform in the action box (-log of its volume), n drawn from
    pi(.|s) and n from pi(.|s') (log pi); and one more draw from pi(.|s'), the TD target's (one
    Gaussian a state, however many draws from it)."""
    next_actions, next_log_probs = actor.sample(next_obs, 1 + n)
    actions, log_probs = actor.sample(obs, n)
    scale, bias = actor.action_scale, actor.action_bias
    uniform = bias + scale * (2 * torch.rand_like(actions) - 1)
    log_uniform = -torch.log(2 * scale).sum().expand(n, len(obs))
    sampled = torch.cat([uniform, actions, next_actions[1:]])
    return sampled, torch.cat([log_uniform, log_probs, next_log_probs[1:]]), next_actions[0]


# The cost of an update, its matmuls counted by hand (2 FLOPs a multiply-add) at the defaults
# (Hopper: 11 + 3 inputs; 3 hidden layers of 256; batch 256; n = 10): per row a critic takes
# c = 14*256 + 2*256*256 + 256 = 134,912 multiply-adds, the actor p = 135,424. The twins on
# (1 + 3n) * 256 = 7,936 rows, forward (c) and backward (c for the weights' gradients, c less the
# first layer's 14*256 for the inputs'): 12.73 GFLOP, the 7,680 sampled rows 12.32 of them; the
# target twins at s' (2c) and the actor at s and s' without gradient (2p), 256 rows each: 0.28;
# the actor's step, forward and backward (3p less 11*256) and through the frozen twins (4c): 0.48.
# 13.49 GFLOP in all (torch's FlopCounterMode agrees, tests/test_cql.py), 25.7x IQL's 524.3
# MFLOP (2 hidden layers, the data's actions only); 91% of it is the penalty's samples.
def cql_update(agent, target_agent, optimizers: dict, log_alpha, batch: dict, args: Args):
    """One step of the twin critics, their TD error plus cql_alpha times the penalty, and the
    target critics' Polyak step; then SAC's actor and alpha steps, on a minibatch of tensors.
    Returns the losses, the penalty, the mean Q(s, a) of each critic and alpha."""
    actor, alpha, obs = agent["actor"], log_alpha.exp().detach(), batch["obs"]
    with torch.no_grad():  # the target and the penalty's samples: no gradient flows into them
        sampled, log_densities, next_actions = penalty_samples(
            actor, obs, batch["next_obs"], args.cql_n_actions
        )
        # clipped double Q-learning; no entropy bonus in the target (CORL's backup_entropy off)
        next_q = target_agent["critic"](batch["next_obs"], next_actions).min(dim=0).values
        targets = td_target(batch["rewards"], next_q, batch["terminations"], args.gamma)
        every_action = torch.cat([batch["actions"][None], sampled])  # (1 + 3n, batch, act)
    # the data's actions and the samples in one call of the twins: (1 + 3n) * batch rows
    q_all = agent["critic"](obs.repeat(len(every_action), 1), every_action.flatten(0, 1))
    q_all = q_all.unflatten(1, every_action.shape[:2])  # (2, 1 + 3n, batch)
    q_values = q_all[:, 0]
    qf_losses = ((q_values - targets) ** 2).mean(dim=1)  # each critic's own MSE
    penalties = cql_penalty(q_values, q_all[:, 1:], log_densities, args.cql_temp)
    optimizers["critic"].zero_grad()
    (qf_losses + args.cql_alpha * penalties).sum().backward()
    optimizers["critic"].step()
    update_target(target_agent["critic"], agent["critic"], args.tau)

    agent["critic"].requires_grad_(False)  # the actor's loss moves the actor alone
    actions, log_probs = actor.sample(obs)
    min_q = agent["critic"](obs, actions[0]).min(dim=0).values
    actor_loss = (alpha * log_probs[0] - min_q).mean()
    optimizers["actor"].zero_grad()
    actor_loss.backward()
    optimizers["actor"].step()
    agent["critic"].requires_grad_(True)

    q_means, qf_losses = q_values.detach().mean(dim=1), qf_losses.detach()
    losses = {"losses/qf1_values": q_means[0], "losses/qf2_values": q_means[1]}
    losses |= {"losses/qf1_loss": qf_losses[0], "losses/qf2_loss": qf_losses[1]}
    losses["losses/qf_loss"] = qf_losses.mean()
    losses["losses/cql_penalty"] = penalties.detach().mean()
    losses["losses/actor_loss"] = actor_loss.detach()
    if args.autotune:  # alpha grows while the entropy -log pi is below its target
        target_entropy = -actor.action_scale.numel()
        alpha_loss = -(log_alpha.exp() * (log_probs.detach() + target_entropy)).mean()
        optimizers["alpha"].zero_grad()
        alpha_loss.backward()
        optimizers["alpha"].step()
        losses["losses/alpha_loss"] = alpha_loss.detach()
    losses["losses/alpha"] = log_alpha.exp().detach()
    return losses


def update_target(target_network: nn.Module, network: nn.Module, tau: float) -> None:
    """Polyak averaging, target <- tau * online + (1 - tau) * target; tau = 1 copies exactly.
    One fused lerp over every tensor: no Python loop per parameter."""
    with torch.no_grad():
        torch._foreach_lerp_(list(target_network.parameters()), list(network.parameters()), tau)


def greedy_action(actor: Actor, obs, device: torch.device) -> np.ndarray:
    """The squashed mean: the policy's most likely action."""
    with torch.inference_mode():
        mean, _ = actor(torch.as_tensor(obs, device=device)[None])
        return (torch.tanh(mean[0]) * actor.action_scale + actor.action_bias).cpu().numpy()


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
    precision, precision_reason = resolve_precision(args.precision, device)
    if args.capture_video:  # MuJoCo reads it when first imported: render off-screen, no display
        os.environ.setdefault("MUJOCO_GL", "egl")
    eval_env = make_env(args.env_id, args.max_episode_steps)
    if args.capture_video:
        video_env = make_env(args.env_id, args.max_episode_steps, render_mode="rgb_array")
        envs.check_can_record(video_env)
    obs_space, action_space = eval_env.observation_space, eval_env.action_space
    if args.load_model is None:  # the logged data, read and checked whole before the run folder
        trajectories = envs.load_dataset(args.dataset, args.env_id)
        envs.check_dataset(
            trajectories, args.dataset, obs_space.shape, action_space.shape, args.env_id,
            action_space,
        )  # fmt: skip
        data, data_returns = (
            envs.transitions(trajectories, args.dataset),
            envs.dataset_returns(trajectories),
        )
        fingerprint = envs.dataset_fingerprint(trajectories)  # the run records which data
        del trajectories
        if args.batch_size > len(data["rewards"]):
            raise SystemExit(
                f"error: --batch-size {args.batch_size} is more than the dataset's "
                f"{len(data['rewards'])} transitions"
            )

    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)  # before the network: its initial weights are drawn from it
    torch.backends.cudnn.deterministic = args.torch_deterministic
    rng = sampling_rng(args.seed)
    agent = nn.ModuleDict(
        {
            "normalizer": Normalizer(obs_space),
            "actor": Actor(obs_space, action_space, args.hidden_sizes),
            "critic": TwinCritic(obs_space, action_space, args.hidden_sizes),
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

    if args.load_model is None:  # the data as the networks see it: normalised, tensors
        agent["normalizer"].fit(data["obs"])
        data = {key: torch.as_tensor(column, device=device) for key, column in data.items()}
        data["obs"], data["next_obs"] = (
            agent["normalizer"](data["obs"]),
            agent["normalizer"](data["next_obs"]),
        )

    def act(obs):  # the greedy policy, for the evaluations and the videos
        return greedy_action(
            agent["actor"], agent["normalizer"](torch.as_tensor(obs, device=device)), device
        )

    def q_value(obs, actions):  # the critic's ruler: its value of the greedy policy's actions
        with torch.inference_mode():
            obs, actions = (torch.as_tensor(x, device=device) for x in (obs, actions))
            return (
                agent["critic"](agent["normalizer"](obs), actions).min(dim=0).values.cpu().numpy()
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
    print(f"precision {precision} ({precision_reason})")
    if args.load_model is None:
        print(
            f"dataset {args.dataset}: {len(data_returns)} trajectories, {len(data['rewards'])} "
            f"transitions; trajectory returns mean {data_returns.mean():.1f}, median "
            f"{np.median(data_returns):.1f}, best {data_returns.max():.1f}; sha256:{fingerprint}"
        )
        writer.add_text("dataset", f"{args.dataset} sha256:{fingerprint}")  # eval_stats reads it
    elif args.dataset != Args.dataset or args.total_updates != Args.total_updates:
        print("note: --load-model evaluates the saved model: --dataset and --total-updates unread")
    hyperparameters = {**vars(args), "precision": f"{precision} ({precision_reason})"}
    writer.add_text(
        "hyperparameters",
        "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in hyperparameters.items()),
    )
    # TensorBoard's add_scalar takes about 50 us, as long as a tenth of an update, so scalars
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

    global_step, train_seconds = 0, 0.0  # global_step: the updates made
    # Ctrl-C, or a kill, stops the run at the end of this block with what was logged so far
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        # Training: the loop over updates, each on a minibatch of the dataset.
        # The target critics: lagging copies that the TD targets are read from, so a gradient
        # step does not move its own target (only target_agent's critics are read).
        target_agent = copy.deepcopy(agent)
        initial_alpha = 1.0 if args.autotune else args.alpha
        log_alpha = torch.tensor(  # alpha 0 (no entropy term): exp(-inf) is 0
            math.log(initial_alpha) if initial_alpha else -math.inf,
            device=device,
            requires_grad=args.autotune,
        )
        # fused: one kernel for all parameters rather than one per tensor
        optimizers = {
            "actor": torch.optim.Adam(agent["actor"].parameters(), lr=args.policy_lr, fused=True),
            "critic": torch.optim.Adam(agent["critic"].parameters(), lr=args.q_lr, fused=True),
        }
        if args.autotune:  # at the actor's rate, as CORL's
            optimizers["alpha"] = torch.optim.Adam([log_alpha], lr=args.policy_lr, fused=True)
        reported_progress = 0.0
        started = last_print = time.perf_counter()
        while args.load_model is None and global_step < args.total_updates:
            global_step += 1
            batch = sample(data, rng, args.batch_size)
            with torch.autocast(device.type, torch.bfloat16, enabled=precision == "bf16"):
                losses = cql_update(agent, target_agent, optimizers, log_alpha, batch, args)
            if global_step % LOG_EVERY == 0 or global_step == args.total_updates:
                scalars += [(tag, value.item(), global_step) for tag, value in losses.items()]

            progress = global_step / args.total_updates
            report = math.floor(10 * progress) > math.floor(10 * reported_progress) or progress >= 1
            evaluate_now = args.eval_interval and global_step % args.eval_interval == 0
            if report or evaluate_now or time.perf_counter() - started >= 5.0:
                train_seconds += time.perf_counter() - started
                sps = int(global_step / train_seconds)
                scalars.append(("charts/SPS", sps, global_step))
                if evaluate_now:
                    greedy = envs.evaluate(
                        eval_env, act, args.interval_eval_episodes, args.seed + 10_000, q_value,
                        args.gamma,
                    )  # fmt: skip
                    scalars.append(("charts/greedy_return", greedy["mean_return"], global_step))
                    score = envs.normalized_score(args.env_id, greedy["mean_return"])
                    if score is not None:
                        scalars.append(("charts/normalized_score", score, global_step))
                    if greedy["q_steps"]:  # the critic's estimate beside the return it predicts
                        scalars.append(("charts/q_estimate", greedy["q_estimate"], global_step))
                        scalars.append(("charts/q_true", greedy["q_true"], global_step))
                    scalars.append(("charts/train_seconds", train_seconds, global_step))
                if report or evaluate_now or time.perf_counter() - last_print >= 30.0:
                    reported_progress, last_print = progress, time.perf_counter()
                    greedy_text = (
                        f" greedy_return={greedy['mean_return']:.2f}" if evaluate_now else ""
                    )
                    print(
                        f"[{100 * progress:3.0f}%] global_step={global_step} "
                        f"qf_loss={losses['losses/qf_loss'].item():.3f} "
                        f"cql_penalty={losses['losses/cql_penalty'].item():.3f}{greedy_text} "
                        f"SPS={sps}"
                    )
                write_scalars()
                started = time.perf_counter()

        # Evaluation: the greedy policy, the actor's action without noise.
        evaluation = envs.evaluate(
            eval_env, act, args.eval_episodes, args.seed + 10_000, q_value, args.gamma
        )
        for episode, episode_return in enumerate(evaluation["returns"]):
            scalars.append(("eval/episodic_return", episode_return, episode))
            if (score := envs.normalized_score(args.env_id, episode_return)) is not None:
                scalars.append(("eval/normalized_score", score, episode))
        summary = {"eval_mean_return": evaluation["mean_return"]}
        if (score := envs.normalized_score(args.env_id, evaluation["mean_return"])) is not None:
            summary["eval_normalized_score"] = score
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
        elif q_value is not None:  # every episode cut by the time limit long before its end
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
    eval_env.close()
    if args.track:
        wandb.finish()
    summary.update(train_seconds=train_seconds, updates=global_step, precision=precision)
    pairs = [f"{k}={v:.4f}" if isinstance(v, float) else f"{k}={v}" for k, v in summary.items()]
    print("summary", *pairs, f"run_dir={run_dir}")
