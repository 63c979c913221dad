"""Fast offscreen MuJoCo rendering shared by the MuJoCo-based suites (Meta-World, Franka Kitchen).

With MuJoCo's default settings offscreen rendering runs at ~6 frames/s on a 2-core CPU; with shadows,
reflections and multisampling off it runs at ~90 frames/s at 128² (BENCHMARKS.md, collection). Depth maps
and the camera's pose back-project to world-frame point clouds.

Import this module before ``mujoco`` is first imported: :func:`configure_gl` picks the GL backend.
"""

from __future__ import annotations

import os
import subprocess
import sys
from typing import Any

import numpy as np


def configure_gl() -> None:
    """Picks the offscreen GL backend before MuJoCo is imported: EGL, else OSMesa.

    A user's ``MUJOCO_GL`` is respected. Otherwise EGL is probed once in a subprocess (a failed EGL
    context cannot be undone in-process); the choice is stored in ``os.environ`` so that worker
    processes inherit it without probing again.
    """
    if os.environ.get("MUJOCO_GL") or "mujoco" in sys.modules:
        return
    probe = "import mujoco; c = mujoco.GLContext(8, 8); c.make_current(); c.free()"
    env = {**os.environ, "MUJOCO_GL": "egl"}
    try:
        ok = (
            subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, timeout=60).returncode
            == 0
        )
    except (OSError, subprocess.TimeoutExpired):
        ok = False
    os.environ["MUJOCO_GL"] = "egl" if ok else "osmesa"


configure_gl()

import mujoco  # noqa: E402  (must follow configure_gl)


def fast_renderer(model: Any, size: int) -> mujoco.Renderer:
    """A ``size`` x ``size`` offscreen renderer with multisampling, shadows and reflections off.

    Raises:
        RuntimeError: no offscreen GL context could be made (names ``MUJOCO_GL`` and the fix).
    """
    model.vis.quality.offsamples = 0
    model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), size)
    model.vis.global_.offheight = max(int(model.vis.global_.offheight), size)
    try:
        renderer = mujoco.Renderer(model, size, size)
    except mujoco.FatalError as e:
        raise RuntimeError(
            f"cannot create an offscreen MuJoCo renderer with MUJOCO_GL={os.environ.get('MUJOCO_GL')!r} "
            f"({e}); set MUJOCO_GL=egl or MUJOCO_GL=osmesa before mujoco is first imported"
        ) from e
    flags = renderer.scene.flags
    flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
    flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
    return renderer


def focal_length(model: Any, cam_id: int, size: int) -> float:
    """Focal length in pixels of a square ``size`` render of camera ``cam_id``."""
    fovy = float(model.cam_fovy[cam_id])
    return 0.5 * size / np.tan(np.deg2rad(fovy) / 2.0)


def backproject(depth: np.ndarray, focal: float, cam_pos: np.ndarray, cam_mat: np.ndarray) -> np.ndarray:
    """Back-projects a raw (not flipped) MuJoCo depth map to world-frame points.

    Args:
        depth: ``(H, W)`` distances along the optical axis in metres, as MuJoCo renders them.
        focal: focal length in pixels.
        cam_pos: ``(3,)`` camera position (``data.cam_xpos``).
        cam_mat: ``(3, 3)`` camera orientation (``data.cam_xmat`` reshaped); columns are the camera's
            x (right), y (up) and z (backwards) axes in the world frame.

    Returns:
        ``(H * W, 3)`` float32 points.
    """
    h, w = depth.shape
    u = (np.arange(w, dtype=np.float32) + 0.5 - w / 2.0) / focal
    v = (np.arange(h, dtype=np.float32) + 0.5 - h / 2.0) / focal
    uu, vv = np.meshgrid(u, v)
    d = depth.astype(np.float32)
    cam = np.stack([uu * d, -vv * d, -d], axis=-1).reshape(-1, 3)  # (H*W, 3) camera frame
    return (cam @ cam_mat.T.astype(np.float32) + cam_pos.astype(np.float32)).astype(np.float32)
