"""Speed of decision_transformer_eval.py after loading, against one forward per step.

The real checkpoint cannot be downloaded where this was written, so the model is a randomly
initialised DecisionTransformerModel of the checkpoint's architecture
(edbeeching/decision-transformer-gym-hopper-medium: hidden 128, 3 layers, 1 head, state 11,
action 3, max_ep_len 1000; 0.86M parameters) and the data a synthetic D4RL-format dataset.
Speed does not depend on the weights, but episode length does: a random model falls over early,
so the closed loop is also timed with Hopper's unhealthy termination off (every episode 1,000
steps, the target's worst case).

Each figure is wall-clock seconds with the process's CPU seconds beside it. On a machine whose
cores other jobs share, wall time swells (two OpenMP threads that wait on each other suffer
most); with `--threads 1` the CPU seconds stay close to what the run takes on an idle machine.

    python benchmarks/bench_decision_transformer.py [--threads 1] [--baseline-episodes 10]
"""

import os
import platform
import statistics
import sys
import time
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
import tyro
from transformers import DecisionTransformerConfig, DecisionTransformerModel
from transformers.utils import logging as transformers_logging

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import decision_transformer_eval as dte  # noqa: E402


@dataclass
class Args:
    repeats: int = 20
    """timed repetitions of the batched open loop (min and median reported)"""
    episodes: int = 10
    """closed-loop episodes (the target: 10 episodes of up to 1,000 steps)"""
    baseline_episodes: int = 10
    """episodes of the one-episode-at-a-time, one-forward-per-step closed-loop baseline"""
    seed: int = 0
    """seed of the model weights, the synthetic data and the episodes"""
    threads: int = 0
    """torch intra-op threads (0: torch's default, one per core)"""


def synthetic_dataset(rng, trajectories=60):
    """D4RL-format trajectories with hopper's shapes: lengths 130-1000, unit-scale states."""
    data = []
    for _ in range(trajectories):
        n = int(rng.integers(130, 1001))
        data.append(
            {
                "observations": rng.normal(size=(n, 11)).astype(np.float32),
                "actions": rng.uniform(-1, 1, (n, 3)).astype(np.float32),
                "rewards": rng.normal(3.0, 1.0, n).astype(np.float32),
                "terminals": np.zeros(n, dtype=bool),
            }
        )
    return data


def machine():
    """The date and the machine, printed with every measurement: figures are per machine."""
    cpu = platform.processor()
    if os.path.exists("/proc/cpuinfo"):
        with open("/proc/cpuinfo") as f:
            names = [line.split(":", 1)[1].strip() for line in f if line.startswith("model name")]
        cpu = names[0] if names else cpu
    return f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {cpu}, {os.cpu_count()} cores"


class Clock:
    """Wall and CPU seconds of a block."""

    def __enter__(self):
        self.wall, self.cpu = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *_):
        self.wall, self.cpu = time.perf_counter() - self.wall, time.process_time() - self.cpu

    def __str__(self):
        return f"{self.wall:.3f} s (CPU {self.cpu:.3f} s)"


def timed(fn, repeats):
    """Median wall and CPU seconds of repeated calls, and the fastest wall time."""
    clocks = []
    for _ in range(repeats):
        with Clock() as clock:
            fn()
        clocks.append(clock)
    wall = statistics.median(c.wall for c in clocks)
    cpu = statistics.median(c.cpu for c in clocks)
    return f"median {wall:.4f} s (CPU {cpu:.4f} s), fastest {min(c.wall for c in clocks):.4f} s"


@torch.inference_mode()
def padded_batch_forward(model, inputs, context):
    """The plain batched alternative: every step's left-padded window through model(...)."""
    windows = []
    for states, actions, rtg, steps in map(lambda x: [torch.as_tensor(a) for a in x], inputs):
        for t in range(len(states)):
            lo, pad = max(0, t + 1 - context), max(0, context - t - 1)
            windows.append(
                [
                    torch.cat([x.new_zeros((pad, *x.shape[1:])), x[lo : t + 1]])
                    for x in (states, actions, rtg, steps)
                ]
                + [torch.cat([torch.zeros(pad), torch.ones(t + 1 - lo)]).long()]
            )
    s, a, r, ts, mask = (torch.stack(parts) for parts in zip(*windows, strict=True))
    out = model(
        states=s, actions=a, returns_to_go=r.unsqueeze(-1), timesteps=ts, attention_mask=mask
    )
    return out.action_preds[:, -1]


def closed_loop_baseline(model, mean, std, episodes, seed, context=20, max_steps=1000):
    """One episode at a time, one model(...) call per step (the Hugging Face example's loop),
    unhealthy termination off so that every episode runs max_steps steps."""
    env = gym.make("Hopper-v5", max_episode_steps=max_steps, terminate_when_unhealthy=False)
    steps = 0
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        states = torch.zeros(max_steps, 11)
        actions = torch.zeros(max_steps, 3)
        rtg = torch.zeros(max_steps)
        rtg[0] = 3.6
        for t in range(max_steps):
            states[t] = torch.as_tensor((obs - mean) / std)
            h = slice(0, t + 1)
            action = dte.padded_window_action(
                model, states[h], actions[h], rtg[h], torch.arange(t + 1), context
            )
            actions[t] = action
            obs, reward, terminated, truncated, _ = env.step(action.numpy())
            steps += 1
            if terminated or truncated:
                break
            rtg[t + 1] = rtg[t] - reward / 1000.0
    env.close()
    return steps


if __name__ == "__main__":
    args = tyro.cli(Args)
    if args.threads:
        torch.set_num_threads(args.threads)
    transformers_logging.set_verbosity_error()
    torch.manual_seed(args.seed)
    config = DecisionTransformerConfig(
        state_dim=11,
        act_dim=3,
        hidden_size=128,
        n_layer=3,
        n_head=1,
        n_positions=1024,
        max_ep_len=1000,
        action_tanh=True,
    )
    model = DecisionTransformerModel(config).eval()
    print(f"machine: {machine()}")
    print(
        f"model: random DecisionTransformerModel, hidden 128, 3 layers, 1 head, "
        f"{sum(p.numel() for p in model.parameters()):,} parameters; torch "
        f"{torch.__version__}, {torch.get_num_threads()} threads, "
        f"load average {os.getloadavg()[0]:.2f}"
    )
    rng = np.random.default_rng(args.seed)
    data = synthetic_dataset(rng)
    mean, std = dte.state_stats(data)
    returns = [t["rewards"].sum() for t in data]
    lengths = [len(t["rewards"]) for t in data]
    best, low = dte.select_trajectories(returns, lengths, 150)
    inputs = [dte.trajectory_inputs(data[i], mean, std, 1000.0, 120, 1000) for i in (best, low)]

    # Open loop, the SPEC protocol: 2 trajectories x 120 steps, K = 20.
    batched = dte.open_loop_predict(model, inputs, 20)  # also warms up
    loop = [dte.predict_actions_loop(model, *map(torch.as_tensor, x), 20) for x in inputs]
    plain = padded_batch_forward(model, inputs, 20)
    diff = max(np.abs(b - p.numpy()).max() for b, p in zip(batched, loop, strict=True))
    diff_plain = np.abs(np.concatenate(batched) - plain.numpy()).max()
    print(f"open loop, 2 x 120 steps: max |batched - loop| = {diff:.1e}, plain {diff_plain:.1e}")
    fast = timed(lambda: dte.open_loop_predict(model, inputs, 20), args.repeats)
    plain_t = timed(lambda: padded_batch_forward(model, inputs, 20), max(3, args.repeats // 4))
    loop_t = timed(
        lambda: [dte.predict_actions_loop(model, *map(torch.as_tensor, x), 20) for x in inputs], 3
    )
    for name, figures in [
        ("batched, pruned forward (the script)", fast),
        ("batched, left-padded windows through model(...)", plain_t),
        ("one model(...) call per step (baseline)", loop_t),
    ]:
        print(f"  {name}: {figures}")

    # Closed loop: the script's vector-env rollout, one batched forward per step.
    for label, kwargs in [
        ("Hopper-v5 as is (a random model falls early)", {}),
        (
            "unhealthy termination off (every episode 1,000 steps)",
            {"terminate_when_unhealthy": False},
        ),
    ]:
        envs = dte.make_envs("Hopper-v5", args.episodes, 1000, **kwargs)
        with Clock() as clock:
            out = dte.rollout(model, envs, 3600.0, mean, std, 1000.0, 20, args.seed, 1000)
        envs.close()
        steps = int(out["lengths"].sum())
        print(
            f"closed loop, {args.episodes} episodes, {label}: {steps} steps in {clock} "
            f"({steps / clock.wall:.0f} steps/s, longest episode {out['lengths'].max()})"
        )

    # What the environments alone cost: the same vector env, zero actions, 1,000 steps.
    envs = dte.make_envs("Hopper-v5", args.episodes, 1000, terminate_when_unhealthy=False)
    envs.reset(seed=args.seed)
    zeros = np.zeros((args.episodes, 3))
    with Clock() as clock:
        for _ in range(1000):
            envs.step(zeros)
    print(f"  of which the vector env alone (1,000 steps, zero actions): {clock}")
    envs.close()

    with Clock() as clock:
        steps = closed_loop_baseline(model, mean, std, args.baseline_episodes, args.seed)
    print(
        f"closed loop baseline, one episode at a time, one forward per step: "
        f"{args.baseline_episodes} episodes, {steps} steps in {clock} "
        f"({steps / clock.wall:.0f} steps/s)"
    )
    print(f"load average at the end: {os.getloadavg()[0]:.2f}")
