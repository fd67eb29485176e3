"""TD3+BC, IQL and CQL: the speed of one update of td3_bc.py, iql.py and cql.py beside
plain PyTorch's and CORL's.

Updates per second on a CPU, no env, no logging: ours is the script's own update function
(`td3_bc_update`, `iql_update` and the actor's cosine schedule, `cql_update`) on the script's
networks (the twin critics as one batched `TwinCritic`, fused Adam, one `_foreach_lerp_` for
the targets; CQL's penalty samples in one call of the twins, one Gaussian a state however
many draws); the baseline is the same algorithm written as CORL writes it (corl-team/CORL,
algorithms/offline/td3_bc.py, iql.py and cql.py), in plain PyTorch here: each critic its own
nn.Sequential (TD3+BC and CQL: two critics, two Adams; IQL: one TwinQ module of two MLPs, one
Adam), Adam not fused, the targets' Polyak step a Python loop over parameters, the actor's
loss backpropagated into the critics' weights too (TD3+BC, CQL), each loss read with `.item()`
for its log; CQL's actor a torch.distributions tanh-Gaussian run on every repeated state (the
penalty's n samples a state: n rows of the actor each), its samples drawn with autograd on,
then detached, each critic called once per kind of sample. Same hyperparameters on both sides:
batch 256, gamma 0.99, tau 0.005; TD3+BC and IQL 256-256 ReLU, lr 3e-4; TD3+BC alpha 2.5,
policy noise 0.2, noise clip 0.5, policy frequency 2; IQL expectile 0.7, beta 3, weights
clipped at 100, deterministic actor; CQL CORL's hopper settings: 256-256-256 ReLU actor and
critics, policy (and alpha) lr 3e-5, critics' lr 3e-4, cql_alpha 10, 10 actions of each kind,
temperature 1, importance-sampled, no Lagrange, alpha tuned from 1 to an entropy of -3, no
entropy in the target. `--corl DIR` adds CORL's own trainers (`TD3_BC(...).train(batch)`,
`ImplicitQLearning(...).train(batch)`, `ContinuousCQL(...).train(batch)`, orthogonal init,
bc_steps 0) from local copies of its files in DIR (they import DIR/corl_local.py).

The data: random Hopper-shaped tensors (11-dim observations, 3-dim actions in [-1, 1],
100,000 transitions), built once; every side samples 256 indices per update, ours with the
script's `sample`, the others as CORL's ReplayBuffer does. Interleaved: each round runs every
implementation's block of `--updates` updates in turn (the order reversed every other round),
after `--warmup-updates` untimed ones each, so a machine whose speed drifts slows them alike;
the ratio ours / this is paired by round. CQL's update is 25.7x IQL's work (a few updates a
second): its blocks are `--cql-updates` long (default a tenth of --updates, at least 1), its
warm-up shortened in proportion. The matmul floor: the FLOPs of one of our updates, counted by
hand (`td3_bc_flops`, `iql_flops`, `cql_flops`), at this CPU's single-thread fp32 (and bf16)
rate of a (256, 256) x (256, 256) torch.mm, timed in each round beside the updates.
`--compile` adds ours with the whole update through torch.compile (inductor), a row per
precision, compiled in the warm-up.

    python benchmarks/bench_offline.py [--algorithms td3_bc iql cql] [--rounds 5]
        [--updates 200] [--cql-updates 20] [--warmup-updates 50] [--threads 1] [--corl DIR]
        [--seed 0] [--precision fp32 bf16] [--compile]
"""

import argparse
import copy
import importlib.util
import math
import os
import statistics
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.distributions import Normal, TanhTransform, TransformedDistribution

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import cql  # noqa: E402
import iql  # noqa: E402
import td3_bc  # noqa: E402

OBS_DIM, ACT_DIM, TRANSITIONS, BATCH, HIDDEN = 11, 3, 100_000, 256, (256, 256)
CQL_HIDDEN, CQL_N_ACTIONS = (256, 256, 256), 10  # CORL's hopper CQL: cql.py's defaults too
NAMES = {"td3_bc": "TD3+BC", "iql": "IQL", "cql": "CQL"}
MODULES = {"td3_bc": td3_bc, "iql": iql, "cql": cql}


def make_data(seed: int) -> dict:
    """Hopper-shaped random transitions, already normalised (as both scripts hold them)."""
    g = torch.Generator().manual_seed(seed)
    return {
        "obs": torch.randn(TRANSITIONS, OBS_DIM, generator=g),
        "actions": torch.rand(TRANSITIONS, ACT_DIM, generator=g) * 2 - 1,
        "rewards": torch.randn(TRANSITIONS, generator=g),
        "next_obs": torch.randn(TRANSITIONS, OBS_DIM, generator=g),
        "terminations": torch.rand(TRANSITIONS, generator=g) < 0.01,
    }


def corl_columns(data: dict) -> list:
    """The data as CORL's ReplayBuffer holds it: rewards and dones (N, 1), dones float."""
    return [data["obs"], data["actions"], data["rewards"][:, None], data["next_obs"],
            data["terminations"].float()[:, None]]  # fmt: skip


def corl_sample(columns: list, rng: np.random.RandomState) -> list:
    """CORL's ReplayBuffer.sample: numpy indices, the tensors indexed with them."""
    indices = rng.randint(0, len(columns[0]), size=BATCH)
    return [column[indices] for column in columns]


# Ours: the scripts' networks, optimizers and update functions, set up as their main blocks do.


def ours(algorithm: str, data: dict, seed: int, precision: str = "fp32", backend=None):
    """A function running `n` of our updates, with its own networks and sampling stream, in
    the script's training loop's autocast (bf16 or fp32); with a `backend` ('inductor'), the
    whole update through torch.compile."""
    module = MODULES[algorithm]
    args = module.Args(seed=seed)
    obs_space = gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (ACT_DIM,), np.float32)
    torch.manual_seed(seed)
    nets = {
        "normalizer": module.Normalizer(obs_space),
        "actor": module.Actor(obs_space, action_space, args.hidden_sizes),
        "critic": module.TwinCritic(obs_space, action_space, args.hidden_sizes),
    }
    if algorithm == "iql":
        nets["value"] = iql.ValueNetwork(obs_space, args.hidden_sizes)
    agent = nn.ModuleDict(nets)
    target_agent = copy.deepcopy(agent)
    adam = lambda params, lr: torch.optim.Adam(params, lr=lr, fused=True)  # noqa: E731
    if algorithm == "cql":  # as cql.py's main block: --autotune, alpha from 1 at the actor's lr
        log_alpha = torch.tensor(math.log(1.0), requires_grad=True)
        optimizers = {
            "actor": adam(agent["actor"].parameters(), args.policy_lr),
            "critic": adam(agent["critic"].parameters(), args.q_lr),
            "alpha": adam([log_alpha], args.policy_lr),
        }
    else:
        optimizers = {
            name: adam(agent[name].parameters(), args.learning_rate)
            for name in nets
            if name != "normalizer"
        }
    rng, step = module.sampling_rng(seed), 0
    if algorithm == "iql":
        schedule = torch.optim.lr_scheduler.CosineAnnealingLR(
            optimizers["actor"], args.total_updates
        )

    def update(batch: dict, step: int) -> None:
        if algorithm == "td3_bc":
            td3_bc.td3_bc_update(agent, target_agent, optimizers, batch, step, args)
        elif algorithm == "iql":
            iql.iql_update(agent, target_agent, optimizers, batch, args)
        else:
            cql.cql_update(agent, target_agent, optimizers, log_alpha, batch, args)

    if backend:  # dynamo cuts it at each backward and optimizer step; compiled in the warm-up
        update = torch.compile(update, backend=backend)

    def run(n: int) -> None:
        nonlocal step
        for _ in range(n):
            step += 1
            batch = module.sample(data, rng, args.batch_size)
            with torch.autocast("cpu", torch.bfloat16, enabled=precision == "bf16"):
                update(batch, step)
            if algorithm == "iql":
                schedule.step()

    run.agent = agent  # the networks it trains, for the tests
    return run


# The baseline: plain PyTorch, CORL's way (written from reading its files, not copied).


def mlp(sizes, output=None) -> nn.Sequential:
    """Linear-ReLU layers, a last Linear, then `output` (an activation module) if given."""
    layers = []
    for fan_in, fan_out in zip(sizes[:-2], sizes[1:-1], strict=True):
        layers += [nn.Linear(fan_in, fan_out), nn.ReLU()]
    layers.append(nn.Linear(sizes[-2], sizes[-1]))
    return nn.Sequential(*layers, *([output] if output is not None else []))


def polyak(target: nn.Module, source: nn.Module, tau: float) -> None:
    """CORL's soft_update: one copy_ per parameter, in a Python loop."""
    for target_param, param in zip(target.parameters(), source.parameters(), strict=True):
        target_param.data.copy_((1 - tau) * target_param.data + tau * param.data)


def baseline_td3_bc(columns: list, seed: int, lr=3e-4, gamma=0.99, tau=0.005, alpha=2.5,
                    policy_noise=0.2, noise_clip=0.5, policy_freq=2):  # fmt: skip
    torch.manual_seed(seed)
    actor = mlp([OBS_DIM, *HIDDEN, ACT_DIM], nn.Tanh())  # max_action 1: no scaling
    q1, q2 = mlp([OBS_DIM + ACT_DIM, *HIDDEN, 1]), mlp([OBS_DIM + ACT_DIM, *HIDDEN, 1])
    actor_target, q1_target, q2_target = (copy.deepcopy(m) for m in (actor, q1, q2))
    actor_opt, q1_opt, q2_opt = (torch.optim.Adam(m.parameters(), lr=lr) for m in (actor, q1, q2))
    rng, step = np.random.RandomState(seed), 0

    def run(n: int) -> None:
        nonlocal step
        for _ in range(n):
            step += 1
            obs, actions, rewards, next_obs, dones = corl_sample(columns, rng)
            log = {}
            with torch.no_grad():
                noise = (torch.randn_like(actions) * policy_noise).clamp(-noise_clip, noise_clip)
                next_actions = (actor_target(next_obs) + noise).clamp(-1.0, 1.0)
                next_sa = torch.cat([next_obs, next_actions], 1)
                next_q = torch.min(q1_target(next_sa), q2_target(next_sa))
                target = rewards + (1 - dones) * gamma * next_q
            sa = torch.cat([obs, actions], 1)
            critic_loss = F.mse_loss(q1(sa), target) + F.mse_loss(q2(sa), target)
            log["critic_loss"] = critic_loss.item()
            q1_opt.zero_grad()
            q2_opt.zero_grad()
            critic_loss.backward()
            q1_opt.step()
            q2_opt.step()
            if step % policy_freq == 0:
                pi = actor(obs)
                q = q1(torch.cat([obs, pi], 1))  # q1's weights keep requires_grad, as CORL's
                actor_loss = -alpha / q.abs().mean().detach() * q.mean() + F.mse_loss(pi, actions)
                log["actor_loss"] = actor_loss.item()
                actor_opt.zero_grad()
                actor_loss.backward()
                actor_opt.step()
                polyak(q1_target, q1, tau)
                polyak(q2_target, q2, tau)
                polyak(actor_target, actor, tau)

    return run


class TwinQ(nn.Module):
    """CORL's IQL critic: two MLPs in one module (one optimizer), squeezed outputs."""

    def __init__(self):
        super().__init__()
        self.q1 = mlp([OBS_DIM + ACT_DIM, *HIDDEN, 1])
        self.q2 = mlp([OBS_DIM + ACT_DIM, *HIDDEN, 1])

    def both(self, obs, actions):
        sa = torch.cat([obs, actions], 1)
        return self.q1(sa).squeeze(-1), self.q2(sa).squeeze(-1)

    def forward(self, obs, actions):
        return torch.min(*self.both(obs, actions))


def baseline_iql(columns: list, seed: int, lr=3e-4, gamma=0.99, tau=0.005, expectile=0.7,
                 beta=3.0, max_weight=100.0, max_steps=1_000_000):  # fmt: skip
    torch.manual_seed(seed)
    qf, vf = TwinQ(), mlp([OBS_DIM, *HIDDEN, 1])
    actor = mlp([OBS_DIM, *HIDDEN, ACT_DIM], nn.Tanh())  # deterministic, max_action 1
    q_target = copy.deepcopy(qf).requires_grad_(False)
    q_opt, v_opt, actor_opt = (torch.optim.Adam(m.parameters(), lr=lr) for m in (qf, vf, actor))
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(actor_opt, max_steps)
    rng = np.random.RandomState(seed)

    def run(n: int) -> None:
        for _ in range(n):
            obs, actions, rewards, next_obs, dones = corl_sample(columns, rng)
            log = {}
            with torch.no_grad():
                next_v = vf(next_obs).squeeze(-1)
            with torch.no_grad():  # V: an upper expectile of the target twins' min
                target_q = q_target(obs, actions)
            adv = target_q - vf(obs).squeeze(-1)
            v_loss = torch.mean(torch.abs(expectile - (adv < 0).float()) * adv**2)
            log["value_loss"] = v_loss.item()
            v_opt.zero_grad()
            v_loss.backward()
            v_opt.step()
            targets = rewards.squeeze(-1) + (1 - dones.squeeze(-1)) * gamma * next_v.detach()
            qs = qf.both(obs, actions)
            q_loss = sum(F.mse_loss(q, targets) for q in qs) / len(qs)
            log["q_loss"] = q_loss.item()
            q_opt.zero_grad()
            q_loss.backward()
            q_opt.step()
            polyak(q_target, qf, tau)
            weights = torch.exp(beta * adv.detach()).clamp(max=max_weight)
            actor_loss = torch.mean(weights * torch.sum((actor(obs) - actions) ** 2, dim=1))
            log["actor_loss"] = actor_loss.item()
            actor_opt.zero_grad()
            actor_loss.backward()
            actor_opt.step()
            schedule.step()

    return run


class TanhGaussianActor(nn.Module):
    """CORL's CQL actor: an MLP to a mean and a log std, the log std times a learned scalar
    (from 1) plus another (from -1), clamped to [-20, 2], a torch.distributions tanh-Gaussian.
    With `repeat`, each state is repeated (batch, repeat, obs) through the whole network."""

    def __init__(self):
        super().__init__()
        self.network = mlp([OBS_DIM, *CQL_HIDDEN, 2 * ACT_DIM])
        self.log_std_scale = nn.Parameter(torch.tensor(1.0))
        self.log_std_shift = nn.Parameter(torch.tensor(-1.0))

    def forward(self, obs, repeat=None):
        if repeat is not None:
            obs = obs.unsqueeze(1).repeat_interleave(repeat, dim=1)
        mean, log_std = self.network(obs).split(ACT_DIM, dim=-1)
        log_std = (self.log_std_scale * log_std + self.log_std_shift).clamp(-20.0, 2.0)
        pi = TransformedDistribution(Normal(mean, log_std.exp()), TanhTransform(cache_size=1))
        actions = pi.rsample()  # max_action 1: no scaling
        return actions, pi.log_prob(actions).sum(-1)


class QFunction(nn.Module):
    """CORL's CQL critic: one MLP; actions (batch, n, act) are valued at their state repeated
    n times, one (batch * n)-row call, Q shaped (batch, n)."""

    def __init__(self):
        super().__init__()
        self.network = mlp([OBS_DIM + ACT_DIM, *CQL_HIDDEN, 1])

    def forward(self, obs, actions):
        if actions.ndim == 2:
            return self.network(torch.cat([obs, actions], 1)).squeeze(-1)
        n = actions.shape[1]
        obs = obs.unsqueeze(1).repeat_interleave(n, dim=1).reshape(-1, OBS_DIM)
        sa = torch.cat([obs, actions.reshape(-1, ACT_DIM)], 1)
        return self.network(sa).squeeze(-1).reshape(-1, n)


def baseline_cql(columns: list, seed: int, policy_lr=3e-5, q_lr=3e-4, gamma=0.99, tau=0.005,
                 cql_alpha=10.0, n=CQL_N_ACTIONS, temperature=1.0):  # fmt: skip
    torch.manual_seed(seed)
    actor, q1, q2 = TanhGaussianActor(), QFunction(), QFunction()
    q1_target, q2_target = copy.deepcopy(q1), copy.deepcopy(q2)
    actor_opt = torch.optim.Adam(actor.parameters(), lr=policy_lr)
    q1_opt, q2_opt = (torch.optim.Adam(m.parameters(), lr=q_lr) for m in (q1, q2))
    log_alpha = nn.Parameter(torch.tensor(0.0))  # alpha from 1, tuned at the actor's rate
    alpha_opt = torch.optim.Adam([log_alpha], lr=policy_lr)
    log_uniform = math.log(0.5**ACT_DIM)  # the density of uniform actions in [-1, 1]^3
    rng = np.random.RandomState(seed)

    def run(updates: int) -> None:
        for _ in range(updates):
            obs, actions, rewards, next_obs, dones = corl_sample(columns, rng)
            # all three losses first, then the steps: alpha's, the actor's, the critics'
            new_actions, log_pi = actor(obs)
            alpha_loss = -(log_alpha * (log_pi + -ACT_DIM).detach()).mean()
            alpha = log_alpha.exp()
            q_new = torch.min(q1(obs, new_actions), q2(obs, new_actions))
            policy_loss = (alpha * log_pi - q_new).mean()  # into the critics' weights too
            log = {"log_pi": log_pi.mean().item(), "policy_loss": policy_loss.item(),
                   "alpha_loss": alpha_loss.item(), "alpha": alpha.item()}  # fmt: skip
            q_data = q1(obs, actions), q2(obs, actions)
            next_actions, _ = actor(next_obs)  # no entropy in the target
            target_q = torch.min(*(q(next_obs, next_actions) for q in (q1_target, q2_target)))
            targets = (rewards + (1 - dones) * gamma * target_q[:, None].detach()).squeeze(-1)
            random_actions = actions.new_empty((len(obs), n, ACT_DIM)).uniform_(-1, 1)
            current, current_log_pi = (x.detach() for x in actor(obs, repeat=n))
            following, following_log_pi = (x.detach() for x in actor(next_obs, repeat=n))
            qf_loss = 0
            for i, (q, q_at_data) in enumerate(zip((q1, q2), q_data, strict=True), 1):
                q_rand, q_current, q_next = (q(obs, a) for a in (random_actions, current,
                                                                 following))  # fmt: skip
                q_std = torch.std(torch.cat([q_rand, q_at_data[:, None], q_next, q_current], 1), 1)
                weighted = torch.cat([q_rand - log_uniform, q_next - following_log_pi,
                                      q_current - current_log_pi], 1)  # fmt: skip
                gap = (temperature * torch.logsumexp(weighted / temperature, 1) - q_at_data).mean()
                td_loss = F.mse_loss(q_at_data, targets.detach())
                qf_loss = qf_loss + td_loss + cql_alpha * gap
                logged = {"loss": td_loss, "average": q_at_data.mean(), "std": q_std.mean(),
                          "rand": q_rand.mean(), "diff": gap, "min_loss": cql_alpha * gap,
                          "current": q_current.mean(), "next": q_next.mean()}  # fmt: skip
                log |= {f"q{i}_{key}": value.item() for key, value in logged.items()}
            log["average_target_q"] = target_q.mean().item()
            alpha_opt.zero_grad()
            alpha_loss.backward()
            alpha_opt.step()
            actor_opt.zero_grad()
            policy_loss.backward()
            actor_opt.step()
            q1_opt.zero_grad()
            q2_opt.zero_grad()
            qf_loss.backward(retain_graph=True)  # as CORL's
            q1_opt.step()
            q2_opt.step()
            polyak(q1_target, q1, tau)
            polyak(q2_target, q2, tau)

    return run


# CORL's own trainer classes, from the local copies in --corl DIR.


def load_corl(directory: str, name: str):
    """DIR/name.py as module `corl_<name>` (our scripts hold the names td3_bc, iql, cql)."""
    if directory not in sys.path:
        sys.path.insert(0, directory)  # for its `from corl_local import ...`
    spec = importlib.util.spec_from_file_location(f"corl_{name}", Path(directory) / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def corl(algorithm: str, directory: str, columns: list, seed: int):
    module = load_corl(directory, algorithm)
    torch.manual_seed(seed)
    adam = lambda m: torch.optim.Adam(m.parameters(), lr=3e-4)  # noqa: E731
    if algorithm == "td3_bc":
        actor = module.Actor(OBS_DIM, ACT_DIM, 1.0)
        critic_1, critic_2 = module.Critic(OBS_DIM, ACT_DIM), module.Critic(OBS_DIM, ACT_DIM)
        trainer = module.TD3_BC(max_action=1.0, actor=actor, actor_optimizer=adam(actor),
                                critic_1=critic_1, critic_1_optimizer=adam(critic_1),
                                critic_2=critic_2, critic_2_optimizer=adam(critic_2),
                                discount=0.99, tau=0.005, policy_noise=0.2, noise_clip=0.5,
                                policy_freq=2, alpha=2.5, device="cpu")  # fmt: skip
    elif algorithm == "iql":
        q, v = module.TwinQ(OBS_DIM, ACT_DIM), module.ValueFunction(OBS_DIM)
        actor = module.DeterministicPolicy(OBS_DIM, ACT_DIM, 1.0, dropout=None)
        trainer = module.ImplicitQLearning(max_action=1.0, actor=actor,
                                           actor_optimizer=adam(actor), q_network=q,
                                           q_optimizer=adam(q), v_network=v, v_optimizer=adam(v),
                                           iql_tau=0.7, beta=3.0, max_steps=1_000_000,
                                           discount=0.99, tau=0.005, device="cpu")  # fmt: skip
    else:  # as CORL's main block builds it, with its configs/offline/cql/hopper settings
        critic_1, critic_2 = (module.FullyConnectedQFunction(OBS_DIM, ACT_DIM, orthogonal_init=True,
                              n_hidden_layers=len(CQL_HIDDEN)) for _ in range(2))  # fmt: skip
        actor = module.TanhGaussianPolicy(OBS_DIM, ACT_DIM, 1.0, log_std_multiplier=1.0,
                                          orthogonal_init=True)  # fmt: skip
        critic_adam = lambda m: torch.optim.Adam(m.parameters(), lr=3e-4)  # noqa: E731
        trainer = module.ContinuousCQL(critic_1=critic_1, critic_1_optimizer=critic_adam(critic_1),
                                       critic_2=critic_2, critic_2_optimizer=critic_adam(critic_2),
                                       actor=actor,
                                       actor_optimizer=torch.optim.Adam(actor.parameters(), 3e-5),
                                       target_entropy=-ACT_DIM, discount=0.99,
                                       alpha_multiplier=1.0, use_automatic_entropy_tuning=True,
                                       backup_entropy=False, policy_lr=3e-5, qf_lr=3e-4,
                                       soft_target_update_rate=0.005, bc_steps=0,
                                       target_update_period=1, cql_n_actions=CQL_N_ACTIONS,
                                       cql_importance_sample=True, cql_lagrange=False,
                                       cql_target_action_gap=-1.0, cql_temp=1.0, cql_alpha=10.0,
                                       cql_max_target_backup=False, cql_clip_diff_min=-np.inf,
                                       cql_clip_diff_max=np.inf, device="cpu")  # fmt: skip
    rng = np.random.RandomState(seed)

    def run(n: int) -> None:
        for _ in range(n):
            trainer.train(corl_sample(columns, rng))

    return run


# The matmul floor.


def layers(sizes) -> list[int]:
    """Multiply-adds per sample of each layer's matmul, input to output: in * out."""
    return [fan_in * fan_out for fan_in, fan_out in zip(sizes[:-1], sizes[1:], strict=True)]


def td3_bc_flops(batch=BATCH, obs=OBS_DIM, act=ACT_DIM, hidden=HIDDEN, policy_frequency=2):
    """FLOPs (2 per multiply-add) of one td3_bc_update, its actor's share averaged over
    `policy_frequency` updates: only the matmuls (elementwise work, Adam, Polyak: not counted).
    Per layer, a forward and each gradient (weights', input's) are one matmul of in * out
    multiply-adds per sample; the input's gradient is skipped where the input needs none."""
    actor, critic = layers([obs, *hidden, act]), layers([obs + act, *hidden, 1])
    macs = sum(actor)  # target actor forward on s'
    macs += 2 * sum(critic)  # target twin critics forward on (s', a')
    macs += 2 * sum(critic)  # twin critics forward on (s, a)
    macs += 2 * sum(critic)  # their backward: every layer's weight gradient
    macs += 2 * sum(critic[1:])  # and the input gradients, none at the first layer (s, a data)
    actor_step = sum(actor)  # every policy_frequency-th update: actor forward on s
    actor_step += sum(actor)  # actor backward: every layer's weight gradient
    actor_step += sum(actor[1:])  # and the input gradients, none at the first layer (s)
    actor_step += sum(critic)  # critic 1 forward on (s, mu(s))
    actor_step += sum(critic)  # its backward, input gradients only (weights frozen), first layer
    # included (down to mu(s))
    return 2 * batch * (macs + actor_step / policy_frequency)


def iql_flops(batch=BATCH, obs=OBS_DIM, act=ACT_DIM, hidden=HIDDEN):
    """FLOPs (2 per multiply-add) of one iql_update's matmuls, counted as td3_bc_flops."""
    actor, critic, value = (layers([obs, *hidden, act]), layers([obs + act, *hidden, 1]),
                            layers([obs, *hidden, 1]))  # fmt: skip
    macs = 2 * sum(critic)  # target twin critics forward on (s, a)
    macs += 2 * sum(value)  # V forward on s' (the TD target) and on s (the expectile loss)
    macs += sum(value) + sum(value[1:])  # V backward: weight gradients, input ones but the first
    macs += 2 * sum(critic)  # twin critics forward on (s, a)
    macs += 2 * (sum(critic) + sum(critic[1:]))  # their backward, as V's
    macs += sum(actor)  # actor forward on s
    macs += sum(actor) + sum(actor[1:])  # actor backward, as V's
    return 2 * batch * macs


def cql_flops(batch=BATCH, obs=OBS_DIM, act=ACT_DIM, hidden=CQL_HIDDEN, n_actions=CQL_N_ACTIONS):
    """FLOPs (2 per multiply-add) of one cql_update's matmuls, counted as td3_bc_flops (cql.py's
    hand count, the comment above cql_update: 13.49 GFLOP at the defaults)."""
    actor, critic = layers([obs, *hidden, 2 * act]), layers([obs + act, *hidden, 1])
    rows = (1 + 3 * n_actions) * batch  # the data's actions and 3n samples a state, one call
    twins = 2 * sum(critic)  # twin critics forward on every row
    twins += 2 * sum(critic)  # their backward: every layer's weight gradient
    twins += 2 * sum(critic[1:])  # and the input gradients, none at the first (no grad there)
    macs = 2 * sum(critic)  # target twin critics forward on (s', a')
    macs += 2 * sum(actor)  # the actor forward on s and on s', no gradient (one row a state)
    macs += sum(actor)  # the actor's step: forward on s
    macs += sum(actor) + sum(actor[1:])  # its backward: weight gradients, input ones but the first
    macs += 2 * sum(critic)  # the frozen twins forward on (s, a ~ pi(.|s))
    macs += 2 * sum(critic)  # their backward, input gradients only, first layer included
    return 2 * (rows * twins + batch * macs)


FLOPS = {"td3_bc": td3_bc_flops, "iql": iql_flops, "cql": cql_flops}


def matmul_gflops(count: int, size: int = 256, dtype=torch.float32) -> float:
    """torch.mm of (size, size) x (size, size) in `dtype`, `count` of them, into one output
    tensor, per CPU second of this process."""
    a, b = torch.randn(size, size, dtype=dtype), torch.randn(size, size, dtype=dtype)
    out = torch.empty(size, size, dtype=dtype)
    for _ in range(5):
        torch.mm(a, b, out=out)
    started = time.process_time()
    for _ in range(count):
        torch.mm(a, b, out=out)
    return 2 * size**3 * count / (time.process_time() - started) / 1e9


def cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as file:
            for line in file:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return torch.cpu.get_capabilities().get("cpu_name") or "unknown CPU"


def load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def rate(value: float) -> str:
    """Updates per second to three figures or more: 1234, 123, 12.3, 1.23."""
    return f"{value:.{max(0, 2 - math.floor(math.log10(value)))}f}" if value > 0 else "0"


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algorithms", nargs="+", default=list(NAMES), choices=list(NAMES))
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--updates", type=int, default=200, help="timed updates of TD3+BC "
                        "and IQL per round per implementation")  # fmt: skip
    parser.add_argument("--cql-updates", type=int,
                        help="CQL's timed updates per round per implementation (default: a tenth "
                        "of --updates, at least 1; its warm-up is shortened alike)")  # fmt: skip
    parser.add_argument("--warmup-updates", type=int, default=50,
                        help="untimed updates of each implementation first")  # fmt: skip
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--corl", metavar="DIR",
                        help="also time CORL's trainers: DIR/td3_bc.py, DIR/iql.py, "
                        "DIR/cql.py (those of --algorithms) and DIR/corl_local.py")  # fmt: skip
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--precision", nargs="+", choices=["fp32", "bf16"],
                        help="ours in each (default: fp32, and bf16 where this CPU has it "
                        "natively, as the scripts' --precision auto)")  # fmt: skip
    parser.add_argument("--compile", action="store_true",
                        help="also ours with the whole update through torch.compile (inductor; "
                        "needs a C++ compiler), a row per precision")  # fmt: skip
    options = parser.parse_args()
    if options.cql_updates is None:
        options.cql_updates = max(1, options.updates // 10)
    if min(options.rounds, options.updates, options.cql_updates) < 1 or options.warmup_updates < 0:
        parser.error(
            "--rounds, --updates and --cql-updates must be at least 1, --warmup-updates at least 0"
        )
    if options.compile:
        from torch._inductor import cpp_builder, exc

        try:  # inductor's CPU code is C++: without a compiler every compiled row would fail
            cpp_builder.get_cpp_compiler()
        except exc.InvalidCxxCompiler:
            parser.error("--compile: inductor finds no C++ compiler (g++) on this machine")
    corl_files = [f"{algorithm}.py" for algorithm in options.algorithms] + ["corl_local.py"]
    if options.corl and not all((Path(options.corl) / f).is_file() for f in corl_files):
        parser.error(f"--corl {options.corl}: needs {', '.join(corl_files)} there")
    # CQL's blocks are shorter, its warm-up in proportion (rounded up): the same share of each
    updates = {NAMES[a]: options.updates for a in NAMES} | {"CQL": options.cql_updates}
    warmups = {NAMES[a]: options.warmup_updates for a in NAMES}
    warmups["CQL"] = math.ceil(options.warmup_updates * options.cql_updates / options.updates)
    torch.set_num_threads(options.threads)
    load_start = load()
    print(f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {cpu_name()} "
          f"({torch.backends.cpu.get_cpu_capability()}), torch {torch.__version__}, "
          f"{options.threads} thread(s), load {load_start}", flush=True)  # fmt: skip

    cpu = torch.device("cpu")
    precisions = options.precision or sorted({"fp32", td3_bc.resolve_precision("auto", cpu)[0]})
    print(f"ours in {' and '.join(precisions)}: {td3_bc.resolve_precision('auto', cpu)[1]}")
    data = make_data(options.seed)
    columns = corl_columns(data)
    runners = {}  # (algorithm, implementation) -> run(n)
    for algorithm in options.algorithms:
        name = NAMES[algorithm]
        baseline = {"td3_bc": baseline_td3_bc, "iql": baseline_iql, "cql": baseline_cql}[algorithm]
        for precision in precisions:
            runners[name, f"ours {precision}"] = ours(algorithm, data, options.seed, precision)
            if options.compile:
                runners[name, f"ours {precision} compiled"] = ours(
                    algorithm, data, options.seed, precision, "inductor"
                )
        runners[name, "baseline (CORL's way)"] = baseline(columns, options.seed)
        if options.corl:
            runners[name, "CORL"] = corl(algorithm, options.corl, columns, options.seed)
    for (name, _), run in runners.items():  # one-off allocations, the optimizers' state: untimed
        run(warmups[name])

    # CPU seconds of this process (one thread): what other jobs on the machine take is not
    # counted, so a loaded machine slows every implementation alike and the ratios hold
    speeds = {key: [] for key in runners}
    gflops = {precision: [] for precision in precisions}
    dtypes = {"fp32": torch.float32, "bf16": torch.bfloat16}
    for round_ in range(options.rounds):
        order = list(runners) if round_ % 2 == 0 else list(reversed(runners))
        for key in order:
            started = time.process_time()
            runners[key](updates[key[0]])
            speeds[key].append(updates[key[0]] / (time.process_time() - started))
        for precision in precisions:
            gflops[precision].append(matmul_gflops(options.updates, dtype=dtypes[precision]))
        print(f"round {round_ + 1}: " + ", ".join(
            f"{a} {i} {rate(v[-1])}" for (a, i), v in speeds.items()) + "; matmul " + ", ".join(
            f"{p} {g[-1]:.1f} GFLOPS" for p, g in gflops.items()), flush=True)  # fmt: skip

    groups = {}  # (updates, warm-up) -> the algorithms' names
    for algorithm in options.algorithms:
        name = NAMES[algorithm]
        groups.setdefault((updates[name], warmups[name]), []).append(name)
    blocks = "; ".join(f"{' and '.join(names)} {n} update{'s' * (n != 1)} (after {w} untimed)"
                       for (n, w), names in groups.items())  # fmt: skip
    print(f"\n{options.rounds} rounds, a block per implementation in each: {blocks}; batch "
          f"{BATCH}, {TRANSITIONS:,} random Hopper-shaped transitions; updates per CPU "
          f"second")  # fmt: skip
    head = " | ".join(f"round {r + 1}" for r in range(options.rounds))
    ratio_heads = " | ".join(f"ours {p} / this: median [range]" for p in precisions)
    print(f"| algorithm | implementation | {head} | median | {ratio_heads} |")
    print("|---|---|" + "---|" * (options.rounds + 1 + len(precisions)))
    for (algorithm, implementation), values in speeds.items():
        ratio_cells = []
        for precision in precisions:
            ratios = [a / b for a, b in zip(speeds[algorithm, f"ours {precision}"], values,
                                            strict=True)]  # fmt: skip
            ratio_cells.append(
                "" if implementation == f"ours {precision}"
                else f"x{statistics.median(ratios):.2f} [{min(ratios):.2f}, {max(ratios):.2f}]"
            )  # fmt: skip
        cells = " | ".join(rate(v) for v in values)
        print(f"| {algorithm} | {implementation} | {cells} | {rate(statistics.median(values))} "
              f"| {' | '.join(ratio_cells)} |")  # fmt: skip

    for precision, rates in gflops.items():
        gflop_rate = statistics.median(rates)
        print(f"\nmatmul rate: {gflop_rate:.1f} GFLOPS {precision}, (256, 256) x (256, 256) "
              f"torch.mm, {options.threads} thread(s), median of the rounds [{min(rates):.1f}, "
              f"{max(rates):.1f}]")  # fmt: skip
        for algorithm in options.algorithms:
            name = NAMES[algorithm]
            flops = FLOPS[algorithm]()
            floor = gflop_rate * 1e9 / flops
            mine = statistics.median(speeds[name, f"ours {precision}"])
            print(f"{name}: {flops / 1e6:.1f} MFLOP of matmuls per update of ours; {precision} "
                  f"matmul floor {rate(floor)} updates/s; ours {precision} {rate(mine)}, "
                  f"{mine / floor:.0%} of it")  # fmt: skip
    print(f"load average at start {load_start}, at end {load()}")
