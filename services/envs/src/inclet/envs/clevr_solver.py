"""A scripted CLEVR-Robot policy that reads only the observation and the goal: a sanity check and a demo.

Each step it plans on a grid of ball-centre positions. The goal region is where the moved ball X would sit
inside the relation's sector, close to the reference ball Y. Y and the walls are hard obstacles; the other
balls are soft ones (X may push them along, at a cost). X is pushed in the one of the 8 directions that most
shortens its path to the region, so it is routed around Y instead of into it. When a wall leaves no room
on Y's goal side, Y is first pushed away from that wall, and when X has no useful push left, Y is pushed
away from X. A push that barely moved its ball is not repeated.
"""

from __future__ import annotations

import numpy as np

from inclet.envs import instructions as ins
from inclet.envs.clevr_robot import BALL_RADIUS, BOX_HIGH, BOX_LOW, DIRECTIONS, N_BALLS

_UNIT_DIRECTIONS = DIRECTIONS / np.linalg.norm(DIRECTIONS, axis=1, keepdims=True)
_CELL = 0.025
_CLEARANCE = 2 * BALL_RADIUS + 0.005  # centre distance below which two balls collide
_GOAL_DISTANCE = 0.36  # inside the 0.39 success radius, with slack for the push's overshoot
_SECTOR_MARGIN = 0.02
_ROOM = 2 * BALL_RADIUS + 0.04  # room Y needs toward the wall on the goal side
_PROBES = (0.025, 0.05, 0.075, 0.1)  # points along a push, about one push long
_PUSH_THROUGH_COST = 6.0  # per cell inside another ball's disc
_STUCK = 0.02  # a push that moved its ball less than this failed
_NEIGHBOURS = [(dy, dx, float(np.hypot(dy, dx))) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx]


class ClevrSolver:
    """``ClevrSolver(goal)(obs) -> action`` for a goal ``(first colour, relation phrase, second colour)``.

    It remembers its last push so that a push which moved nothing (a ball pinned to a wall) is not repeated;
    call :meth:`reset` at the start of each episode.
    """

    def __init__(self, goal: tuple[str, str, str]):
        colours = ins.clevr_colours()
        self.first = colours.index(goal[0])
        self.second = colours.index(goal[2])
        self.u = np.array(ins.clevr_relations()[goal[1]])
        self.p = np.array([-self.u[1], self.u[0]])
        self._low, self._high = np.array(BOX_LOW), np.array(BOX_HIGH)
        xs = np.arange(self._low[0], self._high[0] + 1e-9, _CELL)
        ys = np.arange(self._low[1], self._high[1] + 1e-9, _CELL)
        self._grid = np.stack(np.meshgrid(xs, ys), axis=-1)  # (rows = y, cols = x, 2)
        self.reset()

    def reset(self) -> None:
        """Forget the previous episode."""
        self._previous: tuple[np.ndarray, int] | None = None
        self._banned: set[int] = set()

    def __call__(self, obs: np.ndarray) -> int:
        xy = np.asarray(obs, dtype=np.float64).reshape(N_BALLS, 2)
        if self._previous is not None:
            before, action = self._previous
            ball = action // len(DIRECTIONS)
            if np.linalg.norm(xy[ball] - before[ball]) < _STUCK:
                self._banned.add(action)
            else:
                self._banned.clear()
        action = self._choose(xy)
        self._previous = (xy, action)
        return action

    def _choose(self, xy: np.ndarray) -> int:
        x, y = xy[self.first], xy[self.second]
        d = self._grid - y
        along, across = d @ self.u, d @ self.p
        r = np.linalg.norm(d, axis=-1)
        hard = r < _CLEARANCE  # X cannot pass through Y: pushing into it moves Y as well
        goal = ~hard & (along > np.abs(across) + _SECTOR_MARGIN) & (r <= _GOAL_DISTANCE)
        if self._room(y) < _ROOM or not goal.any():
            return self._push(self.second, -self.u)
        # Other balls are soft obstacles: X may push them along, but going around is preferred.
        cost = np.ones(self._grid.shape[:2])
        for i in range(N_BALLS):
            if i not in (self.first, self.second):
                cost[np.linalg.norm(self._grid - xy[i], axis=-1) < _CLEARANCE] = _PUSH_THROUGH_COST
        field = self._distance_field(goal, hard, cost)
        scores = [self._score(field, hard, x, k) for k in range(len(DIRECTIONS))]
        for k in np.argsort(scores, kind="stable"):
            action = self.first * len(DIRECTIONS) + int(k)
            if np.isfinite(scores[k]) and action not in self._banned:
                return action
        return self._push(self.second, y - x)  # X is hemmed in: move Y out of its way

    def _distance_field(self, goal: np.ndarray, hard: np.ndarray, cost: np.ndarray) -> np.ndarray:
        """Cheapest path cost from each cell to the goal region, by 8-connected relaxation."""
        field = np.where(goal, 0.0, np.inf)
        rows, cols = field.shape
        while True:
            new = field.copy()
            for dy, dx, step in _NEIGHBOURS:
                dst = (slice(max(dy, 0), rows + min(dy, 0)), slice(max(dx, 0), cols + min(dx, 0)))
                src = (slice(max(-dy, 0), rows + min(-dy, 0)), slice(max(-dx, 0), cols + min(-dx, 0)))
                np.minimum(new[dst], field[src] + step * cost[src], out=new[dst])
            new[hard] = np.inf
            if np.array_equal(new, field):
                return field
            field = new

    def _cell(self, point: np.ndarray) -> tuple[int, int] | None:
        col, row = np.rint((point - self._low) / _CELL).astype(int)
        rows, cols = self._grid.shape[:2]
        return (row, col) if 0 <= row < rows and 0 <= col < cols else None

    def _score(self, field: np.ndarray, hard: np.ndarray, x: np.ndarray, k: int) -> float:
        """Path cost left after pushing X in direction ``k``; the push stops at Y or a wall."""
        reached, probes = None, 0
        for s in _PROBES:
            cell = self._cell(x + s * _UNIT_DIRECTIONS[k])
            if cell is None or hard[cell]:
                break
            if field[cell] == 0:
                return 0.0
            reached, probes = cell, probes + 1
        # A push that is stopped almost at once makes no progress: don't let it look attractive.
        return float(field[reached]) if probes >= 2 else np.inf

    def _room(self, point: np.ndarray) -> float:
        """Distance from ``point`` to the box edge along the relation direction."""
        k = int(np.argmax(np.abs(self.u)))
        return float(self._high[k] - point[k] if self.u[k] > 0 else point[k] - self._low[k])

    @staticmethod
    def _push(ball: int, towards: np.ndarray) -> int:
        return ball * len(DIRECTIONS) + int(np.argmax(_UNIT_DIRECTIONS @ towards))
