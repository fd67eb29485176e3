"""Evaluate a pretrained Decision Transformer on logged D4RL Hopper data, then in MuJoCo.

A Decision Transformer (Chen et al. 2021) is a causal GPT-2 over (return-to-go, state, action)
tokens of the last K timesteps: it predicts the action that should follow a state given the
return still wanted. This script loads the Hugging Face checkpoint
`edbeeching/decision-transformer-gym-hopper-medium` and the D4RL hopper-medium-v2 trajectories
(or local stand-ins), replays recorded trajectories open loop (predicted against recorded
actions), and with `--closed-loop` rolls the model out in Gymnasium's Hopper-v5, conditioned on
one or several target returns, reporting the D4RL normalised score with IQM and a bootstrap
interval. `--capture-video` records the first closed-loop episodes; `--track` logs to W&B.
"""

import atexit
import contextlib
import errno
import glob
import io
import json
import math
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
import warnings
from dataclasses import dataclass
from typing import Annotated

import envs

import gymnasium as gym
import huggingface_hub
import imageio.v3 as iio
import numpy as np
import scipy.stats
import torch
import torch.nn.functional as F
import transformers
import tyro
from huggingface_hub import constants as hub_constants
from huggingface_hub.utils import HFValidationError, validate_repo_id
from matplotlib.figure import Figure
from PIL import Image
from tensorboard.compat.proto.summary_pb2 import Summary
from torch.utils.tensorboard import SummaryWriter
from transformers import DecisionTransformerModel


@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment (part of the run folder name)"""
    seed: int = 1
    """seed of random, numpy, torch, the bootstrap and the closed-loop episodes (seed + i)"""
    torch_deterministic: bool = True
    """sets `torch.backends.cudnn.deterministic`"""
    cuda: bool = True
    """if toggled, use CUDA when it is available"""
    track: bool = False
    """if toggled, this experiment will be tracked with Weights and Biases"""
    wandb_project_name: str = "single-file-rl"
    """the wandb's project name"""
    wandb_entity: str | None = None
    """the entity (team) of wandb's project"""
    capture_video: bool = False
    """with --closed-loop, capture videos of the first target's first episodes (`videos` folder)"""
    video_episodes: int = 3
    """how many closed-loop episodes to record with --capture-video (at most --episodes)"""
    env_id: str = "Hopper-v5"
    """Gymnasium Hopper version for the closed loop (the D4RL hopper normalisation applies)"""
    model: str = "edbeeching/decision-transformer-gym-hopper-medium"
    """Hub id of the checkpoint, or a local folder written by `save_pretrained`"""
    dataset: str = "data/hopper-medium-v2.pkl"
    """a D4RL-layout pickle, Minari dataset folder or Minari id; or a pickle in `--dataset-repo`"""
    dataset_repo: str = "edbeeching/decision_transformer_gym_replay"
    """Hub dataset repository that holds `--dataset`"""
    cache_dir: Annotated[
        str | None, tyro.conf.arg(metavar="FOLDER", help_behavior_hint="(default: the Hub's own)")
    ] = None
    """Hugging Face cache folder; with HF_HUB_OFFLINE=1 only it is read"""
    context: Annotated[
        int | None,
        tyro.conf.arg(metavar="INT", help_behavior_hint="(default: the model's own, else 20)"),
    ] = None
    """context length K: timesteps the model sees"""
    return_scale: Annotated[
        float | None,
        tyro.conf.arg(metavar="FLOAT", help_behavior_hint="(default: the model's own, else 1000)"),
    ] = None
    """returns-to-go are divided by this before they enter the model"""
    horizon: int = 120
    """open loop: compare predicted and recorded actions over the first this many steps"""
    low_min_length: int = 150
    """open loop: the low trajectory is the lowest-return one longer than this many steps"""
    all_trajectories: bool = False
    """open loop also over every trajectory of the dataset (mean and bootstrap interval)"""
    closed_loop: bool = False
    """roll the model out in `--env-id` for `--episodes` episodes per target return"""
    episodes: int = 10
    """closed loop: episodes per target return, run in parallel in a vector env"""
    target_return: tuple[float, ...] = (3600.0,)
    """closed loop: return(s) to condition on; several values sweep them"""
    max_episode_steps: int = 1000
    """closed loop: time limit of an episode"""
    threads: int = 1
    """torch's CPU threads (more help an idle many-core CPU, and slow a shared one down)"""
    runs_dir: str = "runs"
    """folder that holds the run folders"""


# Windows per forward pass: enough to fill the matrix kernels, small enough for any memory.
WINDOW_BATCH = 256
BOOTSTRAP_SAMPLES = 5000
# Frame rate of the TensorBoard copy of each video (every n-th frame, at half the resolution).
TENSORBOARD_VIDEO_FPS = 25
# The joint whose predicted and recorded torque are plotted (Hopper: 0 thigh, 1 leg, 2 foot).
PLOT_JOINT = 0
SEED_MAX = 2**32 - 1  # np.random.seed refuses anything outside [0, 2**32 - 1]
# About what a run writes, for the space a full disk needs: each plot (PNG file and its copy
# in the event file), each video (a 1,000-step MP4 at 480 x 480), the scalars and texts.
FIGURE_BYTES, VIDEO_BYTES, EVENT_BYTES = 200_000, 3_000_000, 100_000


def check_args(args):
    # nan passes every range check below (each comparison is False), so refuse it first
    not_finite = [
        f"--{name.replace('_', '-')} must be a finite number"
        for name, value in vars(args).items()
        if isinstance(value, float | tuple)
        and not all(math.isfinite(v) for v in (value if isinstance(value, tuple) else [value]))
    ]
    if not_finite:
        raise SystemExit("error: " + "; ".join(not_finite))
    problems = [
        message
        for bad, message in [
            (not args.env_id.startswith("Hopper-"),
             f"--env-id must be a Hopper version, got {args.env_id}"),
            # it names the run folder even without --closed-loop
            (args.env_id.startswith("Hopper-") and args.env_id not in gym.registry,
             f"--env-id {args.env_id} is not a registered Gymnasium environment"),
            (re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]*", args.exp_name) is None
             or "__" in args.exp_name,
             '--exp-name must be one plain folder name (letters, digits, . _ -, no "__")'),
            (not 0 <= args.seed <= SEED_MAX, "--seed must be in [0, 2**32 - 1]"),
            (args.context is not None and args.context < 1, "--context must be at least 1"),
            (args.return_scale is not None and args.return_scale <= 0,
             "--return-scale must be > 0"),
            (args.horizon < 1, "--horizon must be at least 1"),
            (args.episodes < 1, "--episodes must be at least 1"),
            (not args.target_return, "--target-return needs at least one value"),
            (args.max_episode_steps < 1, "--max-episode-steps must be at least 1"),
            (args.video_episodes < 1, "--video-episodes must be at least 1"),
            (args.threads < 1, "--threads must be at least 1"),
            (args.capture_video and not args.closed_loop,
             "--capture-video records closed-loop episodes: add --closed-loop"),
        ]
        if bad
    ]  # fmt: skip
    if problems:
        raise SystemExit("error: " + "; ".join(problems))


def check_can_record():
    """Before anything is written: one line where no video could be recorded. MuJoCo renders
    off-screen through MUJOCO_GL: the user's choice if set, else EGL, else OSMesa, whichever can
    create a context. Each is tried in a subprocess: PyOpenGL binds one platform per process."""
    try:
        import moviepy  # noqa: F401  (Gymnasium's RecordVideo writes its MP4 files with it)
    except ImportError:
        raise SystemExit("error: --capture-video needs moviepy: pip install moviepy") from None
    chosen = os.environ.get("MUJOCO_GL")
    failures = []
    for backend in [chosen] if chosen else ["egl", "osmesa"]:
        code = f"from mujoco.{backend} import GLContext; GLContext(8, 8).free()"
        probe = subprocess.run(
            [sys.executable, "-c", code],
            env=dict(os.environ, MUJOCO_GL=backend),
            capture_output=True,
            text=True,
        )
        if probe.returncode == 0:
            os.environ["MUJOCO_GL"] = backend  # read when the first frame is rendered
            return
        failures.append(f"{backend}: {(probe.stderr.strip().splitlines() or ['failed'])[-1]}")
    advice = (
        "unset it to try EGL, then OSMesa"
        if chosen
        else "install EGL (apt-get install libegl1) or OSMesa (apt-get install libosmesa6)"
    )
    raise SystemExit(
        f"error: --capture-video: MuJoCo cannot render off-screen here ({'; '.join(failures)}); "
        f"{advice}"
    )


def is_local_path(name, kind):
    """Whether a --model (kind "model") or --dataset value names a local path rather than
    something on the Hub: it exists, starts like a path (/ . ~), or cannot be a Hub name. A
    model's Hub id is 'name' or 'owner/name', so path/to/saved_model is a folder; a dataset file
    inside a Hub repository may hold slashes (the default data/hopper-medium-v2.pkl does)."""
    if os.path.exists(name) or name.startswith(("/", ".", "~")):
        return True
    if os.sep != "/" and os.sep in name:  # Windows separators never appear in a Hub name
        return True
    if kind == "model":
        try:
            validate_repo_id(name)
        except HFValidationError:
            return True
    return False


def describe(error):
    """An exception as one line: its type and the first line of its message."""
    lines = str(error).strip().splitlines()
    return f"{type(error).__name__}: {lines[0]}" if lines else type(error).__name__


def hub_unreachable(repo_id, filename, repo_type):
    """None when the Hub answers for this file, else why not.

    One quick request: hf_hub_download and from_pretrained retry an unreachable Hub with backoff
    for about 20 s per file before falling back to the cache.
    """
    if hub_constants.HF_HUB_OFFLINE:
        return "HF_HUB_OFFLINE is set"
    url = huggingface_hub.hf_hub_url(repo_id, filename, repo_type=repo_type)
    try:
        huggingface_hub.get_hf_file_metadata(url, timeout=hub_constants.HF_HUB_ETAG_TIMEOUT)
    except Exception as e:  # any failure (network, 404, auth) means: try the cache only
        return describe(e)
    return None


def cache_name(cache_dir):
    return cache_dir or hub_constants.HF_HUB_CACHE


def safetensors_sizes(path):
    """The size of a safetensors file, and the size its header says it has (None where the
    header itself is cut off): 8 bytes of header length, the JSON header, then the tensors."""
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        header_length = int.from_bytes(f.read(8), "little")
        if size < 8 or 8 + header_length > size:
            return size, None
        try:
            header = json.loads(f.read(header_length))
            ends = [t["data_offsets"][1] for key, t in header.items() if key != "__metadata__"]
        except (ValueError, TypeError, KeyError, IndexError):
            return size, None
    return size, 8 + header_length + max(ends, default=0)


def check_model_folder(path, name):
    """One line for a model folder that a cut-off save left behind (save_pretrained writes
    config.json, then the weights): both must be there, and whole."""
    files = set(os.listdir(path))
    weights = {"model.safetensors", "pytorch_model.bin", "model.safetensors.index.json"} & files
    missing = ["config.json"] if "config.json" not in files else []
    missing += [] if weights else ["model.safetensors"]
    if missing:
        raise SystemExit(
            f"error: model folder {name} is incomplete: it has no {' and no '.join(missing)} "
            "(a save that was cut off, or no folder written by save_pretrained)"
        )
    try:
        with open(os.path.join(path, "config.json")) as f:
            json.load(f)
    except ValueError:
        raise SystemExit(
            f"error: model folder {name} is truncated: its config.json is no complete JSON "
            "(a save that was cut off); save the model again"
        ) from None
    if "model.safetensors" in files:
        size, expected = safetensors_sizes(os.path.join(path, "model.safetensors"))
        if expected is None or size < expected:
            whole = f"of the {expected} its header lists" if expected else "and no whole header"
            raise SystemExit(
                f"error: model folder {name} is truncated: its model.safetensors holds {size} "
                f"bytes {whole} (a save that was cut off); save the model again"
            )


def load_model(name, cache_dir=None):
    """DecisionTransformerModel from a local folder or a Hub id (cached); one-line SystemExit."""
    hint = "pass local paths: --model FOLDER (written by save_pretrained) --dataset FILE.pkl"
    local = is_local_path(name, "model")
    if local:
        path, kwargs = os.path.expanduser(name), {}
        if not os.path.isdir(path) and os.path.isdir(path + ".partial"):
            raise SystemExit(
                f"error: model folder not found: {name}; {name}.partial is an incomplete save "
                "(its run was killed while saving)"
            )
        if not os.path.isdir(path):
            raise SystemExit(f"error: model folder not found: {name}; {hint}")
        check_model_folder(path, name)
    else:
        reason = hub_unreachable(name, "config.json", "model")
        path, kwargs = name, {"cache_dir": cache_dir, "local_files_only": reason is not None}
    try:
        model, info = DecisionTransformerModel.from_pretrained(
            path, output_loading_info=True, **kwargs
        )
    except Exception as e:
        if local:
            raise SystemExit(
                f"error: could not load a DecisionTransformerModel from {name}: {describe(e)}"
            ) from None
        raise SystemExit(
            f"error: could not load model '{name}' from the Hugging Face Hub "
            f"({reason or describe(e)}) nor from the cache {cache_name(cache_dir)}; {hint}"
        ) from None
    # Another architecture's checkpoint loads too, its missing weights left random: refuse it.
    if info["missing_keys"]:
        missing = sorted(info["missing_keys"])
        raise SystemExit(
            f"error: {name} is not a DecisionTransformerModel checkpoint: {len(missing)} "
            f"weights missing ({', '.join(missing[:3])}, ...)"
        )
    return model


def load_dataset(name, repo_id, cache_dir=None):
    """The trajectory dicts of `envs.load_dataset` (a local pickle, a Minari dataset folder or
    id), or of a pickle in a Hub dataset; one-line SystemExit."""
    if is_local_path(name, "dataset") or not name.endswith((".pkl", ".pickle")):
        return envs.load_dataset(name)
    reason = hub_unreachable(repo_id, name, "dataset")
    try:
        path = huggingface_hub.hf_hub_download(
            repo_id=repo_id,
            filename=name,
            repo_type="dataset",
            cache_dir=cache_dir,
            local_files_only=reason is not None,
        )
    except Exception as e:
        why = reason or describe(e)
        raise SystemExit(
            f"error: could not fetch '{name}' from Hub dataset '{repo_id}' ({why}) nor from "
            f"the cache {cache_name(cache_dir)}, and there is no local file {name}; pass a "
            "local D4RL-layout pickle or Minari dataset: --dataset FILE.pkl (and --model FOLDER)"
        ) from None
    return envs.load_dataset(path)


def check_env(env_id, state_dim, act_dim):
    """SystemExit unless `env_id` can be made (MuJoCo present) with the model's observation
    and action shapes: checked before the run folder is made."""
    try:
        with warnings.catch_warnings():  # an old version's deprecation: the error says enough
            warnings.simplefilter("ignore")
            env = gym.make(env_id)
    except Exception as e:  # an old version needing mujoco-py, MuJoCo missing
        raise SystemExit(f"error: --env-id {env_id} cannot be made here: {describe(e)}") from None
    obs_shape, act_shape = env.observation_space.shape, env.action_space.shape
    env.close()
    if obs_shape != (state_dim,) or act_shape != (act_dim,):
        raise SystemExit(
            f"error: {env_id} has observations {obs_shape} and actions {act_shape}, "
            f"the model expects ({state_dim},) and ({act_dim},)"
        )


def dataset_summary(trajectories):
    """Counts, returns and lengths of the trajectories, as printed and logged."""
    returns = np.array([np.sum(t["rewards"]) for t in trajectories], dtype=np.float64)
    lengths = np.array([np.asarray(t["rewards"]).size for t in trajectories])
    return {
        "trajectories": len(trajectories),
        "transitions": int(lengths.sum()),
        "return_mean": float(returns.mean()),
        "return_max": float(returns.max()),
        "length_mean": float(lengths.mean()),
        "length_max": int(lengths.max()),
    }


def state_stats(trajectories):
    """Mean and std (+1e-6) of the states over all transitions, as the checkpoint was trained."""
    states = np.concatenate([np.asarray(t["observations"], dtype=np.float64) for t in trajectories])
    return states.mean(0).astype(np.float32), (states.std(0) + 1e-6).astype(np.float32)


def returns_to_go(rewards):
    """Undiscounted sum of the rewards from each step to the end of the trajectory."""
    return np.cumsum(np.asarray(rewards, dtype=np.float64).reshape(-1)[::-1])[::-1]


def select_trajectories(returns, lengths, low_min_length):
    """Indices of the highest-return trajectory and of the lowest-return one among those longer
    than low_min_length steps (the reference protocol)."""
    returns, lengths = np.asarray(returns), np.asarray(lengths)
    long_enough = np.flatnonzero(lengths > low_min_length)
    if long_enough.size == 0:
        raise SystemExit(
            f"error: no trajectory is longer than --low-min-length {low_min_length} steps "
            f"(longest: {lengths.max()})"
        )
    return int(np.argmax(returns)), int(long_enough[np.argmin(returns[long_enough])])


def trajectory_inputs(traj, state_mean, state_std, return_scale, horizon, max_ep_len):
    """Model inputs of a recorded trajectory's first `horizon` steps: normalised states,
    recorded actions, scaled returns-to-go (of the whole trajectory) and absolute timesteps."""
    steps = min(np.asarray(traj["rewards"]).size, horizon)
    obs = np.asarray(traj["observations"], dtype=np.float32)[:steps]
    return (
        (obs - state_mean) / state_std,
        np.asarray(traj["actions"], dtype=np.float32)[:steps],
        (returns_to_go(traj["rewards"])[:steps] / return_scale).astype(np.float32),
        np.minimum(np.arange(steps), max_ep_len - 1),
    )


@torch.inference_mode()
def predict_actions(model, states, actions, rtg, timesteps, last_only=True):
    """Action predictions of `model` for unpadded contexts: states (B, L, state_dim), actions
    (B, L, act_dim), rtg (B, L), timesteps (B, L). Returns (B, act_dim) for the last step, or
    (B, L, act_dim) for every step when not last_only.

    The same computation as `model(...).action_preds` (a test holds them equal to 1e-5), pruned
    to what is read: the last action token is dropped (causal attention: nothing attends to it),
    no padding mask is built, and with last_only the final layer runs for the final state token
    alone. It walks transformers' DecisionTransformerGPT2Model blocks (ln_1, attn, ln_2, mlp,
    ln_f) as the pinned transformers version defines them.
    """
    batch, length = states.shape[:2]
    hidden = model.hidden_size
    time_emb = model.embed_timestep(timesteps)
    tokens = torch.stack(
        (
            model.embed_return(rtg.unsqueeze(-1)) + time_emb,
            model.embed_state(states) + time_emb,
            model.embed_action(actions) + time_emb,
        ),
        dim=2,
    ).reshape(batch, 3 * length, hidden)
    # The model hands the encoder position ids of zeros: every token gets position embedding 0.
    x = model.embed_ln(tokens)[:, :-1] + model.encoder.wpe.weight[0]
    blocks = model.encoder.h
    for i, block in enumerate(blocks):
        attn = block.attn
        q, k, v = attn.c_attn(block.ln_1(x)).split(hidden, dim=2)
        last_query = last_only and i == len(blocks) - 1
        if last_query:
            q, x = q[:, -1:], x[:, -1:]
        q, k, v = (
            z.unflatten(-1, (attn.num_heads, attn.head_dim)).transpose(1, 2) for z in (q, k, v)
        )
        out = F.scaled_dot_product_attention(q, k, v, is_causal=not last_query, scale=attn.scaling)
        x = x + attn.c_proj(out.transpose(1, 2).flatten(2))
        x = x + block.mlp(block.ln_2(x))
    # Tokens run (R_0, s_0, a_0, R_1, s_1, ...): actions are read off the state tokens.
    return model.predict_action(model.encoder.ln_f(x[:, -1] if last_only else x[:, 1::3]))


@torch.inference_mode()
def padded_window_action(model, states, actions, rtg, timesteps, context):
    """Action for the last step of a history (T, ...), one `model(...)` call as in the Hugging
    Face example: the last `context` steps, left-padded with zeros under attention mask 0."""
    steps = min(len(states), context)
    pad = context - steps

    def window(x):
        x = x[-steps:]
        return torch.cat([x.new_zeros((pad, *x.shape[1:])), x])[None]

    mask = torch.cat([torch.zeros(pad), torch.ones(steps)]).long()[None].to(states.device)
    out = model(
        states=window(states),
        actions=window(actions),
        returns_to_go=window(rtg).unsqueeze(-1),
        timesteps=window(timesteps),
        attention_mask=mask,
    )
    return out.action_preds[0, -1]


def predict_actions_loop(model, states, actions, rtg, timesteps, context):
    """Open loop one forward per step: the reference the batched open loop must equal."""
    return torch.stack(
        [
            padded_window_action(
                model, states[: t + 1], actions[: t + 1], rtg[: t + 1], timesteps[: t + 1], context
            )
            for t in range(len(states))
        ]
    )


def open_loop_predict(model, inputs, context):
    """Predicted action at every step of each trajectory in `inputs` (tuples from
    trajectory_inputs), each step seeing the recorded last `context` steps, many windows per
    forward pass. Returns one (steps, act_dim) array per trajectory."""
    lengths = [len(x[0]) for x in inputs]
    offsets = np.cumsum([0, *lengths[:-1]])
    flat = [torch.as_tensor(np.concatenate(parts)) for parts in zip(*inputs, strict=True)]
    preds = np.zeros((sum(lengths), model.config.act_dim), dtype=np.float32)

    def run(index, last_only):
        for chunk in np.array_split(index, -(-len(index) // WINDOW_BATCH)):
            window = [x[torch.as_tensor(chunk)].to(model.device) for x in flat]
            out = predict_actions(model, *window, last_only=last_only).cpu().numpy()
            preds[chunk[:, -1] if last_only else chunk] = out

    # Steps before K share window start 0, and with causal attention one pass over a
    # trajectory's first K steps predicts each of them from exactly its own history: equal to
    # the left-padded windows with attention mask 0 of one-window-at-a-time evaluation.
    for steps in sorted({min(n, context) for n in lengths}):
        starts = offsets[[min(n, context) == steps for n in lengths]]
        run(starts[:, None] + np.arange(steps), last_only=False)
    # Every later step t sees the full window t-K+1..t.
    ends = np.concatenate(
        [o + np.arange(context, n) for o, n in zip(offsets, lengths, strict=True)]
    )
    if ends.size:
        run(ends[:, None] + np.arange(1 - context, 1), last_only=True)
    return np.split(preds, offsets[1:])


def action_metrics(pred, recorded):
    """Mean absolute error over steps and joints, and the Pearson correlation per joint (nan
    where a joint's actions are constant)."""
    mae = float(np.abs(pred - recorded).mean())
    p, r = pred - pred.mean(0), recorded - recorded.mean(0)
    denom = np.sqrt((p**2).sum(0) * (r**2).sum(0))
    corr = np.full(pred.shape[1], np.nan)
    np.divide((p * r).sum(0), denom, out=corr, where=denom > 0)
    return mae, corr


def iqm(x, axis=-1):
    """Interquartile mean: the mean of the middle 50% (rliable's definition)."""
    return scipy.stats.trim_mean(x, 0.25, axis=axis)


def bootstrap_ci(x, statistic, rng, confidence=0.95):
    """Percentile bootstrap interval of statistic(x, axis) over resampled x."""
    x = np.asarray(x, dtype=np.float64)
    if x.size == 0:
        return float("nan"), float("nan")
    stats = np.concatenate(
        [
            statistic(x[rng.integers(0, len(x), (500, len(x)))], axis=1)
            for _ in range(BOOTSTRAP_SAMPLES // 500)
        ]
    )
    tail = 100 * (1 - confidence) / 2
    low, high = np.percentile(stats, [tail, 100 - tail])
    return float(low), float(high)


def make_envs(env_id, episodes, max_episode_steps, video_dir=None, video_episodes=0, **env_kwargs):
    """A vector env with one sub-env per closed-loop episode, stepped in this process.

    With video_dir, sub-env i < video_episodes records its first episode (the i-th logged one)
    with Gymnasium's RecordVideo as `closed-loop-{i}-episode-0.mp4`; rendering reads the
    simulation and changes none of it.
    """

    def make(i):
        def thunk():
            record = video_dir is not None and i < video_episodes
            env = gym.make(
                env_id,
                max_episode_steps=max_episode_steps,
                render_mode="rgb_array" if record else None,
                **env_kwargs,
            )
            if record:
                env = gym.wrappers.RecordVideo(
                    env,
                    video_dir,
                    episode_trigger=lambda episode: episode == 0,
                    name_prefix=f"closed-loop-{i}",
                    disable_logger=True,
                )
            return env

        return thunk

    with warnings.catch_warnings():
        # Every recorder after the first finds the videos folder made and warns about it.
        warnings.filterwarnings("ignore", message=".*Overwriting existing videos")
        return gym.vector.SyncVectorEnv([make(i) for i in range(episodes)])


def finish_videos(envs):
    """Write the videos still being recorded and return their paths, in episode order.

    RecordVideo writes a video at its env's next reset; an episode that ended on the rollout's
    last step gets none, so its recording is stopped here.
    """
    paths = []
    for env in envs.envs:
        if isinstance(env, gym.wrappers.RecordVideo):
            if env.recording:
                env.stop_recording()
            paths.append(os.path.join(env.video_folder, f"{env.name_prefix}-episode-0.mp4"))
    return paths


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


def rollout(
    model, envs, target_return, state_mean, state_std, return_scale, context, seed, max_steps
):
    """One episode per sub-env of `envs` (episode i seeded seed + i), conditioned on
    target_return, one batched forward per step over the episodes still running.

    Returns per-episode `returns`, `lengths`, and the `rewards` (episodes, max_steps) and scaled
    returns-to-go `rtg` (episodes, max_steps + 1) the model was given.
    """
    n, max_ep_len = envs.num_envs, model.config.max_ep_len
    state_dim, act_dim = model.config.state_dim, model.config.act_dim
    states = np.zeros((n, max_steps + 1, state_dim), dtype=np.float32)
    # The current step's action slot is still zero when the window is read, as in the Hugging
    # Face example; causal attention keeps it out of the prediction anyway.
    actions = np.zeros((n, max_steps, act_dim), dtype=np.float32)
    rtg = np.zeros((n, max_steps + 1), dtype=np.float32)
    rewards = np.zeros((n, max_steps), dtype=np.float64)
    lengths = np.full(n, max_steps)
    running = np.ones(n, dtype=bool)
    obs, _ = envs.reset(seed=[seed + i for i in range(n)])
    states[:, 0] = (obs - state_mean) / state_std
    rtg[:, 0] = target_return / return_scale
    for t in range(max_steps):
        idx = np.flatnonzero(running)
        lo = max(0, t + 1 - context)
        steps = torch.arange(lo, t + 1).clamp(max=max_ep_len - 1).expand(len(idx), -1)
        window = [torch.from_numpy(x[idx, lo : t + 1]) for x in (states, actions, rtg)]
        # Episodes advance in lockstep, so all contexts have the same length: no padding needed
        # while fewer than K steps exist (the same result as left padding with mask 0).
        act = predict_actions(model, *[w.to(model.device) for w in window], steps.to(model.device))
        actions[idx, t] = act.cpu().numpy()
        # Finished episodes keep zero actions: the vector env spends their next step on the
        # autoreset, and nothing after it is recorded.
        obs, reward, terminated, truncated, _ = envs.step(actions[:, t])
        rewards[idx, t] = reward[idx]
        rtg[idx, t + 1] = rtg[idx, t] - reward[idx] / return_scale
        states[idx, t + 1] = (obs[idx] - state_mean) / state_std
        done = running & (terminated | truncated)
        lengths[done] = t + 1
        running &= ~done
        if not running.any():
            break
    return {"returns": rewards.sum(1), "lengths": lengths, "rewards": rewards, "rtg": rtg}


def plot_open_loop(pred, recorded, joint, title, path):
    """Predicted against recorded torque of one joint; saved as PNG, returned for TensorBoard."""
    fig = Figure(figsize=(8, 3.5), dpi=100)
    ax = fig.add_subplot()
    ax.plot(recorded[:, joint], label="recorded", color="black", linewidth=1.5)
    ax.plot(pred[:, joint], label="predicted (open loop)", color="tab:orange", linewidth=1.2)
    ax.set(xlabel="step", ylabel=f"torque, joint {joint}", title=title, ylim=(-1.1, 1.1))
    ax.legend(loc="upper right")
    fig.tight_layout()
    save_figure(fig, path)
    return fig


def plot_returns(dataset_returns, marks, path):
    """Histogram of the dataset's trajectory returns, with labelled vertical marks."""
    fig = Figure(figsize=(7, 3.5), dpi=100)
    ax = fig.add_subplot()
    ax.hist(dataset_returns, bins=40, color="tab:blue", alpha=0.8)
    for k, (label, value) in enumerate(marks.items()):
        ax.axvline(
            value, color=f"C{k + 1}", linestyle="--", linewidth=1.2, label=f"{label}: {value:.0f}"
        )
    title = f"dataset returns ({len(dataset_returns)} trajectories)"
    ax.set(xlabel="trajectory return", ylabel="trajectories", title=title)
    if marks:
        ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)
    return fig


def no_space_left(path, error, needed_bytes):
    """The one line for a full disk, worded as the algorithm scripts' write_error: the file,
    the error, the space it needs (about) and the space free on its device."""
    folder = os.path.dirname(os.path.abspath(path))
    while not os.path.isdir(folder):
        folder = os.path.dirname(folder)
    free = shutil.disk_usage(folder).free
    # safetensors' Rust I/O error has no errno, only its number in the text: "(os error 28)"
    number = errno.EDQUOT if f"(os error {errno.EDQUOT})" in str(error) else errno.ENOSPC
    reason = os.strerror(getattr(error, "errno", None) or number)
    return SystemExit(
        f"error: cannot write {path}: {reason} (it needs {needed_bytes / 1e6:,.3f} MB, "
        f"{free / 1e6:,.3f} MB free)"
    )


def is_disk_full(error):
    """ENOSPC or a quota, as an OSError or as safetensors' Rust I/O error (its message only)."""
    full = (errno.ENOSPC, errno.EDQUOT)
    if isinstance(error, OSError):
        return error.errno in full
    return any(f"(os error {number})" in str(error) for number in full)


def held_writes(writer, space_needed):
    """Every write of `writer` holds SIGINT and SIGTERM (see envs.signals_held), and a full disk in
    it is one line naming the event file. TensorBoard writes in a thread: its error comes back
    at the writer's next call (so flush before close)."""
    (event_file,) = glob.glob(os.path.join(writer.log_dir, "events.out.tfevents.*"))

    def held(method):
        def write(*args, **kwargs):
            with envs.signals_held():
                try:
                    return method(*args, **kwargs)
                except OSError as error:
                    if is_disk_full(error):
                        raise no_space_left(event_file, error, space_needed()) from None
                    raise

        return write

    for method in ("add_scalar", "add_text", "add_figure", "flush", "close"):
        setattr(writer, method, held(getattr(writer, method)))


def quiet_disk_full(hook):
    """threading.excepthook: a full disk in TensorBoard's writer thread prints no traceback;
    the main thread reports it in one line at its next write."""
    if not is_disk_full(hook.exc_value):
        threading.__excepthook__(hook)


def save_figure(fig, path):
    """A PNG written whole or not at all: into a file beside it, then renamed into place."""
    partial = f"{path}.partial"
    try:
        fig.savefig(partial, format="png")
        os.replace(partial, path)
    except BaseException as error:
        with contextlib.suppress(FileNotFoundError):
            os.remove(partial)
        if is_disk_full(error):
            raise no_space_left(path, error, 2 * FIGURE_BYTES) from None
        raise


def fmt(x):
    """A printed value: integers as they are, floats with 4 decimals."""
    return str(x) if isinstance(x, int | np.integer) else f"{float(x):.4f}"


if __name__ == "__main__":
    args = tyro.cli(Args)
    check_args(args)
    stage, run_dir, writer = "the loading of the model and data", None, None

    def stop(signum, frame):  # Ctrl-C or a kill: say where it stopped; the exit writes the logs
        # Not writer.flush() here: the signal may come while the writer holds its own lock.
        kept = f"{run_dir} keeps the logs written so far" if run_dir else "nothing was written"
        print(f"interrupted at {stage}: {kept}", file=sys.stderr)
        raise SystemExit(130)  # after SIGTERM too, as every script and benchmark.py

    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
    if args.capture_video:
        check_can_record()  # sets MUJOCO_GL before MuJoCo is first imported
    if args.track:
        try:
            import wandb
        except ImportError:
            raise SystemExit("error: --track needs wandb: pip install wandb") from None

    # The checkpoint's GPT-2 config carries bos/eos token ids outside its 1-word vocabulary,
    # which transformers warns about; its weight-loading bar would clutter stderr too.
    transformers.logging.set_verbosity_error()
    transformers.logging.disable_progress_bar()
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    # Two threads on two busy cores made the open loop 4x slower, the closed loop 20x.
    torch.set_num_threads(args.threads)
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")

    model = load_model(args.model, args.cache_dir).to(device).eval()
    cfg = model.config
    # A model from decision_transformer_train.py carries its K and return scale (the Hub
    # checkpoint does not: it was trained with 20 and 1000).
    args.context = args.context or getattr(cfg, "context", 20)
    args.return_scale = args.return_scale or getattr(cfg, "return_scale", 1000.0)
    trajectories = load_dataset(args.dataset, args.dataset_repo, args.cache_dir)
    # Every check that can fail comes before the run folder: a refused run leaves nothing.
    envs.check_dataset(
        trajectories, args.dataset, (cfg.state_dim,), (cfg.act_dim,), shapes_of="the model"
    )
    if hasattr(cfg, "state_mean"):  # the statistics the model was trained with
        state_mean, state_std = (
            np.array(x, dtype=np.float32) for x in (cfg.state_mean, cfg.state_std)
        )
        if state_mean.shape != (cfg.state_dim,) or state_std.shape != (cfg.state_dim,):
            raise SystemExit(
                f"error: {args.model}: its state_mean and state_std are not of size {cfg.state_dim}"
            )
    else:  # as the Hub checkpoint was trained: by the dataset's
        state_mean, state_std = state_stats(trajectories)
    returns = np.array([np.sum(t["rewards"]) for t in trajectories])
    lengths = np.array([np.asarray(t["rewards"]).size for t in trajectories])
    best, low = select_trajectories(returns, lengths, args.low_min_length)
    if args.closed_loop:
        check_env(args.env_id, cfg.state_dim, cfg.act_dim)
    # Part of loading: the first forward pays one-off allocations and kernel set-up.
    predict_actions(
        model,
        torch.zeros(WINDOW_BATCH, args.context, cfg.state_dim, device=device),
        torch.zeros(WINDOW_BATCH, args.context, cfg.act_dim, device=device),
        torch.zeros(WINDOW_BATCH, args.context, device=device),
        torch.zeros(WINDOW_BATCH, args.context, dtype=torch.long, device=device),
    )
    print(
        f"model {args.model}: {sum(p.numel() for p in model.parameters()) / 1e6:.2f}M parameters, "
        f"state_dim {cfg.state_dim}, act_dim {cfg.act_dim}, max_ep_len {cfg.max_ep_len}, "
        f"context {args.context}, device {device}"
    )

    unix_time = int(time.time())
    while True:  # never reuse another run's folder
        run_dir = os.path.join(
            args.runs_dir, f"{args.env_id}__{args.exp_name}__{args.seed}__{unix_time}"
        )
        try:
            os.makedirs(run_dir)
            break
        except FileExistsError:
            unix_time += 1
        except OSError as error:  # e.g. --runs-dir names a file
            raise SystemExit(f"error: cannot create {run_dir}: {error.strerror}") from None
    if args.track:
        # Before the SummaryWriter: every scalar goes to W&B too. Not sync_tensorboard=True:
        # it also copies each event file into W&B's folder inside run_dir, where its watcher
        # finds the copy and copies it again, level after level, each scalar logged each time.
        wandb.tensorboard.patch(root_logdir=run_dir, save=False)
        try:
            wandb.init(
                project=args.wandb_project_name,
                entity=args.wandb_entity,
                config=vars(args),
                name=os.path.basename(run_dir),
                dir=run_dir,
                save_code=True,
            )
        except Exception as e:  # not logged in, no network: the folder holds nothing yet
            shutil.rmtree(run_dir, ignore_errors=True)
            raise SystemExit(f"error: --track: W&B did not start: {describe(e)}") from None

    def space_needed():  # about what a run writes: two plots, the videos, scalars and texts
        videos = args.video_episodes if args.capture_video else 0
        return 2 * FIGURE_BYTES + videos * VIDEO_BYTES + EVENT_BYTES

    threading.excepthook = quiet_disk_full
    try:
        writer = SummaryWriter(run_dir)  # its first event is written and flushed here
    except OSError as e:
        if is_disk_full(e):
            raise no_space_left(run_dir, e, space_needed()) from None
        raise
    atexit.register(writer.close)  # an interrupted run's queued events are written on exit too
    held_writes(writer, space_needed)
    print(f"logging to {run_dir} (tensorboard --logdir {args.runs_dir})", flush=True)
    writer.add_text(
        "hyperparameters",
        "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in vars(args).items()),
    )

    stage = "the dataset statistics"
    stats = dataset_summary(trajectories)
    print(f"dataset {args.dataset}: " + " ".join(f"{k}={fmt(v)}" for k, v in stats.items()))
    writer.add_text(
        "dataset_statistics",
        "|statistic|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in stats.items()),
    )
    for key, value in stats.items():
        writer.add_scalar(f"dataset/{key}", value, 0)

    def inputs_of(i):
        return trajectory_inputs(
            trajectories[i], state_mean, state_std, args.return_scale, args.horizon, cfg.max_ep_len
        )

    # Open loop, the reference protocol: the best and the low trajectory.
    stage = "the open loop"
    start = time.perf_counter()
    protocol = [inputs_of(best), inputs_of(low)]
    predicted = open_loop_predict(model, protocol, args.context)
    metrics = [action_metrics(p, x[1]) for p, x in zip(predicted, protocol, strict=True)]
    open_loop_seconds = time.perf_counter() - start
    summary = {}
    for name, i, x, (mae, corr) in zip(
        ["best", "low"], [best, low], protocol, metrics, strict=True
    ):
        summary.update({f"{name}_return": returns[i], f"{name}_mae": mae})
        summary[f"{name}_corr"] = np.nanmean(corr)
        print(
            f"open loop {name}: trajectory {i} (return {returns[i]:.1f}, length {lengths[i]}), "
            f"{len(x[1])} steps: action MAE {mae:.3f}, correlation per joint "
            f"{' / '.join(f'{c:.2f}' for c in corr)}, recorded action std {x[1].std():.3f}"
        )
        for key in ("return", "mae", "corr"):
            writer.add_scalar(f"open_loop/{name}_{key}", summary[f"{name}_{key}"], 0)
        for j, c in enumerate(corr):
            writer.add_scalar(f"open_loop/{name}_corr_joint{j}", c, 0)
    if low == best:  # e.g. one trajectory long enough: "low" measured the best one again
        print(
            f"open loop low: the same trajectory as best: none longer than --low-min-length "
            f"{args.low_min_length} steps has a lower return (a lower value finds one)"
        )
    summary["open_loop_seconds"] = open_loop_seconds
    print(f"open loop: {sum(len(x[0]) for x in protocol)} steps in {open_loop_seconds:.3f} s")
    writer.add_scalar("open_loop/seconds", open_loop_seconds, 0)
    fig = plot_open_loop(
        predicted[0],
        protocol[0][1],
        PLOT_JOINT,
        f"best trajectory (return {returns[best]:.0f}), open loop: MAE {metrics[0][0]:.3f}",
        os.path.join(run_dir, f"open_loop_best_joint{PLOT_JOINT}.png"),
    )
    writer.add_figure("open_loop/best_trajectory", fig, 0)

    rng = np.random.default_rng(args.seed)
    if args.all_trajectories:
        stage = "the open loop over all trajectories"
        start = time.perf_counter()
        everything = [inputs_of(i) for i in range(len(trajectories))]
        predicted_all = open_loop_predict(model, everything, args.context)
        per_traj = [action_metrics(p, x[1]) for p, x in zip(predicted_all, everything, strict=True)]
        seconds = time.perf_counter() - start
        maes = np.array([mae for mae, _ in per_traj])
        # A trajectory's correlation: the mean over its joints that vary.
        corrs = np.array([np.nanmean(c) for _, c in per_traj if np.isfinite(c).any()])
        for name, values in (("mae", maes), ("corr", corrs)):
            ci_low, ci_high = bootstrap_ci(values, np.mean, rng)
            print(
                f"open loop, all {len(values)} trajectories: {name} mean {values.mean():.3f} "
                f"(95% bootstrap CI {ci_low:.3f} - {ci_high:.3f})"
            )
            writer.add_scalar(f"open_loop/all_{name}_mean", values.mean(), 0)
            writer.add_scalar(f"open_loop/all_{name}_ci_low", ci_low, 0)
            writer.add_scalar(f"open_loop/all_{name}_ci_high", ci_high, 0)
        print(f"open loop, all: {sum(len(x[0]) for x in everything)} steps in {seconds:.2f} s")

    marks = {"best": returns[best], "low": returns[low]}
    if args.closed_loop:
        video_dir = os.path.join(run_dir, "videos") if args.capture_video else None
        eval_envs = make_envs(
            args.env_id, args.episodes, args.max_episode_steps, video_dir, args.video_episodes
        )
        for k, target in enumerate(args.target_return):
            stage = f"the closed loop, target return {target:g}"
            start = time.perf_counter()
            out = rollout(
                model,
                eval_envs,
                target,
                state_mean,
                state_std,
                args.return_scale,
                args.context,
                args.seed,
                args.max_episode_steps,
            )
            seconds = time.perf_counter() - start
            ep_returns, ep_lengths = out["returns"], out["lengths"]
            scores = envs.normalized_score(args.env_id, ep_returns)
            # The normalised score is affine in the return: one interval serves both.
            ci_low, ci_high = bootstrap_ci(ep_returns, iqm, rng)
            score_low, score_high = (
                envs.normalized_score(args.env_id, x) for x in (ci_low, ci_high)
            )
            print(
                f"closed loop, target {target:.0f}: return IQM {iqm(ep_returns):.1f} (95% "
                f"bootstrap CI {ci_low:.1f} - {ci_high:.1f}), mean {ep_returns.mean():.1f}, "
                f"min {ep_returns.min():.1f}, max {ep_returns.max():.1f}; normalised score IQM "
                f"{iqm(scores):.1f} ({score_low:.1f} - {score_high:.1f}), mean "
                f"{scores.mean():.1f}; mean length {ep_lengths.mean():.0f}; {args.episodes} "
                f"episodes in {seconds:.2f} s"
            )
            writer.add_scalar("sweep/return_mean", ep_returns.mean(), int(target))
            writer.add_scalar("sweep/return_iqm", iqm(ep_returns), int(target))
            writer.add_scalar("sweep/normalized_score_iqm", iqm(scores), int(target))
            marks[f"closed-loop mean, target {target:.0f}"] = ep_returns.mean()
            if k == 0:
                # eval/* holds the first target: one value per episode, step = episode index.
                for i in range(args.episodes):
                    writer.add_scalar("eval/episodic_return", ep_returns[i], i)
                    writer.add_scalar("eval/normalized_score", scores[i], i)
                    writer.add_scalar("eval/episodic_length", ep_lengths[i], i)
                writer.add_scalar("eval/normalized_score_iqm", iqm(scores), 0)
                writer.add_scalar("eval/normalized_score_ci_low", score_low, 0)
                writer.add_scalar("eval/normalized_score_ci_high", score_high, 0)
                writer.add_scalar("charts/SPS", int(ep_lengths.sum() / seconds), 0)
                summary.update(
                    eval_mean_return=ep_returns.mean(),
                    eval_normalized_score=scores.mean(),
                    closed_loop_seconds=seconds,
                )
                if args.capture_video:
                    videos = finish_videos(eval_envs)
                    # TensorBoard gets a light copy, the MP4 files keep everything: GIF players
                    # slow frames shorter than 20 ms (Hopper renders at 125 fps) to 100 ms, and
                    # a 1,000-step episode at 480 x 480 would add about 50 MB to the event file.
                    fps = eval_envs.metadata.get("render_fps", 30)
                    stride = math.ceil(fps / TENSORBOARD_VIDEO_FPS)
                    for episode, path in enumerate(videos):
                        frames = iio.imread(path)[::stride, ::2, ::2]
                        add_video(writer, "eval/video", frames, episode, fps / stride)
                    if args.track:
                        wandb.log(
                            {"eval/video": [wandb.Video(path, format="mp4") for path in videos]}
                        )
                    print(f"{len(videos)} videos of target {target:.0f} in {video_dir}")
        eval_envs.close()

    stage = "the returns plot"
    fig = plot_returns(returns, marks, os.path.join(run_dir, "dataset_returns.png"))
    writer.add_figure("dataset/returns", fig, 0)
    writer.flush()  # a write that failed in TensorBoard's thread is raised here, close hides it
    writer.close()
    if args.track:
        wandb.finish()
    print("summary " + " ".join(f"{k}={v:.4f}" for k, v in summary.items()) + f" run_dir={run_dir}")
