"""Pieces every vitreo environment shares: action checking, fault names, stability checks, rendering."""

from __future__ import annotations

import math

import mujoco
import numpy as np

# Fault kinds reported in ``info["fault"]`` when a safety limit ends an episode.
FAULT_RETINA_CONTACT = "retina_contact"
FAULT_RCM_ERROR = "rcm_error"
FAULT_SCLERAL_FORCE = "scleral_force"
FAULT_INSTABILITY = "instability"
FAULT_NON_FINITE = "non_finite_state"
FAULT_TOOL_OUT = "tool_left_eye"
FAULTS = (FAULT_RETINA_CONTACT, FAULT_RCM_ERROR, FAULT_SCLERAL_FORCE, FAULT_INSTABILITY, FAULT_NON_FINITE,
          FAULT_TOOL_OUT)

# Safety limits (chosen, with their reasons).
# An RCM error above 1 mm is several times the TUM robot's ex-vivo maximum of 0.16 mm (Nasseri et al.,
# section V) and the iORBIS precision bound of 0.5 mm (Chen et al. 2021): the incision is being torn.
RCM_ERROR_LIMIT_MM = 1.0
# 200 mN is the maximum tool-tissue interaction force in eye surgery quoted by Chen et al. 2021
# (section 3.2, their ref. [45]); above it the sclera is at risk.
SCLERAL_FORCE_LIMIT_MN = 200.0

_BAD_WARNINGS = (mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_BADQVEL,
                 mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADCTRL)


def check_action(action, shape: tuple[int, ...]) -> np.ndarray:
    """Validate an action: right shape, finite; return it as float64 clipped to [-1, 1].

    Raises ``ValueError`` naming the problem (wrong shape, NaN or inf entries) — never lets a bad command
    reach the simulator.
    """
    try:
        a = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"action must be a numeric array of shape {shape}, got {type(action).__name__}") from exc
    if a.shape != shape:
        raise ValueError(f"action must have shape {shape}, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        bad = [i for i in range(a.size) if not math.isfinite(a.flat[i])]
        raise ValueError(f"action contains NaN or inf at index {bad}: {a.tolist()}")
    return np.clip(a, -1.0, 1.0)


def warning_counts(data: mujoco.MjData) -> tuple[int, ...]:
    """Counters of MuJoCo's numerical-instability warnings."""
    return tuple(int(data.warning[w].number) for w in _BAD_WARNINGS)


def state_is_finite(data: mujoco.MjData) -> bool:
    return bool(np.isfinite(data.qpos).all() and np.isfinite(data.qvel).all() and np.isfinite(data.act).all())


def quat_to_mat(quat: np.ndarray) -> np.ndarray:
    m = np.empty(9)
    mujoco.mju_quat2Mat(m, quat)
    return m.reshape(3, 3)


def quat_to_rotvec(quat: np.ndarray) -> np.ndarray:
    v = np.empty(3)
    mujoco.mju_quat2Vel(v, quat, 1.0)
    return v


def rotvec_to_mat(v: np.ndarray) -> np.ndarray:
    """Rodrigues' formula for a rotation vector (axis * angle)."""
    th = math.sqrt(float(v[0]) ** 2 + float(v[1]) ** 2 + float(v[2]) ** 2)
    if th < 1e-12:
        return np.eye(3)
    k = np.asarray(v, dtype=float) / th
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(th) * kx + (1.0 - math.cos(th)) * (kx @ kx)


class MicroscopeRenderer:
    """Off-screen renderer of the microscope camera (CPU, ``MUJOCO_GL=egl``)."""

    def __init__(self, model: mujoco.MjModel, size: int, camera: str = "microscope") -> None:
        if size > model.vis.global_.offwidth or size > model.vis.global_.offheight:
            raise ValueError(f"image size {size} exceeds the model's off-screen buffer "
                             f"({model.vis.global_.offwidth}x{model.vis.global_.offheight})")
        self._renderer = mujoco.Renderer(model, size, size)
        self._camera = camera
        self._opt = mujoco.MjvOption()
        self._opt.geomgroup[:] = [1, 1, 0, 0, 0, 0]  # eye, trocars and instrument; not the robot frame
        self._opt.sitegroup[:] = [0, 1, 0, 0, 0, 0]  # the target marker only

    def render(self, data: mujoco.MjData) -> np.ndarray:
        self._renderer.update_scene(data, camera=self._camera, scene_option=self._opt)
        return self._renderer.render().copy()

    def close(self) -> None:
        self._renderer.close()
