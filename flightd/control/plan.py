"""A scripted plan (takeoff / hold / move / land) turned into a moving position reference (pure).

The reference travels toward each step's goal on a trapezoidal speed profile: it speeds up and
slows down at `accel_mps2` and cruises at the step's speed, v = min(v + a dt, v_max, ~sqrt(2 a s))
with s the distance left. Position, velocity and acceleration of the reference are all returned,
so the controller gets feed-forward and a 1 m move arrives without overshoot. A step is done when
the reference has arrived and the vehicle is within the step's tolerance (a takeoff: its altitude
within tolerance, horizontally within TAKEOFF_HORIZONTAL_TOLERANCE_M; hold: when its time is up).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from flightd.msgs import ZERO3, Vec3

# A takeoff is a climb: it is reached at its altitude (within the step's tolerance) while the vehicle
# is within this of the point above its start. Wind blows a hovering vehicle a few tens of
# centimetres aside, more than a move's 3D tolerance; the steps after it hold the position
# themselves. Farther off than this, something else is wrong and the step times out.
TAKEOFF_HORIZONTAL_TOLERANCE_M = 0.5


@dataclass(frozen=True, slots=True)
class PlanStep:
    action: str  # takeoff | hold | move | mission | land
    duration_s: float = 0.0
    altitude_m: float = 1.5
    offset_ned_m: Vec3 = ZERO3
    speed_mps: float = 0.5
    tolerance_m: float = 0.1
    timeout_s: float = 60.0

    @property
    def name(self) -> str:
        if self.action == "hold":
            return f"hold {self.duration_s:g}s"
        if self.action == "move":
            return "move " + ",".join(f"{c:+g}" for c in self.offset_ned_m)
        if self.action == "takeoff":
            return f"takeoff {self.altitude_m:g}m"
        return self.action


@dataclass(frozen=True, slots=True)
class Reference:
    p_ned_m: Vec3
    v_ned_mps: Vec3
    step_index: int
    step_name: str
    a_ned_mps2: Vec3 = ZERO3
    finished: bool = False
    land: bool = False  # the plan asks the autopilot to land
    failed: str = ""  # a step timed out: why
    mission: bool = False  # the mission controller flies this step; the reference holds


class PlanRunner:
    def __init__(self, steps: list[PlanStep], start_p_ned_m: Vec3, accel_mps2: float = 0.8) -> None:
        self.steps = steps
        self.index = 0
        self.ref_p = start_p_ned_m
        self.accel_mps2 = accel_mps2
        self._speed = 0.0  # reference speed along the current leg
        self._goal: Vec3 | None = None
        self._step_t0: float | None = None
        self._mission_done = False

    @property
    def current_step(self) -> PlanStep | None:
        return self.steps[self.index] if self.index < len(self.steps) else None

    def finish_mission_step(self, p_ned_m: Vec3) -> None:
        """The mission reports DONE: the plan goes on from where the vehicle is."""
        self.ref_p = p_ned_m
        self._mission_done = True

    def reach_goal(self, step_t0_s: float) -> None:
        """The autopilot flew the current step's leg itself (its own takeoff), begun at step_t0_s: the
        reference is at the step's goal, and the step ends once the vehicle is within tolerance."""
        if self.index >= len(self.steps):
            return
        if self._step_t0 is None:
            self._step_t0 = step_t0_s
        if self._goal is None:
            self._goal = self._goal_of(self.steps[self.index])
        self.ref_p = self._goal
        self._speed = 0.0

    def restart_from(self, p_ned_m: Vec3) -> None:
        """Resume the current step from p (after a hold): the reference restarts where the vehicle is
        and travels to the step's own goal (a takeoff interrupted half-way still ends at its altitude,
        a move at its end point), so the rest of the plan is flown where it was planned."""
        self.ref_p = p_ned_m
        self._step_t0 = None
        self._speed = 0.0

    def shift(self, offset_ned_m: Vec3) -> None:
        """Move the reference and the goal together (an operator move, an estimator reset)."""
        self.ref_p = _add(self.ref_p, offset_ned_m)
        if self._goal is not None:
            self._goal = _add(self._goal, offset_ned_m)

    def update(self, t_s: float, p_ned_m: Vec3, dt_s: float) -> Reference:
        while True:
            if self.index >= len(self.steps):
                return Reference(self.ref_p, ZERO3, self.index, "done", finished=True)
            step = self.steps[self.index]
            if self._step_t0 is None:
                self._step_t0 = t_s
                if self._goal is None:  # kept across a restart: a resumed step flies to the same goal
                    self._goal = self._goal_of(step)
            elapsed = t_s - self._step_t0
            if step.action == "land":
                return Reference(self.ref_p, ZERO3, self.index, step.name, finished=True, land=True)
            if step.action == "mission":
                if self._mission_done:
                    self._mission_done = False
                    self._next()
                    continue
                return Reference(self.ref_p, ZERO3, self.index, step.name, mission=True)
            if step.action == "hold":
                if elapsed >= step.duration_s:
                    self._next()
                    continue
                return Reference(self.ref_p, ZERO3, self.index, step.name)
            assert self._goal is not None
            v, a = self._advance(self._goal, step.speed_mps, dt_s)
            arrived = self.ref_p == self._goal and _within(step, p_ned_m, self._goal)
            if arrived:
                self._next()
                continue
            if elapsed > step.timeout_s:
                return Reference(
                    self.ref_p,
                    ZERO3,
                    self.index,
                    step.name,
                    failed=f"{step.name} not reached within {step.timeout_s:g}s",
                )
            return Reference(self.ref_p, v, self.index, step.name, a)

    def _goal_of(self, step: PlanStep) -> Vec3:
        if step.action == "takeoff":
            return (self.ref_p[0], self.ref_p[1], self.ref_p[2] - step.altitude_m)
        if step.action == "move":
            return _add(self.ref_p, step.offset_ned_m)
        return self.ref_p

    def _advance(self, goal: Vec3, speed_mps: float, dt_s: float) -> tuple[Vec3, Vec3]:
        d = (goal[0] - self.ref_p[0], goal[1] - self.ref_p[1], goal[2] - self.ref_p[2])
        dist = math.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)
        dt = max(0.0, dt_s)
        a_max = self.accel_mps2
        # v = min(v + a dt, v_max, v_brake): accelerate, cruise, and brake to arrive at rest, where
        # v_brake solves v = sqrt(2 a (s - v dt)) so that the braking holds in discrete time too.
        v_brake = -a_max * dt + math.sqrt((a_max * dt) ** 2 + 2.0 * a_max * dist)
        speed = min(self._speed + a_max * dt, speed_mps, v_brake)
        stepd = speed * dt
        if dist == 0.0 or dist <= stepd or (speed < 1e-6 and dist < 1e-6):
            self.ref_p = goal
            self._speed = 0.0
            return ZERO3, ZERO3
        u = (d[0] / dist, d[1] / dist, d[2] / dist)
        acc = (speed - self._speed) / dt if dt > 0 else 0.0
        self._speed = speed
        self.ref_p = (
            self.ref_p[0] + u[0] * stepd,
            self.ref_p[1] + u[1] * stepd,
            self.ref_p[2] + u[2] * stepd,
        )
        return (u[0] * speed, u[1] * speed, u[2] * speed), (u[0] * acc, u[1] * acc, u[2] * acc)

    def _next(self) -> None:
        self._speed = 0.0
        self.index += 1
        self._step_t0 = None
        self._goal = None


def _within(step: PlanStep, p_ned_m: Vec3, goal_ned_m: Vec3) -> bool:
    """The vehicle is where the step wanted it: a takeoff at its altitude and roughly above its
    start (TAKEOFF_HORIZONTAL_TOLERANCE_M), a move within its tolerance in 3D."""
    if step.action == "takeoff":
        horizontal_m = math.hypot(p_ned_m[0] - goal_ned_m[0], p_ned_m[1] - goal_ned_m[1])
        return abs(p_ned_m[2] - goal_ned_m[2]) <= step.tolerance_m and horizontal_m <= max(
            step.tolerance_m, TAKEOFF_HORIZONTAL_TOLERANCE_M
        )
    return math.dist(p_ned_m, goal_ned_m) <= step.tolerance_m


def _add(a: Vec3, b: Vec3) -> Vec3:
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])
