"""The sensor rig of the synthetic world: nuScenes' six cameras and its LIDAR_TOP.

The extrinsics and intrinsics are the public calibration of nuScenes' Singapore vehicle
(v1.0-mini, log n015): sensor-to-ego translations in metres and ``(w, x, y, z)``
quaternions, camera intrinsics for 1600 x 900 images. Intrinsics are scaled to the image
size of the world under the half-pixel rule (``K' = diag(W/1600, H/900, 1) K``).
The lidar sits where nuScenes' does, yawed by -90 deg, so its x points to the ego's
right and its y forward.
"""

from __future__ import annotations

import math

import numpy as np

from bevkit.geometry import make_transform

__all__ = [
    "CAMERA_CHANNELS",
    "LIDAR_CHANNEL",
    "CAMERA_CALIBRATION",
    "LIDAR_CALIBRATION",
    "camera_intrinsics",
    "camera_to_ego",
    "lidar_to_ego",
    "lidar_elevations_deg",
]

CAMERA_CHANNELS = (
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_BACK_RIGHT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_FRONT_LEFT",
)
LIDAR_CHANNEL = "LIDAR_TOP"

# Native resolution the nuScenes intrinsics refer to.
NATIVE_WIDTH, NATIVE_HEIGHT = 1600, 900

CAMERA_CALIBRATION = {
    "CAM_FRONT": {
        "translation": [1.70079118954, 0.0159456324149, 1.51095763913],
        "rotation": [0.4998015430569128, -0.5030316162024876, 0.4997798114386805, -0.49737083824542755],
        "intrinsic": [
            [1266.417203046554, 0.0, 816.2670197447984],
            [0.0, 1266.417203046554, 491.50706579294757],
            [0.0, 0.0, 1.0],
        ],
    },
    "CAM_FRONT_RIGHT": {
        "translation": [1.5508477543, -0.493404796419, 1.49574800619],
        "rotation": [0.2060347966337182, -0.2026940577919598, 0.6824507824531167, -0.6713610884174485],
        "intrinsic": [
            [1260.8474446004698, 0.0, 807.968244525554],
            [0.0, 1260.8474446004698, 495.3344268742088],
            [0.0, 0.0, 1.0],
        ],
    },
    "CAM_BACK_RIGHT": {
        "translation": [1.0148780988, -0.480568219723, 1.56239545128],
        "rotation": [0.12280980120078765, -0.132400842670559, -0.7004305821388234, 0.690496031265798],
        "intrinsic": [
            [1259.5137405846733, 0.0, 807.2529053838625],
            [0.0, 1259.5137405846733, 501.19579884916527],
            [0.0, 0.0, 1.0],
        ],
    },
    "CAM_BACK": {
        "translation": [0.0283260309358, 0.00345136761476, 1.57910346144],
        "rotation": [0.5037872666382278, -0.49740249788611096, -0.4941850223835201, 0.5045496097725578],
        "intrinsic": [
            [809.2209905677063, 0.0, 829.2196003259838],
            [0.0, 809.2209905677063, 481.77842384512485],
            [0.0, 0.0, 1.0],
        ],
    },
    "CAM_BACK_LEFT": {
        "translation": [1.03569100218, 0.484795032713, 1.59097014818],
        "rotation": [0.6924185592174665, -0.7031619420114925, -0.11648342771943819, 0.11203317912370753],
        "intrinsic": [
            [1256.7414812095406, 0.0, 792.1125740759628],
            [0.0, 1256.7414812095406, 492.7757465151356],
            [0.0, 0.0, 1.0],
        ],
    },
    "CAM_FRONT_LEFT": {
        "translation": [1.52387798135, 0.494631336551, 1.50932822144],
        "rotation": [0.6757265034669446, -0.6736266522251881, 0.21214015046209478, -0.21122827103904068],
        "intrinsic": [
            [1272.5979470598488, 0.0, 826.6154927353808],
            [0.0, 1272.5979470598488, 479.75165386361925],
            [0.0, 0.0, 1.0],
        ],
    },
}

# Yaw -90 deg about z: lidar x = ego -y (right), lidar y = ego x (forward).
LIDAR_CALIBRATION = {
    "translation": [0.985793, 0.0, 1.84019],
    "rotation": [math.cos(-math.pi / 4), 0.0, 0.0, math.sin(-math.pi / 4)],
}

# Velodyne HDL-32E, nuScenes' lidar: 32 beams from -30.67 deg to +10.67 deg.
LIDAR_MIN_ELEVATION_DEG = -30.67
LIDAR_MAX_ELEVATION_DEG = 10.67


def camera_intrinsics(channel: str, width: int, height: int) -> np.ndarray:
    """The 3 x 3 intrinsics of ``channel`` for ``width`` x ``height`` images (scaled from 1600 x 900)."""
    K = np.asarray(CAMERA_CALIBRATION[channel]["intrinsic"], dtype=np.float64)
    S = np.diag([width / NATIVE_WIDTH, height / NATIVE_HEIGHT, 1.0])
    return S @ K


def camera_to_ego(channel: str) -> np.ndarray:
    """``[4, 4]`` transform of ``channel`` from the OpenCV camera frame to the ego frame."""
    cal = CAMERA_CALIBRATION[channel]
    return make_transform(cal["rotation"], cal["translation"])


def lidar_to_ego() -> np.ndarray:
    """``[4, 4]`` transform from the LIDAR_TOP sensor frame to the ego frame."""
    return make_transform(LIDAR_CALIBRATION["rotation"], LIDAR_CALIBRATION["translation"])


def lidar_elevations_deg(beams: int) -> np.ndarray:
    """Elevation of each beam in degrees, ``[beams]``, lowest first (ring 0 is the lowest)."""
    if beams < 1:
        raise ValueError(f"lidar_beams must be at least 1, got {beams}")
    if beams == 1:
        return np.array([0.0])
    return np.linspace(LIDAR_MIN_ELEVATION_DEG, LIDAR_MAX_ELEVATION_DEG, beams)
