"""Train a Decision Transformer from logged trajectories: offline RL as sequence modelling.

A Decision Transformer (Chen et al. 2021) reads the last K timesteps of a trajectory as
(return-to-go, state, action) tokens, and learns by plain supervised learning to predict each
action from the tokens before it. Nothing is bootstrapped and no value is learned: asked at
test time for a high return-to-go, it acts as the logged episodes that got such returns did.
The recipe is the paper's Gym one: windows of K steps sampled in proportion to trajectory
length, left-padded and masked; returns-to-go divided by a return scale; states normalised by
the dataset's mean and std; MSE on the actions; AdamW with a linear warmup and gradient
clipping. The saved model folder carries the normalisation, the return scale and K, so
`decision_transformer_eval.py --model RUN/model --dataset FILE` scores it as it was trained.
"""

import contextlib
import errno
import glob
import math
import os
import random
import re
import shutil
import signal
import sys
import threading
import time
import warnings
from dataclasses import dataclass
from typing import Literal

import envs

import gymnasium as gym
import huggingface_hub
import imageio.v3 as iio
import numpy as np
import torch
import torch.nn.functional as F
import transformers
import tyro
from torch.utils.tensorboard import SummaryWriter
from transformers import DecisionTransformerConfig, DecisionTransformerModel


@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment"""
    seed: int = 1
    """seed of random, numpy, torch (initial weights, dropout, windows) and the evaluation"""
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
    """whether to capture videos of the final closed loop's first episodes (`videos` folder)"""
    video_episodes: int = 3
    """how many final closed-loop episodes (of the first target) to record with --capture-video"""
    env_id: str = "Hopper-v5"
    """the environment the data was logged in, for the closed-loop evaluations"""
    dataset: str = "data/hopper-medium-replay-v2.pkl"
    """a D4RL-layout pickle, Minari dataset folder or Minari id; or a pickle in --dataset-repo"""
    dataset_repo: str = "edbeeching/decision_transformer_gym_replay"
    """the Hugging Face Hub dataset repository that holds --dataset, when it is no local file"""
    total_updates: int = 100_000
    """gradient steps (the paper's 100,000)"""
    batch_size: int = 64
    """windows per gradient step"""
    context: int = 20
    """K, the timesteps in a window: the model sees at most this many"""
    hidden_size: int = 128
    """the embedding size of every token"""
    n_layer: int = 3
    """transformer blocks"""
    n_head: int = 1
    """attention heads per block"""
    dropout: float = 0.1
    """dropout of the embeddings, the attention weights and the residual branches"""
    learning_rate: float = 1e-4
    """the AdamW learning rate after the warmup"""
    weight_decay: float = 1e-4
    """AdamW's decoupled weight decay"""
    warmup_updates: int = 10_000
    """the learning rate grows linearly from lr / warmup to lr over this many updates"""
    max_grad_norm: float = 0.25
    """the maximum norm for the gradient clipping"""
    return_scale: float = 1000.0
    """returns-to-go are divided by this before they enter the model"""
    max_episode_steps: int = 1000
    """the env's time limit in the closed loop; later timesteps share the last embedding"""
    precision: Literal["auto", "bf16", "fp32"] = "auto"
    """bf16 autocast or plain fp32; auto: bf16 where bf16 matmuls are native, else fp32"""
    attn_implementation: Literal["eager", "sdpa"] = "eager"
    """attention: GPT-2's own matmuls (faster on every CPU tried) or torch's scaled_dot_product"""
    threads: int = 1
    """torch's CPU threads (more help an idle many-core CPU, and slow a shared one down)"""
    target_return: tuple[float, ...] = (3600.0, 1800.0)
    """returns to condition the closed-loop evaluations on (the paper's two for Hopper)"""
    eval_episodes: int = 10
    """closed-loop episodes per target return, in each evaluation"""
    eval_interval: int = 10_000
    """run a closed-loop evaluation every this many updates (0: only after training)"""
    save_model: bool = True
    """save the model folder (save_pretrained, with its normalisation) into the run folder"""
    runs_dir: str = "runs"
    """the folder that holds the run folders"""


LOG_EVERY = 100  # updates between logged losses (each the mean over those updates)
TENSORBOARD_VIDEO_FPS = 25  # the GIF copy in TensorBoard: every n-th frame, half the size
# CPU features that multiply bf16 matrices in hardware (torch.cpu.get_capabilities() names):
# without one, oneDNN emulates bf16 and autocast is slower than fp32, 12x on an AVX2-only EPYC.
NATIVE_BF16 = {"amx_bf16": "AMX-BF16", "avx512_bf16": "AVX512-BF16", "bf16": "Arm BF16"}
SCALAR_EVENT_BYTES = 60  # one add_scalar in the event file, its record's framing included


def check_args(args: Args) -> None:
    """One line for every flag value that would fail later, or fail silently."""
    flags = {f"--{name.replace('_', '-')}": value for name, value in vars(args).items()}
    problems = [
        f"{flag} must be finite numbers"
        for flag, value in flags.items()
        if isinstance(value, float | tuple) and not all(map(math.isfinite, np.atleast_1d(value)))
    ]
    if not problems:  # nan passes every range check below (each comparison is False)
        counts_from_zero = ("--seed", "--eval-interval")  # every other int flag counts from 1
        problems = [
            f"{flag} must be at least 1"
            for flag, value in flags.items()
            if type(value) is int and value < 1 and flag not in counts_from_zero
        ]
        plain_name = re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]*", args.exp_name)
        checks = {
            "--seed must be in [0, 2**32 - 1]": not 0 <= args.seed < 2**32,
            '--exp-name must be one plain folder name (letters, digits, . _ -, no "__")': (
                not plain_name or "__" in args.exp_name
            ),
            "--eval-interval must be >= 0": args.eval_interval < 0,
            # the evaluation script's, and the D4RL normalised score's, references are Hopper's
            f"--env-id must be a Hopper version, got {args.env_id}": not args.env_id.startswith(
                "Hopper-"
            ),
            "--hidden-size must be a multiple of --n-head": args.hidden_size % args.n_head != 0,
            "--dropout must be in [0, 1)": not 0 <= args.dropout < 1,
            "--learning-rate must be > 0": args.learning_rate <= 0,
            "--weight-decay must be >= 0": args.weight_decay < 0,
            "--max-grad-norm must be > 0": args.max_grad_norm <= 0,
            "--return-scale must be > 0": args.return_scale <= 0,
            "--target-return needs at least one value": not args.target_return,
            # a window of more steps than an episode has is padding, and its attention grows
            # with the square of the window: 5,000 steps would need many GB
            "--context must be at most --max-episode-steps": args.context > args.max_episode_steps,
        }
        problems += [message for message, bad in checks.items() if bad]
    if problems:
        raise SystemExit("error: " + "; ".join(problems))


def load_trajectories(name: str, repo_id: str) -> list:
    """The trajectory dicts of `envs.load_dataset` (a local pickle, a Minari dataset folder or
    id); a pickle's name that is none of these is a file of the Hub dataset `repo_id`."""
    path = os.path.expanduser(name)
    hub_file = name.endswith((".pkl", ".pickle")) and not name.startswith(("/", ".", "~"))
    if hub_file and not os.path.exists(path):
        # a file inside a Hub dataset repository: from the Hub's cache, else downloaded into it
        huggingface_hub.utils.logging.set_verbosity_error()  # its retries' warnings: one line
        try:
            path = huggingface_hub.hf_hub_download(
                repo_id, name, repo_type="dataset", local_files_only=True
            )
        except Exception:
            try:  # one quick request first: a download retries an unreachable Hub for ~20 s
                url = huggingface_hub.hf_hub_url(repo_id, name, repo_type="dataset")
                huggingface_hub.get_hf_file_metadata(url, timeout=10)
                path = huggingface_hub.hf_hub_download(repo_id, name, repo_type="dataset")
            except Exception as error:
                raise SystemExit(
                    f"error: --dataset {name} is no local file, and the Hub dataset {repo_id} "
                    f"could not give it ({type(error).__name__}); pass a local pickle or a "
                    "Minari dataset"
                ) from None
        return envs.load_dataset(path)
    return envs.load_dataset(name)


def returns_to_go(rewards: np.ndarray) -> np.ndarray:
    """The undiscounted sum of the rewards from each step to the end of the trajectory."""
    return np.cumsum(np.asarray(rewards, dtype=np.float64)[::-1])[::-1]


def flatten_dataset(trajectories: list, return_scale: float, max_ep_len: int) -> dict:
    """Every transition in one array per model input, computed once: states normalised by the
    dataset's mean and std (+1e-6, as the paper), returns-to-go divided by `return_scale`,
    timesteps within the episode (capped at max_ep_len - 1); `firsts` and `lengths` index
    the trajectories."""
    lengths = np.array([len(t["rewards"]) for t in trajectories])
    states = np.concatenate([np.asarray(t["observations"], np.float64) for t in trajectories])
    state_mean, state_std = states.mean(0), states.std(0) + 1e-6
    return {
        "states": ((states - state_mean) / state_std).astype(np.float32),
        "actions": np.concatenate([t["actions"] for t in trajectories]).astype(np.float32),
        "rtg": np.concatenate([returns_to_go(t["rewards"]) for t in trajectories]) / return_scale,
        "timesteps": np.minimum(np.concatenate([np.arange(n) for n in lengths]), max_ep_len - 1),
        "firsts": np.cumsum(lengths) - lengths,
        "lengths": lengths,
        "state_mean": state_mean.astype(np.float32),
        "state_std": state_std.astype(np.float32),
    }


def sample_windows(data: dict, batch_size: int, context: int, rng: np.random.Generator) -> dict:
    """A batch of windows of `context` steps, as the paper's: a trajectory drawn with
    probability proportional to its length, a uniform start in it; a window that runs past the
    trajectory's end is left-padded with zeros, its `attention_mask` 0 there."""
    lengths = data["lengths"]
    trajectory = rng.choice(len(lengths), size=batch_size, p=lengths / lengths.sum())
    start = rng.integers(0, lengths[trajectory])
    real_steps = np.minimum(context, lengths[trajectory] - start)
    # position p of a window holds step p - padding of it; a negative step is padding
    step = np.arange(context) - (context - real_steps)[:, None]
    mask = step >= 0
    index = data["firsts"][trajectory, None] + start[:, None] + np.maximum(step, 0)
    batch = {"attention_mask": torch.from_numpy(mask.astype(np.int64))}
    for key, dtype in (("states", torch.float32), ("actions", torch.float32),
                       ("rtg", torch.float32), ("timesteps", torch.long)):  # fmt: skip
        values = data[key][index]
        values = values * (mask[..., None] if values.ndim == 3 else mask)
        batch[key] = torch.as_tensor(values, dtype=dtype)
    return batch


def make_model(state_dim: int, act_dim: int, args: Args) -> DecisionTransformerModel:
    """The paper's Gym model: GPT-2 blocks over (R, s, a) tokens, ReLU, tanh-squashed actions."""
    config = DecisionTransformerConfig(
        state_dim=state_dim,
        act_dim=act_dim,
        hidden_size=args.hidden_size,
        n_layer=args.n_layer,
        n_head=args.n_head,
        n_inner=4 * args.hidden_size,
        activation_function="relu",
        resid_pdrop=args.dropout,
        embd_pdrop=args.dropout,
        attn_pdrop=args.dropout,
        max_ep_len=args.max_episode_steps,
        action_tanh=True,
        attn_implementation=args.attn_implementation,
    )
    return DecisionTransformerModel(config)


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


def no_space_left(path: str, error: BaseException, needed_bytes: float) -> SystemExit:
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


def is_disk_full(error: BaseException) -> bool:
    """ENOSPC or a quota, as an OSError or as safetensors' Rust I/O error (its message only)."""
    full = (errno.ENOSPC, errno.EDQUOT)
    if isinstance(error, OSError):
        return error.errno in full
    return any(f"(os error {number})" in str(error) for number in full)


def model_bytes(model: torch.nn.Module) -> int:
    """About what save_pretrained writes: the weights (safetensors), its config a few KB."""
    return sum(p.numel() * p.element_size() for p in model.parameters()) + 20_000


def save_model(model: DecisionTransformerModel, model_dir: str) -> None:
    """save_pretrained whole or not at all: into a sibling folder, synced, then renamed into
    place (one atomic step), so a kill or a full disk mid-save leaves no half model folder."""
    partial = model_dir + ".partial"
    shutil.rmtree(partial, ignore_errors=True)
    try:
        model.save_pretrained(partial)
        for name in os.listdir(partial):
            with open(os.path.join(partial, name), "rb") as f:
                os.fsync(f.fileno())
        os.rename(partial, model_dir)
    except BaseException as error:  # Ctrl-C included: no half folder stays behind
        shutil.rmtree(partial, ignore_errors=True)
        if is_disk_full(error):
            raise no_space_left(model_dir, error, model_bytes(model)) from None
        raise


def held_writes(writer: SummaryWriter, space_needed) -> None:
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


def quiet_disk_full(hook: threading.ExceptHookArgs) -> None:
    """threading.excepthook: a full disk in TensorBoard's writer thread prints no traceback;
    the main thread reports it in one line at its next write."""
    if not is_disk_full(hook.exc_value):
        threading.__excepthook__(hook)


def action_mse(model: DecisionTransformerModel, batch: dict) -> torch.Tensor:
    """The mean squared error of the predicted actions at the real (unpadded) steps."""
    predicted = model(
        states=batch["states"],
        actions=batch["actions"],
        returns_to_go=batch["rtg"].unsqueeze(-1),
        timesteps=batch["timesteps"],
        attention_mask=batch["attention_mask"],
    ).action_preds
    real = batch["attention_mask"].bool()
    return F.mse_loss(predicted[real].float(), batch["actions"][real])


def learning_rate_at(update: int, args: Args) -> float:
    """The paper's schedule: linear warmup over --warmup-updates, then constant."""
    return args.learning_rate * min((update + 1) / args.warmup_updates, 1.0)


def rate_text(updates: int, seconds: float) -> str:
    """The training speed as a person reads it: updates/s to 2 significant digits, or seconds
    per update where it is below one a second (an int of updates/s would print 0)."""
    rate = updates / max(seconds, 1e-9)
    key, value = ("updates/s", rate) if rate >= 1 else ("s/update", 1 / rate)
    decimals = max(0, 1 - math.floor(math.log10(value)))
    return f"{key}={value:.{decimals}f}"


def make_eval_envs(args: Args, video_dir: str | None = None) -> gym.vector.SyncVectorEnv:
    """One sub-env per closed-loop episode; with video_dir the first --video-episodes record
    their first episode through Gymnasium's RecordVideo (rendering changes no number)."""

    def thunk(i):
        record = video_dir is not None and i < args.video_episodes
        env = gym.make(
            args.env_id,
            max_episode_steps=args.max_episode_steps,
            render_mode="rgb_array" if record else None,
        )
        if record:
            env = gym.wrappers.RecordVideo(
                env, video_dir, lambda episode: episode == 0, name_prefix=f"closed-loop-{i}",
                disable_logger=True,
            )  # fmt: skip
        return env

    with warnings.catch_warnings():  # each recorder after the first finds the folder made
        warnings.filterwarnings("ignore", message=".*Overwriting existing videos")
        return gym.vector.SyncVectorEnv([lambda i=i: thunk(i) for i in range(args.eval_episodes)])


@torch.inference_mode()
def closed_loop(model, eval_envs, target_return: float, data: dict, args: Args) -> np.ndarray:
    """The return of one episode per sub-env, conditioned on `target_return`: each step the
    model sees the last K steps, and each reward received is taken off the return-to-go."""
    n, steps, device = eval_envs.num_envs, args.max_episode_steps, model.device
    states = np.zeros((n, steps, model.config.state_dim), dtype=np.float32)
    actions = np.zeros((n, steps, model.config.act_dim), dtype=np.float32)
    rtg = np.full((n, steps + 1), target_return / args.return_scale, dtype=np.float32)
    returns, running = np.zeros(n), np.ones(n, dtype=bool)
    obs, _ = eval_envs.reset(seed=[args.seed + 10_000 + i for i in range(n)])
    for t in range(steps):
        states[:, t] = (obs - data["state_mean"]) / data["state_std"]
        window = slice(max(0, t + 1 - args.context), t + 1)
        # The episodes run in lockstep: every window has the same length, so none is padded.
        # Its last action is still 0, as the model was trained never to look at.
        timesteps = torch.arange(t + 1)[window].clamp(max=model.config.max_ep_len - 1)
        predicted = model(
            states=torch.from_numpy(states[:, window]).to(device),
            actions=torch.from_numpy(actions[:, window]).to(device),
            returns_to_go=torch.from_numpy(rtg[:, window, None]).to(device),
            timesteps=timesteps.expand(n, -1).to(device),
        ).action_preds[:, -1]
        actions[:, t] = predicted.float().cpu().numpy()
        # An episode that ended keeps stepping its sub-env (autoreset): nothing of it counts.
        obs, rewards, terminations, truncations, _ = eval_envs.step(actions[:, t])
        returns += rewards * running
        rtg[:, t + 1] = rtg[:, t] - rewards / args.return_scale
        running &= ~(terminations | truncations)
        if not running.any():
            break
    return returns


if __name__ == "__main__":
    # Setup: flags, data, seeds, the model, the run folder and its logs.
    args = tyro.cli(Args)
    check_args(args)
    if args.track:
        try:
            import wandb
        except ImportError:
            raise SystemExit("error: --track needs wandb: pip install wandb") from None
    torch.set_num_threads(args.threads)
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    precision, precision_reason = resolve_precision(args.precision, device)
    if args.capture_video:  # MuJoCo reads it when first imported: render off-screen, no display
        os.environ.setdefault("MUJOCO_GL", "egl")
    trajectories = load_trajectories(args.dataset, args.dataset_repo)
    probe_env = envs.make(args.env_id, render_mode="rgb_array" if args.capture_video else None)
    (state_dim,), (act_dim,) = probe_env.observation_space.shape, probe_env.action_space.shape
    envs.check_dataset(
        trajectories, args.dataset, (state_dim,), (act_dim,), args.env_id, probe_env.action_space
    )
    if args.capture_video:
        envs.check_can_record(probe_env)
    probe_env.close()
    data = flatten_dataset(trajectories, args.return_scale, args.max_episode_steps)
    episode_returns = envs.dataset_returns(trajectories)
    fingerprint = envs.dataset_fingerprint(trajectories)  # the run records which data
    del trajectories  # the flat arrays hold all that training needs

    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)  # before the model: its initial weights are drawn from it
    torch.backends.cudnn.deterministic = args.torch_deterministic
    rng = np.random.default_rng(args.seed)  # the windows
    transformers.logging.set_verbosity_error()  # GPT-2's unused token ids draw a warning
    transformers.logging.disable_progress_bar()  # save_pretrained's one-shard bar
    model = make_model(state_dim, act_dim, args).to(device).train()
    # What the evaluation script needs to feed the model as it was trained goes with it.
    model.config.state_mean = data["state_mean"].tolist()
    model.config.state_std = data["state_std"].tolist()
    model.config.return_scale = args.return_scale
    model.config.context = args.context
    # fused: one kernel for all parameters, where this device has one
    optimizer = torch.optim.AdamW(
        model.parameters(), lr=args.learning_rate, weight_decay=args.weight_decay, fused=True
    )
    dataset_summary = (
        f"{len(data['lengths'])} trajectories, {len(data['rtg'])} steps; return median "
        f"{np.median(episode_returns):.1f}, max {episode_returns.max():.1f}"
    )

    unix_time = int(time.time())
    while True:  # never reuse another run's folder: if this second's is taken, the next one
        run_name = f"{args.env_id}__{args.exp_name}__{args.seed}__{unix_time}"
        run_dir = os.path.join(args.runs_dir, run_name)
        try:
            os.makedirs(run_dir)
            break
        except FileExistsError:
            unix_time += 1
        except OSError as error:  # e.g. --runs-dir names a file
            raise SystemExit(f"error: cannot create {run_dir}: {error.strerror}") from None
    if args.track:
        # Not sync_tensorboard=True: it also copies each event file into the W&B folder inside
        # the run folder, where its watcher finds the copy again, and so on, level after level.
        wandb.tensorboard.patch(root_logdir=run_dir, save=False)
        try:
            wandb.init(
                project=args.wandb_project_name,
                entity=args.wandb_entity,
                config=vars(args),
                name=run_name,
                dir=run_dir,
                save_code=True,
            )
        except Exception as error:  # not logged in, no network: the folder holds nothing yet
            shutil.rmtree(run_dir, ignore_errors=True)
            raise SystemExit(f"error: --track: W&B did not start: {error}") from None
    model_dir = os.path.join(run_dir, "model")
    update, train_seconds = 0, 0.0

    def space_needed():  # about what the rest of the run writes: scalars, the model folder
        scalars = 5 * (args.total_updates - update) / LOG_EVERY + 4 * args.eval_episodes + 100
        model_left = args.save_model and not os.path.isdir(model_dir)
        return scalars * SCALAR_EVENT_BYTES + (model_bytes(model) if model_left else 0)

    threading.excepthook = quiet_disk_full
    try:
        writer = SummaryWriter(run_dir)  # its first event is written and flushed here
    except OSError as error:
        if is_disk_full(error):
            raise no_space_left(run_dir, error, space_needed()) from None
        raise
    print(f"logging to {run_dir} (tensorboard --logdir {args.runs_dir})", flush=True)
    held_writes(writer, space_needed)
    hyperparameters = {**vars(args), "precision": f"{precision} ({precision_reason})"}
    writer.add_text(
        "hyperparameters",
        "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in hyperparameters.items()),
    )
    writer.add_text("dataset", f"{args.dataset} sha256:{fingerprint}")  # eval_stats reads it
    writer.add_text("dataset_statistics", dataset_summary)
    eval_envs = make_eval_envs(args)

    def evaluate(update):  # the closed loop at every target; logged at this update
        model.eval()
        results = {}
        for target in args.target_return:
            returns = closed_loop(model, eval_envs, target, data, args)
            results[target] = returns
            writer.add_scalar(f"charts/eval_return_{target:g}", returns.mean(), update)
            score = envs.normalized_score(args.env_id, returns.mean())
            writer.add_scalar(f"charts/eval_normalized_score_{target:g}", score, update)
        model.train()
        return results

    # Ctrl-C, or a kill, stops the run at the end of this block with what was logged so far
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        print(
            f"dataset {args.dataset}: {dataset_summary}; sha256:{fingerprint}; model "
            f"{sum(p.numel() for p in model.parameters()) / 1e6:.2f}M parameters; precision "
            f"{precision} ({precision_reason})"
        )
        # Training: the loop over gradient steps, each on a fresh batch of windows.
        loss_sum, losses_summed = torch.zeros(()), 0  # no .item() a step: it would sync
        started = last_print = time.perf_counter()
        reported = 0
        while update < args.total_updates:
            for group in optimizer.param_groups:
                group["lr"] = learning_rate_at(update, args)
            batch = sample_windows(data, args.batch_size, args.context, rng)
            batch = {key: value.to(device) for key, value in batch.items()}
            with torch.autocast(device.type, torch.bfloat16, enabled=precision == "bf16"):
                loss = action_mse(model, batch)
            optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), args.max_grad_norm)
            optimizer.step()
            loss_sum += loss.detach().cpu()
            losses_summed += 1
            update += 1

            report = 10 * update // args.total_updates > 10 * reported // args.total_updates
            evaluate_now = args.eval_interval and update % args.eval_interval == 0
            # A slow run's 100 updates take long: it prints every 30 s too, but logs only at
            # the fixed steps, so the logged numbers are the same on a fast machine and a slow.
            overdue = time.perf_counter() - last_print >= 30.0
            log_now = update % LOG_EVERY == 0 or report or evaluate_now
            if log_now or overdue:
                train_seconds += time.perf_counter() - started
                mean_loss = loss_sum.item() / losses_summed
                if log_now:
                    action_loss = mean_loss
                    loss_sum, losses_summed = torch.zeros(()), 0
                    writer.add_scalar("losses/action_mse", action_loss, update)
                    writer.add_scalar(
                        "charts/learning_rate", optimizer.param_groups[0]["lr"], update
                    )
                    writer.add_scalar("charts/SPS", update / train_seconds, update)  # updates/s
                    if not math.isfinite(action_loss):  # diverged: the run stops with its logs
                        writer.add_scalar("charts/diverged", 1.0, update)
                        writer.flush()
                        writer.close()
                        raise SystemExit(
                            f"error: training diverged at update={update}: "
                            f"losses/action_mse={action_loss}"
                        )
                if report or overdue:
                    reported, last_print = update, time.perf_counter()
                    print(
                        f"[{100 * update / args.total_updates:3.0f}%] update={update} "
                        f"action_mse={mean_loss:.4f} {rate_text(update, train_seconds)}"
                    )
                if evaluate_now and update < args.total_updates:
                    results = evaluate(update)
                    print(
                        f"closed loop at update {update}: "
                        + ", ".join(f"target {t:g} -> {r.mean():.1f}" for t, r in results.items())
                    )
                if log_now:
                    writer.add_scalar("charts/train_seconds", train_seconds, update)
                started = time.perf_counter()

        # Evaluation: the closed loop at every target, the first one's episodes as eval/*.
        if args.save_model:
            save_model(model, model_dir)
            print(f"model saved to {model_dir}")
        video_dir = os.path.join(run_dir, "videos") if args.capture_video else None
        if video_dir:  # the recording sub-envs replace the plain ones for this last evaluation
            eval_envs.close()
            eval_envs = make_eval_envs(args, video_dir)
        results = evaluate(update)
        summary = {}
        for k, (target, returns) in enumerate(results.items()):
            scores = envs.normalized_score(args.env_id, returns)
            print(
                f"closed loop, target {target:g}: mean return {returns.mean():.1f} (std "
                f"{returns.std():.1f}), normalised score {scores.mean():.1f}, over "
                f"{args.eval_episodes} episodes"
            )
            writer.add_scalar("sweep/return_mean", returns.mean(), int(target))
            writer.add_scalar("sweep/normalized_score_mean", scores.mean(), int(target))
            summary[f"eval_return_{target:g}"] = returns.mean()
            summary[f"eval_normalized_score_{target:g}"] = scores.mean()
            if k == 0:  # as every script: one value per episode, step = episode index
                for i, (episode_return, score) in enumerate(zip(returns, scores, strict=True)):
                    writer.add_scalar("eval/episodic_return", episode_return, i)
                    writer.add_scalar("eval/normalized_score", score, i)
        if video_dir:
            paths = []
            for env in eval_envs.envs[: args.video_episodes]:
                if env.recording:  # an episode cut at the last step was never saved
                    env.stop_recording()
                paths.append(os.path.join(video_dir, f"{env.name_prefix}-episode-0.mp4"))
            fps = eval_envs.metadata.get("render_fps", 30)
            stride = math.ceil(fps / TENSORBOARD_VIDEO_FPS)
            for episode, path in enumerate(paths):
                frames = list(iio.imread(path)[::stride, ::2, ::2])
                envs.add_gif(writer, "eval/video", frames, episode, fps / stride)
            if args.track:
                wandb.log({"eval/video": [wandb.Video(path, format="mp4") for path in paths]})
            print(f"{len(paths)} videos in {video_dir}")

    except KeyboardInterrupt:
        writer.flush()
        kept = "logs written so far"
        if args.save_model and update and not os.path.isdir(model_dir):
            with contextlib.suppress(KeyboardInterrupt):  # a second Ctrl-C: no model, no half
                save_model(model, model_dir)
                kept += f", and the model at that update in {model_dir}"
        print(f"interrupted at update={update}: {run_dir} keeps the {kept}", file=sys.stderr)
        raise SystemExit(130) from None
    except OSError as error:  # a full disk in a write that names no file of its own (a video)
        if not is_disk_full(error):
            raise
        raise no_space_left(error.filename or run_dir, error, space_needed()) from None
    eval_envs.close()
    writer.flush()  # a write that failed in TensorBoard's thread is raised here, close hides it
    writer.close()
    if args.track:
        wandb.finish()
    summary.update(final_action_mse=action_loss, train_seconds=train_seconds, updates=update)
    pairs = [f"{k}={v:.4f}" if isinstance(v, float) else f"{k}={v}" for k, v in summary.items()]
    print("summary", *pairs, f"run_dir={run_dir}")
