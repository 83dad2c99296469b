"""One RGB-D frame: depth, registered colour, intrinsics and the camera pose.

Conventions (DESIGN.md): metres, radians; the camera frame is OpenCV's (x right, y down,
z forward); ``base_T_cam`` maps camera coordinates to the robot base frame (z up).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class Frame:
    """An RGB-D frame as a rig delivers it.

    Attributes
    ----------
    depth_m : (h, w) float32
        Depth along the optical axis in metres; 0 where the sensor returned nothing.
    color : (h, w, 3) uint8
        Colour registered to the depth image (sRGB).
    K : (3, 3) float64
        Pinhole intrinsics of the depth image.
    base_T_cam : (4, 4) float64
        Camera pose the rig reports (robot pose times hand-eye calibration).
    base_T_cam_true : (4, 4) float64 or None
        The true pose; known only in simulation (ground truth for registration tests).
    sensor : str
        Sensor model name (``d435i``, ``phoxi-m``, or a hardware device id).
    timestamp : float
        Seconds since the capture started.
    index : int
        Frame number within its capture.
    joints : (6,) float64 or None
        Joint angles reported by the arm at capture time, radians.
    """

    depth_m: np.ndarray
    color: np.ndarray
    K: np.ndarray
    base_T_cam: np.ndarray
    base_T_cam_true: np.ndarray | None = None
    sensor: str = "unknown"
    timestamp: float = 0.0
    index: int = 0
    joints: np.ndarray | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, int]:
        return self.depth_m.shape  # type: ignore[return-value]

    def valid(self) -> np.ndarray:
        """(h, w) bool: pixels with a depth measurement."""
        return self.depth_m > 0

    def points_cam(self, drop: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Back-project valid pixels: (n, 3) float64 points in the camera frame and their
        (n, 3) uint8 colours; ``drop``: (h, w) bool, pixels left out."""
        v, u = np.nonzero(self.valid() if drop is None else self.valid() & ~drop)
        z = self.depth_m[v, u].astype(np.float64)
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        pts = np.column_stack(((u - cx) * z / fx, (v - cy) * z / fy, z))
        return pts, self.color[v, u]

    def points_base(self, true_pose: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Valid pixels as (n, 3) points in the base frame, with the reported pose (or the
        true one when ``true_pose`` and it is known), and their (n, 3) uint8 colours."""
        pose = self.base_T_cam_true if (true_pose and self.base_T_cam_true is not None) \
            else self.base_T_cam
        pts, col = self.points_cam()
        return pts @ pose[:3, :3].T + pose[:3, 3], col


def frame_pose(frame: Frame, source: str) -> np.ndarray:
    """(4, 4) ``base_T_cam`` of ``frame``: the ``reported`` pose, or the simulator's ``true``
    one (``InputError`` when the frame has none, as on hardware)."""
    if source == "true":
        if frame.base_T_cam_true is None:
            from surfcli.errors import InputError

            raise InputError(f"frame {frame.index}: no true pose (not a simulated capture)",
                             hint="use the reported pose")
        return frame.base_T_cam_true
    return frame.base_T_cam
