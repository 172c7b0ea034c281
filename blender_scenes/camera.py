"""OpenCV pinhole camera -> Blender camera parameters, in pure numpy (no bpy: testable anywhere).

The one place where ``generator.core.conventions``' camera (OpenCV frame, ``K`` with pixel centres at integer
coordinates) is converted to Blender's (OpenGL-like frame, lens / sensor / shift / pixel aspect).

Extrinsics
    Blender's camera looks down its local -z with y up; ours looks down +z with y down. A point in the GL frame
    maps to the CV frame with ``T_CV_FROM_GL`` (flip y and z), so the Blender camera object's world matrix is
    ``matrix_world = T_world_cam @ T_CV_FROM_GL``.

Intrinsics (derived from Blender's ``BKE_camera_params_compute_viewplane`` and Cycles'
``blender_camera_viewplane``, pinned by ``tests/test_blender_renderer.py``)
    With ``sensor_fit = 'HORIZONTAL'`` the sensor width ``S`` (mm) spans the image width ``W`` pixels, so

    * ``lens = fx * S / W``                                    (focal length in mm)
    * pixel aspect: Cycles scales the vertical extent by ``pixel_aspect_x / pixel_aspect_y``, giving
      ``fy = fx * pixel_aspect_x / pixel_aspect_y``. Blender wants both aspects >= 1, so the larger of
      ``fx / fy`` and ``fy / fx`` goes to ``pixel_aspect_y`` (fx > fy) or ``pixel_aspect_x`` (fy > fx).
    * Blender's raster has pixel centres at ``i + 0.5`` (Cycles samples pixel ``i`` around ``i + 0.5``; the
      image spans ``[0, W]``) while ours has them at integers, so ``u_ours = u_blender - 0.5``. ``shift_x`` moves
      the view plane right by ``shift_x * W`` pixels, i.e. the principal point left:
      ``cx = W / 2 - 0.5 - shift_x * W``  ->  ``shift_x = ((W - 1) / 2 - cx) / W``.
    * ``shift_y`` moves the view plane up by ``shift_y * W * pixel_aspect_x / pixel_aspect_y`` pixels; Blender's
      raster y points up while our rows go down, so the principal point moves down the rows:
      ``cy = H / 2 - 0.5 + shift_y * W * ax / ay``  ->  ``shift_y = (cy - (H - 1) / 2) * (ay / ax) / W``.

    (BlenderProc's ``set_intrinsics_from_K_matrix`` uses the same formulas with the same integer-centre
    convention.) Skew (``K[0, 1] != 0``) cannot be represented and is rejected.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from generator.core.conventions import T_CV_FROM_GL, _check_K

__all__ = ["SENSOR_WIDTH_MM", "BlenderIntrinsics", "K_from_blender", "blender_intrinsics", "blender_matrix_world"]

#: Any value works (only lens / sensor matters); 36 mm is Blender's default full-frame width.
SENSOR_WIDTH_MM = 36.0


@dataclass(frozen=True)
class BlenderIntrinsics:
    """What to set on ``bpy.types.Camera`` (lens, sensor, shift) and ``scene.render`` (resolution, pixel aspect)."""

    lens_mm: float
    sensor_width_mm: float
    shift_x: float
    shift_y: float
    pixel_aspect_x: float
    pixel_aspect_y: float
    resolution_x: int
    resolution_y: int
    sensor_fit: str = "HORIZONTAL"


def blender_intrinsics(K: np.ndarray, width: int, height: int, sensor_width_mm: float = SENSOR_WIDTH_MM
                       ) -> BlenderIntrinsics:
    """OpenCV ``K`` (3, 3) for a ``width`` x ``height`` image -> Blender camera parameters (see module docstring)."""
    K = _check_K(K)
    if abs(K[0, 1]) > 1e-12:
        raise ValueError(f"Blender cameras have no skew; got K[0,1] = {K[0, 1]}")
    W, H = int(width), int(height)
    if W <= 0 or H <= 0:
        raise ValueError(f"image size must be positive, got {W}x{H}")
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if fx >= fy:
        ax, ay = 1.0, fx / fy
    else:
        ax, ay = fy / fx, 1.0
    return BlenderIntrinsics(
        lens_mm=float(fx * sensor_width_mm / W),
        sensor_width_mm=float(sensor_width_mm),
        shift_x=float(((W - 1) / 2.0 - cx) / W),
        shift_y=float((cy - (H - 1) / 2.0) * (ay / ax) / W),
        pixel_aspect_x=float(ax),
        pixel_aspect_y=float(ay),
        resolution_x=W,
        resolution_y=H,
    )


def K_from_blender(b: BlenderIntrinsics) -> np.ndarray:
    """Inverse of ``blender_intrinsics`` (for round-trip tests): Blender parameters -> ``K`` (3, 3) float64."""
    if b.sensor_fit != "HORIZONTAL":
        raise ValueError("only sensor_fit='HORIZONTAL' is supported")
    W, H = b.resolution_x, b.resolution_y
    fx = b.lens_mm * W / b.sensor_width_mm
    fy = fx * b.pixel_aspect_x / b.pixel_aspect_y
    cx = (W - 1) / 2.0 - b.shift_x * W
    cy = (H - 1) / 2.0 + b.shift_y * W * b.pixel_aspect_x / b.pixel_aspect_y
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def blender_matrix_world(T_world_cam: np.ndarray) -> np.ndarray:
    """OpenCV camera pose ``T_world_cam`` (4, 4) -> the Blender camera object's ``matrix_world`` (4, 4) float64."""
    T = np.asarray(T_world_cam, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T_world_cam must be (4, 4), got {T.shape}")
    return T @ T_CV_FROM_GL
