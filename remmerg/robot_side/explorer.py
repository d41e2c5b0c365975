"""Roomba-like exploration: wheel-speed commands from bumps and time.

The behaviour of a Roomba's coverage mode, as far as mapping needs it: straight
runs with random turns now and then, and bump-and-arc wall following. It sees
only bumps (a bearing in the robot frame) and the clock, so the same
:class:`Explorer` drives a simulated robot (:mod:`remmerg.robot_side.sim`) and a real
Roomba (the robot node's Roomba source).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

__all__ = ["Explorer", "ExplorerParams"]


class _Geometry(Protocol):
    @property
    def wheel_base(self) -> float: ...


@dataclass(frozen=True, slots=True)
class ExplorerParams:
    """Roomba-like exploration: straight runs, random turns, bump-and-arc wall following."""

    speed: float = 0.3
    turn_rate: float = 1.5
    backup: float = 0.05
    wall_probability: float = 0.5
    wall_time: tuple[float, float] = (15.0, 45.0)
    wall_radius: float = 0.6
    wall_lost: float = 4.0
    random_turn_every: tuple[float, float] = (8.0, 25.0)


class Explorer:
    """Wheel-speed commands from bumps and time, like a Roomba's coverage behaviour.

    Modes: ``forward`` (straight; a bump backs up and turns 60-180 degrees away;
    random turns now and then) and ``wall`` (arcs toward the wall on one side; a
    bump turns 10-30 degrees away from it, so the robot hugs the wall; leaves after
    a while or when the wall is lost).
    """

    def __init__(self, geometry: _Geometry, params: ExplorerParams,
                 rng: np.random.Generator) -> None:
        self.g, self.p, self.rng = geometry, params, rng
        self.mode = "forward"
        self.side = 1.0
        self._plan: list[list[float]] = []
        self._wall_until = 0.0
        self._last_bump = 0.0
        self._next_turn = float(rng.uniform(*params.random_turn_every))

    def _turn(self, angle: float) -> list[float]:
        w = self.p.turn_rate
        v = 0.5 * w * self.g.wheel_base * math.copysign(1.0, angle)
        return [abs(angle) / w, -v, v]

    def _on_bump(self, t: float, bearing: float) -> None:
        p, rng = self.p, self.rng
        away = -math.copysign(1.0, bearing) if abs(bearing) > 0.05 else float(rng.choice((-1.0, 1.0)))
        self._last_bump = t
        if self.mode == "wall":
            self._plan = [self._turn(-self.side * float(rng.uniform(0.17, 0.52)))]
            return
        self._plan = [[p.backup / p.speed, -p.speed, -p.speed],
                      self._turn(away * float(rng.uniform(math.pi / 3, math.pi)))]
        if rng.random() < p.wall_probability:
            self.mode, self.side = "wall", -away
            self._wall_until = t + float(rng.uniform(*p.wall_time))

    def _leave_wall(self, t: float) -> None:
        self.mode = "forward"
        self._plan = [self._turn(-self.side * float(self.rng.uniform(math.pi / 4, math.pi / 2)))]
        self._next_turn = t + float(self.rng.uniform(*self.p.random_turn_every))

    def command(self, t: float, dt: float, bump: float | None) -> tuple[float, float]:
        """(v_left, v_right) for the next ``dt`` seconds at time ``t``."""
        p = self.p
        if bump is not None:
            self._on_bump(t, bump)
        elif not self._plan:
            if self.mode == "wall" and (t > self._wall_until or t - self._last_bump > p.wall_lost):
                self._leave_wall(t)
            elif self.mode == "forward" and t > self._next_turn:
                self._plan = [self._turn(float(self.rng.choice((-1.0, 1.0)))
                                         * float(self.rng.uniform(math.pi / 6, math.pi)))]
                self._next_turn = t + float(self.rng.uniform(*p.random_turn_every))
        if self._plan:
            step = self._plan[0]
            step[0] -= dt
            if step[0] <= 0:
                self._plan.pop(0)
            return step[1], step[2]
        if self.mode == "wall":
            dv = 0.5 * p.speed / p.wall_radius * self.g.wheel_base * self.side
            return p.speed - dv, p.speed + dv
        return p.speed, p.speed
