"""WindyGrid, the project's built-in MDP, and what the scripts need of any environment.

WindyGrid is a 10x10 gridworld: start top-left, goal bottom-right, a strip of lava in row 1.
Each step costs -1, the goal pays +100 and lava -50, both ending the episode. With probability
`wind_prob` a move is blown 90 degrees off course. Moves past the border are clipped.

Importing this module registers `WindyGrid-v0` (200-step `TimeLimit`, and a NumPy vector env
for `gymnasium.make_vec`); `gymnasium.make("envs:WindyGrid-v0")` imports it first, which works
from any program that has this folder on `sys.path`.

Beside it, what belongs to an environment rather than to an algorithm: `make` (one error line
for a bad id), `ExactRuler` (the exact expected return of a policy on an env that exposes its
transition model `P`, beside the optimum), `evaluate` (sampled episodes of a policy) and
`record_episodes` (videos of them); and the logged data of the offline scripts, `load_dataset`
(D4RL-layout pickles, Minari datasets), `check_dataset`, `transitions` and `normalized_score`.
`python envs.py` prints the grid and its exact values.
"""

from __future__ import annotations

import bisect
import contextlib
import hashlib
import io
import math
import os
import pickle
import shutil
import signal
import sys
import time
import warnings
from typing import Any, get_args


def quiet_interrupt(exc_type, exc, traceback, default_hook=sys.excepthook) -> None:
    """sys.excepthook of every script (importing this module sets it, before its own and the
    script's slower imports): a Ctrl-C before the training loop, during the imports or while
    the data loads, has nothing of the run to keep, so it is one line and exit status 130, not
    a traceback. Inside the loop the scripts catch it themselves."""
    if not issubclass(exc_type, KeyboardInterrupt):
        return default_hook(exc_type, exc, traceback)
    print("interrupted before training began", file=sys.stderr, flush=True)
    os._exit(130)  # an exception raised in an excepthook would print one more traceback


sys.excepthook = quiet_interrupt


import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

# Action id -> (row, col) offset, in the order up, down, left, right.
MOVES = ((-1, 0), (1, 0), (0, -1), (0, 1))
# The two 90-degree deflections of each action: a vertical move is blown left or right,
# a horizontal one up or down.
DEFLECTIONS = ((2, 3), (2, 3), (0, 1), (0, 1))
ARROWS = "^v<>"
# An evaluation, like training, prints its progress at least this often: a greedy policy that
# walks into a wall for a 10^8-step episode cap is not silent for hours.
PROGRESS_SECONDS = 30.0
# The critic's ruler: where a time limit cut an episode, a step's discounted return-to-go is
# its true value only if the tail it never saw weighs less than this (gamma^(steps left)).
UNSEEN_TAIL = 0.01


class WindyGrid(gym.Env):
    """A stochastic gridworld with discrete states `row * size + col` and four moves."""

    metadata = {"render_modes": ["ansi", "rgb_array"], "render_fps": 4}

    def __init__(
        self,
        size: int = 10,
        start: tuple[int, int] = (0, 0),
        goal: tuple[int, int] = (9, 9),
        lava: tuple[tuple[int, int], ...] = ((1, 3), (1, 4), (1, 5), (1, 6)),
        wind_prob: float = 0.15,
        step_reward: float = -1.0,
        goal_reward: float = 100.0,
        lava_reward: float = -50.0,
        render_mode: str | None = None,
    ):
        cells = [start, goal, *lava]
        if not all(0 <= r < size and 0 <= c < size for r, c in cells):
            raise ValueError(f"start, goal and lava must lie inside the {size}x{size} grid")
        if goal == start or goal in lava or start in lava:
            raise ValueError("start, goal and lava cells must be distinct")
        if not 0.0 <= wind_prob <= 1.0:
            raise ValueError(f"wind_prob must be in [0, 1], got {wind_prob}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']}")
        self.size, self.wind_prob, self.render_mode = size, wind_prob, render_mode
        self.start_state = start[0] * size + start[1]
        self.goal_state = goal[0] * size + goal[1]
        self.lava_states = frozenset(r * size + c for r, c in lava)
        num_states = size * size
        self.observation_space = spaces.Discrete(num_states)
        self.action_space = spaces.Discrete(len(MOVES))

        # Everything about a move is tabulated once, so a step is a few lookups.
        # next_state[s, a, k]: k = 0, 1 the two deflections, k = 2 the intended move.
        def clipped_move(state: int, move: int) -> int:
            row = min(max(state // size + MOVES[move][0], 0), size - 1)
            col = min(max(state % size + MOVES[move][1], 0), size - 1)
            return row * size + col

        self.next_state = np.array(
            [
                [[clipped_move(s, m) for m in (*DEFLECTIONS[a], a)] for a in range(len(MOVES))]
                for s in range(num_states)
            ]
        )
        self.terminal = np.zeros(num_states, dtype=bool)
        self.terminal[[self.goal_state, *self.lava_states]] = True
        self.reward = np.full(num_states, step_reward)  # reward for *entering* a state
        self.reward[self.goal_state] = goal_reward
        self.reward[list(self.lava_states)] = lava_reward
        self.outcome_probs = (wind_prob / 2, wind_prob / 2, 1.0 - wind_prob)
        # A uniform draw u picks outcome k = the number of thresholds below u.
        self.wind_thresholds = [wind_prob / 2, wind_prob]
        # Python-level copies of the tables: indexing lists is faster than NumPy for one env.
        self._next, self._reward = self.next_state.tolist(), self.reward.tolist()
        self._terminal = self.terminal.tolist()

        # The toy-text interface, so the MDP can be solved exactly:
        # P[s][a] = [(prob, next_state, reward, terminated), ...]; terminal states absorb.
        self.initial_state_distrib = np.zeros(num_states)
        self.initial_state_distrib[self.start_state] = 1.0
        self.P = {
            s: {
                a: [(1.0, s, 0.0, True)]
                if self._terminal[s]
                else [
                    (p, n, self._reward[n], self._terminal[n])
                    for p, n in zip(self.outcome_probs, self._next[s][a], strict=True)
                    if p > 0
                ]
                for a in range(len(MOVES))
            }
            for s in range(num_states)
        }
        self.state = self.start_state
        self.previous_state, self.last_action = None, None  # what render() draws of the last step
        self._uniforms = []  # wind draws taken from np_random in blocks, consumed in order

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._uniforms = []  # a new seed starts a new stream
        self.state = self.start_state
        self.previous_state, self.last_action = None, None
        return self.state, {"is_success": False}

    def step(self, action):
        if not self._uniforms:
            # One NumPy call per step would cost half of the step; the block holds the same
            # numbers, in the same order, as one draw at a time.
            self._uniforms = self.np_random.random(1024).tolist()[::-1]
        outcome = bisect.bisect_left(self.wind_thresholds, self._uniforms.pop())
        self.previous_state, self.last_action = self.state, action
        self.state = self._next[self.state][action][outcome]
        terminated = self._terminal[self.state]
        info = {"is_success": self.state == self.goal_state}
        return self.state, self._reward[self.state], terminated, False, info

    def render(self):
        state, previous, action = self.state, self.previous_state, self.last_action
        return render_frame(self, self.render_mode, state, previous, action)

    def frame(self, state: int, previous_state=None, action=None, cell: int = 24) -> np.ndarray:
        """An RGB image of the grid with the agent in `state`, `cell` pixels a cell.

        Lava is red, the goal green, the start grey, the agent blue. After a step the cell it
        came from is light blue, and where the wind blew it off course the cell it meant to
        enter is framed in yellow.
        """
        colours = np.full((self.size * self.size, 3), 235, dtype=np.uint8)
        colours[self.start_state] = (190, 190, 190)
        colours[list(self.lava_states)] = (220, 70, 30)
        colours[self.goal_state] = (40, 170, 60)
        if previous_state is not None:
            colours[previous_state] = (160, 190, 245)
        colours[state] = (40, 90, 220)
        image = colours.reshape(self.size, self.size, 3).repeat(cell, 0).repeat(cell, 1)
        image[::cell], image[:, ::cell] = 120, 120  # grid lines
        intended = None if previous_state is None else self.next_state[previous_state, action, 2]
        if intended is not None and intended != state:  # the wind blew the move off course
            row, col = divmod(int(intended), self.size)
            framed = image[row * cell : (row + 1) * cell, col * cell : (col + 1) * cell]
            yellow = (250, 200, 0)
            framed[:3], framed[-3:], framed[:, :3], framed[:, -3:] = yellow, yellow, yellow, yellow
        return image


def render_frame(grid: WindyGrid, render_mode, state, previous_state, action):
    """What `render()` returns for one grid: text, an RGB image, or None."""
    if render_mode == "ansi":
        return grid_text(grid, {state: "A"})
    if render_mode == "rgb_array":
        return grid.frame(state, previous_state, action)
    return None


def grid_text(grid: WindyGrid, marks: dict[int, str]) -> str:
    """Draw the grid as text, lava `#`, goal `G`, start `S`; `marks` overrides cells."""
    cells = ["." for _ in range(grid.size * grid.size)]
    cells[grid.start_state] = "S"
    for s in grid.lava_states:
        cells[s] = "#"
    cells[grid.goal_state] = "G"
    for s, mark in marks.items():
        cells[s] = mark
    rows = [cells[r * grid.size : (r + 1) * grid.size] for r in range(grid.size)]
    return "\n".join(" ".join(row) for row in rows)


def policy_text(grid: WindyGrid, actions: np.ndarray, visited: np.ndarray) -> str:
    """The grid with each open cell's action as an arrow, `?` where the agent never acted."""
    marks = {s: ARROWS[a] if visited[s] else "?" for s, a in enumerate(actions)}
    for s in [grid.goal_state, *grid.lava_states]:
        del marks[s]
    return grid_text(grid, marks)


def value_heatmap(grid: WindyGrid, values: np.ndarray, actions: np.ndarray, visited: np.ndarray):
    """A matplotlib figure of V(s) over the grid, the action in every visited open cell."""
    from matplotlib.figure import Figure  # imported here: envs alone needs no matplotlib

    blank = (grid.terminal | ~visited).reshape(grid.size, grid.size)
    fig = Figure(figsize=(6, 5.2))
    ax = fig.subplots()
    # terminal and unvisited cells have no value
    image = ax.imshow(np.ma.masked_array(values.reshape(blank.shape), mask=blank), cmap="viridis")
    fig.colorbar(image, ax=ax, label="V(s) = max_a Q(s, a)")
    for s, action in enumerate(actions):
        mark = "G" if s == grid.goal_state else "#" if s in grid.lava_states else "↑↓←→"[action]
        mark = mark if visited[s] or grid.terminal[s] else "?"
        colour = "white" if visited[s] and not grid.terminal[s] else "black"
        ax.text(s % grid.size, s // grid.size, mark, ha="center", va="center", color=colour)
    ax.set_title("Greedy policy and state values (?: never visited)")
    ax.set_xticks(range(grid.size))
    ax.set_yticks(range(grid.size))
    return fig


class WindyGridVectorEnv(VectorEnv):
    """`num_envs` WindyGrids stepped at once in NumPy, with the single env's dynamics.

    Autoreset follows Gymnasium's default (next step): the step after an episode ends
    resets that grid, ignores its action and returns reward 0, like `CartPoleVectorEnv`.
    """

    metadata = {"render_modes": ["ansi", "rgb_array"], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 1, max_episode_steps: int = 200, **grid_kwargs):
        self.grid = WindyGrid(**grid_kwargs)  # checks the arguments, render_mode included
        self.num_envs, self.max_episode_steps = num_envs, max_episode_steps
        self.single_observation_space = self.grid.observation_space
        self.single_action_space = self.grid.action_space
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.render_mode = self.grid.render_mode
        self.state = np.full(num_envs, self.grid.start_state)
        self.previous_state, self.last_actions = None, None  # for render()
        self.elapsed = np.zeros(num_envs, dtype=np.int64)
        self.prev_done = np.zeros(num_envs, dtype=bool)
        self._every_env = np.ones(num_envs, dtype=bool)  # every grid reports is_success
        self._wind_thresholds = np.array(self.grid.wind_thresholds)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self.state[:] = self.grid.start_state
        self.elapsed[:] = 0
        self.prev_done[:] = False
        self.previous_state, self.last_actions = None, None
        return self.state.copy(), {}

    def step(self, actions):
        # searchsorted (side="left") counts the thresholds below each draw, as bisect_left does
        outcome = self._wind_thresholds.searchsorted(self.np_random.random(self.num_envs))
        self.previous_state, self.last_actions = self.state, actions
        self.state = self.grid.next_state[self.state, actions, outcome]
        self.elapsed += 1
        reward = self.grid.reward[self.state]
        terminated = self.grid.terminal[self.state]
        restarting = self.prev_done
        if np.count_nonzero(restarting):  # grids whose episode ended last step restart instead
            self.state[restarting] = self.grid.start_state
            self.elapsed[restarting] = 0
            reward[restarting] = 0.0
            terminated[restarting] = False
        truncated = self.elapsed >= self.max_episode_steps
        self.prev_done = terminated | truncated
        info = {"is_success": self.state == self.grid.goal_state, "_is_success": self._every_env}
        return self.state.copy(), reward, terminated, truncated, info

    def render(self):
        """One frame per grid, as Gymnasium's vector envs do (a restarted grid shows no move)."""
        if self.render_mode is None:
            return None
        moved = self.previous_state is not None
        return tuple(
            render_frame(
                self.grid,
                self.render_mode,
                self.state[i],
                self.previous_state[i] if moved and self.elapsed[i] else None,
                self.last_actions[i] if moved and self.elapsed[i] else None,
            )
            for i in range(self.num_envs)
        )


def make(env_id: str, num_envs=None, observations=spaces.Space, actions=spaces.Space, **kwargs):
    """`gymnasium.make` (or `make_vec` with `num_envs`), with one error line for a bad id, or for
    spaces of other types than the caller handles (`observations`, `actions`: a type or a union).
    A single env with no time limit gets one of 1000 steps: a greedy policy may circle forever."""
    try:
        # A warning on the way to an error (Taxi-v3 "is out of date") would only bury the
        # error line: the warnings are held back, and shown only if the env is made.
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            if num_envs is not None:
                env = gym.make_vec(env_id, num_envs=num_envs, **kwargs)
            else:
                if kwargs.get("max_episode_steps") is None and env_id in gym.registry:
                    kwargs["max_episode_steps"] = gym.spec(env_id).max_episode_steps or 1000
                env = gym.make(env_id, **kwargs)
    except gym.error.Error as error:
        raise SystemExit(f"error: cannot make environment {env_id!r}: {error}") from None
    except ModuleNotFoundError as error:  # an optional dependency of that env (jax, box2d, ...)
        # Gymnasium raises the import error of "module:Env-v0" again, without the module's name
        name = error.name or getattr(error.__cause__, "name", None)
        raise SystemExit(
            f"error: cannot make environment {env_id!r}: it needs the Python package "
            f"{name!r}, which is not installed"
        ) from None
    for warning in caught:
        warnings.warn_explicit(warning.message, warning.category, warning.filename, warning.lineno)
    obs_space = getattr(env, "single_observation_space", env.observation_space)
    action_space = getattr(env, "single_action_space", env.action_space)
    if not (isinstance(obs_space, observations) and isinstance(action_space, actions)):
        needed = [
            " or ".join(t.__name__ for t in get_args(u) or [u]) for u in (observations, actions)
        ]
        raise SystemExit(
            f"error: {os.path.basename(sys.argv[0])} needs {needed[0]} observations and "
            f"{needed[1]} actions; {env_id} has {obs_space} observations and {action_space} actions"
        )
    return env


class ExactRuler:
    """The exact expected return of a policy from the start, by backward induction on `P`.

    Sampled evaluation returns carry the noise of the episodes drawn; on an env that exposes
    its transition model in the toy-text format (`P[s][a] = [(prob, next_state, reward,
    terminated), ...]`, with `initial_state_distrib`) the expected undiscounted return within
    the episode cap can be computed exactly instead, for any policy and for the optimum.
    """

    def __init__(self, env: gym.Env):
        model = env.unwrapped.P
        num_states, num_actions = len(model), len(model[0])
        self.expected_reward = np.zeros((num_states, num_actions))
        self.continuation = np.zeros((num_states, num_actions, num_states))  # P(s'|s,a), s' alive
        for s, actions in model.items():
            for a, outcomes in actions.items():
                for prob, next_state, reward, terminated in outcomes:
                    self.expected_reward[s, a] += prob * reward
                    if not terminated:
                        self.continuation[s, a, next_state] += prob
        self.start = env.unwrapped.initial_state_distrib
        # CliffWalking has no time limit: 1000 steps stand in for its endless horizon
        self.horizon = env.spec.max_episode_steps or 1000
        self.optimum = self.expected_return(None)

    def expected_return(self, policy: np.ndarray | None) -> float:
        """`policy`: pi(a | s) as a (states, actions) table, greedy actions as a (states,)
        vector, or None for the optimal policy."""
        if policy is not None and policy.ndim == 1:
            policy = np.eye(self.expected_reward.shape[1])[policy]
        values, increment = np.zeros(len(self.start)), None  # values with `step` steps to go
        for step in range(self.horizon):
            q_values = self.expected_reward + self.continuation @ values
            new_values = q_values.max(axis=1) if policy is None else (q_values * policy).sum(1)
            new_increment, values = new_values - values, new_values
            # At a fixed point the values stop changing; under a fixed policy (a linear map)
            # values that changed by the same amount twice (-1 a step where it loops) always
            # will. The remaining steps are then known: a 10^8-step cap needs no 10^8 steps.
            if np.array_equal(new_increment, increment) and (
                policy is not None or not increment.any()
            ):
                values = values + (self.horizon - step - 1) * increment
                break
            increment = new_increment
        return float(self.start @ values)

    def discounted_q_values(self, actions: np.ndarray, gamma: float) -> np.ndarray | None:
        """Q^pi(s, a) of the greedy policy `actions` (a (states,) vector), discounted by
        `gamma` with no time limit, as a critic that bootstraps through time-limit cuts learns
        it: V solves V = r_pi + gamma P_pi V. None where the sum has no end (gamma 1 and a
        policy that can loop forever)."""
        states = np.arange(len(actions))
        r_pi, p_pi = self.expected_reward[states, actions], self.continuation[states, actions]
        if np.abs(np.linalg.eigvals(gamma * p_pi)).max() > 1 - 1e-9:  # the sum never ends
            return None
        values = np.linalg.solve(np.eye(len(states)) - gamma * p_pi, r_pi)
        return self.expected_reward + gamma * self.continuation @ values

    def judge_critic(self, q_table: np.ndarray, gamma: float) -> tuple[float, float] | None:
        """The critic's ruler with no sampling: a critic's Q(s, pi(s)) at the start, pi its
        greedy policy, beside the exact discounted Q^pi(s, pi(s)) there (None where it has
        none: see discounted_q_values)."""
        greedy = q_table.argmax(axis=1)
        if (exact := self.discounted_q_values(greedy, gamma)) is None:
            return None
        states = np.arange(len(greedy))
        return float(self.start @ q_table[states, greedy]), float(
            self.start @ exact[states, greedy]
        )


def true_values(rewards: np.ndarray, terminated: bool, gamma: float) -> np.ndarray:
    """Each step's discounted return-to-go within its episode, where that is its true value:
    every step of an episode that terminated; where a time limit cut it, the steps whose unseen
    tail weighs gamma^(steps left) < UNSEEN_TAIL (with gamma 0.99, those 459 or more steps
    before the cut). NaN at the others: nothing the episode saw tells their value."""
    values, future = np.empty(len(rewards)), 0.0
    for t in range(len(rewards) - 1, -1, -1):
        future = values[t] = rewards[t] + gamma * future
    if not terminated:
        values[gamma ** np.arange(len(rewards), 0, -1) >= UNSEEN_TAIL] = np.nan
    return values


def exact_ruler(env: gym.Env) -> ExactRuler | None:
    """The env's `ExactRuler`, or None where it exposes no model (or no Discrete states)."""
    if hasattr(env.unwrapped, "P") and isinstance(env.observation_space, spaces.Discrete):
        return ExactRuler(env)
    return None


def evaluate(env: gym.Env, act, episodes: int, seed: int, q_value=None, gamma=1.0) -> dict:
    """Run `act(obs) -> action` for `episodes` episodes from `reset(seed=seed)`; return the
    mean and std of the returns, the mean length, the success rate (None where the env reports
    no `is_success`) and `returns`, the first 10,000 returns, to log. Running sums, not lists
    of every episode: memory stays flat however many episodes.

    With `q_value(observations, actions) -> estimates`, a critic's Q of the acting policy,
    also its ruler: `q_estimate` and `q_true`, the critic's mean estimate and the mean
    `true_values` over the steps whose true value the episodes tell, `q_steps` of them (None
    for both where there is no such step)."""
    total, total_sq, total_length, successes, reports_success = 0.0, 0.0, 0, 0, True
    returns, last_print, q_sums, q_steps = [], time.perf_counter(), np.zeros(2), 0
    for episode in range(episodes):
        obs, info = env.reset(seed=seed if episode == 0 else None)
        episode_return, done, steps = 0.0, False, []  # steps: (obs, action, reward) to judge
        while not done:
            action = act(obs)
            next_obs, reward, terminated, truncated, info = env.step(action)
            if q_value is not None:
                steps.append((obs, action, float(reward)))
            obs, episode_return = next_obs, episode_return + float(reward)
            total_length, done = total_length + 1, terminated or truncated
            if time.perf_counter() - last_print >= PROGRESS_SECONDS:
                print_eval_progress(episode, episodes, total_length, total)
                last_print = time.perf_counter()
        if steps:
            visited, actions, rewards = (np.array(column) for column in zip(*steps, strict=True))
            values = true_values(rewards, terminated, gamma)
            if (known := ~np.isnan(values)).any():
                q_sums += q_value(visited[known], actions[known]).sum(), values[known].sum()
                q_steps += int(known.sum())
        total, total_sq = total + episode_return, total_sq + episode_return**2
        reports_success = reports_success and "is_success" in info
        successes += bool(info.get("is_success"))
        if episode < 10_000:
            returns.append(episode_return)
    mean = total / episodes
    return {
        "mean_return": mean,
        "std_return": max(total_sq / episodes - mean**2, 0.0) ** 0.5,
        "mean_length": total_length / episodes,
        "success_rate": successes / episodes if reports_success else None,
        "returns": np.array(returns),
        "q_estimate": q_sums[0] / q_steps if q_steps else None,
        "q_true": q_sums[1] / q_steps if q_steps else None,
        "q_steps": q_steps,
    }


def print_eval_progress(episode: int, episodes: int, steps: int, total_return: float) -> None:
    """An evaluation's progress line, in the format of training's: `episode` episodes of
    `episodes` done in `steps` steps, their returns summing to `total_return`."""
    mean_return = total_return / episode if episode else math.nan
    print(
        f"[eval {100 * episode / episodes:3.0f}%] episode={episode}/{episodes} steps={steps} "
        f"mean_return={mean_return:.2f}",
        flush=True,
    )


class EvalProgress(gym.vector.VectorWrapper):
    """A vector env that prints an evaluation's progress (`print_eval_progress`) at least every
    PROGRESS_SECONDS, between its steps, so that a script's loop over steps needs no change:
    the evaluation adds each finished chunk's `episodes` and `total_return`. `steps` counts
    every sub-env's steps."""

    def __init__(self, env: VectorEnv, episodes: int):
        super().__init__(env)
        self.episodes, self.episode, self.steps, self.total_return = episodes, 0, 0, 0.0
        self.last_print = time.perf_counter()

    def add_episodes(self, returns: np.ndarray) -> None:
        self.episode += len(returns)
        self.total_return += float(returns.sum())

    def step(self, actions):
        self.steps += self.num_envs
        if time.perf_counter() - self.last_print >= PROGRESS_SECONDS:
            print_eval_progress(self.episode, self.episodes, self.steps, self.total_return)
            self.last_print = time.perf_counter()
        return self.env.step(actions)


def check_can_record(env: gym.Env) -> None:
    """Before any training: stop with one line where no video could be recorded."""
    try:
        import moviepy  # noqa: F401  (Gymnasium's RecordVideo writes its MP4 files with it)

        env.reset()
        env.render()  # classic-control envs need pygame, MuJoCo ones a working GL backend
    except (ImportError, gym.error.DependencyNotInstalled) as error:
        raise SystemExit(f"error: --capture-video: {error}") from None
    except Exception as error:  # e.g. MuJoCo's FatalError where no OpenGL context can be made
        raise SystemExit(
            f"error: --capture-video: cannot render {env.spec.id if env.spec else env}: "
            f"{str(error).splitlines()[0]} (MuJoCo without a display needs MUJOCO_GL=egl or "
            "osmesa)"
        ) from None


def record_episodes(env: gym.Env, act, video_dir: str, episodes: int, seed: int, writer=None):
    """Record `episodes` episodes of `act(obs) -> action` into `video_dir`; return the MP4 paths.

    Gymnasium's RecordVideo writes the files. With a TensorBoard `writer`, each episode also
    goes in as `eval/video`, an animated GIF: TensorBoard shows videos as GIFs, and torch's
    own `add_video` needs moviepy 1, where RecordVideo needs moviepy 2. `env` (made with
    render_mode="rgb_array") must serve nothing else, so recording changes no logged number.
    """
    env = gym.wrappers.RecordVideo(
        env, video_dir, episode_trigger=lambda _: True, name_prefix="greedy", disable_logger=True
    )
    paths = []
    try:
        for episode in range(episodes):
            obs, _ = env.reset(seed=seed if episode == 0 else None)  # saves the last episode's
            done = False
            while not done:
                obs, _, terminated, truncated, _ = env.step(act(obs))
                done = terminated or truncated
            if writer is not None:  # the frames stay in the wrapper until the next reset saves them
                add_gif(writer, "eval/video", env.recorded_frames, episode, env.frames_per_sec)
            paths.append(os.path.join(video_dir, f"greedy-episode-{episode}.mp4"))
        env.close()
        # ffmpeg can end without an error and leave a video cut short (by a full disk)
        if cut := [path for path in paths if not whole_mp4(path)]:
            for path in cut:
                os.remove(path)
            free = shutil.disk_usage(video_dir).free / 1e6
            raise SystemExit(f"error: cannot write {cut[0]}: cut short ({free:,.3f} MB free)")
    except OSError as error:  # moviepy's has no errno, but all of ffmpeg's log (a full disk, say)
        env.recorded_frames = []  # or the wrapper warns at exit that it could not save them
        failed = paths[-1] if paths else video_dir
        if paths and os.path.exists(failed):
            os.remove(failed)  # a part of a video
        full = "No space left on device" in str(error)
        reason = "No space left on device" if full else str(error).strip().partition("\n")[0]
        free = f" ({shutil.disk_usage(video_dir).free / 1e6:,.3f} MB free)" if full else ""
        raise SystemExit(f"error: cannot write {failed}: {reason}{free}") from None
    return paths


def whole_mp4(path: str) -> bool:
    """Whether an MP4 file is whole: its top-level boxes (4-byte size, 4-byte type) fill it
    exactly, and its index, `moov`, which ffmpeg writes last, is one of them."""
    with open(path, "rb") as file:
        data = file.read()
    position, kinds = 0, set()
    while position + 8 <= len(data):
        size, kind = (
            int.from_bytes(data[position : position + 4], "big"),
            data[position + 4 : position + 8],
        )
        if size == 1:  # a 64-bit size follows the type
            size = int.from_bytes(data[position + 8 : position + 16], "big")
        if size < 8:  # 0: up to the end of the file, where ffmpeg had not yet set it
            return False
        position, kinds = position + size, kinds | {kind}
    return position == len(data) and b"moov" in kinds


def add_gif(writer, tag: str, frames: list[np.ndarray], step: int, fps: float) -> None:
    """Add frames to a TensorBoard writer as one animated GIF image."""
    from PIL import Image  # imported here, as the video pieces are needed only for videos
    from tensorboard.compat.proto.summary_pb2 import Summary

    # a fast palette per frame: PIL's default adaptive one takes twice as long
    images = [Image.fromarray(frame).quantize(method=Image.Quantize.FASTOCTREE) for frame in frames]
    gif = io.BytesIO()
    images[0].save(
        gif, format="GIF", save_all=True, append_images=images[1:], duration=1000 / fps, loop=0
    )
    height, width = frames[0].shape[:2]
    image = Summary.Image(
        height=height, width=width, colorspace=3, encoded_image_string=gif.getvalue()
    )
    with signals_held():
        writer.file_writer.add_summary(Summary(value=[Summary.Value(tag=tag, image=image)]), step)


def allocate(make, needed: int, what: str):
    """`make()`, which allocates `needed` bytes (`what`), or one error line, before the run
    starts, where that is more memory than is available (Linux's MemAvailable) or than this
    process may take (`ulimit -v`). NumPy reserves a large array at once but takes its pages
    as it fills: past the memory it would fail, or be killed, hours into the run."""
    available = available_memory()
    if available is None or needed <= available:
        with contextlib.suppress(MemoryError):
            return make()
    line = f"error: {what} needs {needed / 1e6:,.0f} MB of memory; "
    if available is None:
        raise SystemExit(line + "this process could not allocate it")
    line += f"{available / 1e6:,.0f} MB are available"
    raise SystemExit(
        line + (", but not to this process (ulimit -v?)" if needed <= available else "")
    )


# D4RL's reference returns (random policy, expert policy) of its MuJoCo tasks, by the env's
# name without its version: Hopper-v5 is scored as D4RL's hopper (and Minari's, the same).
D4RL_REFERENCES = {
    "Hopper": (-20.272305, 3234.3),
    "HalfCheetah": (-280.178953, 12135.0),
    "Walker2d": (1.629008, 4592.3),
    "Ant": (-325.6, 3879.7),
}


def normalized_score(env_id: str, episode_return):
    """D4RL's normalised score, 100 (R - random) / (expert - random): 0 a random policy, 100
    an expert; None for an env D4RL does not score."""
    if (references := D4RL_REFERENCES.get(env_id.split("-")[0])) is None:
        return None
    random_return, expert_return = references
    return 100 * (episode_return - random_return) / (expert_return - random_return)


def load_dataset(name: str, env_id: str | None = None) -> list[dict]:
    """Logged trajectories in D4RL's layout, one dict each: `observations`, `actions`,
    `rewards`, `terminals` (a terminal state reached), `timeouts` and `next_observations` where
    the data has them. `name` is a pickle of such a list (`--save-dataset`'s files, the Hub's
    `decision_transformer_gym_replay` ones: a pickle can run code, read only trusted ones), a
    Minari dataset's folder, or a Minari id in the local store (~/.minari/datasets, or
    $MINARI_DATASETS_PATH). A Minari dataset names the env it was recorded in: another than
    `env_id` is refused (a pickle names none). One error line for whatever cannot be read."""
    path = os.path.expanduser(name)
    if os.path.isfile(path):
        try:
            with open(path, "rb") as file:
                trajectories = pickle.load(file)
        except (EOFError, pickle.UnpicklingError) as error:
            why = "empty" if os.path.getsize(path) == 0 else f"truncated or no pickle ({error})"
            raise SystemExit(f"error: cannot read --dataset {name}: the file is {why}") from None
        except MemoryError:
            raise SystemExit(
                f"error: --dataset {name} ({os.path.getsize(path) / 1e6:,.0f} MB on disk) does "
                f"not fit in memory: {available_memory_text()}"
            ) from None
        except Exception as error:  # a pickle of classes this program does not have...
            raise SystemExit(f"error: cannot read --dataset {name}: {error}") from None
        if not isinstance(trajectories, list) or not trajectories:
            raise SystemExit(
                f"error: --dataset {name} holds {type(trajectories).__name__}, not a "
                "non-empty list of trajectory dicts (D4RL's layout)"
            )
        return trajectories
    if not os.path.isdir(path) and (
        name.endswith((".pkl", ".pickle")) or name.startswith(("/", ".", "~"))
    ):
        raise SystemExit(f"error: --dataset: no such file {name}")
    try:
        import minari
    except ImportError:
        raise SystemExit(
            f"error: --dataset {name} is no file; a Minari dataset needs minari: "
            "pip install 'minari[hdf5]'"
        ) from None
    with warnings.catch_warnings():  # its notes on optional metadata would bury the error
        warnings.simplefilter("ignore")
        try:
            if os.path.isdir(path):  # a dataset's folder, or the data folder inside it
                data = os.path.join(path, "data")
                dataset = minari.MinariDataset(data if os.path.isdir(data) else path)
            elif name in minari.list_local_datasets():
                dataset = minari.load_dataset(name)
            else:
                store = os.environ.get("MINARI_DATASETS_PATH", "~/.minari/datasets")
                raise SystemExit(
                    f"error: --dataset {name}: no such file, nor a Minari dataset in the local "
                    f"store {store}; with a network: minari download {name}"
                )
            recorded_in = dataset.env_spec.id if dataset.env_spec is not None else None
            if env_id is not None and recorded_in not in (None, env_id):
                raise SystemExit(
                    f"error: --dataset {name} was recorded in {recorded_in}, not in --env-id "
                    f"{env_id}: evaluate it in the env it came from (--env-id {recorded_in})"
                )
            episodes = list(dataset.iterate_episodes())
        except (OSError, ValueError, KeyError, AssertionError) as error:
            raise SystemExit(f"error: cannot read the Minari dataset {name}: {error}") from None
        except MemoryError:
            raise SystemExit(
                f"error: the Minari dataset {name} does not fit in memory: "
                f"{available_memory_text()}"
            ) from None
    if not episodes:
        raise SystemExit(f"error: the Minari dataset {name} holds no episodes")
    if not isinstance(episodes[0].observations, np.ndarray):
        raise SystemExit(f"error: --dataset {name}: its observations are no arrays (a Dict space?)")
    # Minari keeps T + 1 observations an episode: the last is the one after the last action.
    return [
        {
            "observations": episode.observations[:-1],
            "next_observations": episode.observations[1:],
            "actions": episode.actions,
            "rewards": episode.rewards,
            "terminals": episode.terminations,
            "timeouts": episode.truncations,
        }
        for episode in episodes
    ]


def available_memory() -> int | None:
    """Bytes of memory available (Linux's MemAvailable); None where the system does not say."""
    with contextlib.suppress(OSError, KeyError, ValueError):  # not Linux
        with open("/proc/meminfo") as meminfo:
            fields = dict(line.split(":", 1) for line in meminfo)
        return int(fields["MemAvailable"].split()[0]) * 1024
    return None


def available_memory_text() -> str:
    """How much memory is available, for an error line."""
    available = available_memory()
    if available is None:
        return "this process could not allocate it"
    return f"{available / 1e6:,.0f} MB are available"


def check_dataset(
    trajectories: list,
    name: str,
    obs_shape: tuple,
    action_shape: tuple,
    shapes_of="the env",
    action_space: spaces.Box | None = None,
) -> None:
    """One error line for the first trajectory that training would misread: fields missing,
    no numbers (strings, objects), a shape other than one reward a step and the observations
    (T, *obs_shape) and actions (T, *action_shape) of `shapes_of` (the env, or a model), no
    steps, values NaN or infinite as float32 (the dtype the networks train in: a float64 past
    float32's range becomes inf), flags (`terminals`, `dones`, `timeouts`) other than booleans
    or 0/1 or a termination before the last step, or actions outside `action_space`'s bounds.
    Each line names the trajectory, the field and the first bad step."""
    expected = {"rewards": (), "observations": obs_shape, "actions": action_shape}
    for i, trajectory in enumerate(trajectories):
        where = f"error: --dataset {name}: trajectory {i}"
        if not isinstance(trajectory, dict) or not set(expected) <= set(trajectory):
            raise SystemExit(
                f"{where} is no dict of observations, actions and rewards (D4RL's layout)"
            )
        length = None  # T, set by the rewards, which come first
        for key in (*expected, "next_observations", "terminals", "dones", "timeouts"):
            if key not in trajectory:
                continue
            try:
                values = np.asarray(trajectory[key])
            except ValueError:  # ragged: rows of different lengths
                raise SystemExit(f"{where}'s {key} are no array: rows of unequal size") from None
            if values.dtype.kind not in "biuf":  # NumPy casts "1.5" and "False" without a word
                raise SystemExit(f"{where}'s {key} are not numbers ({values.dtype} values)")
            if length is None:
                if values.shape == (0,):
                    raise SystemExit(f"{where} has no steps")
                if values.ndim != 1:
                    raise SystemExit(
                        f"{where}'s rewards have shape {values.shape}, not (T,): one a step"
                    )
                length = len(values)
            shape = (length, *expected.get(key, obs_shape if "obs" in key else ()))
            if values.shape != shape:
                what = f"{shapes_of}'s {key.replace('next_', '')} are {shape[1:]} a step"
                raise SystemExit(
                    f"{where}'s {key} have shape {values.shape}, not {shape}: "
                    + (what if "obs" in key or key == "actions" else "one a step")
                )
            if key in ("terminals", "dones", "timeouts"):
                flags = values.astype(bool)
                if values.dtype != bool and not np.isin(values, (0, 1)).all():
                    step = int(np.argmax(~np.isin(values, (0, 1))))
                    raise SystemExit(
                        f"{where}'s {key} at step {step} hold {values[step]}: flags are "
                        "booleans, or 0 and 1"
                    )
                if key != "timeouts" and flags[:-1].any():
                    raise SystemExit(
                        f"{where}'s {key} mark step {int(np.argmax(flags))} of {length} "
                        "terminal: an episode ends there, so only its last step can be (split "
                        "the trajectory)"
                    )
                continue
            with np.errstate(over="ignore", invalid="ignore"):
                values = values.astype(np.float32)
            if not np.isfinite(values).all():
                bad = np.argwhere(~np.isfinite(values))
                more = f"; {len(bad) - 1} more not finite" if len(bad) > 1 else ""
                original = np.asarray(trajectory[key])[tuple(bad[0])]
                what = "NaN or infinite" if not np.isfinite(original) else "beyond float32's range"
                raise SystemExit(
                    f"{where}'s {key} at step {bad[0][0]} hold {original} ({what}{more})"
                )
            if key == "actions" and action_space is not None:
                # a float32 rounding of the bounds is no violation
                low, high = (np.float32(b) for b in (action_space.low, action_space.high))
                outside = (values < low - 1e-6) | (values > high + 1e-6)
                if outside.any():
                    step, joint = np.argwhere(outside)[0]
                    raise SystemExit(
                        f"{where}'s actions at step {step} hold {values[step, joint]:g} "
                        f"(dimension {joint}), outside {shapes_of}'s bounds "
                        f"[{low.flat[joint]:g}, {high.flat[joint]:g}]; "
                        f"{int(outside.sum())} values outside in all"
                    )


def transitions(trajectories: list, name: str = "the dataset") -> dict:
    """The trajectories' steps as one array each, float32 (bool `terminations`): `obs`,
    `actions`, `rewards`, `next_obs`, `terminations` ("terminals", or "dones" in older files;
    a time-limit cut is none). Without `next_observations`, each step's next observation is the
    one after it, and the last step of a trajectory that did not terminate is left out: its
    next state is unknown, and its value bootstraps from it. One error line where the arrays
    need more memory than is available, or where no transition is left."""
    columns = {key: [] for key in ("obs", "actions", "rewards", "next_obs", "terminations")}
    for trajectory in trajectories:
        terminals = np.asarray(trajectory.get("terminals", trajectory.get("dones")), dtype=bool)
        if terminals.shape != (len(trajectory["rewards"]),):
            raise SystemExit(
                f"error: --dataset {name}: its trajectories need terminals (or dones), one a step"
            )
        kept = len(terminals)
        if "next_observations" not in trajectory:  # the cut last step: its next state unknown
            kept -= not terminals[-1]
        columns["terminations"].append(terminals[:kept])
    steps = sum(len(flags) for flags in columns["terminations"])
    if steps == 0:
        raise SystemExit(
            f"error: --dataset {name} has no transition to learn from: every trajectory is one "
            "step that did not terminate, and without next_observations its next state is unknown"
        )
    obs_size = int(np.prod(np.shape(trajectories[0]["observations"])[1:]))
    action_size = int(np.prod(np.shape(trajectories[0]["actions"])[1:]))
    # the per-trajectory float32 copies and their concatenation: twice the arrays at the peak
    needed = 2 * steps * 4 * (2 * obs_size + action_size + 1)

    def build():
        for trajectory, flags in zip(trajectories, columns["terminations"], strict=True):
            kept = len(flags)
            obs = np.asarray(trajectory["observations"], dtype=np.float32)
            if "next_observations" in trajectory:
                next_obs = np.asarray(trajectory["next_observations"], dtype=np.float32)
            else:  # a terminal step's next observation is never read: any will do
                next_obs = np.concatenate((obs[1:], obs[-1:]))
            for key, values in (
                ("obs", obs),
                ("actions", trajectory["actions"]),
                ("rewards", trajectory["rewards"]),
                ("next_obs", next_obs),
            ):
                columns[key].append(np.asarray(values, dtype=np.float32)[:kept])
        return {key: np.concatenate(values) for key, values in columns.items()}

    return allocate(build, needed, f"--dataset {name}'s {steps:,} transitions")


def dataset_returns(trajectories: list) -> np.ndarray:
    """Each trajectory's undiscounted return."""
    return np.array([float(np.sum(trajectory["rewards"])) for trajectory in trajectories])


def dataset_fingerprint(trajectories: list) -> str:
    """16 hex digits of a SHA-256 of the data as training reads it (observations, actions and
    rewards as float32, terminations): the same data under two names has one fingerprint, two
    files that differ anywhere have two. A run records it beside `--dataset`, and eval_stats
    pools only runs of one fingerprint."""
    digest = hashlib.sha256()
    for trajectory in trajectories:
        for key in ("observations", "actions", "rewards"):
            digest.update(np.ascontiguousarray(trajectory[key], dtype=np.float32).tobytes())
        flags = trajectory.get("terminals", trajectory.get("dones"))
        digest.update(np.asarray(flags, dtype=bool).tobytes() + b"|")
    return digest.hexdigest()[:16]


@contextlib.contextmanager
def signals_held():
    """SIGINT and SIGTERM that come inside the block wait for its end, then act as they would
    have: raised inside TensorBoard's queue, they can break or hang its writer thread. (Blocked
    with pthread_sigmask, they would not wait: from torch's import on another thread is there
    to take them, and Python raises them in the main thread all the same.)"""
    caught = []
    handlers = {
        sig: signal.signal(sig, lambda signum, frame: caught.append(signum))
        for sig in (signal.SIGINT, signal.SIGTERM)
    }
    try:
        yield
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
    if caught:
        signal.raise_signal(caught[0])  # to the handler it was meant for


if "WindyGrid-v0" not in gym.registry:
    gym.register(
        id="WindyGrid-v0",
        entry_point="envs:WindyGrid",
        vector_entry_point="envs:WindyGridVectorEnv",
        max_episode_steps=200,
    )


if __name__ == "__main__":
    env = gym.make("WindyGrid-v0")
    grid, ruler = env.unwrapped, exact_ruler(env)
    uniform = np.full((grid.observation_space.n, grid.action_space.n), 1 / grid.action_space.n)
    print(grid_text(grid, {}))
    print(
        f"{grid.size}x{grid.size}, wind {grid.wind_prob}, {ruler.horizon}-step cap. Exact "
        f"expected return from the start: optimum {ruler.optimum:.2f}, uniform random policy "
        f"{ruler.expected_return(uniform):.2f}"
    )
