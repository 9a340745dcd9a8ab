"""Camera models (pure, vectorised).

`KannalaBrandtCamera` is the pinhole + equidistant (Kannala-Brandt) model of the thesis camera and of
OpenCV's `cv2.fisheye`: for a point (x, y, z) in the camera optical frame, with a = x/z, b = y/z,
r = sqrt(a^2 + b^2), theta = atan(r),

    theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)
    x' = (theta_d / r) a,   y' = (theta_d / r) b
    u = fx x' + cx,         v = fy y' + cy

Unprojection inverts theta_d -> theta with Newton iterations (as cv2.fisheye.undistortPoints does),
here on whole arrays at once. `PinholeCamera` is the same without distortion (the ToF camera).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

NEWTON_ITERATIONS = 8  # converges to < 1e-10 rad over the lens's field of view
THESIS_CAMERA = {  # thesis A.3 / issue: the eye-in-hand RGB camera
    "width": 1440,
    "height": 1080,
    "fx": 1210.19,
    "fy": 1211.66,
    "cx": 717.19,
    "cy": 486.47,
    "k": (-0.117170, 0.005431, 0.003128, -0.007101),
}


@dataclass(frozen=True, eq=False)
class KannalaBrandtCamera:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    k: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    _rays: list[FloatArray] = field(default_factory=list, repr=False)

    @staticmethod
    def thesis() -> KannalaBrandtCamera:
        return KannalaBrandtCamera(**THESIS_CAMERA)  # type: ignore[arg-type]

    @property
    def K(self) -> FloatArray:  # the conventional name of the intrinsic matrix
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, factor: float) -> KannalaBrandtCamera:
        """The same lens at another resolution (image scaled by `factor`)."""
        return KannalaBrandtCamera(
            round(self.width * factor),
            round(self.height * factor),
            self.fx * factor,
            self.fy * factor,
            (self.cx + 0.5) * factor - 0.5,
            (self.cy + 0.5) * factor - 0.5,
            self.k,
        )

    def _distort(self, theta: FloatArray) -> FloatArray:
        k1, k2, k3, k4 = self.k
        t2 = theta * theta
        return theta * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))

    def project(self, p_cam: FloatArray) -> tuple[FloatArray, NDArray[np.bool_]]:
        """Points (N, 3) in the optical frame -> pixels (N, 2) and a mask of points in front (z > 0)."""
        p = np.asarray(p_cam, dtype=np.float64).reshape(-1, 3)
        z = p[:, 2]
        front = z > 1e-9
        zs = np.where(front, z, 1.0)
        a, b = p[:, 0] / zs, p[:, 1] / zs
        r = np.hypot(a, b)
        theta = np.arctan(r)
        theta_d = self._distort(theta)
        scale = np.where(r > 1e-12, theta_d / np.maximum(r, 1e-12), 1.0)
        uv = np.stack([self.fx * a * scale + self.cx, self.fy * b * scale + self.cy], axis=1)
        return uv, front

    def undistort_normalized(self, uv: FloatArray) -> FloatArray:
        """Pixels (N, 2) -> normalised pinhole coordinates (N, 2) (x/z, y/z)."""
        q = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        xd = (q[:, 0] - self.cx) / self.fx
        yd = (q[:, 1] - self.cy) / self.fy
        theta_d = np.hypot(xd, yd)
        theta = theta_d.copy()
        k1, k2, k3, k4 = self.k
        for _ in range(NEWTON_ITERATIONS):
            t2 = theta * theta
            f = theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))) - theta_d
            df = 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
            theta = theta - f / df
        theta = np.clip(theta, 0.0, np.pi / 2 - 1e-6)
        scale = np.where(theta_d > 1e-12, np.tan(theta) / np.maximum(theta_d, 1e-12), 1.0)
        return np.stack([xd * scale, yd * scale], axis=1)

    def unproject(self, uv: FloatArray) -> FloatArray:
        """Pixels (N, 2) -> unit rays (N, 3) in the optical frame."""
        n = self.undistort_normalized(uv)
        rays = np.concatenate([n, np.ones((n.shape[0], 1))], axis=1)
        return rays / np.linalg.norm(rays, axis=1, keepdims=True)

    def ray_map(self) -> FloatArray:
        """Unit ray of every pixel centre, (H, W, 3), computed once and cached."""
        if not self._rays:
            u, v = np.meshgrid(
                np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64)
            )
            rays = self.unproject(np.stack([u.ravel(), v.ravel()], axis=1))
            self._rays.append(rays.reshape(self.height, self.width, 3))
        return self._rays[0]


@dataclass(frozen=True)
class PinholeCamera:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def project(self, p_cam: FloatArray) -> tuple[FloatArray, NDArray[np.bool_]]:
        p = np.asarray(p_cam, dtype=np.float64).reshape(-1, 3)
        front = p[:, 2] > 1e-9
        z = np.where(front, p[:, 2], 1.0)
        return np.stack([self.fx * p[:, 0] / z + self.cx, self.fy * p[:, 1] / z + self.cy], axis=1), front

    def unproject(self, uv: FloatArray) -> FloatArray:
        q = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        rays = np.stack(
            [(q[:, 0] - self.cx) / self.fx, (q[:, 1] - self.cy) / self.fy, np.ones(len(q))], axis=1
        )
        return rays / np.linalg.norm(rays, axis=1, keepdims=True)
