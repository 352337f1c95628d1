"""Camera models from ROS camera_info fields: undistorting keypoints, checking the image size.

No ROS imports: `CameraModel.from_camera_info` reads any object with the sensor_msgs/CameraInfo
field names (rclpy or rosbags messages), `CameraModel.from_fields` plain values.

What a model gives: ``K`` (3, 3), the intrinsics of *undistorted* pixel coordinates, and
``undistort(pixels)`` mapping raw image pixels (N, 2) to them. Pose estimation runs on those;
published match coordinates stay raw pixels.

    * plumb_bob / rational_polynomial: OpenCV's radial-tangential model (D of 4, 5, 8, 12 or 14
      coefficients), undistorted with ``cv2.undistortPoints`` onto K.
    * equidistant: OpenCV's fisheye model (D = k1..k4), ``cv2.fisheye.undistortPoints`` onto K.
    * a rectified stream (every D coefficient zero, P given): the image is already undistorted
      and rectified, its intrinsics are ``P[:, :3]`` (REP 104 / image_pipeline), not K.
    * any other model with non-zero D: refused (`CameraModelError`), a wrong model would bend
      every pose silently.

Pixel convention as `stfm_core.geometry`: pixel centres at integer coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional, Sequence

import cv2
import numpy as np

from stfm_core.errors import InputError

__all__ = ["CameraModel", "CameraModelError", "SUPPORTED_DISTORTION_MODELS", "ASPECT_TOLERANCE"]

SUPPORTED_DISTORTION_MODELS = ("plumb_bob", "rational_polynomial", "equidistant")
RADIAL_TANGENTIAL_LENGTHS = (4, 5, 8, 12, 14)  # what cv2.undistortPoints accepts
# Relative difference of width and height scale factors under which camera_info of another
# size is taken as the same camera binned / resized (its K is then scaled).
ASPECT_TOLERANCE = 0.01


class CameraModelError(InputError):
    """camera_info that cannot describe the image. ``reason``: ``"unsupported_distortion"``,
    ``"size_mismatch"`` or ``"invalid"`` (K missing, all zero, non-finite)."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


def _matrix(values: Any, shape: tuple[int, int]) -> Optional[np.ndarray]:
    """values as a finite float64 array of ``shape``, or None (missing, wrong size, non-finite)."""
    if values is None:
        return None
    array = np.asarray(values, dtype=np.float64).ravel()
    if array.size != shape[0] * shape[1] or not np.all(np.isfinite(array)):
        return None
    return array.reshape(shape)


@dataclass(frozen=True)
class CameraModel:
    """One camera's calibration.

    width, height: image size the calibration is for (0 = not stated: not checked).
    raw_K: (3, 3) K of the raw image. D: (k,) distortion coefficients. distortion_model: as in
    camera_info. K: (3, 3) intrinsics of the coordinates `undistort` returns (raw_K, or P[:, :3]
    for a rectified stream). rectified: True when the image needs no undistortion.
    """

    width: int
    height: int
    raw_K: np.ndarray
    D: np.ndarray
    distortion_model: str
    K: np.ndarray
    rectified: bool

    @classmethod
    def pinhole(cls, K: np.ndarray, width: int = 0, height: int = 0) -> "CameraModel":
        """A distortion-free camera with intrinsics K (3, 3)."""
        K = np.asarray(K, np.float64)
        return cls(width, height, K, np.zeros(0), "plumb_bob", K, rectified=True)

    @classmethod
    def from_fields(cls, width: int, height: int, K: Optional[Sequence[float]], D: Sequence[float],
                    distortion_model: str, P: Optional[Sequence[float]] = None) -> "CameraModel":
        """The model of camera_info fields (K 9 row-major, D any length, P 12 row-major or None /
        all zero). Raises CameraModelError with the reason when they cannot be used."""
        raw_K = _matrix(K, (3, 3))
        if raw_K is None or raw_K[0, 0] <= 0 or raw_K[1, 1] <= 0:
            raise CameraModelError("invalid", "camera_info has no usable K (missing, all zero, non-finite or "
                                   "without a positive focal length)")
        D_array = np.asarray([] if D is None else D, dtype=np.float64).ravel()
        if not np.all(np.isfinite(D_array)):
            raise CameraModelError("invalid", f"camera_info D has non-finite values: {D_array.tolist()}")
        P_matrix = _matrix(P, (3, 4))
        if P_matrix is not None and not (P_matrix[0, 0] > 0 and P_matrix[1, 1] > 0):
            P_matrix = None  # all zero (or no focal length): no rectified projection given
        model = str(distortion_model or "").strip()
        width, height = int(width or 0), int(height or 0)
        if not np.any(D_array):
            # No distortion: a rectified stream (use P) or an ideal camera (K).
            K_out = P_matrix[:, :3].copy() if P_matrix is not None else raw_K
            return cls(width, height, raw_K, np.zeros(0), model or "plumb_bob", K_out, rectified=True)
        if model not in SUPPORTED_DISTORTION_MODELS:
            raise CameraModelError(
                "unsupported_distortion",
                f"camera_info distortion_model {model!r} with non-zero D is not supported (supported: "
                f"{', '.join(SUPPORTED_DISTORTION_MODELS)}; or publish rectified images with D all zero and P)")
        if model == "equidistant":
            if D_array.size < 4 or np.any(D_array[4:]):
                raise CameraModelError("unsupported_distortion",
                                       f"equidistant needs D = k1 k2 k3 k4, got {D_array.size} values")
            D_array = D_array[:4]
        elif D_array.size not in RADIAL_TANGENTIAL_LENGTHS:
            raise CameraModelError("unsupported_distortion",
                                   f"{model} D must have {', '.join(map(str, RADIAL_TANGENTIAL_LENGTHS))} values, "
                                   f"got {D_array.size}")
        return cls(width, height, raw_K, D_array, model, raw_K, rectified=False)

    @classmethod
    def from_camera_info(cls, msg: Any) -> "CameraModel":
        """From a sensor_msgs/CameraInfo-like object (fields width height k d distortion_model p)."""
        return cls.from_fields(getattr(msg, "width", 0), getattr(msg, "height", 0), getattr(msg, "k", None),
                               getattr(msg, "d", ()), getattr(msg, "distortion_model", ""), getattr(msg, "p", None))

    def for_image(self, width: int, height: int) -> tuple["CameraModel", Optional[str]]:
        """The model for an image of ``width`` x ``height`` and a note when it had to be scaled.

        Same size (or no size stated): itself, None. Same aspect ratio (within ASPECT_TOLERANCE):
        K and P scaled to the image (pixel centres kept), with a note saying so. Otherwise raises
        CameraModelError("size_mismatch").
        """
        if self.width <= 0 or self.height <= 0 or (self.width, self.height) == (width, height):
            return self, None
        sx, sy = width / self.width, height / self.height
        if abs(sx - sy) > ASPECT_TOLERANCE * max(sx, sy):
            raise CameraModelError(
                "size_mismatch",
                f"camera_info is for {self.width}x{self.height} images but the image is {width}x{height} "
                "(another aspect ratio): no pose, its K would be wrong")
        scaled = CameraModel(width, height, _scale_K(self.raw_K, sx, sy), self.D, self.distortion_model,
                             _scale_K(self.K, sx, sy), self.rectified)
        note = (f"camera_info is for {self.width}x{self.height} images, the image is {width}x{height}: "
                f"K scaled by {sx:.4g}")
        return scaled, note

    def undistort(self, pixels: np.ndarray) -> np.ndarray:
        """Raw image pixels (N, 2) -> undistorted pixels (N, 2) of the pinhole camera ``K``."""
        pts = np.asarray(pixels, np.float64).reshape(-1, 2)
        if self.rectified or len(pts) == 0:
            return pts.copy()
        src = pts.reshape(-1, 1, 2)
        if self.distortion_model == "equidistant":
            out = cv2.fisheye.undistortPoints(src, self.raw_K, self.D, P=self.K)
        else:
            out = cv2.undistortPoints(src, self.raw_K, self.D, P=self.K)
        return out.reshape(-1, 2).astype(np.float64)

    def distort(self, undistorted: np.ndarray) -> np.ndarray:
        """Inverse of `undistort`: pixels (N, 2) of the pinhole camera ``K`` -> raw pixels (N, 2)."""
        pts = np.asarray(undistorted, np.float64).reshape(-1, 2)
        if self.rectified or len(pts) == 0:
            return pts.copy()
        rays = np.concatenate([(pts - self.K[:2, 2]) / self.K[[0, 1], [0, 1]], np.ones((len(pts), 1))], axis=1)
        if self.distortion_model == "equidistant":
            out = cv2.fisheye.distortPoints(rays[:, None, :2], self.raw_K, self.D)
        else:
            out, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), self.raw_K, self.D)
        return out.reshape(-1, 2).astype(np.float64)


def _scale_K(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K (3, 3) for the image resized by (sx, sy), pixel centres at integer coordinates:
    ``u' + 0.5 = s (u + 0.5)``."""
    S = np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])
    return S @ K
