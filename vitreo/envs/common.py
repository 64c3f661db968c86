"""Pieces every vitreo environment shares: action checking, fault names, stability checks, rendering.

The vitreo environment protocol
-------------------------------
Datasets (``vitreo.datasets``), evaluation, dashboards and the LeRobot adapter work with any vitreo env
through these members of the unwrapped environment (``RetinalReachIORBISEnv`` is the reference):

- ``STATE_LABELS`` (names of the state vector; its **last 12 entries** are, in the eye frame, the goal
  [mm], goal − tip [mm], the RCM error vector [mm] and the eye's rotation vector [rad] — the
  ``observation.environment_state`` of the datasets) and ``ACTION_NAMES`` (``{action_mode: names}``);
- ``obs_mode`` (``"state"`` | ``"pixels"``: ``{"state", "pixels"}`` dict), ``action_mode``, ``image_size``,
  ``control_dt`` [s], ``n_substeps``, ``model``, ``data``, ``model_hash``, ``eye`` (:class:`EyeParams`);
- ``target_eye`` (the episode's retinal target, eye frame, m), ``_tip_eye`` (tool tip, eye frame, m),
  ``_tool_body`` (body id of the tool whose z axis is the shaft), ``_eye_rot`` (eye rotation matrix);
- ``reset(options={"target": xyz_eye_m})`` reaches that target (``--targets grid`` of ``vitreo eval``);
  a task whose goal is not a visible retinal target sets the class attribute ``GRID_TARGETS = False``, and
  ``vitreo eval --targets grid`` refuses it;
- ``info`` holds every reward term, ``is_success``, ``rcm_error_mm``, ``tip_error_mm``,
  ``scleral_force_mN`` and ``fault`` (one of :data:`FAULTS` or ``None``); an env whose tool leaves the eye
  during an episode also reports ``trocar_depth_mm`` (≤ 0 while outside: those steps carry no RCM error);
- optionally ``task_string``: the episode's task in words, set by ``reset`` (e.g. "change to instrument 2");
  the datasets write it as the LeRobot ``task`` of the episode's frames ("reach the retinal target" if absent).
"""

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
# Faults of the automatic tool change (vitreo/ToolChange-iORBIS-v0)
FAULT_STAGE_MOVED = "stage_moved_with_tool_inserted"
FAULT_DROPPED = "instrument_dropped"
FAULT_PUNCTURE = "sclera_puncture"
FAULTS = (FAULT_RETINA_CONTACT, FAULT_RCM_ERROR, FAULT_SCLERAL_FORCE, FAULT_INSTABILITY, FAULT_NON_FINITE,
          FAULT_TOOL_OUT, FAULT_STAGE_MOVED, FAULT_DROPPED, FAULT_PUNCTURE)

# Safety limits (chosen, with their reasons).
# An RCM error above 1 mm is several times the TUM robot's ex-vivo maximum of 0.16 mm (Nasseri et al.,
# section V) and the iORBIS precision bound of 0.5 mm (Chen et al. 2021): the incision is being torn.
RCM_ERROR_LIMIT_MM = 1.0
# 200 mN is the maximum tool-tissue interaction force in eye surgery quoted by Chen et al. 2021
# (section 3.2, their ref. [45]); above it the sclera is at risk.
SCLERAL_FORCE_LIMIT_MN = 200.0
# While the tip passes through the scleral wall at the incision (in or out) it is beyond the retina's
# radius without touching the retina: within this depth along the shaft from the trocar the retina check
# does not apply (chosen: 3x the 0.45 mm wall, for the steepest approach of the tasks).
INCISION_CHANNEL_MM = 1.5


_IMMUTABLE = (float, int, bool, str, type(None))


class StepInfo(dict):
    """The ``info`` dict of vitreo envs: a plain dict whose deep copy skips immutable values.

    Vectorized runners deep-copy every step's ``info`` (stable-baselines3's ``DummyVecEnv`` does, for each
    env and step); ``copy.deepcopy`` of a dict of ~20 floats costs ~100 us in pure Python, as much as a
    third of a control step's physics. Floats, ints, bools and strings cannot change, so a deep copy only
    needs to recurse into the other values (e.g. a wrapper's ``terminal_observation`` array)."""

    __slots__ = ()

    def __deepcopy__(self, memo):
        import copy

        out = StepInfo()
        for k, v in self.items():
            out[k] = v if type(v) in _IMMUTABLE else copy.deepcopy(v, memo)
        return out


class MicroscopeEnvMixin:
    """The observation, rendering and info plumbing every vitreo task shares (used before ``gym.Env`` in
    the bases). A task supplies ``_state_vector()``, ``_metrics`` (the float metrics of the last step),
    ``obs_mode``, ``image_size``, ``model``, ``data`` and ``_renderer`` (``None`` until the first image),
    ``eye`` (for the retina radius of the default ``_safety_fault``), and may add entries to the info in
    ``_info_extra``."""

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return self._render_microscope()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def _observation(self):
        state = self._state_vector()
        if self.obs_mode == "state":
            return state
        return {"state": state, "pixels": self._render_microscope()}

    def _safe_observation(self):
        """Observation after a numerical fault: zeros where the state is not finite (all zeros where it
        cannot even be computed)."""
        try:
            state = np.nan_to_num(self._state_vector(), nan=0.0, posinf=0.0, neginf=0.0)
        except (np.linalg.LinAlgError, ValueError):
            state = np.zeros(len(self.STATE_LABELS), np.float32)
        if self.obs_mode == "state":
            return state
        return {"state": state, "pixels": np.zeros((self.image_size, self.image_size, 3), np.uint8)}

    def _render_microscope(self) -> np.ndarray:
        if self._renderer is None:
            self._renderer = MicroscopeRenderer(self.model, self.image_size)
        return self._renderer.render(self.data)

    def _info(self, terms: dict, fault: str | None, success: bool = False) -> StepInfo:
        info = StepInfo(terms)
        info.update(self._metrics)
        info["is_success"] = bool(success)
        self._info_extra(info)
        if fault is not None:
            info["fault"] = fault
        return info

    def _safety_fault(self) -> str | None:
        """The faults of a tool inside the eye (tool out of the incision, retina contact, RCM error,
        scleral force) from ``_metrics``, in that order; a task with more (tool change) overrides it."""
        mt = self._metrics
        if mt["trocar_depth_mm"] <= 0.0:
            return FAULT_TOOL_OUT
        # within the incision channel the tip is in the scleral wall, beyond the retina's radius without
        # touching the retina (a tool pulled out would otherwise be reported as retina contact)
        if mt["tip_radius_mm"] >= self.eye.retina_radius_m * 1e3 and mt["trocar_depth_mm"] > INCISION_CHANNEL_MM:
            return FAULT_RETINA_CONTACT
        if mt["rcm_error_mm"] > RCM_ERROR_LIMIT_MM:
            return FAULT_RCM_ERROR
        if mt["scleral_force_mN"] > SCLERAL_FORCE_LIMIT_MN:
            return FAULT_SCLERAL_FORCE
        return None

    def _info_extra(self, info: dict) -> None:
        """Task-specific info entries (none by default)."""


def check_action(action, shape: tuple[int, ...]) -> np.ndarray:
    """Validate an action: right shape, finite; return it as float64 clipped to [-1, 1].

    Raises ``ValueError`` naming the problem (wrong shape, NaN or inf entries) — never lets a bad command
    reach the simulator.
    """
    if type(action) is np.ndarray and action.dtype.kind == "f" and action.shape == shape:
        a = action.astype(np.float64)  # the fast path: a float array of the right shape (a copy)
        if math.isfinite(a.sum()):
            return a.clip(-1.0, 1.0, out=a)
    try:
        a = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"action must be a numeric array of shape {shape}, got {type(action).__name__}") from exc
    if a.shape != shape:
        raise ValueError(f"action must have shape {shape}, got shape {a.shape}")
    # a sum is NaN or inf whenever an entry is (and, harmlessly, for entries near 1e308): one cheap test
    # on the fast path, the full check only to name the bad entries
    if not math.isfinite(a.sum()):
        finite = np.isfinite(a)
        if not finite.all():
            bad = np.flatnonzero(~finite).tolist()
            raise ValueError(f"action contains NaN or inf at index {bad}: {a.tolist()}")
    return np.clip(a, -1.0, 1.0)


def warning_count(data: mujoco.MjData) -> int:
    """Total of MuJoCo's warning counters (bad qacc/qvel/qpos/ctrl, full buffers, bad inertia).

    MuJoCo checks positions and velocities for NaN, inf and runaway values at every physics step and
    accelerations after it; a change of this total between two control steps means one of those checks
    fired during the substeps."""
    return int(data.warning.number.sum())


def state_is_finite(data: mujoco.MjData) -> bool:
    """True when no position, velocity or actuator state is NaN or inf (NaN and inf propagate into sums)."""
    return math.isfinite(float(data.qpos.sum()) + float(data.qvel.sum()) + float(data.act.sum()))


def quat_to_mat(quat: np.ndarray) -> np.ndarray:
    m = np.empty(9)
    mujoco.mju_quat2Mat(m, quat)
    return m.reshape(3, 3)


def quat_to_rotvec(quat: np.ndarray) -> np.ndarray:
    v = np.empty(3)
    mujoco.mju_quat2Vel(v, quat, 1.0)
    return v


def rotvec_to_mat(v: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (axis * angle)."""
    th = math.sqrt(float(v[0]) ** 2 + float(v[1]) ** 2 + float(v[2]) ** 2)
    if th < 1e-12:
        return np.eye(3)
    quat = np.empty(4)
    mujoco.mju_axisAngle2Quat(quat, np.asarray(v, dtype=float) / th, th)
    return quat_to_mat(quat)


def rotate_by_rotvec(rv, v, inverse: bool = False) -> tuple[float, float, float]:
    """Rotate the 3-vector ``v`` by the rotation vector ``rv`` (Rodrigues), in plain floats (fast path)."""
    rx, ry, rz = float(rv[0]), float(rv[1]), float(rv[2])
    vx, vy, vz = float(v[0]), float(v[1]), float(v[2])
    th = math.sqrt(rx * rx + ry * ry + rz * rz)
    if th < 1e-12:
        return vx, vy, vz
    kx, ky, kz = rx / th, ry / th, rz / th
    if inverse:
        th = -th
    c, s = math.cos(th), math.sin(th)
    dot = (kx * vx + ky * vy + kz * vz) * (1.0 - c)
    return (vx * c + (ky * vz - kz * vy) * s + kx * dot,
            vy * c + (kz * vx - kx * vz) * s + ky * dot,
            vz * c + (kx * vy - ky * vx) * s + kz * dot)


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
