"""Realistic benchmark inputs: the default rig, gesture poses with noise, and the
silhouettes of a nearby pose, as a tracker sees them mid-sequence."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.camera import Camera
from common.gestures import GESTURES, gesture_pose
from common.hand import HandShape
from common.primitives import pose_primitives
from common.render import render_sdf
from common.rig import default_rig

# spread of the candidates around the frame's pose: about what the seed's
# dynamics add in one iteration (degrees for angles, world units for position)
JOINT_NOISE_DEG = 6.0
ROTATION_NOISE_DEG = 4.0
POSITION_NOISE = 1.0


@dataclass
class BenchScene:
    shape: HandShape
    cameras: list[Camera]
    poses: np.ndarray  # (P, 27) float32 candidates
    sils: np.ndarray  # (C, H, W) bool silhouettes of the frame pose
    frame_pose: np.ndarray  # (27,)

    @property
    def image_size(self) -> tuple[int, int]:
        return self.cameras[0].size


def noisy_poses(base: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """``count`` poses scattered around ``base`` (27,) like one filter iteration's particles."""
    sigma = np.full(27, JOINT_NOISE_DEG)
    sigma[21:24] = ROTATION_NOISE_DEG
    sigma[24:27] = POSITION_NOISE
    return (base[None] + rng.normal(0.0, 1.0, (count, 27)) * sigma).astype(np.float32)


def render_silhouettes(pose: np.ndarray, shape: HandShape, cameras: list[Camera]) -> np.ndarray:
    """Silhouettes (C, H, W) bool of one pose, drawn by the reference renderer."""
    prims = pose_primitives(np.asarray(pose, dtype=np.float64)[None], shape, cameras)
    return np.stack([
        render_sdf(prims.caps[0, c], prims.polys[0, c], prims.poly_r[0, c], cam.size) < 0
        for c, cam in enumerate(cameras)
    ])


def bench_scene(size: int, batch: int, num_cameras: int = 5, seed: int = 0) -> BenchScene:
    """Candidates near a rock / paper / scissors gesture (a third each) around a
    frame pose of the same gestures, at a random global pose near the rig centre."""
    rng = np.random.default_rng(seed)
    cameras = default_rig(num_cameras, (size, size))
    shape = HandShape.default()
    rotation = rng.uniform(-15.0, 15.0, 3)
    position = rng.uniform(-2.0, 2.0, 3)
    gesture = GESTURES[int(rng.integers(len(GESTURES)))]
    frame_pose = gesture_pose(gesture, rotation, position)
    sils = render_silhouettes(frame_pose, shape, cameras)
    parts = np.array_split(np.arange(batch), len(GESTURES))
    poses = np.concatenate([
        noisy_poses(gesture_pose(g, rotation, position), len(idx), rng) for g, idx in zip(GESTURES, parts)
    ])
    return BenchScene(shape, cameras, poses, sils, frame_pose)
