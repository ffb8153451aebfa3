"""Pinhole cameras in the OpenCV convention and the Anipose-style calibration.toml.

Convention (the only place it is fixed): x right, y down, z forward;
``X_cam = R_cam_from_world @ X_world + t``; pixel (u, v) has its centre at
x = u, y = v.  Distortion is OpenCV's 5-coefficient model (k1, k2, p1, p2, k3).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import tomli_w

from .errors import FormatError


def rodrigues_to_matrix(rvec: np.ndarray) -> np.ndarray:
    """Rotation matrix of a Rodrigues vector (axis times angle in radians)."""
    r = np.asarray(rvec, dtype=np.float64).reshape(3)
    theta = float(np.linalg.norm(r))
    if theta < 1e-12:
        return np.eye(3)
    k = r / theta
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(theta) * kx + (1 - math.cos(theta)) * (kx @ kx)


def matrix_to_rodrigues(R: np.ndarray) -> np.ndarray:
    """Rodrigues vector of a rotation matrix."""
    R = np.asarray(R, dtype=np.float64)
    cos = np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)
    theta = math.acos(cos)
    if theta < 1e-9:
        return np.zeros(3)
    if math.pi - theta < 1e-6:
        # near 180 degrees the antisymmetric part vanishes: use the symmetric part
        M = (R + np.eye(3)) / 2
        axis = np.sqrt(np.clip(np.diag(M), 0, None))
        i = int(np.argmax(axis))
        axis = M[:, i] / math.sqrt(max(M[i, i], 1e-12))
        return axis / np.linalg.norm(axis) * theta
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (2 * math.sin(theta))
    return w * theta


@dataclass
class Camera:
    """One calibrated camera."""

    name: str
    size: tuple[int, int]  # (W, H)
    matrix: np.ndarray  # K, 3x3
    distortions: np.ndarray = field(default_factory=lambda: np.zeros(5))
    rotation: np.ndarray = field(default_factory=lambda: np.zeros(3))  # Rodrigues
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        self.size = (int(self.size[0]), int(self.size[1]))
        self.matrix = np.asarray(self.matrix, dtype=np.float64).reshape(3, 3)
        self.distortions = np.asarray(self.distortions, dtype=np.float64).reshape(5)
        self.rotation = np.asarray(self.rotation, dtype=np.float64).reshape(3)
        self.translation = np.asarray(self.translation, dtype=np.float64).reshape(3)

    # --- constructors -----------------------------------------------------
    @classmethod
    def from_fov(cls, name: str, size: tuple[int, int], fov_deg: float,
                 rotation=np.zeros(3), translation=np.zeros(3)) -> "Camera":
        """The seed's model (3.3): one field of view (across the width), principal
        point at the image centre, square pixels, no distortion, 6 extrinsics."""
        W, H = size
        f = (W / 2) / math.tan(math.radians(fov_deg) / 2)
        K = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]])
        return cls(name, size, K, np.zeros(5), rotation, translation)

    @classmethod
    def look_at(cls, name: str, size: tuple[int, int], fov_deg: float, eye, target,
                up=(0.0, -1.0, 0.0)) -> "Camera":
        """A camera at ``eye`` looking at ``target``; ``up`` is the world direction
        that should appear upwards in the image."""
        eye = np.asarray(eye, float)
        z = np.asarray(target, float) - eye
        z /= np.linalg.norm(z)
        x = np.cross(z, np.asarray(up, float))
        if np.linalg.norm(x) < 1e-9:
            raise ValueError("look_at: up is parallel to the viewing direction")
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z])  # rows: camera axes in world coordinates
        t = -R @ eye
        cam = cls.from_fov(name, size, fov_deg, matrix_to_rodrigues(R), t)
        return cam

    # --- geometry ---------------------------------------------------------
    @property
    def R_cam_from_world(self) -> np.ndarray:
        return rodrigues_to_matrix(self.rotation)

    @property
    def center_world(self) -> np.ndarray:
        return -self.R_cam_from_world.T @ self.translation

    @property
    def focal(self) -> float:
        """Mean focal length in pixels (used to scale capsule radii)."""
        return float((self.matrix[0, 0] + self.matrix[1, 1]) / 2)

    def to_camera(self, points_world: np.ndarray) -> np.ndarray:
        p = np.asarray(points_world, dtype=np.float64)
        return p @ self.R_cam_from_world.T + self.translation

    def project(self, points_world: np.ndarray) -> np.ndarray:
        """Pixels (..., 2) of world points (..., 3), with distortion (as cv2.projectPoints)."""
        return self.project_camera(self.to_camera(points_world))

    def project_camera(self, points_cam: np.ndarray) -> np.ndarray:
        pc = np.asarray(points_cam, dtype=np.float64)
        z = pc[..., 2]
        z = np.where(np.abs(z) < 1e-9, 1e-9, z)
        x = pc[..., 0] / z
        y = pc[..., 1] / z
        k1, k2, p1, p2, k3 = self.distortions
        if np.any(self.distortions != 0):
            r2 = x * x + y * y
            radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
            xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
            yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
            x, y = xd, yd
        K = self.matrix
        u = K[0, 0] * x + K[0, 1] * y + K[0, 2]
        v = K[1, 1] * y + K[1, 2]
        return np.stack([u, v], axis=-1)

    # --- serialisation ----------------------------------------------------
    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "size": [int(self.size[0]), int(self.size[1])],
            "matrix": self.matrix.tolist(),
            "distortions": self.distortions.tolist(),
            "rotation": self.rotation.tolist(),
            "translation": self.translation.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict, path: str = "<calibration>", key: str = "cam") -> "Camera":
        def need(name, shape):
            if name not in d:
                raise FormatError(path, f"{key}.{name}", "missing")
            try:
                a = np.asarray(d[name], dtype=np.float64)
            except (TypeError, ValueError):
                raise FormatError(path, f"{key}.{name}", f"expected numbers of shape {shape}") from None
            if a.shape != shape:
                raise FormatError(path, f"{key}.{name}", f"expected shape {shape}, got {a.shape}")
            if not np.all(np.isfinite(a)):
                raise FormatError(path, f"{key}.{name}", "contains non-finite values")
            return a

        size = need("size", (2,))
        if np.any(size <= 0) or np.any(size != np.round(size)):
            raise FormatError(path, f"{key}.size", f"expected two positive integers, got {d['size']}")
        K = need("matrix", (3, 3))
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise FormatError(path, f"{key}.matrix", "focal lengths must be positive")
        dist = np.asarray(d.get("distortions", [0.0] * 5), dtype=np.float64).ravel()
        if dist.shape == (4,):
            dist = np.append(dist, 0.0)
        if dist.shape != (5,) or not np.all(np.isfinite(dist)):
            raise FormatError(path, f"{key}.distortions", f"expected 5 finite values, got {d.get('distortions')}")
        rotation = need("rotation", (3,))
        # finite components whose angle overflows (above ~1e154) make no rotation matrix
        with np.errstate(over="ignore", invalid="ignore"):
            try:
                R = rodrigues_to_matrix(rotation)
            except ValueError:
                R = None
        if R is None or not np.all(np.isfinite(R)):
            raise FormatError(path, f"{key}.rotation", f"not a rotation: its angle |{rotation.tolist()}| overflows")
        return cls(str(d.get("name", key)), (int(size[0]), int(size[1])), K, dist, rotation,
                   need("translation", (3,)))


def load_calibration(path: str | Path) -> list[Camera]:
    """Cameras of an Anipose-style calibration.toml, in file order ([metadata] skipped)."""
    from .atomic import read_toml

    path = Path(path)
    data = read_toml(path)
    cams = [Camera.from_dict(v, str(path), k) for k, v in data.items()
            if isinstance(v, dict) and k != "metadata"]
    if not cams:
        raise FormatError(str(path), None, "no camera tables")
    return cams


def save_calibration(path: str | Path, cameras: list[Camera]) -> None:
    """Write calibration.toml atomically (tables named cam_0, cam_1, ...)."""
    from .atomic import atomic_write_bytes

    doc = {f"cam_{i}": c.to_dict() for i, c in enumerate(cameras)}
    atomic_write_bytes(Path(path), tomli_w.dumps(doc).encode())


def select_cameras(cameras: list[Camera], names: list[str]) -> list[Camera]:
    by_name = {c.name: c for c in cameras}
    missing = [n for n in names if n not in by_name]
    if missing:
        raise ValueError(f"cameras {missing} not in calibration (have {list(by_name)})")
    return [by_name[n] for n in names]


def rig_image_size(cameras: list[Camera]) -> tuple[int, int]:
    """The one (width, height) every camera of a rig shares, as the renderers need it."""
    if not cameras:
        raise ValueError("cameras: at least one camera is needed")
    sizes = {tuple(c.size) for c in cameras}
    if len(sizes) != 1:
        raise ValueError(f"cameras: all cameras must share one image size, got {sorted(sizes)}")
    return tuple(cameras[0].size)
