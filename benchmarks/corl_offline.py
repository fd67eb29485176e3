"""CORL's own offline TD3+BC and IQL on one of this project's datasets, for a side-by-side of
scores: the same data, seeds, budget and evaluation as `td3_bc.py` and `iql.py`.

CORL's file (corl-team/CORL at eeeeef2, algorithms/offline/td3_bc.py or iql.py, from the
checkout `--corl` names) runs unedited, through its own `train(config)`: its git blob is
checked, and it is imported with stand-ins for the four modules it needs that this machine
lacks, present only while it imports:
  d4rl      `qlearning_dataset(env)`: the dataset's transitions as `envs.transitions()` gives
            them to our scripts (observations, actions, next_observations, rewards, terminals)
  gym       gym 0.23's API over gymnasium's `--env-id`: `seed(s)` seeds the next `reset()`
            (later resets go on with that generator), `reset()` -> obs, `step(a)` -> (obs,
            reward, terminated or truncated, info); `get_normalized_score` by D4RL's references;
            gym 0.23's `TransformObservation(env, f)` and `TransformReward(env, f)`
  pyrallis  `wrap()` the identity: the config is CORL's yaml (`--config`), each value cast by
            its field's type as pyrallis does, with the budget, evaluation, seed and device
            replaced by the flags
  wandb     no-ops
The harness wraps (never edits) CORL's functions: the CPU time of each update (`sample()` to
the end of `train(batch)`, evaluation excluded) as train_seconds, each evaluation into
evals.csv, and a final evaluation after `train()` (CORL's has none) with CORL's `eval_actor`
and its seed (CORL's `config.seed`: it reseeds the env with it at every evaluation).

Out: `--out` (a new folder) gets config.json, evals.csv (one row an evaluation, as it comes)
and, once the run is done, score.csv: a one-row score table eval_stats reads beside our runs
(`python eval_stats.py RUNS CORL_RUNS/*/score.csv`), naming the dataset by its fingerprint.

    git clone https://github.com/corl-team/CORL && git -C CORL checkout eeeeef2
    python benchmarks/corl_offline.py td3_bc --corl CORL --dataset hopper-replay-10th.pkl \
        --seed 0 --total-updates 100000 --out corl_runs/td3_bc_0
"""

import csv
import dataclasses
import hashlib
import importlib.util
import json
import os
import sys
import threading
import time
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import gymnasium
import numpy as np
import torch
import tyro
import yaml

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
import envs  # noqa: E402

CORL_COMMIT = "eeeeef2671235fcce3a3eb255576a207d78840e6"
# git blob ids at CORL_COMMIT: algorithms/offline/<algo>.py and its hopper medium-replay yaml
CORL_BLOBS = {
    "td3_bc": "6ae0379c16a21cbd91e81ab6a70581d3605514dd",
    "iql": "14cec70a54a05a9f0a6187758c84e841cbf151bf",
}
TRAINER_CLASS = {"td3_bc": "TD3_BC", "iql": "ImplicitQLearning"}
ALGORITHM_NAME = {"td3_bc": "corl_td3_bc", "iql": "corl_iql"}  # eval_stats' algorithm column


@dataclass
class Args:
    algorithm: Annotated[Literal["td3_bc", "iql"], tyro.conf.Positional]
    """CORL's file to run: algorithms/offline/td3_bc.py or iql.py"""
    corl: str
    """a checkout of corl-team/CORL at eeeeef2"""
    dataset: str
    """the dataset, as our scripts' --dataset (a pickle in D4RL's layout, a Minari dataset)"""
    out: str
    """the run's folder (a new one)"""
    env_id: str = "Hopper-v5"
    """the gymnasium env CORL evaluates in (and D4RL's references its score is normalised by)"""
    config: str | None = None
    """CORL's yaml (default: configs/offline/ALGORITHM/hopper/medium_replay_v2.yaml)"""
    seed: int = 0
    """CORL's seed: torch, numpy, random and its evaluations' env"""
    total_updates: int = 100_000
    """CORL's max_timesteps (IQL's cosine schedule spans it, as in iql.py)"""
    eval_interval: int = 5000
    """evaluate every this many updates (0: only the final evaluation)"""
    interval_eval_episodes: int = 10
    """episodes of each evaluation during training"""
    eval_episodes: int = 20
    """episodes of the final evaluation"""
    threads: int = 1
    """torch threads"""


# ---------------------------------------------------------------- the stand-ins
def d4rl_dataset(trajectories: list, name: str) -> dict:
    """D4RL's qlearning_dataset layout of exactly the transitions our scripts learn from."""
    steps = envs.transitions(trajectories, name)
    return {
        "observations": steps["obs"],
        "actions": steps["actions"],
        "next_observations": steps["next_obs"],
        "rewards": steps["rewards"],
        "terminals": steps["terminations"],
    }


class Env:  # gym.Env: CORL only names it in type hints
    pass


class OldApiEnv(Env):
    """A gymnasium env speaking gym 0.23's API (see the module's docstring)."""

    def __init__(self, env_id: str):
        self.env = gymnasium.make(env_id)
        self.env_id = env_id
        self.observation_space = self.env.observation_space
        self.action_space = self.env.action_space
        self.next_seed = None

    def seed(self, seed=None):
        self.next_seed = seed
        return [seed]

    def reset(self):
        obs, _ = self.env.reset(seed=self.next_seed)  # None: go on with the seeded generator
        self.next_seed = None
        return obs

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, float(reward), bool(terminated or truncated), info

    def get_normalized_score(self, episode_return):  # D4RL's: a fraction, CORL multiplies
        return envs.normalized_score(self.env_id, episode_return) / 100


class Wrapper(Env):
    def __init__(self, env, f):
        self.env, self.f = env, f

    def __getattr__(self, name):  # gym 0.23 forwards other attributes to the env inside
        if name in ("env", "f"):
            raise AttributeError(name)
        return getattr(self.env, name)

    def seed(self, seed=None):
        return self.env.seed(seed)

    def reset(self):
        return self.env.reset()


class TransformObservation(Wrapper):
    def reset(self):
        return self.f(self.env.reset())

    def step(self, action):
        obs, reward, done, info = self.env.step(action)
        return self.f(obs), reward, done, info


class TransformReward(Wrapper):
    def step(self, action):
        obs, reward, done, info = self.env.step(action)
        return obs, self.f(reward), done, info


def stand_ins(env_id: str, data: dict) -> dict:
    def no_op(*args, **kwargs):
        return None

    d4rl = types.ModuleType("d4rl")
    d4rl.qlearning_dataset = lambda env=None, **kwargs: data  # read once: CORL's to change
    gym = types.ModuleType("gym")
    gym.Env, gym.make = Env, lambda name, **kwargs: OldApiEnv(env_id)
    gym.wrappers = types.SimpleNamespace(
        TransformObservation=TransformObservation, TransformReward=TransformReward
    )
    pyrallis = types.ModuleType("pyrallis")
    pyrallis.wrap, pyrallis.dump = lambda *args, **kwargs: lambda train: train, no_op
    wandb = types.ModuleType("wandb")
    wandb.init = wandb.log = wandb.finish = no_op
    wandb.run = types.SimpleNamespace(save=no_op)
    return {"d4rl": d4rl, "gym": gym, "pyrallis": pyrallis, "wandb": wandb}


def git_blob(path: Path) -> str:
    data = path.read_bytes()
    return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()


def load_corl(path: Path, modules: dict) -> types.ModuleType:
    """CORL's file, unedited, imported with `modules` standing in (nothing else sees them)."""
    saved = {name: sys.modules.get(name) for name in modules}
    sys.modules.update(modules)
    try:
        spec = importlib.util.spec_from_file_location(f"corl_{path.stem}", path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    finally:
        for name, module_before in saved.items():
            if module_before is None:
                sys.modules.pop(name, None)
            else:
                sys.modules[name] = module_before
    return module


def decode(value, annotation):
    """A yaml value as pyrallis decodes it, by its field's type ('3e-4' -> 0.0003)."""
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        if value is None:
            return None
        annotation = next(a for a in typing.get_args(annotation) if a is not type(None))
    if annotation is bool and not isinstance(value, bool):
        raise ValueError(f"not a bool: {value!r}")
    return annotation(value)


def build_config(module, yaml_path: Path, overrides: dict):
    values = yaml.safe_load(yaml_path.read_text())
    fields = {field.name: field for field in dataclasses.fields(module.TrainConfig)}
    if unknown := sorted(set(values) - set(fields)):
        raise SystemExit(f"error: --config {yaml_path}: fields CORL's TrainConfig lacks: {unknown}")
    try:
        values = {key: decode(value, fields[key].type) for key, value in values.items()}
    except (TypeError, ValueError) as error:
        raise SystemExit(f"error: --config {yaml_path}: {error}") from None
    return module.TrainConfig(**{**values, **overrides}), values


def write_whole(path: Path, text: str) -> None:
    """Write a file whole or not at all (a temporary file renamed over it)."""
    partial = path.with_name(path.name + ".partial")
    with open(partial, "w", newline="") as file:
        file.write(text)
        file.flush()
        os.fsync(file.fileno())
    os.replace(partial, path)


def score_table(args: Args, mean: float, fingerprint: str, train_seconds: float) -> str:
    """The run as a one-row score table. A NaN return (a diverged policy) is scored at the
    random policy's return and marked, as eval_stats scores a diverged run of ours."""
    diverged = not np.isfinite(mean)
    score = envs.D4RL_REFERENCES[args.env_id.split("-")[0]][0] if diverged else mean
    row = [args.env_id, ALGORITHM_NAME[args.algorithm], args.seed, f"{score:.4f}", int(diverged)]
    row += [os.path.basename(args.dataset), fingerprint, f"{train_seconds:.2f}"]
    header = "env_id,algorithm,seed,score,diverged,dataset,fingerprint,train_seconds\n"
    return header + ",".join(map(str, row)) + "\n"


def check_args(args: Args) -> tuple[Path, Path]:
    for name in ("total_updates", "interval_eval_episodes", "eval_episodes", "threads"):
        if not getattr(args, name) >= 1:
            raise SystemExit(f"error: --{name.replace('_', '-')} must be >= 1")
    if not args.eval_interval >= 0:
        raise SystemExit("error: --eval-interval must be >= 0")
    if args.seed < 0:
        raise SystemExit(f"error: --seed must be >= 0 (NumPy refuses {args.seed})")
    if envs.normalized_score(args.env_id, 0.0) is None:
        raise SystemExit(f"error: --env-id {args.env_id}: D4RL has no references to score it")
    if os.path.lexists(args.out):
        raise SystemExit(f"error: --out {args.out} exists: name a new folder")
    source = Path(args.corl) / "algorithms" / "offline" / f"{args.algorithm}.py"
    default_yaml = f"configs/offline/{args.algorithm}/hopper/medium_replay_v2.yaml"
    yaml_path = Path(args.config) if args.config else Path(args.corl) / default_yaml
    for path in (source, yaml_path):
        if not path.is_file():
            raise SystemExit(f"error: no file {path} (--corl: a checkout of corl-team/CORL)")
    if (blob := git_blob(source)) != CORL_BLOBS[args.algorithm]:
        raise SystemExit(
            f"error: {source} is not CORL's file at {CORL_COMMIT[:7]} (git blob {blob[:8]}): "
            f"git -C {args.corl} checkout {CORL_COMMIT[:7]}"
        )
    return source, yaml_path


def main(args: Args) -> None:
    source, yaml_path = check_args(args)
    trajectories = envs.load_dataset(args.dataset, args.env_id)
    fingerprint = envs.dataset_fingerprint(trajectories)
    data = d4rl_dataset(trajectories, args.dataset)
    module = load_corl(source, stand_ins(args.env_id, data))
    overrides = {
        "max_timesteps": args.total_updates,
        # CORL evaluates when (t + 1) % eval_freq == 0: past the end means never
        "eval_freq": args.eval_interval or args.total_updates + 1,
        "n_episodes": args.interval_eval_episodes,
        "seed": args.seed,
        "device": "cpu",
        "checkpoints_path": None,
    }
    config, from_yaml = build_config(module, yaml_path, overrides)
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True)
    write_whole(
        out / "config.json",
        json.dumps(
            {
                "corl_commit": CORL_COMMIT,
                "corl_file": str(source),
                "yaml": str(yaml_path),
                "yaml_values": from_yaml,
                "overrides": overrides,
                "config_used": dataclasses.asdict(config),
                "dataset": args.dataset,
                "fingerprint": fingerprint,
                "env_id": args.env_id,
                "torch_threads": args.threads,
            },
            indent=1,
        ),
    )
    evals_path = out / "evals.csv"
    write_whole(evals_path, "update,mean_return,normalized_score,episodes,kind\n")
    state = {"trainer": None, "env": None, "cpu": 0.0, "started": 0.0, "phase": "training"}

    def record(returns, kind: str) -> float:
        mean = float(np.mean(returns))
        score = envs.normalized_score(args.env_id, mean)
        with open(evals_path, "a", newline="") as file:  # a log: a killed run keeps its rows
            csv.writer(file).writerow(
                [state["trainer"].total_it, f"{mean:.4f}", f"{score:.4f}", len(returns), kind]
            )
        return mean

    class TimedBuffer(module.ReplayBuffer):
        def sample(self, batch_size):  # an update starts here in CORL's loop
            state["started"] = time.process_time()
            return super().sample(batch_size)

    class TimedTrainer(getattr(module, TRAINER_CLASS[args.algorithm])):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            state["trainer"] = self

        def train(self, batch):
            log = super().train(batch)
            state["cpu"] += time.process_time() - state["started"]
            return log

    corl_wrap_env, corl_eval_actor = module.wrap_env, module.eval_actor

    def wrap_env(*a, **k):
        state["env"] = corl_wrap_env(*a, **k)
        return state["env"]

    def eval_actor(env, actor, device, n_episodes, seed):
        state["phase"] = f"evaluating ({n_episodes} episodes)"
        returns = corl_eval_actor(env, actor, device=device, n_episodes=n_episodes, seed=seed)
        record(returns, "interval")
        state["phase"] = "training"
        return returns

    def heartbeat():  # a progress line every 30 s, whatever CORL is doing
        while True:
            time.sleep(30.0)
            done = state["trainer"].total_it if state["trainer"] is not None else 0
            print(
                f"progress {state['phase']} update={done}/{args.total_updates} "
                f"train_seconds={state['cpu']:.1f}",
                flush=True,
            )

    module.ReplayBuffer, module.wrap_env, module.eval_actor = TimedBuffer, wrap_env, eval_actor
    setattr(module, TRAINER_CLASS[args.algorithm], TimedTrainer)
    print(f"CORL {CORL_COMMIT[:7]} {source}: {yaml_path} with {overrides}", flush=True)
    print(f"dataset {args.dataset}: {len(data['rewards'])} transitions; sha256:{fingerprint}")
    threading.Thread(target=heartbeat, daemon=True).start()
    try:
        module.train(config)  # CORL's own: normalisation, seeding, its loop and evaluations
        state["phase"] = f"final evaluation ({args.eval_episodes} episodes)"
        trainer = state["trainer"]
        returns = corl_eval_actor(
            state["env"], trainer.actor, config.device, args.eval_episodes, config.seed
        )
    except KeyboardInterrupt:
        raise SystemExit(
            f"error: interrupted at update {state['trainer'] and state['trainer'].total_it}: "
            f"no score written; {evals_path} keeps the evaluations so far"
        ) from None
    mean = record(returns, "final")
    write_whole(out / "score.csv", score_table(args, mean, fingerprint, state["cpu"]))
    if not np.isfinite(mean):
        print(f"diverged: the final return is {mean}; score.csv scores it as a random policy")
    print(f"final evaluation over {args.eval_episodes} episodes: {np.round(returns, 1).tolist()}")
    print(
        f"summary eval_mean_return={mean:.4f} "
        f"eval_normalized_score={envs.normalized_score(args.env_id, mean):.4f} "
        f"train_seconds={state['cpu']:.4f} updates={trainer.total_it} run_dir={out}"
    )


if __name__ == "__main__":
    main(tyro.cli(Args))
