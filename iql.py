"""IQL, implicit Q-learning (Kostrikov et al. 2021): td3_bc.py that never asks its critic
about an action the data did not take.

TD3+BC's critic bootstraps from Q(s', mu(s')), an action of the actor's, and the actor climbs
Q: both query actions outside the data. IQL learns a state value V(s) by expectile regression
on the target twins' min Q(s, a) at the dataset's own actions (expectile tau 0.7: an upper
expectile, a soft maximum over the actions the data took), bootstraps Q from
r + gamma V(s'), and extracts the policy by advantage-weighted regression: behaviour cloning
weighted by exp(beta (Q - V)), clipped at `max_weight`. No target actor, no smoothing noise,
no delay. Rewards are scaled by 1000 / (best - worst trajectory return), as CORL's, and the
scale is kept with the model. Born from td3_bc.py, its nearer neighbour: the dataset, the
normaliser, the evaluation and the conventions are the same lines.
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
    learning_rate: float = 3e-4
    """the learning rate of the Adam optimizers (the actor's decays to 0 on a cosine)"""
    expectile: float = 0.7
    """V's expectile of Q over the data's actions (0.5: the mean, SARSA; towards 1: the max)"""
    beta: float = 3.0
    """the inverse temperature of the actor's weights exp(beta (Q - V))"""
    max_weight: float = 100.0
    """the actor's weights are clipped to at most this"""
    gamma: float = 0.99
    """the discount factor gamma"""
    tau: float = 0.005
    """the target network update rate (1: a hard copy; the paper's 0.005, CORL's hopper 0.001)"""
    batch_size: int = 256
    """the batch size of samples from the dataset"""
    hidden_sizes: tuple[int, ...] = (256, 256)
    """units in each hidden layer of the actor, of each critic and of the value network"""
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
        "--learning-rate must be > 0": args.learning_rate <= 0,
        "--gamma must be in [0, 1]": not 0 <= args.gamma <= 1,
        "--tau must be in (0, 1]": not 0 < args.tau <= 1,
        "--expectile must be in (0, 1)": not 0 < args.expectile < 1,
        "--beta must be >= 0": args.beta < 0,
        "--max-weight must be > 0": args.max_weight <= 0,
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
        hidden = self.network[:-1](obs.float())
        return torch.tanh(in_fp32(self.network[-1], hidden)) * self.action_scale + self.action_bias


class TwinCritic(nn.Module):
    """Two Q(s, a) networks as one: each layer's weights stacked (2, in, out), so both critics
    take one batched matmul (baddbmm) a layer instead of two small ones. Each is initialised
    as nn.Linear would be, uniform in +-1/sqrt(in)."""

    def __init__(self, obs_space: gym.Space, action_space: gym.Space, hidden_sizes):
        super().__init__()
        sizes = [int(np.prod(obs_space.shape)) + action_space.shape[0], *hidden_sizes, 1]
        self.weights, self.biases = nn.ParameterList(), nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:], strict=True):
            bound = 1 / math.sqrt(fan_in)
            self.weights.append(
                nn.Parameter(torch.empty(2, fan_in, fan_out).uniform_(-bound, bound))
            )
            self.biases.append(nn.Parameter(torch.empty(2, 1, fan_out).uniform_(-bound, bound)))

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


class ValueNetwork(nn.Module):
    """V(s): a state's value, the expectile of Q(s, a) over the data's actions there."""

    def __init__(self, obs_space: gym.Space, hidden_sizes):
        super().__init__()
        in_features = int(np.prod(obs_space.shape))
        layers = []
        for size in hidden_sizes:
            layers += [nn.Linear(in_features, size), nn.ReLU()]
            in_features = size
        self.network = nn.Sequential(*layers, nn.Linear(in_features, 1))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return in_fp32(self.network[-1], self.network[:-1](obs.float())).squeeze(-1)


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
    """(obs - mean) / std with the dataset's mean and std (+1e-3, TD3+BC's), and the rewards'
    scale 1000 / (best - worst trajectory return): buffers, so that agent.pt keeps them and a
    reloaded policy sees what it was trained on (and its critic is read in the env's units)."""

    def __init__(self, obs_space: gym.Space):
        super().__init__()
        self.register_buffer("mean", torch.zeros(obs_space.shape))
        self.register_buffer("std", torch.ones(obs_space.shape))
        self.register_buffer("reward_scale", torch.ones(()))

    def fit(self, obs: np.ndarray, returns: np.ndarray) -> None:
        self.mean.copy_(torch.as_tensor(obs.mean(axis=0)))
        self.std.copy_(torch.as_tensor(obs.std(axis=0) + 1e-3))
        spread = returns.max() - returns.min()  # equal returns: no spread to scale by
        self.reward_scale.fill_(1000 / spread if spread > 0 else 1.0)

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


def expectile_loss(differences: torch.Tensor, expectile: float) -> torch.Tensor:
    """mean |expectile - 1(u < 0)| u^2 of u = Q - V: an asymmetric square, so V is pulled up by
    expectile and down by 1 - expectile; 0.5 is half the mean squared error."""
    weights = torch.where(differences < 0, 1 - expectile, expectile)
    return (weights * differences**2).mean()


def advantage_weights(advantages: torch.Tensor, args: Args) -> torch.Tensor:
    """exp(beta A), clipped at max_weight: where the data's action beat V, clone it harder."""
    return torch.exp(args.beta * advantages).clamp(max=args.max_weight)


def iql_update(agent, target_agent, optimizers: dict, batch: dict, args: Args) -> dict:
    """One step each of V, of the twin critics and of the actor, and the target critics'
    Polyak step, on a minibatch of tensors; every value is read at the data's actions."""
    with torch.no_grad():  # regression labels: no gradient flows into them
        q_data = target_agent["critic"](batch["obs"], batch["actions"]).min(0).values
        next_values = agent["value"](batch["next_obs"])
        targets = td_target(batch["rewards"], next_values, batch["terminations"], args.gamma)
    advantages = q_data - agent["value"](batch["obs"])
    value_loss = expectile_loss(advantages, args.expectile)
    optimizers["value"].zero_grad()
    value_loss.backward()
    optimizers["value"].step()

    q_values = agent["critic"](batch["obs"], batch["actions"])
    qf_losses = ((q_values - targets) ** 2).mean(dim=1)  # each critic's own MSE
    optimizers["critic"].zero_grad()
    qf_losses.sum().backward()
    optimizers["critic"].step()
    update_target(target_agent["critic"], agent["critic"], args.tau)

    # advantage-weighted regression: a deterministic actor's weighted squared error
    weights = advantage_weights(advantages.detach(), args)
    squared_errors = ((agent["actor"](batch["obs"]) - batch["actions"]) ** 2).sum(dim=1)
    actor_loss = (weights * squared_errors).mean()
    optimizers["actor"].zero_grad()
    actor_loss.backward()
    optimizers["actor"].step()

    q_means, qf_losses = q_values.detach().mean(dim=1), qf_losses.detach()
    losses = {"losses/qf1_values": q_means[0], "losses/qf2_values": q_means[1]}
    losses |= {"losses/qf1_loss": qf_losses[0], "losses/qf2_loss": qf_losses[1]}
    losses["losses/qf_loss"] = qf_losses.mean()
    losses["losses/value_loss"], losses["losses/actor_loss"] = (
        value_loss.detach(),
        actor_loss.detach(),
    )
    losses["losses/advantage_weight"] = weights.mean()
    return losses


def update_target(target_network: nn.Module, network: nn.Module, tau: float) -> None:
    """Polyak averaging, target <- tau * online + (1 - tau) * target; tau = 1 copies exactly.
    One fused lerp over every tensor: no Python loop per parameter."""
    with torch.no_grad():
        torch._foreach_lerp_(list(target_network.parameters()), list(network.parameters()), tau)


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
            "value": ValueNetwork(obs_space, args.hidden_sizes),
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
        agent["normalizer"].fit(data["obs"], data_returns)
        data = {key: torch.as_tensor(column, device=device) for key, column in data.items()}
        data["rewards"] = data["rewards"] * agent["normalizer"].reward_scale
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
            q_values = agent["critic"](agent["normalizer"](obs), actions).min(dim=0).values
            return (q_values / agent["normalizer"].reward_scale).cpu().numpy()  # env's units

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
        # The target critics: lagging copies that V's targets are read from, so a gradient
        # step does not move its own target (only target_agent's critics are read).
        target_agent = copy.deepcopy(agent)
        # fused: one kernel for all parameters rather than one per tensor
        optimizers = {
            name: torch.optim.Adam(agent[name].parameters(), lr=args.learning_rate, fused=True)
            for name in ("actor", "critic", "value")
        }
        actor_schedule = torch.optim.lr_scheduler.CosineAnnealingLR(
            optimizers["actor"], args.total_updates
        )
        reported_progress = 0.0
        started = last_print = time.perf_counter()
        while args.load_model is None and global_step < args.total_updates:
            global_step += 1
            batch = sample(data, rng, args.batch_size)
            with torch.autocast(device.type, torch.bfloat16, enabled=precision == "bf16"):
                losses = iql_update(agent, target_agent, optimizers, batch, args)
            actor_schedule.step()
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
                        f"value_loss={losses['losses/value_loss'].item():.3f}{greedy_text} "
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
