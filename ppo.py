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

import io
import math
import os
import random
import time
from collections import deque
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro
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
    total_episodes: int = 2000
    """number of training episodes"""
    total_timesteps: int | None = None
    """also stop after the update that reaches this many environment steps"""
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
    """run a short greedy evaluation every this many updates (0: only after training)"""
    interval_eval_episodes: int = 10
    """episodes in each of those short greedy evaluations"""
    save_model: bool = False
    """whether to save the network's state_dict (agent.pt) into the run folder"""
    load_model: str | None = None
    """path of a saved agent.pt to evaluate, instead of training"""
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
            (args.total_timesteps is not None and args.total_timesteps < 1,
             "--total-timesteps must be at least 1"),
            (args.episodes_per_batch < 1, "--episodes-per-batch must be at least 1"),
            (args.num_envs < 1, "--num-envs must be at least 1"),
            (args.learning_rate <= 0, "--learning-rate must be > 0"),
            (not 0 <= args.gamma <= 1, "--gamma must be in [0, 1]"),
            (not 0 <= args.gae_lambda <= 1, "--gae-lambda must be in [0, 1]"),
            (args.update_epochs < 1, "--update-epochs must be at least 1"),
            (args.num_minibatches < 1, "--num-minibatches must be at least 1"),
            (args.clip_coef <= 0, "--clip-coef must be > 0"),
            (args.target_kl is not None and args.target_kl <= 0, "--target-kl must be > 0"),
            (args.hidden_size < 1, "--hidden-size must be at least 1"),
            (args.max_grad_norm <= 0, "--max-grad-norm must be > 0"),
            (args.value_coef < 0, "--value-coef must be >= 0"),
            (args.entropy_coef < 0, "--entropy-coef must be >= 0"),
            (args.eval_episodes < 1, "--eval-episodes must be at least 1"),
            (args.eval_interval < 0, "--eval-interval must be >= 0"),
            (args.interval_eval_episodes < 1, "--interval-eval-episodes must be at least 1"),
            (args.video_episodes < 1, "--video-episodes must be at least 1"),
            (args.load_model is not None and not os.path.isfile(str(args.load_model)),
             f"--load-model: no such file {args.load_model}"),
        ]
        if bad
    ]  # fmt: skip
    if problems:
        raise SystemExit("error: " + "; ".join(problems))


def make_envs(env_id: str, num_envs: int) -> gym.vector.VectorEnv:
    vector_env = envs.make(env_id, num_envs=num_envs)
    obs_space, action_space = vector_env.single_observation_space, vector_env.single_action_space
    if not (
        isinstance(action_space, gym.spaces.Discrete)
        and isinstance(obs_space, gym.spaces.Discrete | gym.spaces.Box)
    ):
        raise SystemExit(
            f"error: this script needs Discrete actions and Discrete or Box observations; "
            f"{env_id} has {action_space} actions and {obs_space} observations"
        )
    return vector_env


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


def load_agent(agent: Agent, path: str, device: torch.device) -> None:
    """Load a state_dict saved by `--save-model` into `agent`; any other file is one error line."""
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
    expected = agent.state_dict()
    for name in [*expected, *state]:
        if name not in state or name not in expected:
            where = "is missing from the file" if name not in state else "is not in this Agent"
            raise SystemExit(f"error: cannot load {path}: weight {name} {where}")
        if state[name].shape != expected[name].shape:
            raise SystemExit(
                f"error: cannot load {path}: weight {name} has shape {tuple(state[name].shape)} "
                f"in the file and {tuple(expected[name].shape)} in this Agent"
            )
    agent.load_state_dict(state)


def rollout_policy(agent: Agent, obs_space: gym.Space, device: torch.device, greedy=False):
    """The current policy as a NumPy function for rollouts: (observations, rng) -> actions.

    The policy does not change while a batch is collected, so for Discrete observations every
    state goes through the network once and each step is a table lookup; Box observations
    take one batched forward pass per step. Sampling inverts the CDF with one uniform draw.
    """

    def lookup_table(obs):  # greedy actions, or the cumulative action probabilities
        with torch.inference_mode():
            probs = agent.action_probs(torch.as_tensor(obs, device=device)).cpu().numpy()
        if greedy:
            return probs.argmax(axis=1)
        cdf = probs.cumsum(axis=1)
        cdf[:, -1] = 1.0  # float32 round-off must leave no gap below 1
        return cdf

    def choose(table, rng):  # inverse-CDF: the first action whose cumulative probability > u
        return table if greedy else (table > rng.random((len(table), 1))).argmax(axis=1)

    if isinstance(obs_space, gym.spaces.Discrete):
        table = lookup_table(np.arange(obs_space.n))
        return lambda obs, rng: choose(table[obs], rng)
    return lambda obs, rng: choose(lookup_table(obs), rng)


def sampling_rng(seed: int) -> np.random.Generator:
    """The policy's own random stream: a child of `seed`, independent of the envs' streams.

    Seeded with the same number, NumPy generators draw the same numbers as the env's
    `np_random`: every action would be correlated with the wind it meets.
    """
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(1,)))


def collect_episodes(vector_env, policy, num_episodes: int, rng):
    """Run exactly `num_episodes` whole episodes from a reset with `policy(obs, rng)`.

    Returns per-step arrays of shape (steps, num_envs): obs, actions, rewards, next_obs,
    terminations (a terminal state reached), dones (last step of an episode, terminated or
    truncated) and valid (a real sample), plus each episode's return, length, success and
    end step (the number of samples in the batch when it ended).
    """
    num_envs = vector_env.num_envs
    # Each env runs a share of the episodes fixed before any starts: keeping whichever
    # episodes finish first instead would over-sample the short ones.
    remaining = num_episodes // num_envs + (np.arange(num_envs) < num_episodes % num_envs)
    active, episodes_left = remaining > 0, num_episodes
    # The step after an episode ends only restarts that env (Gymnasium's next-step
    # autoreset): its action is ignored, so it is no sample.
    fresh = np.ones(num_envs, dtype=bool)
    obs, _ = vector_env.reset()
    steps, successes = [], []
    while episodes_left:
        actions = policy(obs, rng)
        next_obs, rewards, terminations, truncations, infos = vector_env.step(actions)
        valid = active & fresh
        ended = terminations | truncations
        dones = ended & valid
        # next_obs is the real last observation of an episode: the reset comes a step later.
        steps.append((obs, actions, rewards, next_obs, terminations & valid, dones, valid))
        if "is_success" in infos:
            successes.append(infos["is_success"])
        if finished := np.count_nonzero(dones):  # envs done with their share idle till the end
            episodes_left -= finished
            remaining -= dones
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
    # nonzero walks dones.T env by env, in time order: the episodes' order above
    batch["episode_end_steps"] = (
        batch["valid"].sum(axis=1).cumsum()[np.nonzero(batch["dones"].T)[1]]
    )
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


def compute_loss(agent: Agent, obs, actions, old_log_probs, old_values, advantages, returns,
                 args: Args):  # fmt: skip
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
    return loss, {
        "losses/policy_loss": policy_loss.item(),
        "losses/entropy": entropy.item(),
        "losses/value_loss": value_loss.item(),
        "losses/approx_kl": approx_kl(log_ratio.detach()).item(),
        "losses/clipfrac": clipfrac.item(),
    }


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


def policy_table(agent: Agent, num_states: int, device: torch.device, greedy=False) -> np.ndarray:
    """pi(a | s) for every state of a Discrete observation space; greedy: one-hot rows."""
    with torch.inference_mode():
        probs = agent.action_probs(torch.arange(num_states, device=device)).double().cpu().numpy()
    return np.eye(probs.shape[1])[probs.argmax(axis=1)] if greedy else probs


if __name__ == "__main__":
    args = tyro.cli(Args)
    check_args(args)
    if args.track:
        try:
            import wandb
        except ImportError:
            raise SystemExit("error: --track needs wandb: pip install wandb") from None
    torch.set_num_threads(1)  # the networks are tiny: extra threads cost more than they give
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    rng = sampling_rng(args.seed)
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    vector_env = make_envs(args.env_id, args.num_envs)
    eval_env = make_envs(args.env_id, args.num_envs)
    obs_space = vector_env.single_observation_space
    agent = Agent(obs_space, vector_env.single_action_space.n, args.hidden_size).to(device)
    if args.load_model is not None:
        load_agent(agent, args.load_model, device)
    # The vector env hides its sub-envs' transition model; one single env of the id exposes it.
    model_env = envs.make(args.env_id)
    if args.capture_video:
        video_env = envs.make(args.env_id, render_mode="rgb_array")
        check_can_record(video_env)
    has_model = hasattr(model_env.unwrapped, "P") and isinstance(obs_space, gym.spaces.Discrete)
    if has_model:
        # CliffWalking has no time limit: 1000 steps stand in for its endless horizon
        horizon = model_env.spec.max_episode_steps or 1000
        optimum = exact_expected_return(model_env, horizon)

    vector_env.reset(seed=args.seed)
    eval_env.reset(seed=args.seed + 10_000)  # evaluation never replays a training seed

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

    # fused: one kernel for all parameters rather than one per tensor, a fifth of an update here
    optimizer = torch.optim.Adam(agent.parameters(), lr=args.learning_rate, fused=True)
    num_updates = 0 if args.load_model else -(-args.total_episodes // args.episodes_per_batch)
    global_step, train_seconds, regret, reported_progress = 0, 0.0, 0.0, 0.0
    # TensorBoard's pure-Python writer costs about 25 us a scalar, so scalars are buffered
    # and written outside the timed loop: at each progress report, and at least every
    # few seconds, so that a killed run keeps all but its last seconds.
    pending_logs, recent_returns = [], deque(maxlen=100)
    started = time.perf_counter()
    for update in range(1, num_updates + 1):
        num_episodes = min(
            args.episodes_per_batch, args.total_episodes - (update - 1) * args.episodes_per_batch
        )
        batch = collect_episodes(
            vector_env, rollout_policy(agent, obs_space, device), num_episodes, rng
        )
        if args.anneal_lr:  # linearly to 0 over the budget that ends the run first
            spent = max(
                (update - 1) / num_updates, global_step / (args.total_timesteps or math.inf)
            )
            optimizer.param_groups[0]["lr"] = (1 - spent) * args.learning_rate
        valid = batch["valid"]
        with torch.no_grad():  # pi_old and V_old: the network as it collected the batch
            logits, values = agent(torch.as_tensor(batch["obs"], device=device).flatten(0, 1))
            _, next_values = agent(torch.as_tensor(batch["next_obs"], device=device).flatten(0, 1))
        advantages = generalized_advantages(
            batch["rewards"], values.view(valid.shape).cpu().numpy(),
            next_values.view(valid.shape).cpu().numpy(), batch["terminations"], batch["dones"],
            args.gamma, args.gae_lambda,
        )[valid]  # fmt: skip
        obs = torch.as_tensor(batch["obs"][valid], device=device)
        actions = torch.as_tensor(batch["actions"][valid], device=device)
        is_sample = torch.as_tensor(valid.ravel(), device=device)
        old_log_probs = logits[is_sample].log_softmax(-1).gather(1, actions.long()[:, None])[:, 0]
        old_values = values[is_sample]
        advantages = torch.as_tensor(advantages, dtype=torch.float32, device=device)
        returns = advantages + old_values  # the critic's target: the lambda-return

        batch_size = len(returns)
        minibatch_size = -(-batch_size // args.num_minibatches)
        for _ in range(args.update_epochs):
            order = torch.randperm(batch_size, device=device)
            for start in range(0, batch_size, minibatch_size):
                mb = order[start : start + minibatch_size]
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
        losses["losses/explained_variance"] = (
            1 - unexplained / return_var if return_var else math.nan
        )
        losses["charts/learning_rate"] = optimizer.param_groups[0]["lr"]
        end_steps = global_step + batch["episode_end_steps"]
        global_step += int(valid.sum())
        pending_logs.append(
            (global_step, end_steps, batch["episode_returns"], batch["episode_lengths"], losses)
        )
        recent_returns.extend(batch["episode_returns"])
        # The run ends with whichever budget runs out first; progress is reported in tenths.
        progress = max(update / num_updates, global_step / (args.total_timesteps or math.inf))
        report = math.floor(10 * progress) > math.floor(10 * reported_progress) or progress >= 1
        is_eval_update = args.eval_interval and update % args.eval_interval == 0
        if report or is_eval_update or time.perf_counter() - started >= 5.0:
            train_seconds += time.perf_counter() - started
            for step, end_steps, episode_returns, episode_lengths, scalars in pending_logs:
                # each episode at the step at which it ended, in the order they ended
                for i in np.argsort(end_steps, kind="stable"):
                    writer.add_scalar("charts/episodic_return", episode_returns[i], end_steps[i])
                    writer.add_scalar("charts/episodic_length", episode_lengths[i], end_steps[i])
                    if has_model:  # what the episodes so far fell short of the optimum
                        regret += optimum - episode_returns[i]
                        writer.add_scalar("charts/regret", regret, end_steps[i])
                for tag, value in scalars.items():
                    writer.add_scalar(tag, value, step)
            writer.add_scalar("charts/SPS", int(global_step / train_seconds), global_step)
            if has_model and (report or is_eval_update):  # a learning curve free of noise
                greedy_table = policy_table(agent, obs_space.n, device, greedy=True)
                expected_return = exact_expected_return(model_env, horizon, greedy_table)
                writer.add_scalar("charts/expected_return", expected_return, global_step)
            if is_eval_update:
                greedy_policy = rollout_policy(agent, obs_space, device, greedy=True)
                greedy = collect_episodes(eval_env, greedy_policy, args.interval_eval_episodes, rng)
                writer.add_scalar(
                    "charts/greedy_return", greedy["episode_returns"].mean(), global_step
                )
                writer.add_scalar("charts/train_seconds", train_seconds, global_step)
            if report:
                reported_progress = progress
                print(
                    f"[{100 * min(progress, 1):3.0f}%] update={update} global_step={global_step} "
                    f"mean_return={np.mean(recent_returns):.2f} "
                    f"entropy={losses['losses/entropy']:.3f} SPS={int(global_step / train_seconds)}"
                )
            pending_logs.clear()
            writer.flush()  # the writer's thread would otherwise compete with the timed loop
            started = time.perf_counter()
        if progress >= 1:
            break
    greedy_policy = rollout_policy(agent, obs_space, device, greedy=True)
    evaluation = collect_episodes(eval_env, greedy_policy, args.eval_episodes, rng)
    returns, successes = evaluation["episode_returns"], evaluation["episode_successes"]
    for episode, episode_return in enumerate(returns):
        writer.add_scalar("eval/episodic_return", episode_return, episode)
    summary = {"eval_mean_return": float(np.mean(returns))}
    if successes is not None:
        summary["eval_success_rate"] = float(np.mean(successes))
        writer.add_scalar("eval/success_rate", summary["eval_success_rate"], global_step)
    if has_model:
        sampling_table = policy_table(agent, obs_space.n, device)
        greedy_table = policy_table(agent, obs_space.n, device, greedy=True)
        summary["eval_expected_return"] = exact_expected_return(model_env, horizon, greedy_table)
        stochastic = exact_expected_return(model_env, horizon, sampling_table)
        writer.add_scalar("eval/expected_return", summary["eval_expected_return"], global_step)
        writer.add_scalar("eval/expected_return_stochastic", stochastic, global_step)
        writer.add_scalar("eval/optimal_return", optimum, global_step)
        print(
            f"exact expected return over {horizon} steps: greedy policy "
            f"{summary['eval_expected_return']:.3f}, sampling policy {stochastic:.3f}, "
            f"optimum {optimum:.3f}"
        )
    print(
        f"greedy evaluation, {len(returns)} episodes: mean return {np.mean(returns):.3f} "
        f"(std {np.std(returns):.3f}), mean length {np.mean(evaluation['episode_lengths']):.1f}"
    )
    if args.capture_video:
        video_policy = rollout_policy(agent, obs_space, device, greedy=True)
        videos = record_videos(
            video_env, lambda obs: int(video_policy(np.array([obs]), None)[0]),
            os.path.join(run_dir, "videos"), args.video_episodes, args.seed + 10_000,
        )  # fmt: skip
        fps = video_env.metadata.get("render_fps", 30)
        for episode, (_, frames) in enumerate(videos):
            add_video(writer, "eval/video", frames, episode, fps)
        if args.track:
            wandb.log({"eval/video": [wandb.Video(path, format="mp4") for path, _ in videos]})
        print(f"{len(videos)} videos in {os.path.join(run_dir, 'videos')}")
    if args.save_model:
        torch.save(agent.state_dict(), os.path.join(run_dir, "agent.pt"))
        print(f"model saved to {os.path.join(run_dir, 'agent.pt')}")

    vector_env.close()
    eval_env.close()
    model_env.close()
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
