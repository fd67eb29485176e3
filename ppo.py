"""Proximal Policy Optimization (PPO, Schulman et al. 2017): A2C that reuses each batch.

Each update collects `episodes_per_batch` whole episodes with the current policy, as a2c.py
does, then takes `update_epochs` passes over them in `num_minibatches` shuffled minibatches.
Reusing samples of an older policy is safe because the clipped surrogate
-mean(min(r_t A_t, clip(r_t, 1 - eps, 1 + eps) A_t)), r_t = pi(a_t | s_t) / pi_old(a_t | s_t),
gives no gradient for moving r_t further than eps in the direction A_t rewards. A_t is GAE(lambda)
on a critic with a network of its own; the rest are the details of Huang et al. 2022 ("The 37
Implementation Details of PPO") as CleanRL's ppo.py has them: advantages normalised per
minibatch, an optionally clipped value loss, an entropy bonus, global gradient clipping, the
learning rate annealed to 0 and an optional `target_kl` early stop. A time-limit cut is not a
terminal state: GAE bootstraps from V of the real last observation (CleanRL's ppo.py does not).
Whole episodes, not CleanRL's `num_steps` per env: the rollout stays a2c.py's (the diff shows
only the two arrays GAE needs), no episode is cut where a batch ends, so the only bootstrap is
at the env's own time limit, and the batch grows as episodes lengthen, which gives the many
gradient steps of a good policy more data (CartPole-v1: 500 on five of five seeds).
Discrete observations are one-hot encoded, Box observations used as float vectors; actions
must be Discrete. Rollouts step `num_envs` environments at once through Gymnasium's vector API.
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
    total_episodes: int | None = 2000
    """training episodes (the run ends with whichever budget runs out first)"""
    total_timesteps: int | None = None
    """training environment steps (the run ends with whichever budget runs out first)"""
    episodes_per_batch: int = 20
    """whole episodes collected for each update"""
    num_envs: int = 10
    """environments stepped in parallel while collecting a batch"""
    learning_rate: float = 3e-3
    """the learning rate of the Adam optimizer (its start, with --anneal-lr)"""
    anneal_lr: bool = True
    """Toggle learning rate annealing (linear to 0 over the budget that ends the run)"""
    gamma: float = 0.99
    """the discount factor gamma"""
    gae_lambda: float = 0.95
    """the lambda for the general advantage estimation"""
    update_epochs: int = 4
    """the K epochs to update the policy"""
    num_minibatches: int = 2
    """the number of mini-batches"""
    norm_adv: bool = True
    """Toggles advantages normalization"""
    clip_coef: float = 0.2
    """the surrogate clipping coefficient"""
    clip_vloss: bool = False
    """clip the value loss as CleanRL does (off: on returns near 100 it holds V back)"""
    target_kl: float | None = None
    """the target KL divergence threshold: stop the update's epochs once approx_kl exceeds it"""
    hidden_size: int = 128
    """units in the hidden layer (the actor's, and the critic's own)"""
    max_grad_norm: float = 0.5
    """the maximum norm for the gradient clipping"""
    value_coef: float = 0.5
    """coefficient of the value function loss"""
    entropy_coef: float = 0.01
    """coefficient of the entropy bonus"""
    eval_episodes: int = 200
    """number of greedy evaluation episodes after training"""
    eval_interval: int = 0
    """run a short greedy evaluation every this many environment steps (0: only after training)"""
    interval_eval_episodes: int = 10
    """episodes in each of those short greedy evaluations"""
    save_model: bool = False
    """whether to save the network's state_dict (agent.pt) into the run folder"""
    load_model: str | None = None
    """path of a saved agent.pt to evaluate, instead of training"""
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
        "--num-envs must be <= --episodes-per-batch: an env with no episode of the batch idles": (
            args.num_envs > args.episodes_per_batch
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
    if all(math.isfinite(v) for v in vars(args).values() if isinstance(v, float)):  # nan passes all
        problems += [message for message, bad in checks.items() if bad]
    if problems:
        raise SystemExit("error: " + "; ".join(problems))


def make_envs(env_id: str, num_envs: int) -> gym.vector.VectorEnv:
    discrete_or_box = gym.spaces.Discrete | gym.spaces.Box
    return envs.make(env_id, num_envs, observations=discrete_or_box, actions=gym.spaces.Discrete)


class Agent(nn.Module):
    def __init__(self, obs_space: gym.Space, num_actions: int, hidden_size: int):
        super().__init__()
        # A Discrete observation is one-hot encoded; a Box one is flattened to a float vector.
        self.num_states = obs_space.n if isinstance(obs_space, gym.spaces.Discrete) else None
        in_features = self.num_states or int(np.prod(obs_space.shape))
        self.trunk = nn.Sequential(nn.Linear(in_features, hidden_size), nn.ReLU())
        self.actor = nn.Linear(hidden_size, num_actions)
        # The critic has a network of its own (CleanRL's choice): GAE bootstraps from V, so V
        # is in the reward's units, and in a shared trunk their scale would swamp the actor.
        critic_layers = [nn.Linear(in_features, hidden_size), nn.ReLU(), nn.Linear(hidden_size, 1)]
        self.critic = nn.Sequential(*critic_layers)

    def encode(self, obs: torch.Tensor) -> torch.Tensor:
        if self.num_states is not None:
            return F.one_hot(obs.long(), self.num_states).float()
        return obs.float().flatten(1)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        features = self.encode(obs)
        return self.actor(self.trunk(features)), self.critic(features).squeeze(-1)

    def action_probs(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor(self.trunk(self.encode(obs))).softmax(dim=-1)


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


def action_table(agent: Agent, obs, device: torch.device, greedy: bool) -> np.ndarray:
    """The policy at each of `obs`: the greedy action, or the cumulative action probabilities
    that `sample_actions` draws from."""
    with torch.inference_mode():
        probs = agent.action_probs(torch.as_tensor(obs, device=device)).cpu().numpy()
    if greedy:
        return probs.argmax(axis=1)
    cdf = probs.cumsum(axis=1)
    cdf[:, -1] = 1.0  # float32 round-off must leave no gap below 1
    return cdf


def sample_actions(cdf: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Inverse CDF, one uniform draw u a row: the first action whose cumulative probability > u."""
    return (cdf > rng.random((len(cdf), 1))).argmax(axis=1)


def collect_episodes(
    vector_env, agent, device, num_episodes: int, rng, greedy=False, max_steps=math.inf
) -> dict:
    """Run `num_episodes` whole episodes from a reset, with the agent's policy sampled
    with `rng`, or greedy. Returns per-step arrays of shape (steps, num_envs): obs, actions,
    rewards, next_obs, terminations (a terminal state reached), dones (last step of an episode,
    terminated or truncated) and valid (a real sample), plus each episode's return, length,
    success and end step (the number of samples in the batch when it ended).
    Fewer where the batch reaches `max_steps` samples (the budget left) first: an env whose
    episode ends then starts no other, each finishes the one it is in.
    """
    obs_space, num_envs = vector_env.single_observation_space, vector_env.num_envs
    # The policy does not change while a batch is collected: for Discrete observations every
    # state goes through the network once, then a step is a lookup; Box ones take a forward pass.
    discrete = isinstance(obs_space, gym.spaces.Discrete)
    table = action_table(agent, np.arange(obs_space.n), device, greedy) if discrete else None
    # Each env runs a share of the episodes fixed before any starts, and every episode started
    # is finished: keeping whichever episodes finish first would over-sample the short ones.
    remaining = num_episodes // num_envs + (np.arange(num_envs) < num_episodes % num_envs)
    active, samples = remaining > 0, 0
    # The step after an episode ends only restarts that env (Gymnasium's next-step
    # autoreset): its action is ignored, so it is no sample.
    fresh = np.ones(num_envs, dtype=bool)
    obs, _ = vector_env.reset()
    steps, successes = [], []
    while active.any():
        policy = action_table(agent, obs, device, greedy) if table is None else table[obs]
        actions = policy if greedy else sample_actions(policy, rng)
        next_obs, rewards, terminations, truncations, infos = vector_env.step(actions)
        valid = active & fresh
        ended = terminations | truncations
        dones = ended & valid
        samples += np.count_nonzero(valid)
        # next_obs is the real last observation of an episode: the reset comes a step later.
        steps.append((obs, actions, rewards, next_obs, terminations & valid, dones, valid))
        if "is_success" in infos:
            successes.append(infos["is_success"])
        if dones.any():  # envs done with their share idle till the end
            remaining -= dones
            if samples >= max_steps:  # nor does any once the budget is spent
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
    logits, values = agent(obs)
    log_pi = logits.log_softmax(dim=-1)  # log pi(. | s); torch's Categorical costs a third more
    log_probs = log_pi.gather(1, actions.long()[:, None]).squeeze(1)
    entropy = -(log_pi.exp() * log_pi).sum(dim=-1).mean()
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
    vector_env = make_envs(args.env_id, args.num_envs)
    eval_env = make_envs(args.env_id, args.num_envs)
    if args.capture_video:
        video_env = envs.make(args.env_id, render_mode="rgb_array")
        envs.check_can_record(video_env)
    obs_space, num_actions = vector_env.single_observation_space, vector_env.single_action_space.n

    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)  # before the network: its initial weights are drawn from it
    torch.backends.cudnn.deterministic = args.torch_deterministic
    vector_env.reset(seed=args.seed)
    eval_seed = args.seed + 10_000  # evaluation never replays a training seed
    rng = sampling_rng(args.seed)
    agent = Agent(obs_space, num_actions, args.hidden_size).to(device)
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
    # The vector env hides its sub-envs' transition model; one single env of the id exposes it.
    ruler = envs.exact_ruler(envs.make(args.env_id))  # None where the env exposes no model

    def act(obs):  # the greedy policy at one observation, for the videos
        return int(action_table(agent, np.array([obs]), device, greedy=True)[0])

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

    episode, global_step, train_seconds, regret = 0, 0, 0.0, 0.0
    # Ctrl-C, or a kill, stops the run at the end of this block with what was logged so far
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        # Training: the loop over updates, each on a batch of whole episodes.
        # fused: one kernel for all parameters rather than one per tensor, a fifth of an update here
        optimizer = torch.optim.Adam(agent.parameters(), lr=args.learning_rate, fused=True)
        recent_returns = deque(maxlen=100)  # for the progress line; memory stays flat
        progress, reported_progress, evaluations = 0.0, 0.0, 0
        started = last_print = time.perf_counter()
        while args.load_model is None and progress < 1:
            # the last batch holds only the episodes left (min with inf: an int all the same),
            # and starts none once the steps left are spent: it overshoots by its last ones only
            num_episodes = min(args.episodes_per_batch, (args.total_episodes or math.inf) - episode)
            steps_left = (args.total_timesteps or math.inf) - global_step
            batch = collect_episodes(
                vector_env, agent, device, num_episodes, rng, max_steps=steps_left
            )
            if args.anneal_lr:  # linearly to 0 over the budget that ends the run first
                optimizer.param_groups[0]["lr"] = (1 - progress) * args.learning_rate
            valid = batch["valid"]
            with torch.no_grad():  # pi_old and V_old: the network as it collected the batch
                logits, values = agent(torch.as_tensor(batch["obs"]).flatten(0, 1).to(device))
                _, next_values = agent(torch.as_tensor(batch["next_obs"]).flatten(0, 1).to(device))
            advantages = generalized_advantages(
                batch["rewards"], values.view(valid.shape).cpu().numpy(),
                next_values.view(valid.shape).cpu().numpy(), batch["terminations"], batch["dones"],
                args.gamma, args.gae_lambda,
            )[valid]  # fmt: skip
            obs = torch.as_tensor(batch["obs"][valid], device=device)
            actions = torch.as_tensor(batch["actions"][valid], device=device)
            is_sample = torch.as_tensor(valid.ravel(), device=device)
            old_log_pi = logits[is_sample].log_softmax(-1)  # log pi_old(. | s)
            old_log_probs = old_log_pi.gather(1, actions.long()[:, None])[:, 0]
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

            end_steps = global_step + batch["episode_end_steps"]
            for i in np.argsort(end_steps, kind="stable"):  # each episode at the step it ended
                episode, step = episode + 1, end_steps[i]
                episode_return = batch["episode_returns"][i]
                recent_returns.append(episode_return)
                if ruler:  # what the episodes so far fell short of the optimum
                    regret += ruler.optimum - episode_return
                if logs_episode(episode):
                    scalars.append(("charts/episodic_return", episode_return, step))
                    scalars.append(("charts/episodic_length", batch["episode_lengths"][i], step))
                    if ruler:
                        scalars.append(("charts/regret", regret, step))
            global_step += int(valid.sum())
            scalars += [(tag, value, global_step) for tag, value in losses.items()]

            progress = budget_spent(episode, global_step, args)
            report = math.floor(10 * progress) > math.floor(10 * reported_progress) or progress >= 1
            evaluate_now = args.eval_interval and global_step // args.eval_interval > evaluations
            if report or evaluate_now or time.perf_counter() - started >= 5.0:
                train_seconds += time.perf_counter() - started
                sps = int(global_step / train_seconds)
                scalars.append(("charts/SPS", sps, global_step))
                if ruler and (report or evaluate_now):  # a learning curve free of evaluation noise
                    greedy = action_table(agent, np.arange(obs_space.n), device, greedy=True)
                    scalars.append(
                        ("charts/expected_return", ruler.expected_return(greedy), global_step)
                    )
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

        # Evaluation: the greedy policy, exactly where the env has a model (in milliseconds,
        # so it comes first), then sampled.
        if ruler:
            with torch.inference_mode():  # pi(a | s) in every state
                probs = agent.action_probs(torch.arange(obs_space.n, device=device)).cpu().numpy()
            expected_return = ruler.expected_return(probs.argmax(axis=1))
            stochastic = ruler.expected_return(probs)
            scalars.append(("eval/expected_return", expected_return, global_step))
            scalars.append(("eval/expected_return_stochastic", stochastic, global_step))
            scalars.append(("eval/optimal_return", ruler.optimum, global_step))
            print(
                f"exact expected return over {ruler.horizon} steps: greedy policy "
                f"{expected_return:.3f}, sampling policy {stochastic:.3f}, "
                f"optimum {ruler.optimum:.3f}"
            )
        evaluation = evaluate(eval_env, agent, device, args.eval_episodes, eval_seed)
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
    vector_env.close()
    eval_env.close()
    if args.track:
        wandb.finish()
    summary.update(train_seconds=train_seconds, env_steps=global_step)
    pairs = [f"{k}={v:.4f}" if isinstance(v, float) else f"{k}={v}" for k, v in summary.items()]
    print("summary", *pairs, f"run_dir={run_dir}")
