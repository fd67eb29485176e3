"""Training speed of decision_transformer_train.py against the plain recipe, side by side.

The plain recipe is the Decision Transformer paper's Gym training loop as its code and the
Hugging Face example write it: each batch built window by window in Python (`get_batch`, with a
Python-loop discounted cumsum per window), left-padded with the paper's values, the model's own
forward in fp32, AdamW. The script's recipe: windows gathered from arrays prepared once
(`sample_windows`), fused AdamW, GPT-2's own attention matmuls in place of PyTorch's
scaled-dot-product attention, and bf16 autocast where the CPU multiplies bf16 natively
(`--precision auto`: AMX-BF16 or AVX512-BF16; on an AVX2-only CPU bf16 is emulated, 12x
slower than fp32, and the last row is fp32). Rows in between show what each piece gives;
`--no-bf16-rows` leaves out the bf16 rows, which take hours where bf16 is emulated.

Every variant starts from the same initial weights and trains on the same data at the same
batch size and thread count; the variants take turns, a block of updates each, so that a
machine whose speed drifts (shared cores) slows them alike. Reported: the median of the
blocks' updates per second, and the mean action MSE over each variant's last 100 updates,
which must stay within 5% of the plain recipe's. The warmup is shortened (--warmup-updates)
so that the loss has moved by then: over the recipe's 10,000 warmup updates it barely would.

    python benchmarks/bench_decision_transformer_train.py --dataset FILE.pkl [--updates 600]
"""

import os
import pickle
import platform
import random
import sys
import time
from dataclasses import dataclass

import numpy as np
import torch
import tyro
from transformers.utils import logging as transformers_logging

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import decision_transformer_train as dtt  # noqa: E402


@dataclass
class Args:
    dataset: str | None = None
    """a D4RL-format pickle (default: synthetic Hopper-shaped trajectories)"""
    updates: int = 600
    """updates per variant"""
    block: int = 50
    """updates a variant runs before the next one takes its turn"""
    threads: int = 1
    """torch threads, the same for every variant"""
    warmup_updates: int = 100
    """the learning rate's warmup (the recipe's 10,000 would leave the loss where it started)"""
    seed: int = 0
    """seed of the initial weights, the windows and the synthetic data"""
    bf16_rows: bool = True
    """run the rows with bf16 autocast even where this CPU emulates bf16 (hours there)"""


def discount_cumsum(x, gamma):
    """The paper's: a Python loop over the rest of the trajectory."""
    out = np.zeros_like(x)
    out[-1] = x[-1]
    for t in reversed(range(x.shape[0] - 1)):
        out[t] = x[t] + gamma * out[t + 1]
    return out


def paper_get_batch(trajectories, state_mean, state_std, batch_size, K, max_ep_len, scale, rng):
    """The paper's gym/experiment.py get_batch, per window in Python (its padding values)."""
    lengths = np.array([len(t["rewards"]) for t in trajectories])
    chosen = rng.choice(len(trajectories), size=batch_size, p=lengths / lengths.sum())
    s, a, rtg, timesteps, mask = [], [], [], [], []
    for i in chosen:
        traj = trajectories[i]
        si = int(rng.integers(0, len(traj["rewards"])))
        states = traj["observations"][si : si + K]
        tlen = len(states)
        steps = np.minimum(np.arange(si, si + tlen), max_ep_len - 1)
        returns = discount_cumsum(traj["rewards"][si:], 1.0)[:tlen]
        pad = K - tlen
        s.append(
            np.concatenate([np.zeros((pad, states.shape[1])), (states - state_mean) / state_std])
        )
        a.append(np.concatenate([np.full((pad, traj["actions"].shape[1]), -10.0),
                                 traj["actions"][si : si + K]]))  # fmt: skip
        rtg.append(np.concatenate([np.zeros(pad), returns]) / scale)
        timesteps.append(np.concatenate([np.zeros(pad), steps]))
        mask.append(np.concatenate([np.zeros(pad), np.ones(tlen)]))
    return {
        "states": torch.tensor(np.array(s), dtype=torch.float32),
        "actions": torch.tensor(np.array(a), dtype=torch.float32),
        "rtg": torch.tensor(np.array(rtg), dtype=torch.float32),
        "timesteps": torch.tensor(np.array(timesteps), dtype=torch.long),
        "attention_mask": torch.tensor(np.array(mask), dtype=torch.long),
    }


def synthetic(rng, count=300):
    trajectories = []
    for _ in range(count):
        n = int(rng.integers(20, 1001))
        trajectories.append(
            {"observations": rng.normal(size=(n, 11)).astype(np.float32),
             "actions": rng.uniform(-1, 1, (n, 3)).astype(np.float32),
             "rewards": rng.normal(3.0, 1.0, n).astype(np.float32)}
        )  # fmt: skip
    return trajectories


if __name__ == "__main__":
    args = tyro.cli(Args)
    torch.set_num_threads(args.threads)
    transformers_logging.set_verbosity_error()
    if args.dataset:
        with open(args.dataset, "rb") as f:
            trajectories = pickle.load(f)
    else:
        trajectories = synthetic(np.random.default_rng(args.seed))
    recipe = dtt.Args(warmup_updates=args.warmup_updates)
    data = dtt.flatten_dataset(trajectories, recipe.return_scale, recipe.max_episode_steps)
    state_dim, act_dim = data["states"].shape[1], data["actions"].shape[1]
    torch.manual_seed(args.seed)
    random.seed(args.seed)
    initial = dtt.make_model(state_dim, act_dim, recipe).state_dict()

    def paper_batch(rng):
        return paper_get_batch(trajectories, data["state_mean"], data["state_std"],
                               recipe.batch_size, recipe.context, recipe.max_episode_steps,
                               recipe.return_scale, rng)  # fmt: skip

    def script_batch(rng):
        return dtt.sample_windows(data, recipe.batch_size, recipe.context, rng)

    precision, why = dtt.resolve_precision("auto", torch.device("cpu"))
    script_row = f"decision_transformer_train.py ({precision}, {why})"
    # name: (batches, bf16 autocast, fused AdamW, attention)
    variants = {
        "plain recipe (paper's get_batch, fp32, AdamW, SDPA)": (paper_batch, False, False, "sdpa"),
        "+ sample_windows": (script_batch, False, False, "sdpa"),
        "+ sample_windows, fused AdamW": (script_batch, False, True, "sdpa"),
        "+ sample_windows, fused AdamW, eager attention": (script_batch, False, True, "eager"),
        "+ sample_windows, fused AdamW, bf16 autocast": (script_batch, True, True, "sdpa"),
        script_row: (script_batch, precision == "bf16", True, "eager"),
    }
    if not args.bf16_rows:
        variants = {name: row for name, row in variants.items() if not row[1] or name == script_row}
    state = {}
    for name, (_, _, fused, attention) in variants.items():
        recipe.attn_implementation = attention
        model = dtt.make_model(state_dim, act_dim, recipe)
        model.load_state_dict(initial)  # every variant starts from the same weights
        model.train()
        optimizer = torch.optim.AdamW(model.parameters(), lr=recipe.learning_rate,
                                      weight_decay=recipe.weight_decay, fused=fused)  # fmt: skip
        state[name] = {"model": model, "optimizer": optimizer, "losses": [], "speeds": [],
                       "rng": np.random.default_rng(args.seed), "done": 0}  # fmt: skip

    def run_block(name, updates):
        make_batch, bf16, _, _ = variants[name]
        s = state[name]
        model, optimizer = s["model"], s["optimizer"]
        started = time.perf_counter()
        for _ in range(updates):
            for group in optimizer.param_groups:
                group["lr"] = dtt.learning_rate_at(s["done"], recipe)
            batch = make_batch(s["rng"])
            with torch.autocast("cpu", torch.bfloat16, enabled=bf16):
                loss = dtt.action_mse(model, batch)
            optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), recipe.max_grad_norm)
            optimizer.step()
            s["losses"].append(loss.item())
            s["done"] += 1
        return updates / (time.perf_counter() - started)

    for name in variants:  # one-off allocations and kernel set-up, untimed
        run_block(name, 3)
    while any(s["done"] < args.updates + 3 for s in state.values()):
        for name, s in state.items():
            if s["done"] < args.updates + 3:
                s["speeds"].append(run_block(name, min(args.block, args.updates + 3 - s["done"])))

    cpu = torch.cpu.get_capabilities().get("cpu_name") or platform.processor()
    when = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    print(f"{when}, {cpu} ({torch.backends.cpu.get_cpu_capability()}), load "
          f"{os.getloadavg()[0]:.2f}")  # fmt: skip
    print(f"{len(trajectories)} trajectories, batch {recipe.batch_size}, K {recipe.context}, "
          f"{args.updates} updates per variant, {args.threads} thread(s), torch "
          f"{torch.__version__}")  # fmt: skip
    base = state[next(iter(variants))]
    base_speed, base_loss = np.median(base["speeds"]), np.mean(base["losses"][-100:])
    print("| variant | updates/s | speed-up | action MSE, last 100 updates | vs plain |")
    print("|---|---|---|---|---|")
    for name, s in state.items():
        speed, loss = np.median(s["speeds"]), np.mean(s["losses"][-100:])
        print(f"| {name} | {speed:.2f} | x{speed / base_speed:.2f} | {loss:.4f} | "
              f"{100 * (loss / base_loss - 1):+.1f}% |")  # fmt: skip
