"""What ManiSkill needs before it is imported: the private software Vulkan driver, and a clear error
where ManiSkill is not installed.

SAPIEN renders (and even builds a state-only scene) through Vulkan. On a machine without a GPU that is
Mesa's lavapipe, and Debian 12's Mesa 22 lavapipe fails, so ``make install-maniskill`` unpacks Mesa 25's
into ``.maniskill/lavapipe`` beside ``.venv-maniskill`` without touching the system's Mesa (which MuJoCo
uses). :func:`setup` points the Vulkan loader at that driver (``VK_ICD_FILENAMES``), loads the newer
libdrm it needs ahead of the system's, and sets ``XDG_RUNTIME_DIR`` where it is missing. A machine with
its own working Vulkan (``VK_ICD_FILENAMES`` already set, or a GPU) is left as it is.
"""

from __future__ import annotations

import ctypes
import hashlib
import importlib.util
import json
import os
import sys
import tempfile
from pathlib import Path

from raea.sim.base import SimUnavailable

INSTALL_HINT = (
    "ManiSkill runs in its own environment: run `make install-maniskill`, then the same command with "
    ".venv-maniskill/bin/raea"
)
_DONE: list[bool] = []


def lavapipe_dir() -> Path | None:
    """The private lavapipe: ``$RAEA_LAVAPIPE``, else ``.maniskill/lavapipe`` beside this environment."""
    env = os.environ.get("RAEA_LAVAPIPE")
    candidates = [Path(env)] if env else [Path(sys.prefix).resolve().parent / ".maniskill" / "lavapipe"]
    for c in candidates:
        if (c / "lib" / "libvulkan_lvp.so").is_file():
            return c
    return None


def setup() -> None:
    """Prepares this process for SAPIEN (idempotent); raises :class:`SimUnavailable` without ManiSkill."""
    if _DONE:
        return
    if importlib.util.find_spec("mani_skill") is None:
        raise SimUnavailable(f"ManiSkill (mani-skill) is not installed in {sys.prefix}. {INSTALL_HINT}")
    if not os.environ.get("XDG_RUNTIME_DIR"):
        run = Path(tempfile.gettempdir()) / f"raea-xdg-{os.getuid()}"
        run.mkdir(mode=0o700, exist_ok=True)
        os.environ["XDG_RUNTIME_DIR"] = str(run)
    lvp = lavapipe_dir()
    if "VK_ICD_FILENAMES" not in os.environ and lvp is not None:
        lib = lvp / "lib"
        for name in ("libdrm.so.2", "libdrm_amdgpu.so.1"):  # lavapipe 25 needs libdrm >= 2.4.121
            ctypes.CDLL(str(lib / name), mode=ctypes.RTLD_GLOBAL)
        # one file per driver: two checkouts on one machine never point at each other's
        tag = hashlib.sha256(str(lib.resolve()).encode()).hexdigest()[:12]
        icd = Path(os.environ["XDG_RUNTIME_DIR"]) / f"raea-lvp-icd-{tag}.json"
        body = {
            "file_format_version": "1.0.0",
            "ICD": {"library_path": str(lib / "libvulkan_lvp.so"), "api_version": "1.4.305"},
        }
        tmp = icd.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(json.dumps(body))
        os.replace(tmp, icd)
        os.environ["VK_ICD_FILENAMES"] = str(icd)
    _DONE.append(True)


def check() -> None:
    """Builds one state-only ManiSkill scene and steps it: the install's own test."""
    setup()
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401  (registers the environments)

    env = gym.make("PickCube-v1", obs_mode="state", control_mode="pd_ee_delta_pose", sim_backend="cpu")
    try:
        env.reset(seed=0)
        env.step(env.action_space.sample())
    finally:
        env.close()
    print(
        f"[install-maniskill] ManiSkill works (Vulkan driver: {os.environ.get('VK_ICD_FILENAMES', 'the system')})"
    )
