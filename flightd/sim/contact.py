"""End-effector contact with the wall, its target blocks and their holes (pure, deterministic).

The compliant tip is a sphere of `tip_radius_m` at the end of the arm (RigExtrinsics.p_tip_body).
Geometry in the wall frame W (flightd.sim.scene.wall_frame: z_W into the wall, wall surface z = 0):
each block's face lies at z = -thickness (proud of the wall, towards the room) and its hole is a
cylinder of radius r_h, from the face to z = -thickness + hole_depth. The tip's surface at its
lateral position (x, y) is
- the hole bottom where the tip fits in the hole (lateral offset <= r_h - tip_radius),
- the block face elsewhere on the block,
- the wall off the blocks.
Once in the hole (below the face) the tip stays in it: the hole wall pushes back laterally with a
spring when the offset exceeds r_h - tip_radius, so a peg that is in stays in against gusts, as a
real one does, and a peg on the face slides over it until it drops in.

Forces: penetration delta > 0 into the surface gives a normal spring-damper force
F_n = max(0, k delta + c v_in) out of the surface, plus regularised Coulomb friction
F_t = -mu F_n v_t / max(|v_t|, v_eps) against the tip's wall-parallel velocity. The vehicle gets the
sum (no torque: the fully actuated airframe's attitude loop absorbs it). The rotation-induced tip
velocity (w x r) is neglected in the damping and friction terms (slow rotations).

`measured_force_n` is what a force sensor at the tip reads (|F_n|), streamed by the simulated
autopilot as NAMED_VALUE_FLOAT "EE_FORCE"; `truth()` is for the truth log and the demo's scoring.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from flightd.geometry import Quat, Vec3
from flightd.perception.extrinsics import RigExtrinsics, rot_from_quat
from flightd.schema import param
from flightd.sim.scene import SceneConfig, wall_frame

F64 = NDArray[np.float64]

FRICTION_REGULARISATION_MPS = 1e-3  # below this tip speed friction scales down (no chatter at rest)


@dataclass(frozen=True)
class ContactConfig:
    """The end effector touching the wall (scenario section `contact`)."""

    enabled: bool = param(True, doc="model the tip touching the wall, blocks and holes")
    tip_radius_m: float = param(0.0015, "m", 0.0, 0.05, "radius of the compliant tip (the peg's end)")
    stiffness_n_per_m: float = param(3000.0, "N/m", 10.0, 1e6, "normal stiffness of tip + compliance")
    damping_n_s_per_m: float = param(60.0, "N s/m", 0.0, 1e4, "normal damping of the contact")
    friction: float = param(0.3, "", 0.0, 2.0, "Coulomb friction of the tip on the surfaces")
    hole_wall_stiffness_n_per_m: float = param(
        3000.0, "N/m", 10.0, 1e6, "lateral stiffness of the hole's side wall on a seated tip"
    )


@dataclass(frozen=True, slots=True)
class _Hole:
    centre_w: F64  # (3,) hole centre on the block face, wall frame (z = -thickness)
    R_wall_block: F64
    block_centre_w: F64
    half_m: tuple[float, float]
    thickness_m: float
    radius_m: float
    depth_m: float


@dataclass(frozen=True, slots=True)
class ContactTruth:
    force_n: float  # normal force magnitude
    in_hole: bool
    touching: bool
    lateral_error_m: float  # tip to the nearest hole centre, parallel to the wall
    p_tip_ned_m: Vec3
    hole_index: int


class WallContact:
    """The `ContactForce` hook of flightd.sim.vehicle.Vehicle for the scene's wall and blocks."""

    def __init__(
        self,
        cfg: ContactConfig,
        scene: SceneConfig,
        rig: RigExtrinsics,
        arm_angle_rad: Callable[[], float],
    ) -> None:
        self.cfg = cfg
        self.rig = rig
        self.arm_angle_rad = arm_angle_rad
        self.T_world_wall = wall_frame(scene.wall)
        self.R_wall_world = self.T_world_wall[:3, :3].T
        self.o_world = self.T_world_wall[:3, 3].copy()
        self.holes: list[_Hole] = []
        for t in scene.targets:
            c = math.radians(t.rotation_deg)
            R = np.array([[math.cos(c), -math.sin(c), 0.0], [math.sin(c), math.cos(c), 0.0], [0.0, 0.0, 1.0]])
            bc = np.array([t.position_m[0], t.position_m[1], 0.0])
            centre = bc + R @ np.array([t.hole_offset_m[0], t.hole_offset_m[1], -t.thickness_m])
            self.holes.append(
                _Hole(
                    centre,
                    R,
                    bc,
                    (0.5 * t.block_size_m[0], 0.5 * t.block_size_m[1]),
                    t.thickness_m,
                    0.5 * t.hole_diameter_m,
                    t.hole_depth_m,
                )
            )
        self._in_hole: int | None = None
        self._last = ContactTruth(0.0, False, False, math.nan, (math.nan,) * 3, -1)

    def hole_centres_world(self) -> F64:
        if not self.holes:
            return np.zeros((0, 3))
        return np.stack([h.centre_w for h in self.holes]) @ self.T_world_wall[:3, :3].T + self.o_world

    def tip_world(self, p_ned_m: Vec3, q_wxyz: Quat) -> F64:
        return np.asarray(p_ned_m) + rot_from_quat(q_wxyz) @ self.rig.p_tip_body(self.arm_angle_rad())

    def __call__(self, p_ned_m: Vec3, v_ned_mps: Vec3, q_wxyz: Quat) -> Vec3:
        cfg = self.cfg
        tip_world = self.tip_world(p_ned_m, q_wxyz)
        tip = self.R_wall_world @ (tip_world - self.o_world)
        v = self.R_wall_world @ np.asarray(v_ned_mps, dtype=np.float64)
        nearest, lateral = self._nearest_hole(tip)
        surface_z, lateral_force = self._surface(tip)
        # The tip sphere's front touches at z + r.
        delta = tip[2] + cfg.tip_radius_m - surface_z
        f = np.zeros(3)
        f[:2] = lateral_force
        f_n = 0.0
        if delta > 0.0:
            f_n = max(0.0, cfg.stiffness_n_per_m * delta + cfg.damping_n_s_per_m * v[2])
            f[2] = -f_n
            v_t = v[:2]
            speed = float(np.hypot(v_t[0], v_t[1]))
            if speed > 0.0:
                f[:2] -= cfg.friction * f_n * v_t / max(speed, FRICTION_REGULARISATION_MPS)
        self._last = ContactTruth(
            float(f_n),
            self._in_hole is not None,
            bool(delta > 0.0 or np.any(lateral_force)),
            float(lateral),
            (float(tip_world[0]), float(tip_world[1]), float(tip_world[2])),
            nearest,
        )
        f_world = self.T_world_wall[:3, :3] @ f
        return (float(f_world[0]), float(f_world[1]), float(f_world[2]))

    def _nearest_hole(self, tip: F64) -> tuple[int, float]:
        best, best_d = -1, math.nan
        for i, h in enumerate(self.holes):
            d = math.hypot(tip[0] - h.centre_w[0], tip[1] - h.centre_w[1])
            if best < 0 or d < best_d:
                best, best_d = i, d
        return best, best_d

    def _surface(self, tip: F64) -> tuple[float, F64]:
        """Surface depth z under the tip, and the hole wall's lateral force on a seated tip."""
        r_tip = self.cfg.tip_radius_m
        if self._in_hole is not None:
            h = self.holes[self._in_hole]
            if tip[2] + r_tip > h.centre_w[2]:  # still below the face: the hole holds it
                off = tip[:2] - h.centre_w[:2]
                rho = float(np.hypot(off[0], off[1]))
                free = max(0.0, h.radius_m - r_tip)
                lateral = np.zeros(2)
                if rho > free and rho > 0.0:
                    lateral = -self.cfg.hole_wall_stiffness_n_per_m * (rho - free) * off / rho
                return h.centre_w[2] + h.depth_m, lateral
            self._in_hole = None  # pulled out
        for i, h in enumerate(self.holes):
            local = h.R_wall_block.T @ (tip - h.block_centre_w)
            if abs(local[0]) > h.half_m[0] or abs(local[1]) > h.half_m[1]:
                continue
            rho = math.hypot(tip[0] - h.centre_w[0], tip[1] - h.centre_w[1])
            if rho <= h.radius_m - r_tip:
                if tip[2] + r_tip > h.centre_w[2]:
                    self._in_hole = i  # it has dropped in past the face
                return h.centre_w[2] + h.depth_m, np.zeros(2)
            return h.centre_w[2], np.zeros(2)
        return 0.0, np.zeros(2)

    def truth(self) -> ContactTruth:
        return self._last

    @property
    def measured_force_n(self) -> float:
        return self._last.force_n
