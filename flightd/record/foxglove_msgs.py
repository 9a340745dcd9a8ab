"""flightd messages as Foxglove's built-in messages (pure: values in, foxglove.messages out).

Frames published (FrameTransform, parent -> child, Foxglove's convention: the child's pose in the
parent):
    world (z up) -> world_ned -> body (odometry) -> arm (servo tilt) -> camera (optical) / tip
                                          body -> tof (optical)
`world` is world_ned turned half a turn about north (x north, y west, z up): a 3D panel showing
`world` has the sky up, which NED and FRD frames would put below.
The rectified camera image keeps the camera's optical axes, so it is in frame `camera` too.

Camera: flightd's lens model is Kannala-Brandt, which Foxglove cannot draw. The image is
therefore remapped to an ideal pinhole camera with the same focal length and principal point
scaled by `scale` (`Rectifier`), and published with that pinhole calibration (no distortion,
R = I, P = [K | 0]). Detections, which are in raw (distorted) pixels, are moved into the
rectified image the same way; tracks, the target and the tip are projected through the pinhole.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from foxglove.messages import (
    CameraCalibration,
    CircleAnnotation,
    Color,
    CompressedImage,
    CubePrimitive,
    FrameTransform,
    FrameTransforms,
    ImageAnnotations,
    KeyValuePair,
    Log,
    LogLevel,
    PackedElementField,
    PackedElementFieldNumericType,
    Point2,
    PointCloud,
    PointsAnnotation,
    PointsAnnotationType,
    Pose,
    PoseInFrame,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    TextAnnotation,
    Timestamp,
    Vector3,
)

from flightd.perception.camera import KannalaBrandtCamera, PinholeCamera
from flightd.perception.extrinsics import RigExtrinsics, inv_T

WORLD_UP, WORLD, BODY, ARM, CAMERA, TOF, TIP = "world", "world_ned", "body", "arm", "camera", "tof", "tip"

RED = Color(r=1.0, g=0.15, b=0.1, a=1.0)
YELLOW = Color(r=1.0, g=0.85, b=0.0, a=1.0)
CYAN = Color(r=0.0, g=0.8, b=1.0, a=1.0)
GREEN = Color(r=0.1, g=1.0, b=0.2, a=1.0)
CLEAR = Color(r=0.0, g=0.0, b=0.0, a=0.0)
LABEL_BG = Color(r=0.0, g=0.0, b=0.0, a=0.5)


def stamp(t_ns: int) -> Timestamp:
    return Timestamp(int(t_ns // 1_000_000_000), int(t_ns % 1_000_000_000))


def quat_of_R(R: Any) -> Quaternion:
    """Unit quaternion of a rotation matrix (Shepperd's method: stable for every rotation)."""
    m = np.asarray(R, dtype=np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        w, x, y, z = 0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        w, x, y, z = (m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        w, x, y, z = (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        w, x, y, z = (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s
    return Quaternion(x=float(x), y=float(y), z=float(z), w=float(w))


def _vec(v: Sequence[float]) -> Vector3:
    return Vector3(x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _tf(t_ns: int, parent: str, child: str, T: Any) -> FrameTransform:
    T = np.asarray(T, dtype=np.float64)
    return FrameTransform(
        timestamp=stamp(t_ns),
        parent_frame_id=parent,
        child_frame_id=child,
        translation=_vec(T[:3, 3]),
        rotation=quat_of_R(T[:3, :3]),
    )


def transforms(
    t_ns: int,
    rig: RigExtrinsics,
    arm_angle_rad: float,
    p_ned_m: Sequence[float] | None = None,
    q_wxyz: Sequence[float] | None = None,
) -> FrameTransforms:
    """The whole tree at one instant; world_ned -> body only when the pose is given."""
    out: list[FrameTransform] = [
        FrameTransform(
            timestamp=stamp(t_ns),
            parent_frame_id=WORLD_UP,
            child_frame_id=WORLD,
            translation=Vector3(x=0.0, y=0.0, z=0.0),
            rotation=Quaternion(x=1.0, y=0.0, z=0.0, w=0.0),  # half a turn about north
        )
    ]
    if p_ned_m is not None and q_wxyz is not None:
        w, x, y, z = (float(c) for c in q_wxyz)
        out.append(
            FrameTransform(
                timestamp=stamp(t_ns),
                parent_frame_id=WORLD,
                child_frame_id=BODY,
                translation=_vec(p_ned_m),
                rotation=Quaternion(x=x, y=y, z=z, w=w),
            )
        )
    T_body_arm = rig.T_body_arm(arm_angle_rad)
    T_arm_cam = inv_T(T_body_arm) @ rig.T_body_cam(arm_angle_rad)  # constant: the mount
    T_arm_tip = np.eye(4)
    T_arm_tip[:3, 3] = rig.geometry.arm.tip_arm_m
    out += [
        _tf(t_ns, BODY, ARM, T_body_arm),
        _tf(t_ns, ARM, CAMERA, T_arm_cam),
        _tf(t_ns, ARM, TIP, T_arm_tip),
        _tf(t_ns, BODY, TOF, rig.T_body_tof()),
    ]
    return FrameTransforms(transforms=out)


def pose_in_frame(t_ns: int, p_ned_m: Sequence[float], q_wxyz: Sequence[float]) -> PoseInFrame:
    w, x, y, z = (float(c) for c in q_wxyz)
    return PoseInFrame(
        timestamp=stamp(t_ns),
        frame_id=WORLD,
        pose=Pose(position=_vec(p_ned_m), orientation=Quaternion(x=x, y=y, z=z, w=w)),
    )


# --- camera --------------------------------------------------------------------------------------


class Rectifier:
    """Kannala-Brandt image -> ideal pinhole image (same fx, fy, cx, cy, times `scale`), via one
    precomputed cv2.remap table. Pixels whose ray falls outside the lens's image are black."""

    def __init__(self, lens: KannalaBrandtCamera, scale: float = 1.0) -> None:
        self.lens = lens
        self.scale = scale
        w, h = max(1, round(lens.width * scale)), max(1, round(lens.height * scale))
        self.pinhole = PinholeCamera(
            w,
            h,
            lens.fx * scale,
            lens.fy * scale,
            (lens.cx + 0.5) * scale - 0.5,
            (lens.cy + 0.5) * scale - 0.5,
        )
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        rays = self.pinhole.unproject(np.stack([u.ravel(), v.ravel()], axis=1))
        uv, _front = lens.project(rays)
        self._map_x = uv[:, 0].reshape(h, w).astype(np.float32)
        self._map_y = uv[:, 1].reshape(h, w).astype(np.float32)
        self._src_shape: tuple[int, int] | None = (lens.height, lens.width)

    def rectify(self, image: Any) -> Any:
        img = np.asarray(image)
        if img.shape[:2] != self._src_shape:  # a lens of another resolution: scale the table's source
            sy, sx = img.shape[0] / self.lens.height, img.shape[1] / self.lens.width
            return cv2.remap(
                img, self._map_x * sx, self._map_y * sy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT
            )
        return cv2.remap(img, self._map_x, self._map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)

    def raw_to_rectified(self, uv_raw: Any) -> Any:
        """Raw (distorted) pixels (N, 2) -> rectified pixels (N, 2)."""
        n = self.lens.undistort_normalized(np.asarray(uv_raw, dtype=np.float64).reshape(-1, 2))
        p = self.pinhole
        return np.stack([p.fx * n[:, 0] + p.cx, p.fy * n[:, 1] + p.cy], axis=1)

    def project(self, p_cam_m: Sequence[float]) -> tuple[float, float] | None:
        """A point in the camera frame -> rectified pixel; None behind the camera or non-finite."""
        if not all(math.isfinite(c) for c in p_cam_m):
            return None
        uv, front = self.pinhole.project(np.asarray(p_cam_m, dtype=np.float64))
        if not front[0]:
            return None
        return float(uv[0, 0]), float(uv[0, 1])

    def calibration(self, t_ns: int) -> CameraCalibration:
        p = self.pinhole
        K = [p.fx, 0.0, p.cx, 0.0, p.fy, p.cy, 0.0, 0.0, 1.0]
        return CameraCalibration(
            timestamp=stamp(t_ns),
            frame_id=CAMERA,
            width=p.width,
            height=p.height,
            distortion_model="plumb_bob",
            D=[0.0, 0.0, 0.0, 0.0, 0.0],
            K=K,
            R=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            P=[p.fx, 0.0, p.cx, 0.0, 0.0, p.fy, p.cy, 0.0, 0.0, 0.0, 1.0, 0.0],
        )


def compressed_image(t_ns: int, image: Any, rectifier: Rectifier, quality: int) -> CompressedImage | None:
    ok, jpg = cv2.imencode(".jpg", rectifier.rectify(image), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        return None
    return CompressedImage(timestamp=stamp(t_ns), frame_id=CAMERA, data=jpg.tobytes(), format="jpeg")


@dataclass(frozen=True, slots=True)
class ImagePoint:
    """Something to draw on the image, in raw pixels (`raw=True`) or in the camera frame."""

    label: str
    kind: str  # "detection", "track", "target"
    uv_raw: tuple[float, float] | None = None
    p_cam_m: tuple[float, float, float] | None = None
    size_px: float = 0.0


def _circle(t: Timestamp, uv: tuple[float, float], d: float, color: Color, thick: float) -> CircleAnnotation:
    return CircleAnnotation(
        timestamp=t,
        position=Point2(x=uv[0], y=uv[1]),
        diameter=d,
        thickness=thick,
        fill_color=CLEAR,
        outline_color=color,
    )


def _text(t: Timestamp, uv: tuple[float, float], text: str, color: Color) -> TextAnnotation:
    return TextAnnotation(
        timestamp=t,
        position=Point2(x=uv[0], y=uv[1]),
        text=text,
        font_size=14.0,
        text_color=color,
        background_color=LABEL_BG,
    )


def image_annotations(
    t_ns: int, rectifier: Rectifier, items: Iterable[ImagePoint], p_tip_cam_m: Sequence[float]
) -> ImageAnnotations:
    """Detections (yellow), tracks (cyan, labelled with their id), the selected target (red, large)
    and the end-effector tip's image point (green cross), in the rectified image."""
    t = stamp(t_ns)
    circles: list[CircleAnnotation] = []
    texts: list[TextAnnotation] = []
    points: list[PointsAnnotation] = []
    scale = rectifier.scale
    style = {"detection": (YELLOW, 2.0), "track": (CYAN, 2.0), "target": (RED, 3.0)}
    for it in items:
        if it.uv_raw is not None:
            uv_arr = rectifier.raw_to_rectified([it.uv_raw])[0]
            uv: tuple[float, float] | None = (float(uv_arr[0]), float(uv_arr[1]))
        elif it.p_cam_m is not None:
            uv = rectifier.project(it.p_cam_m)
        else:
            uv = None
        if uv is None or not all(math.isfinite(c) for c in uv):
            continue
        color, thick = style.get(it.kind, (YELLOW, 2.0))
        d = max(it.size_px * scale, 8.0) + (16.0 if it.kind == "target" else 0.0)
        circles.append(_circle(t, uv, d, color, thick))
        if it.label:
            texts.append(_text(t, (uv[0] + d / 2 + 2, uv[1] - d / 2), it.label, color))
    tip = rectifier.project(tuple(p_tip_cam_m))  # type: ignore[arg-type]
    if tip is not None:
        u, v = tip
        r = 10.0
        cross = [Point2(x=u - r, y=v), Point2(x=u + r, y=v), Point2(x=u, y=v - r), Point2(x=u, y=v + r)]
        points.append(
            PointsAnnotation(
                timestamp=t,
                type=PointsAnnotationType.LineList,
                points=cross,
                outline_color=GREEN,
                thickness=2.0,
            )
        )
        texts.append(_text(t, (u + r + 2, v + r), "tip", GREEN))
    return ImageAnnotations(
        timestamp=t,
        circles=circles,
        texts=texts,
        points=points,
        metadata=[KeyValuePair(key="count", value=str(len(circles)))],
    )


# --- ToF ----------------------------------------------------------------------------------------

XYZ_FIELDS = [
    PackedElementField(name=n, offset=4 * i, type=PackedElementFieldNumericType.Float32)
    for i, n in enumerate("xyz")
]


def point_cloud(t_ns: int, points_m: Any, stride: int) -> PointCloud:
    """Every `stride`-th ToF pixel in each direction with a valid return, packed float32 x y z, in
    the ToF optical frame."""
    pts = np.asarray(points_m, dtype=np.float32)
    if pts.ndim == 3:
        pts = pts[::stride, ::stride]
    pts = pts.reshape(-1, 3)
    pts = np.ascontiguousarray(pts[np.isfinite(pts).all(axis=1)])
    return PointCloud(
        timestamp=stamp(t_ns),
        frame_id=TOF,
        pose=Pose(position=Vector3(x=0.0, y=0.0, z=0.0), orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
        point_stride=12,
        fields=XYZ_FIELDS,
        data=pts.tobytes(),
    )


# --- 3D scene -----------------------------------------------------------------------------------

WALL_SIZE_M = 3.0
WALL_COLOR = Color(r=0.6, g=0.6, b=0.9, a=0.35)
TARGET_COLOR = Color(r=1.0, g=0.2, b=0.1, a=0.5)
TIP_COLOR = Color(r=0.1, g=1.0, b=0.2, a=0.9)
SIGMA = 2.0  # the ellipsoid spans +-2 sigma on each axis
MIN_ELLIPSOID_M = 0.01  # a converged estimate is still drawn


def _rotation_z_to(n: Sequence[float]) -> Quaternion:
    """A rotation taking +z onto unit vector n."""
    z = np.asarray(n, dtype=np.float64)
    z = z / np.linalg.norm(z)
    a = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(a, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return quat_of_R(np.stack([x, y, z], axis=1))


def wall_entity(t_ns: int, n_cam: Sequence[float], d_m: float) -> SceneEntity | None:
    """The fitted wall (n . x + d = 0 in the camera frame) as a thin square plate centred on the
    point of the plane nearest the camera."""
    n = np.asarray(n_cam, dtype=np.float64)
    if not (np.isfinite(n).all() and math.isfinite(d_m)) or np.linalg.norm(n) < 1e-9:
        return None
    n = n / np.linalg.norm(n)
    centre = -d_m * n
    plate = CubePrimitive(
        pose=Pose(position=_vec(centre), orientation=_rotation_z_to(n)),
        size=Vector3(x=WALL_SIZE_M, y=WALL_SIZE_M, z=0.005),
        color=WALL_COLOR,
    )
    return SceneEntity(timestamp=stamp(t_ns), frame_id=CAMERA, id="wall", cubes=[plate])


def target_entity(
    t_ns: int, p_world_ned_m: Sequence[float], var_world_m2: Sequence[float]
) -> SceneEntity | None:
    """The target estimate with its covariance: an axis-aligned ellipsoid (the covariance's
    diagonal, world axes) of +-2 sigma, in world_ned."""
    if not all(math.isfinite(c) for c in (*p_world_ned_m, *var_world_m2)):
        return None
    size = [max(2.0 * SIGMA * math.sqrt(max(v, 0.0)), MIN_ELLIPSOID_M) for v in var_world_m2]
    sphere = SpherePrimitive(
        pose=Pose(position=_vec(p_world_ned_m), orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
        size=_vec(size),
        color=TARGET_COLOR,
    )
    return SceneEntity(timestamp=stamp(t_ns), frame_id=WORLD, id="target", spheres=[sphere])


def tip_entity(t_ns: int) -> SceneEntity:
    sphere = SpherePrimitive(
        pose=Pose(position=Vector3(x=0.0, y=0.0, z=0.0), orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
        size=Vector3(x=0.03, y=0.03, z=0.03),
        color=TIP_COLOR,
    )
    return SceneEntity(timestamp=stamp(t_ns), frame_id=TIP, id="tip", frame_locked=True, spheres=[sphere])


def scene_update(entities: Iterable[SceneEntity | None]) -> SceneUpdate:
    return SceneUpdate(entities=[e for e in entities if e is not None])


# --- logs ---------------------------------------------------------------------------------------

LOG_LEVELS = {
    "debug": LogLevel.Debug,
    "info": LogLevel.Info,
    "warning": LogLevel.Warning,
    "warn": LogLevel.Warning,
    "error": LogLevel.Error,
    "critical": LogLevel.Fatal,
    "exception": LogLevel.Error,
}
LOG_SKIP = ("event", "level", "timestamp")


def log_message(t_ns: int, event: dict[str, Any]) -> Log:
    """A structlog event as a Foxglove Log: the event text, then its key=value pairs."""
    text = str(event.get("event", ""))
    rest = " ".join(f"{k}={event[k]}" for k in event if k not in LOG_SKIP and k != "component")
    return Log(
        timestamp=stamp(t_ns),
        level=LOG_LEVELS.get(str(event.get("level", "")).lower(), LogLevel.Unknown),
        message=f"{text} {rest}" if rest else text,
        name=str(event.get("component", "flightd")),
    )
