"""Deep Q-learning (DQN, Mnih et al. 2015): Q-learning with a neural network for the table.

A network Q(s, .) regresses on the target r + gamma * max_a' Q_target(s', a'), with the target
r alone past a terminal state. Two tricks keep it stable: transitions go into a replay buffer
and are learned from in random minibatches, and the target comes from a copy of the network
that follows it only every `target_network_frequency` steps (or slowly, by Polyak averaging
with `tau`). Epsilon decays linearly over environment steps from `start_e` to `end_e`.
Discrete observations are one-hot encoded, Box observations used as float vectors; actions
must be Discrete. Where the env exposes its transition model `P`, the greedy policy's exact
expected return is computed beside the optimum.
"""

import io
import math
import os
import random
import time
from collections import deque
from dataclasses import dataclass
from typing import Annotated, Literal

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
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
    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=True`"""
    cuda: bool = True
    """if toggled, use CUDA when it is available"""
    env_id: str = "WindyGrid-v0"
    """the id of the environment (Discrete actions; Discrete or Box observations)"""
    total_timesteps: int = 30_000
    """total environment steps of training"""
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
    batch_size: int = 64
    """the batch size of samples from the replay memory"""
    start_e: float = 1.0
    """the starting epsilon for exploration"""
    end_e: float = 0.05
    """the epsilon that exploration decays towards"""
    exploration_fraction: float = 0.5
    """the fraction of `total_timesteps` it takes from start_e to go end_e"""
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
            (args.total_timesteps < 1, "--total-timesteps must be at least 1"),
            (args.learning_rate <= 0, "--learning-rate must be > 0"),
            (args.buffer_size < 1, "--buffer-size must be at least 1"),
            (not 0 <= args.gamma <= 1, "--gamma must be in [0, 1]"),
            (not 0 < args.tau <= 1, "--tau must be in (0, 1]"),
            (args.target_network_frequency < 1, "--target-network-frequency must be at least 1"),
            (args.batch_size < 1, "--batch-size must be at least 1"),
            (not 0 <= args.end_e <= args.start_e <= 1, "need 0 <= --end-e <= --start-e <= 1"),
            (not 0 < args.exploration_fraction <= 1, "--exploration-fraction must be in (0, 1]"),
            (args.learning_starts < 0, "--learning-starts must be >= 0"),
            (args.train_frequency < 1, "--train-frequency must be at least 1"),
            (args.gradient_steps < 1, "--gradient-steps must be at least 1"),
            (
                not args.hidden_sizes or min(args.hidden_sizes) < 1,
                "--hidden-sizes needs at least one layer, each of at least 1 unit",
            ),
            (args.max_grad_norm <= 0, "--max-grad-norm must be > 0"),
            (args.eval_episodes < 1, "--eval-episodes must be at least 1"),
            (args.video_episodes < 1, "--video-episodes must be at least 1"),
            (args.eval_interval < 0, "--eval-interval must be >= 0"),
            (args.interval_eval_episodes < 1, "--interval-eval-episodes must be at least 1"),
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
        isinstance(env.observation_space, gym.spaces.Discrete | gym.spaces.Box)
        and isinstance(env.action_space, gym.spaces.Discrete)
    ):
        raise SystemExit(
            f"error: DQN needs Discrete or Box observations and Discrete actions; {env_id} has "
            f"{env.observation_space} observations and {env.action_space} actions"
        )
    return env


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


def load_q_network(q_network: QNetwork, path: str, device: torch.device) -> None:
    """Load a state_dict saved by `--save-model` into `q_network`; any other file is one line."""
    try:
        # weights_only: unpickling arbitrary objects could run arbitrary code
        state = torch.load(path, map_location=device, weights_only=True)
    except Exception as error:  # foreign bytes fail in many ways: UnpicklingError, KeyError, ...
        raise SystemExit(
            f"error: cannot load {path}: not a state dict saved with --save-model "
            f"({type(error).__name__})"
        ) from None
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise SystemExit(
            f"error: cannot load {path}: it holds a {type(state).__name__}, not a state dict "
            f"saved with --save-model"
        )
    expected = q_network.state_dict()
    for name in [*expected, *state]:
        if name not in state or name not in expected:
            where = "is missing from the file" if name not in state else "is not in this QNetwork"
            raise SystemExit(f"error: cannot load {path}: weight {name} {where}")
        if state[name].shape != expected[name].shape:
            raise SystemExit(
                f"error: cannot load {path}: weight {name} has shape {tuple(state[name].shape)} "
                f"in the file and {tuple(expected[name].shape)} in this QNetwork"
            )
    q_network.load_state_dict(state)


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


def epsilon_at(step: int, args: Args) -> float:
    duration = args.exploration_fraction * args.total_timesteps
    return max(args.end_e, args.start_e + (args.end_e - args.start_e) * step / duration)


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


def greedy_action(q_network: QNetwork, obs, device: torch.device) -> int:
    with torch.inference_mode():
        return int(q_network(torch.as_tensor(obs, device=device)[None]).argmax())


def q_table_of(q_network: QNetwork, num_states: int, device: torch.device) -> np.ndarray:
    """The network read back as a table: Q(s, a) for every state of a Discrete space."""
    with torch.inference_mode():
        return q_network(torch.arange(num_states, device=device)).cpu().numpy()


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


def evaluate(env: gym.Env, q_network: QNetwork, episodes: int, seed: int, device: torch.device):
    """Run the greedy policy; return episodic returns, lengths and successes (None if unknown)."""
    returns, lengths, successes = [], [], []
    for episode in range(episodes):
        obs, info = env.reset(seed=seed if episode == 0 else None)
        episode_return, length, done = 0.0, 0, False
        while not done:
            action = greedy_action(q_network, obs, device)
            obs, reward, terminated, truncated, info = env.step(action)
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


def visited_states(buffer: ReplayBuffer, num_states: int) -> np.ndarray:
    """The states the agent acted from, as far as the replay buffer still holds them.

    Off them the network's values are extrapolation: nothing was ever learned there.
    """
    return np.bincount(buffer.obs[: buffer.size], minlength=num_states) > 0


def value_heatmap(grid: envs.WindyGrid, q_table: np.ndarray, visited: np.ndarray) -> Figure:
    """V(s) = max_a Q(s, a) as a heatmap, the greedy action in every visited open cell."""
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
    torch.set_num_threads(1)  # the networks are tiny: extra threads cost more than they give
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    env = make_env(args.env_id, args.max_episode_steps)
    eval_env = make_env(args.env_id, args.max_episode_steps)
    if args.capture_video:
        video_env = make_env(args.env_id, args.max_episode_steps, render_mode="rgb_array")
        check_can_record(video_env)
    obs_space, num_actions = env.observation_space, env.action_space.n

    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)  # before the network: its initial weights are drawn from it
    torch.backends.cudnn.deterministic = args.torch_deterministic
    rng = sampling_rng(args.seed)
    q_network = QNetwork(obs_space, num_actions, args.hidden_sizes).to(device)
    if args.load_model is not None:
        load_q_network(q_network, args.load_model, device)
    has_model = hasattr(env.unwrapped, "P") and isinstance(obs_space, gym.spaces.Discrete)
    if has_model:
        horizon = env.spec.max_episode_steps
        optimum = exact_expected_return(env, horizon)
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

    # The target network: a lagging copy of the Q-network that the TD targets are read from,
    # so a gradient step does not move its own target.
    target_network = QNetwork(obs_space, num_actions, args.hidden_sizes).to(device)
    target_network.load_state_dict(q_network.state_dict())
    # fused: one kernel for all parameters rather than one per tensor
    optimizer = torch.optim.Adam(q_network.parameters(), lr=args.learning_rate, fused=True)
    buffer = ReplayBuffer(args.buffer_size, obs_space)
    global_step, train_seconds, regret = 0, 0.0, 0.0
    if args.load_model is None:
        # TensorBoard's pure-Python writer costs about 25 us a scalar, so scalars are buffered
        # and written outside the timed loop: at each progress report, and at least every few
        # seconds, so that a killed run keeps all but its last seconds.
        pending_logs, pending_losses, recent_returns = [], [], deque(maxlen=100)
        report_every = max(1, args.total_timesteps // 10)
        obs, _ = env.reset()
        current_return, current_length = 0.0, 0
        started = time.perf_counter()
        for global_step in range(1, args.total_timesteps + 1):
            epsilon = epsilon_at(global_step, args)
            if random.random() < epsilon:
                action = random.randrange(num_actions)
            else:
                action = greedy_action(q_network, obs, device)
            next_obs, reward, terminated, truncated, _ = env.step(action)
            buffer.add(obs, action, reward, next_obs, terminated)
            current_return, current_length = current_return + reward, current_length + 1
            obs = next_obs
            if terminated or truncated:
                pending_logs.append((global_step, current_return, current_length, epsilon))
                recent_returns.append(current_return)
                # one env, reset here: no vector-env autoreset step ever enters the buffer
                obs, _ = env.reset()
                current_return, current_length = 0.0, 0

            if global_step > args.learning_starts:
                if global_step % args.train_frequency == 0:
                    # all of this training's minibatches in one draw, moved to torch at once
                    sampled = buffer.sample(rng, args.gradient_steps, args.batch_size)
                    sampled = {k: torch.as_tensor(v, device=device) for k, v in sampled.items()}
                    for i in range(args.gradient_steps):
                        batch = {k: v[i] for k, v in sampled.items()}
                        td_loss, q_values = dqn_update(
                            q_network, target_network, optimizer, batch, args
                        )
                    # a point every 100 steps (the one training inside each 100-step window),
                    # or at every training when they are further apart
                    if global_step % max(100, args.train_frequency) < args.train_frequency:
                        pending_losses.append((global_step, td_loss, q_values))
                if global_step % args.target_network_frequency == 0:
                    update_target(target_network, q_network, args.tau)

            report = global_step % report_every == 0 or global_step == args.total_timesteps
            is_eval_step = args.eval_interval > 0 and global_step % args.eval_interval == 0
            if report or is_eval_step or time.perf_counter() - started >= 5.0:
                train_seconds += time.perf_counter() - started
                for step, episode_return, length, epsilon in pending_logs:
                    writer.add_scalar("charts/episodic_return", episode_return, step)
                    writer.add_scalar("charts/episodic_length", length, step)
                    writer.add_scalar("charts/epsilon", epsilon, step)
                    if has_model:  # what the episodes so far fell short of the optimum
                        regret += optimum - episode_return
                        writer.add_scalar("charts/regret", regret, step)
                for step, td_loss, q_values in pending_losses:
                    writer.add_scalar("losses/td_loss", td_loss.item(), step)
                    writer.add_scalar("losses/q_values", q_values.item(), step)
                writer.add_scalar("charts/SPS", int(global_step / train_seconds), global_step)
                if has_model and (report or is_eval_step):  # a learning curve free of noise
                    q_table = q_table_of(q_network, obs_space.n, device)
                    greedy_table = np.eye(num_actions)[q_table.argmax(axis=1)]
                    expected_return = exact_expected_return(env, horizon, greedy_table)
                    writer.add_scalar("charts/expected_return", expected_return, global_step)
                if is_eval_step:
                    greedy_returns, _, _ = evaluate(
                        eval_env, q_network, args.interval_eval_episodes, args.seed + 10_000, device
                    )
                    writer.add_scalar("charts/greedy_return", greedy_returns.mean(), global_step)
                    writer.add_scalar("charts/train_seconds", train_seconds, global_step)
                if report:
                    print(
                        f"global_step={global_step}/{args.total_timesteps} "
                        f"mean_return={np.mean(recent_returns or [np.nan]):.2f} "
                        f"epsilon={epsilon_at(global_step, args):.3f} "
                        f"SPS={int(global_step / train_seconds)}"
                    )
                pending_logs.clear()
                pending_losses.clear()
                writer.flush()  # the writer's thread would otherwise compete with the timed loop
                started = time.perf_counter()
    returns, lengths, successes = evaluate(
        eval_env, q_network, args.eval_episodes, args.seed + 10_000, device
    )
    for episode, episode_return in enumerate(returns):
        writer.add_scalar("eval/episodic_return", episode_return, episode)
    summary = {"eval_mean_return": float(np.mean(returns))}
    if successes is not None:
        summary["eval_success_rate"] = float(np.mean(successes))
        writer.add_scalar("eval/success_rate", summary["eval_success_rate"], global_step)
    if isinstance(obs_space, gym.spaces.Discrete):
        q_table = q_table_of(q_network, obs_space.n, device)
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
        # A saved network carries no record of the states it was trained on.
        visited = visited_states(buffer, grid.size**2) | (args.load_model is not None)
        arrows = {
            s: envs.ARROWS[a] if visited[s] else "?" for s, a in enumerate(q_table.argmax(axis=1))
        }
        for s in [grid.goal_state, *grid.lava_states]:
            del arrows[s]
        print("greedy policy (?: never visited):\n" + envs.grid_text(grid, arrows))
        figure = value_heatmap(grid, q_table, visited)
        figure.savefig(os.path.join(run_dir, "value_heatmap.png"), dpi=100)
        writer.add_figure("eval/value_heatmap", figure, global_step)
    if args.capture_video:
        videos = record_videos(
            video_env, lambda obs: greedy_action(q_network, obs, device),
            os.path.join(run_dir, "videos"), args.video_episodes, args.seed + 10_000,
        )  # fmt: skip
        fps = video_env.metadata.get("render_fps", 30)
        for episode, (_, frames) in enumerate(videos):
            add_video(writer, "eval/video", frames, episode, fps)
        if args.track:
            wandb.log({"eval/video": [wandb.Video(path, format="mp4") for path, _ in videos]})
        print(f"{len(videos)} videos in {os.path.join(run_dir, 'videos')}")
    if args.save_model:
        torch.save(q_network.state_dict(), os.path.join(run_dir, "q_network.pt"))
        print(f"model saved to {os.path.join(run_dir, 'q_network.pt')}")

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
