"""DDPG, TD3 and SAC on Hopper-v5: the speed of ours beside Stable-Baselines3's, after learning
starts.

Steps per second while learning (one update per env step), measured in this process, one torch
thread, interleaved: each round runs ours and SB3's DDPG, then TD3, then SAC (those named by
`--algorithms`), each for `--steps` env steps after `--learning-starts` random ones (not
timed), and the table gives each one's median over `--rounds` rounds. `--clock cpu` counts this
process's CPU seconds instead of the wall clock's: on a loaded machine the ratio of CPU seconds
is the fairer one (one thread each: CPU seconds are its time on a core). Ours is timed through
the script's own `run_episode` (its update, buffer and actor: all but the per-episode logging);
SB3's is `model.learn`. SB3 with rl-baselines3-zoo's Hopper settings (hyperparams/td3.yml,
sac.yml): TD3 lr 3e-4, batch 256, normal action noise 0.1, train_freq 1, its default 400-300
networks; SAC its defaults (256-256, lr 3e-4, batch 256, autotuned entropy); DDPG as its TD3
but with our 256-256 networks and learning rate 1e-3 (SB3's DDPG: one critic, no smoothing, the
actor every step). SB3's TD3 with our 256-256 networks is a row too, so the networks' size is
not the whole of the difference. The floor is our update alone, without the env: ms per update
on a fixed minibatch from the filled buffer.

    python benchmarks/bench_offpolicy_sb3.py [--rounds 3] [--steps 2000] [--learning-starts 1000]
        [--algorithms ddpg td3 sac] [--clock wall|cpu]
"""

import argparse
import copy
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import ddpg_continuous_action as ddpg  # noqa: E402
import sac_continuous_action as sac  # noqa: E402
import td3_continuous_action as td3  # noqa: E402

ENV_ID = "Hopper-v5"
clock = time.perf_counter  # or time.process_time: --clock


def ours(module, steps: int, learning_starts: int, seed: int) -> tuple[float, float]:
    """Our script's training loop for `steps` steps after `learning_starts` random ones; returns
    its steps/s and the floor, ms per update on a fixed minibatch."""
    args = module.Args(seed=seed, learning_starts=learning_starts, batch_size=256)
    torch.manual_seed(seed)
    env = module.make_env(ENV_ID, None)
    env.reset(seed=seed)
    env.action_space.seed(seed)
    rng = module.sampling_rng(seed)
    agent = nn.ModuleDict(
        {
            "actor": module.Actor(env.observation_space, env.action_space, args.hidden_sizes),
            "critic": (ddpg.Critic if module is ddpg else module.TwinCritic)(
                env.observation_space, env.action_space, args.hidden_sizes
            ),
        }
    )
    buffer = module.ReplayBuffer(args.buffer_size, env.observation_space, env.action_space)
    if module in (ddpg, td3):
        target_agent, extra = copy.deepcopy(agent), ()
        lr = {"actor": args.learning_rate, "critic": args.learning_rate}
    else:
        target_agent = nn.ModuleDict({"critic": copy.deepcopy(agent["critic"])})
        log_alpha = torch.tensor(0.0, requires_grad=True)
        extra = (log_alpha,)
        lr = {"actor": args.policy_lr, "critic": args.q_lr}
    optimizers = {
        name: torch.optim.Adam(agent[name].parameters(), lr=lr[name], fused=True)
        for name in ("actor", "critic")
    }
    if module is sac:
        optimizers["alpha"] = torch.optim.Adam([log_alpha], lr=args.q_lr, fused=True)

    def loop(total: int, global_step: int) -> int:
        args.total_timesteps = total
        while global_step < total:
            _, length, *_ = module.run_episode(
                env, agent, target_agent, optimizers, *extra, buffer, rng, global_step, args
            )
            global_step += length
        return global_step

    global_step = loop(learning_starts, 0)  # the random steps, untimed
    started = clock()
    loop(learning_starts + steps, global_step)
    steps_per_second = steps / (clock() - started)

    sampled = buffer.sample(rng, 1, args.batch_size)
    batch = {k: torch.as_tensor(v[0]) for k, v in sampled.items()}
    started, updates = clock(), 200
    for step in range(updates):
        if module is ddpg:
            ddpg.ddpg_update(agent, target_agent, optimizers, batch, args)
        else:
            update = td3.td3_update if module is td3 else sac.sac_update
            update(agent, target_agent, optimizers, *extra, batch, step, args)
    return steps_per_second, 1000 * (clock() - started) / updates


def sb3(name: str, steps: int, learning_starts: int, seed: int, net_arch=None) -> float:
    """SB3's `learn` for `steps` steps after `learning_starts` random ones; its steps/s."""
    import gymnasium as gym
    from stable_baselines3 import DDPG, SAC, TD3
    from stable_baselines3.common.noise import NormalActionNoise

    env = gym.make(ENV_ID)
    kwargs = dict(learning_starts=learning_starts, seed=seed, device="cpu")
    if net_arch is not None:
        kwargs["policy_kwargs"] = dict(net_arch=net_arch)
    actions = env.action_space.shape[0]
    noise = NormalActionNoise(np.zeros(actions), 0.1 * np.ones(actions))
    if name == "td3":  # the zoo's Hopper-v3 entry
        model = TD3("MlpPolicy", env, learning_rate=3e-4, batch_size=256, train_freq=1,
                    gradient_steps=1, action_noise=noise, **kwargs)  # fmt: skip
    elif name == "ddpg":  # as ours: 256-256 (net_arch), learning rate 1e-3
        model = DDPG("MlpPolicy", env, learning_rate=1e-3, batch_size=256, train_freq=1,
                     gradient_steps=1, action_noise=noise, **kwargs)  # fmt: skip
    else:  # the zoo's Hopper-v3 entry: SB3's defaults but learning_starts
        model = SAC("MlpPolicy", env, **kwargs)
    model.learn(learning_starts)  # the random steps, untimed
    started = clock()
    model.learn(steps, reset_num_timesteps=False)
    return steps / (clock() - started)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--learning-starts", type=int, default=1000)
    parser.add_argument("--algorithms", nargs="+", default=["ddpg", "td3", "sac"],
                        choices=["ddpg", "td3", "sac"])  # fmt: skip
    parser.add_argument("--clock", choices=["wall", "cpu"], default="wall")
    options = parser.parse_args()
    torch.set_num_threads(1)  # as the scripts: one thread per run
    clock = time.process_time if options.clock == "cpu" else time.perf_counter
    modules = {"ddpg": ddpg, "td3": td3, "sac": sac}
    peers = {  # SB3's rows of each algorithm: (label, net_arch)
        "ddpg": [("SB3 (256-256)", [256, 256])],
        "td3": [("SB3 zoo (400-300)", None), ("SB3 (256-256)", [256, 256])],
        "sac": [("SB3 zoo (256-256)", None)],
    }
    rows, floors = {}, {}
    for seed in range(options.rounds):
        n, start = options.steps, options.learning_starts
        for name in options.algorithms:
            sps, floor = ours(modules[name], n, start, seed)
            rows.setdefault(f"{name.upper()} ours (256-256)", []).append(sps)
            floors.setdefault(name.upper(), []).append(floor)
            for label, net_arch in peers[name]:
                value = sb3(name, n, start, seed, net_arch)
                rows.setdefault(f"{name.upper()} {label}", []).append(value)
        print(
            f"round {seed}: " + ", ".join(f"{k} {v[-1]:.1f}" for k, v in rows.items()), flush=True
        )
    per = "CPU second" if options.clock == "cpu" else "second"
    print(f"\n{options.rounds} rounds of {options.steps} learning steps each, median, per {per}")
    print("| implementation | steps/s | s per 100k steps | ours / this |")
    print("|---|---|---|---|")
    medians = {name: statistics.median(values) for name, values in rows.items()}
    for name, value in medians.items():
        mine = medians[f"{name.split()[0]} ours (256-256)"]
        print(f"| {name} | {value:.1f} | {100_000 / value:.0f} | x{mine / value:.2f} |")
    for name, values in floors.items():
        print(f"floor, {name} update alone (no env): {statistics.median(values):.2f} ms")
