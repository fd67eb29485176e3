"""ppo_continuous_action.py against Stable-Baselines3's PPO on Hopper-v5, same budget and protocol.

SB3 runs with rl-baselines3-zoo's Hopper-v3 settings (VecNormalize of observations and rewards,
1 env, n_steps 512, batch 32, 5 epochs, gamma 0.999, GAE lambda 0.99, learning rate 9.80828e-5,
entropy 0.00229519, clip 0.2, gradient norm 0.7, value coefficient 0.835671, log std -2, no
orthogonal initialisation, ReLU, 256-256 for both networks); ppo_continuous_action.py with the
flags the README documents. Both get the same number of environment steps and one thread, and
run one after the other, seed by seed, so that both meet the same machine at the same moment.
Protocol: after training, 10 greedy episodes (the mean action, the observation statistics
frozen) on an eval env seeded 10,000 + seed, through the same code, `envs.evaluate`; reported
are those episodes' mean return, its D4RL-normalised score and the training seconds.

    python benchmarks/bench_ppo_continuous_sb3.py [--seeds 0 1] [--timesteps 1000000]
        [--tensorboard-log DIR]

With --tensorboard-log, SB3 logs its training to DIR/Hopper-v5/sb3_ppo_zoo_N (SB3's layout,
which eval_stats.py and benchmarks/plot_learning_curves.py read) beside ours in --runs-dir, so
that both learning curves can be drawn in one picture.

Needs `pip install stable-baselines3==2.9.2` (requirements-dev.txt).
"""

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))
import envs  # noqa: E402

from scripttools import parse_summary  # noqa: E402

EVAL_EPISODES = 10
OURS_FLAGS = "--env-id Hopper-v5 --eval-episodes 10"
SB3_SETTINGS = dict(
    n_steps=512, batch_size=32, n_epochs=5, gamma=0.999, gae_lambda=0.99,
    learning_rate=9.80828e-5, ent_coef=0.00229519, clip_range=0.2, max_grad_norm=0.7,
    vf_coef=0.835671,
)  # fmt: skip


def d4rl_score(episode_return: float) -> float:
    return 100 * (episode_return + 20.272305) / (3234.3 + 20.272305)


def run_sb3(seed: int, timesteps: int, tensorboard_log: str | None) -> tuple[float, float]:
    """Train SB3's PPO (zoo settings); return the greedy mean and the training seconds."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    torch.set_num_threads(1)
    vec_env = VecNormalize(make_vec_env("Hopper-v5", n_envs=1, seed=seed), gamma=0.999)
    policy_kwargs = dict(
        log_std_init=-2, ortho_init=False, activation_fn=torch.nn.ReLU,
        net_arch=dict(pi=[256, 256], vf=[256, 256]),
    )  # fmt: skip
    log = tensorboard_log and os.path.join(tensorboard_log, "Hopper-v5")
    model = PPO("MlpPolicy", vec_env, seed=seed, device="cpu", policy_kwargs=policy_kwargs,
                tensorboard_log=log, **SB3_SETTINGS)  # fmt: skip
    started = time.perf_counter()
    model.learn(timesteps, tb_log_name="sb3_ppo_zoo")
    seconds = time.perf_counter() - started
    vec_env.training = False  # the statistics frozen, as the evaluation of ours

    def act(obs):
        action, _ = model.predict(vec_env.normalize_obs(obs[None]), deterministic=True)
        return np.clip(action[0], -1.0, 1.0)

    evaluation = envs.evaluate(gym.make("Hopper-v5"), act, EVAL_EPISODES, seed + 10_000)
    return evaluation["mean_return"], seconds


def run_ours(seed: int, timesteps: int, runs_dir: Path) -> tuple[float, float]:
    command = [sys.executable, str(ROOT / "ppo_continuous_action.py"), *OURS_FLAGS.split(),
               "--total-timesteps", str(timesteps), "--seed", str(seed),
               "--runs-dir", str(runs_dir)]  # fmt: skip
    result = subprocess.run(command, capture_output=True, text=True, check=True,
                            env=dict(os.environ, OMP_NUM_THREADS="1"))  # fmt: skip
    summary = parse_summary(result.stdout)
    return summary["eval_mean_return"], summary["train_seconds"]


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--timesteps", type=int, default=1_000_000)
    parser.add_argument("--runs-dir", default=str(ROOT / "runs" / "ppo_continuous_sb3"))
    parser.add_argument("--tensorboard-log", help="SB3's TensorBoard folder (default: none)")
    options = parser.parse_args()
    print(f"{time.strftime('%Y-%m-%d %H:%M')}, {options.timesteps} steps, flags: {OURS_FLAGS}")
    rows = []
    for seed in options.seeds:
        for name, run, log_dir in [
            ("SB3 PPO (zoo)", run_sb3, options.tensorboard_log),
            ("ppo_continuous_action.py", run_ours, Path(options.runs_dir)),
        ]:
            mean, seconds = run(seed, options.timesteps, log_dir)
            rows.append(
                f"| {name} | {seed} | {mean:.1f} | {d4rl_score(mean):.1f} | {seconds:.0f} | "
                f"{options.timesteps / seconds:.0f} |"
            )
            print(rows[-1], flush=True)
    print(
        f"\n| implementation | seed | greedy mean ({EVAL_EPISODES} episodes) | D4RL score "
        "| train seconds | steps/s |"
    )
    print("|---|---|---|---|---|---|")
    print("\n".join(rows))
