"""WindyGrid, the project's built-in MDP, and the one helper the scripts share to make envs.

WindyGrid is a 10x10 gridworld: start top-left, goal bottom-right, a strip of lava in row 1.
Each step costs -1, the goal pays +100 and lava -50, both ending the episode. With probability
`wind_prob` a move is blown 90 degrees off course. Moves past the border are clipped.

Importing this module registers `WindyGrid-v0` (200-step `TimeLimit`, and a NumPy vector env
for `gymnasium.make_vec`); `gymnasium.make("envs:WindyGrid-v0")` imports it first, which works
from any program that has this folder on `sys.path`.
"""

from __future__ import annotations

import bisect
from typing import Any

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


def make(env_id: str, num_envs: int | None = None, **kwargs) -> gym.Env | VectorEnv:
    """`gymnasium.make` (or `make_vec` with `num_envs`), with a one-line error for a bad id."""
    try:
        if num_envs is None:
            return gym.make(env_id, **kwargs)
        return gym.make_vec(env_id, num_envs=num_envs, **kwargs)
    except gym.error.Error as error:
        raise SystemExit(f"error: cannot make environment {env_id!r}: {error}") from None
    except ModuleNotFoundError as error:  # an optional dependency of that env (jax, box2d, ...)
        raise SystemExit(
            f"error: cannot make environment {env_id!r}: it needs the Python package "
            f"{error.name!r}, which is not installed"
        ) from None


if "WindyGrid-v0" not in gym.registry:
    gym.register(
        id="WindyGrid-v0",
        entry_point="envs:WindyGrid",
        vector_entry_point="envs:WindyGridVectorEnv",
        max_episode_steps=200,
    )
