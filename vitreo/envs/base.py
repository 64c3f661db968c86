"""The task base every vitreo environment is built on: one ``reset`` and one ``step`` template, action
checking, faults, the tool-in-incision measurements, observations, rendering and the ``info`` dict.

The vitreo environment protocol
-------------------------------
Datasets (``vitreo.datasets``), evaluation, dashboards and the LeRobot adapter work with any vitreo env
through these members of the unwrapped environment:

- ``STATE_LABELS`` (names of the state vector; its **last 12 entries** are, in the eye frame, the goal
  [mm], goal − tip [mm], the RCM error vector [mm] and the eye's rotation vector [rad] — the
  ``observation.environment_state`` of the datasets) and ``ACTION_NAMES`` (``{action_mode: names}``);
- ``obs_mode`` (``"state"`` | ``"pixels"``: ``{"state", "pixels"}`` dict, and ``"pixels_zoom"`` with
  ``zoom_view=True``, see :class:`ZoomRenderer`), ``obs_set`` (what the state vector
  holds: ``"privileged"``, the default, or ``"sensors"``, see below), ``action_mode``, ``image_size``,
  ``control_dt`` [s], ``n_substeps``, ``model``, ``data``, ``model_hash()``, ``eye`` (:class:`EyeParams`),
  ``robot`` (``"iorbis"`` | ``"tum"`` | ``"two_arm"``);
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

Observation sets (``obs_set``)
------------------------------
``"privileged"`` (the default, and the only set before it had a name): the state holds what the simulator
knows — the true tip, the true RCM error vector and the true eye rotation, none of which a surgical robot
can measure during surgery. A result on it is an upper bound.

``"sensors"`` (where a task supports it: ``SENSOR_LABELS`` is not None): only what a real system has —
joint / actuator positions and velocities (encoders), the tip and the tool axis as the **robot's own
kinematic model** computes them from those (a wrong model is a wrong belief), the goal as the microscope
sees it, and the scleral force read by a force-sensing instrument (:class:`ForceSensor`: noise and bias
of the published FBG instruments). Vectors are in the microscope (world) axes with the origin at the
incision as registered at set-up. Its last 12 entries take the place of the protocol's: goal [mm],
goal − tip (model) [mm], the measured scleral force on the tool [mN] and the model's tool axis (unit),
so ``observation.environment_state`` holds the same kind of thing (what the task is and how the tool
stands) in both sets. ``STATE_LABELS`` is then the instance's sensor labels; datasets and runs record the
set (``obs_set``) and ``vitreo eval`` refuses a policy on the set it was not trained on.

The templates
-------------
:meth:`VitreoEnv.step` is the same for every task: check the action → ``_apply_action`` (the robot's
commands, through its ``vitreo.robots.<robot>.control``) → ``_simulate`` (the physics substeps) → the
numerical checks → **one** state update (:func:`sync_derived`: MuJoCo's positions and velocities of the
state after the last substep) → ``_update_metrics`` → faults (``_safety_fault``) → ``_task_success`` →
reward terms (``_reward_terms``, weights from :class:`RewardWeights`) → observation and ``info``.
:meth:`VitreoEnv.reset` resets to the model's ``home`` keyframe, lets ``_reset_episode`` place the robot
and the task, and measures. A task supplies those hooks; nothing else is written twice.
"""

from __future__ import annotations

import copy
import hashlib
import math
from dataclasses import dataclass, fields, replace

import gymnasium as gym
import mujoco
import numpy as np

from vitreo import eye as eyemod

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
NUMERICAL_FAULTS = (FAULT_INSTABILITY, FAULT_NON_FINITE)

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

CONTROL_HZ = 50  # policy rate of every task (20 substeps of 1 kHz physics; 40 of the two-arm's 2 kHz)

OBS_SETS = ("privileged", "sensors")  # see "Observation sets" above
DEFAULT_OBS_SET = "privileged"

# The simulated force-sensing instrument of obs_set="sensors": the 2-DOF transverse force on the shaft at the
# sclera, as the fiber-Bragg-grating (FBG) instruments of the Johns Hopkins group measure it. Per-step noise:
# He et al., "A submillimetric 3-DOF force sensing instrument with integrated fiber Bragg grating for
# retinal microsurgery", IEEE TBME 61(2):522-534, 2014 -- "a quarter millinewton" resolution for transverse
# forces (taken as the noise's standard deviation). Bias: He et al., "A new 3-DOF force sensing instrument
# for retinal microsurgery" (PMC4276342, 2014) -- transverse forces measured with 0.5 mN accuracy (taken as a
# per-episode offset drawn uniformly within +-0.5 mN on each axis, as a calibration that drifts between uses).
FORCE_NOISE_STD_MN = 0.25
FORCE_BIAS_MAX_MN = 0.5


@dataclass(frozen=True)
class RewardWeights:
    """Weights of the reward terms of the reach-like tasks (chosen), passed to an env as
    ``reward_weights=RewardWeights(...)`` or a dict of the fields to change (``{"rcm": 2.0}``).

    The progress term is potential-based: over an episode it sums to the distance covered (about 15 mm
    from the start to a goal), whatever the path. The fault penalty (20) is larger than the progress plus
    bonus a reckless policy could collect before hitting the retina, so crashing never pays; the small
    per-step distance term rewards getting there sooner; RCM error and scleral force cost what they cost
    (1 per mm, 1 per 200 mN), per step."""

    progress: float = 1.0  # per unit of progress (mm of goal distance, deg of eye rotation) in the step
    tip: float = 0.01  # per unit of remaining distance, per step
    rcm: float = 1.0  # per mm of RCM error, per step
    force: float = 0.005  # per mN of scleral force, per step
    action: float = 0.01  # per unit of squared action norm, per step
    success: float = 10.0  # once, on success
    fault: float = 20.0  # once, on a fault (subtracted)


def resolve_reward_weights(default: RewardWeights, given) -> RewardWeights:
    """``given`` (None, a weights dataclass or a dict of field names) applied over ``default``."""
    if given is None:
        return default
    if isinstance(given, type(default)):
        return given
    if isinstance(given, dict):
        names = {f.name for f in fields(default)}
        unknown = sorted(set(given) - names)
        if unknown:
            raise ValueError(f"unknown reward weight(s) {unknown}; known: {sorted(names)}")
        bad = [k for k, v in given.items() if not (isinstance(v, (int, float)) and math.isfinite(v))]
        if bad:
            raise ValueError(f"reward weights must be finite numbers, got {({k: given[k] for k in bad})}")
        return replace(default, **{k: float(v) for k, v in given.items()})
    raise ValueError(f"reward_weights must be a {type(default).__name__} or a dict, got {type(given).__name__}")


_IMMUTABLE = (float, int, bool, str, type(None))


class StepInfo(dict):
    """The ``info`` dict of vitreo envs: a plain dict whose deep copy skips immutable values.

    Vectorized runners deep-copy every step's ``info`` (stable-baselines3's ``DummyVecEnv`` does, for each
    env and step); ``copy.deepcopy`` of a dict of ~20 floats costs ~100 us in pure Python, as much as a
    third of a control step's physics. Floats, ints, bools and strings cannot change, so a deep copy only
    needs to recurse into the other values (e.g. a wrapper's ``terminal_observation`` array)."""

    __slots__ = ()

    def __deepcopy__(self, memo):
        out = StepInfo()
        for k, v in self.items():
            out[k] = v if type(v) in _IMMUTABLE else copy.deepcopy(v, memo)
        return out


def check_action(action, shape: tuple[int, ...]) -> np.ndarray:
    """Validate an action: right shape, finite; return it as float64 clipped to [-1, 1].

    Raises ``ValueError`` naming the problem (wrong shape, NaN or inf entries) — never lets a bad command
    reach the simulator.
    """
    if type(action) is np.ndarray and action.dtype.kind == "f" and action.shape == shape and len(shape) == 1:
        # the fast path, a float vector of the right shape: plain floats are checked and clipped in
        # ~1 us where numpy's astype, sum and clip of a 4-16 vector cost ~5 us (the same values: the
        # clip of a finite float, -0.0 kept)
        v = action.tolist()
        if math.isfinite(sum(v)):
            return np.array([-1.0 if x < -1.0 else 1.0 if x > 1.0 else x for x in v])
    if action is None or isinstance(action, (str, bytes)) or np.iscomplexobj(action):
        # numpy would turn None into NaN, a numeric string into a number and drop a complex part with a warning
        raise ValueError(f"action must be a real numeric array of shape {shape}, got "
                         f"{type(action).__name__}{' (complex)' if np.iscomplexobj(action) else ''}")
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
    return sum(data.warning.number.tolist())


def state_is_finite(data: mujoco.MjData) -> bool:
    """True when no position, velocity or actuator state is NaN or inf (NaN and inf propagate into sums;
    ``mju_sum`` adds in C without numpy's per-call cost)."""
    return math.isfinite(mujoco.mju_sum(data.qpos) + mujoco.mju_sum(data.qvel)
                         + (mujoco.mju_sum(data.act) if data.act.size else 0.0))


def sync_derived(model: mujoco.MjModel, data: mujoco.MjData) -> None:
    """Bring MuJoCo's derived quantities up to the state after the last substep.

    ``mj_step`` integrates at its end: afterwards ``qpos``/``qvel`` are at *t*, but body and site poses,
    the camera and the com-based velocities still belong to the start of the last substep. This computes
    just what observations, metrics and rendering read (poses, camera, velocities), cheaper than a full
    ``mj_forward``; the next ``mj_step`` recomputes everything from ``qpos``/``qvel``, so the trajectory is
    unchanged."""
    mujoco.mj_kinematics(model, data)
    mujoco.mj_comPos(model, data)
    mujoco.mj_camlight(model, data)
    mujoco.mj_comVel(model, data)


def model_hash(model: mujoco.MjModel) -> str:
    """A short hash of a compiled model (its binary serialization)."""
    buf = np.empty(mujoco.mj_sizeModel(model), dtype=np.uint8)
    mujoco.mj_saveModel(model, None, buf)
    return hashlib.sha256(buf.tobytes()).hexdigest()[:16]


class MicroscopeRenderer:
    """Off-screen renderer of the microscope camera (CPU, ``MUJOCO_GL=egl``)."""

    def __init__(self, model: mujoco.MjModel, size: int, camera: str = "microscope", sitegroups: tuple = ()) -> None:
        if size > model.vis.global_.offwidth or size > model.vis.global_.offheight:
            raise ValueError(f"image size {size} exceeds the model's off-screen buffer "
                             f"({model.vis.global_.offwidth}x{model.vis.global_.offheight})")
        self._renderer = mujoco.Renderer(model, size, size)
        self._camera = camera
        self._opt = mujoco.MjvOption()
        self._opt.geomgroup[:] = [1, 1, 0, 0, 0, 0]  # eye, trocars and instrument; not the robot frame
        self._opt.sitegroup[:] = [0, 1, 0, 0, 0, 0]  # the target marker only
        for g in sitegroups:  # and the marker's other parts where the env shows them (eye.CROSSHAIR_GROUP)
            self._opt.sitegroup[g] = 1

    def render(self, data: mujoco.MjData) -> np.ndarray:
        self._renderer.update_scene(data, camera=self._camera, scene_option=self._opt)
        return self._renderer.render().copy()

    def close(self) -> None:
        self._renderer.close()


# The zoom view (``zoom_view=True``, the reach tasks of the iORBIS and the TUM robot; chosen): the microscope
# at a higher magnification, its optical axis kept over the instrument tip as an XY-coupled surgical
# microscope is kept over the working area. The whole view (ZOOM_FOVY_DEG) is 4.0 mm across at the working
# distance ZOOM_DISTANCE_M, 0.031 mm per pixel at 128 x 128, where the wide view's 18 mm give 0.14 mm: the
# reach's 0.05 mm success bound (SUCCESS_TIP_ERROR_MM) is 1.6 pixels of it, a third of a pixel of the wide
# view (README, issue #14's pixel row: why).
ZOOM_FOVY_DEG = 2.3
ZOOM_DISTANCE_M = 0.100  # the microscope's distance above the eye centre (MICROSCOPE_HEIGHT_M of every robot)


class ZoomRenderer(MicroscopeRenderer):
    """Off-screen renderer of the zoom view: the microscope looking straight down from ZOOM_DISTANCE_M above
    a point (the tool tip), ZOOM_FOVY_DEG wide, the image's up the world's +y as in the wide view."""

    def __init__(self, model: mujoco.MjModel, size: int, sitegroups: tuple = ()) -> None:
        super().__init__(model, size, sitegroups=sitegroups)
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        self._camera.distance, self._camera.elevation, self._camera.azimuth = ZOOM_DISTANCE_M, -90.0, 90.0
        self._model = model

    def render_at(self, data: mujoco.MjData, centre: np.ndarray) -> np.ndarray:
        self._camera.lookat[:] = centre
        # a free camera's field of view is the model's global one: set for this scene only, then restored
        # (the dashboards' free cameras keep theirs)
        vis = self._model.vis.global_
        fovy, vis.fovy = vis.fovy, ZOOM_FOVY_DEG
        try:
            self._renderer.update_scene(data, camera=self._camera, scene_option=self._opt)
        finally:
            vis.fovy = fovy
        return self._renderer.render().copy()


class TrocarProbe:
    """One tool in one incision: what every task measures of it, from one place.

    The incision model (``eye.add_trocar_coupling``) is a follower on the tool whose lateral slides are the
    tool axis's offset from the incision (the sclera's spring acts on them) and whose axial slide is the
    tip's depth below the trocar. :meth:`measure` returns, after :func:`sync_derived`, the tip and the RCM
    error vector (tool axis → trocar) in the eye frame [m], the RCM error [mm], the scleral force [mN] and
    the trocar depth [mm]. It runs every control step, so it works in plain floats (3-vector numpy
    operations cost ~1 us each)."""

    def __init__(self, model: mujoco.MjModel, eye: eyemod.EyeParams, index: int, tool_body: int, tip_site: int,
                 eye_body: int) -> None:
        self.trocar_site = model.site(f"trocar{index}").id
        self.axial_qpos = model.joint(f"trocar{index}_axial").qposadr[0]
        lat = model.joint(f"trocar{index}_lat_x")
        self.lat_qpos, self.lat_dof = int(lat.qposadr[0]), int(lat.dofadr[0])
        self.tool_body, self.tip_site, self.eye_body = tool_body, tip_site, eye_body
        self.k, self.c = eye.sclera_stiffness_n_per_m, eye.sclera_damping_ns_per_m

    def tip_and_rcm(self, d: mujoco.MjData, rot: list[float], tip_site: int | None = None,
                    axis_body: int | None = None):
        """(tip, RCM error vector) in the eye frame [m] as tuples, and the RCM error [mm]; ``rot`` is the
        eye's rotation matrix as 9 floats (row-major). The shaft is the ``z`` axis of the tool body through
        its origin (the tip of a straight tool; the cannula of the two-arm robot, whose bent tube's tip is
        off that axis). ``tip_site`` / ``axis_body`` override the tool's (the tool change's held
        instrument)."""
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = rot
        body = self.tool_body if axis_body is None else axis_body
        ax, ay, az = d.xmat[body][2::3].tolist()
        lx, ly, lz = d.xpos[body].tolist()
        ox, oy, oz = d.site_xpos[self.trocar_site].tolist()
        wx, wy, wz = ox - lx, oy - ly, oz - lz
        p = wx * ax + wy * ay + wz * az
        rx, ry, rz = wx - p * ax, wy - p * ay, wz - p * az  # tool axis -> trocar, world frame
        tx, ty, tz = d.site_xpos[self.tip_site if tip_site is None else tip_site].tolist()
        cx, cy, cz = d.xpos[self.eye_body].tolist()
        px, py, pz = tx - cx, ty - cy, tz - cz
        # R^T v: world -> eye frame
        tip = (px * r00 + py * r10 + pz * r20, px * r01 + py * r11 + pz * r21, px * r02 + py * r12 + pz * r22)
        rcm = (rx * r00 + ry * r10 + rz * r20, rx * r01 + ry * r11 + rz * r21, rx * r02 + ry * r12 + rz * r22)
        return tip, rcm, math.sqrt(rx * rx + ry * ry + rz * rz) * 1e3

    def force_mN(self, d: mujoco.MjData) -> float:
        """The sclera's reaction on the tool [mN]: spring and damper on the lateral offset."""
        lq, lv = self.lat_qpos, self.lat_dof
        lx, ly = d.qpos[lq:lq + 2].tolist()  # plain floats: numpy scalars cost ~0.1 us per operation
        vx, vy = d.qvel[lv:lv + 2].tolist()
        return math.hypot(self.k * lx + self.c * vx, self.k * ly + self.c * vy) * 1e3

    def force_vector_tool(self, d: mujoco.MjData) -> tuple[float, float]:
        """The sclera's force on the tool [mN] along the tool's x and y axes (the follower's lateral slides
        are those axes): towards the incision, the direction of the RCM error vector; its norm is
        :meth:`force_mN`."""
        lq, lv = self.lat_qpos, self.lat_dof
        lx, ly = d.qpos[lq:lq + 2].tolist()
        vx, vy = d.qvel[lv:lv + 2].tolist()
        return (self.k * lx + self.c * vx) * 1e3, (self.k * ly + self.c * vy) * 1e3

    def depth_mm(self, d: mujoco.MjData) -> float:
        return float(d.qpos[self.axial_qpos]) * 1e3


def site_speed_mm_s(model: mujoco.MjModel, data: mujoco.MjData, site: int, buf: np.ndarray) -> float:
    """Linear speed of a site [mm/s] (after :func:`sync_derived`); ``buf`` is a scratch (6,) array."""
    mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_SITE, site, buf, 0)
    return math.hypot(float(buf[3]), float(buf[4]), float(buf[5])) * 1e3


class ForceSensor:
    """The force-sensing instrument of ``obs_set="sensors"``: the sclera's transverse force on the shaft
    (:meth:`TrocarProbe.force_vector_tool`, tool x / y axes) plus a per-episode bias and per-reading
    Gaussian noise (:data:`FORCE_BIAS_MAX_MN`, :data:`FORCE_NOISE_STD_MN`, with their sources), both
    drawn from its own generator, seeded from the episode's seed, so that the env's ``np_random`` (the
    targets) is untouched."""

    def __init__(self, noise_std_mN: float = FORCE_NOISE_STD_MN, bias_max_mN: float = FORCE_BIAS_MAX_MN) -> None:
        self.noise_std_mN, self.bias_max_mN = float(noise_std_mN), float(bias_max_mN)
        self._rng = np.random.default_rng(0)
        self.bias = (0.0, 0.0)

    def reset(self, seed_source: np.random.Generator) -> None:
        self._rng = np.random.default_rng(int(seed_source.integers(2**63)))
        b = self._rng.uniform(-self.bias_max_mN, self.bias_max_mN, 2).tolist()
        self.bias = (b[0], b[1])

    def read(self, fx: float, fy: float) -> tuple[float, float]:
        """One reading [mN] of the true transverse force ``(fx, fy)`` [mN]."""
        n = self._rng.normal(0.0, self.noise_std_mN, 2).tolist()
        return fx + self.bias[0] + n[0], fy + self.bias[1] + n[1]


def choose_target(eye: eyemod.EyeParams, rng: np.random.Generator, options: dict, patch_half_angle_rad: float,
                  center: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """The episode's retinal target (eye frame, m): ``options["target"]`` (any non-zero point, projected
    onto the retina), ``options["target_angles"]`` (θ, φ) or, by default, drawn uniformly by area among
    the visible points of the patch around ``center``."""
    if "target" in options:
        try:
            t = np.asarray(options["target"], dtype=float)
        except (TypeError, ValueError):
            t = None
        if t is None or t.shape != (3,) or not np.isfinite(t).all() or np.linalg.norm(t) == 0:
            raise ValueError(f"options['target'] must be a finite, non-zero eye-frame point (3,), got "
                             f"{options['target']!r}")
        return t / np.linalg.norm(t) * eye.retina_radius_m
    if "target_angles" in options:
        try:
            th, ph = (float(x) for x in options["target_angles"])
        except (TypeError, ValueError):
            th = ph = float("nan")
        if not (math.isfinite(th) and math.isfinite(ph)):
            raise ValueError(f"options['target_angles'] must be two finite angles (theta, phi) [rad], got "
                             f"{options['target_angles']!r}")
        return eyemod.retina_point(eye, th, ph)
    return eyemod.sample_retinal_targets(eye, rng, 1, patch_half_angle_rad, center=center)[0]


TARGET_OPTIONS = ("target", "target_angles")  # reset options of the retinal target (choose_target)


class VitreoEnv(gym.Env):
    """The task base (see the module docstring): validation, spaces, the model hash, the reset and step
    templates, observations, rendering, info and the in-eye safety faults.

    A task subclass sets the class attributes ``STATE_LABELS``, ``ACTION_NAMES`` (``{mode: names}``),
    ``robot`` and optionally ``DEFAULT_ACTION_MODE``, ``MAX_EPISODE_STEPS``, ``GRID_TARGETS``,
    ``REWARD_WEIGHTS``; in ``__init__`` it calls :meth:`_init_common` first, builds its model and calls
    :meth:`_init_model`; and it implements the hooks ``_reset_episode``, ``_apply_action``,
    ``_update_metrics`` (fills ``self._metrics``), ``_task_success`` and ``_state_vector``. Optional hooks:
    ``_simulate`` (per-substep work), ``_progress_value``, ``_reward_terms``, ``_safety_fault``,
    ``_info_extra``."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}
    STATE_LABELS: tuple[str, ...] = ()
    # the labels of obs_set="sensors" (None: the task has only the privileged set); a task that has them
    # implements _sensor_vector
    SENSOR_LABELS: tuple[str, ...] | None = None
    ACTION_NAMES: dict[str, tuple[str, ...]] = {}
    DEFAULT_ACTION_MODE = "joint"
    MAX_EPISODE_STEPS = 400  # 8 s of simulated time at 50 Hz
    GRID_TARGETS = True
    # Fine inputs a learned policy may add to the state (BCConfig.fine_inputs "task"): (state label, offset,
    # scale) rows, each the feature sign(x) log(1 + |x| / scale) of x = state[label] - offset, for targets that
    # are fixed points of an absolute coordinate and must be reached far more finely than its range (the tool
    # change's holders and home: 0.05 mm on a 100 mm stage travel). Empty: none.
    FINE_INPUTS: tuple[tuple[str, float, float], ...] = ()
    # The same for obs_set="sensors", whose entries have other labels (vitreo train ppo|sac --fine-inputs task
    # reads the table of the observation set it trains on: :meth:`fine_input_table`). Empty: none.
    SENSOR_FINE_INPUTS: tuple[tuple[str, float, float], ...] = ()
    # The keys ``reset(options=...)`` takes (a key close to one of them is a ValueError, see _check_reset_options;
    # TARGET_OPTIONS a task without a retinal target refuses by name): the retinal target, as a point or as
    # angles; a task with more adds its own.
    RESET_OPTIONS: tuple[str, ...] = TARGET_OPTIONS
    # Action entries that are switches, thresholded by the task rather than integrated as rates (the tool
    # change's clamp command). A learned policy's fine outputs (BCConfig.fine_outputs) fit these as they are:
    # log-compressed, a rare +-1 label among zeros is averaged in the logarithm and comes out a small fraction of
    # itself, below the threshold. Empty: none.
    SWITCH_ACTIONS: tuple[str, ...] = ()
    ZOOM_VIEW = False  # whether the task offers zoom_view=True (ZoomRenderer: centred on site _tip_site)
    _marker_sitegroups: tuple = ()  # site groups the microscope shows besides the target dot's (reach: cross-hair)
    REWARD_WEIGHTS = RewardWeights()
    robot = ""

    # ------------------------------------------------------------------ construction
    def _init_common(self, obs_mode: str = "state", action_mode: str | None = None, render_mode: str | None = None,
                     image_size: int = 128, max_episode_steps: int | None = None, randomize_start: bool = True,
                     reward_weights: RewardWeights | dict | None = None, obs_set: str = DEFAULT_OBS_SET,
                     zoom_view: bool = False) -> None:
        """The arguments every task takes (see each task's docstring): ``obs_mode`` ("state" | "pixels"),
        ``action_mode`` (None: the task's default), ``render_mode`` (None | "rgb_array"), ``image_size``
        (128 px), ``max_episode_steps`` (None: the task's), ``randomize_start``, ``reward_weights``,
        ``obs_set`` ("privileged" | "sensors", see the module docstring), ``zoom_view`` (False; True adds
        ``"pixels_zoom"`` to the pixel observations: :class:`ZoomRenderer`)."""
        action_mode = action_mode or self.DEFAULT_ACTION_MODE
        if obs_mode not in ("state", "pixels"):
            raise ValueError(f"obs_mode must be 'state' or 'pixels', got {obs_mode!r}")
        if obs_set not in OBS_SETS:
            raise ValueError(f"obs_set must be one of {', '.join(map(repr, OBS_SETS))}, got {obs_set!r}")
        if obs_set == "sensors" and self.SENSOR_LABELS is None:
            raise ValueError(f"obs_set='sensors' is not available for {type(self).__name__} yet (it is for the "
                             "iORBIS and TUM reach tasks); use obs_set='privileged'")
        self.obs_set = obs_set
        if obs_set == "sensors":
            self.STATE_LABELS = self.SENSOR_LABELS  # the instance's labels: datasets and dashboards read them
            self._force_sensor = ForceSensor()
        if action_mode not in self.ACTION_NAMES:
            modes = " | ".join(repr(m) for m in self.ACTION_NAMES)
            raise ValueError(f"action_mode must be one of {modes}, got {action_mode!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if zoom_view and not self.ZOOM_VIEW:
            raise ValueError(f"zoom_view=True is not available for {type(self).__name__} (it is for the iORBIS and "
                             "TUM reach tasks)")
        if zoom_view and obs_mode != "pixels":
            raise ValueError("zoom_view=True is a second image of the pixel observations: it needs obs_mode='pixels'")
        self.zoom_view = bool(zoom_view)
        max_episode_steps = self.MAX_EPISODE_STEPS if max_episode_steps is None else max_episode_steps
        if max_episode_steps < 1:
            raise ValueError("max_episode_steps must be at least 1")
        if int(image_size) < 1:
            raise ValueError(f"image_size must be a positive number of pixels, got {image_size}")
        self.obs_mode, self.action_mode, self.render_mode = obs_mode, action_mode, render_mode
        self.image_size, self.max_episode_steps = int(image_size), int(max_episode_steps)
        self.randomize_start = bool(randomize_start)
        self.reward_weights = resolve_reward_weights(self.REWARD_WEIGHTS, reward_weights)
        self.offscreen_size = max(256, self.image_size)  # the model's off-screen buffer

    def _init_model(self, model: mujoco.MjModel) -> None:
        """Adopt the compiled model: data, hash, timing, the spaces and the per-episode fields."""
        self.model = model
        self.data = mujoco.MjData(model)
        self._model_hash = model_hash(model)
        self.control_dt = 1.0 / CONTROL_HZ
        self.n_substeps = int(round(self.control_dt / model.opt.timestep))
        self._key_home = model.key("home").id
        self._eye_body = model.body("eye").id
        self._eye_qpos = model.joint("eye_ball").qposadr[0]
        self._eye_dof = model.joint("eye_ball").dofadr[0]
        self._target_site = model.site("target").id
        n_act = len(self.ACTION_NAMES[self.action_mode])
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(n_act,), dtype=np.float32)
        state_space = gym.spaces.Box(-np.inf, np.inf, shape=(len(self.STATE_LABELS),), dtype=np.float32)
        if self.obs_mode == "state":
            self.observation_space = state_space
        else:
            self.observation_space = gym.spaces.Dict({
                "state": state_space,
                "pixels": gym.spaces.Box(0, 255, shape=(self.image_size, self.image_size, 3), dtype=np.uint8),
            })
            if self.zoom_view:
                self.observation_space["pixels_zoom"] = self.observation_space["pixels"]
        self._renderer: MicroscopeRenderer | None = None
        self._zoom_renderer: ZoomRenderer | None = None
        self.target_eye = np.zeros(3)
        self.goal_eye = np.zeros(3)
        self._steps = 0
        self._warn0 = 0
        self._metrics: dict[str, float] = {}
        self._eye_rot_flat = np.zeros(9)
        self._eye_rot = self._eye_rot_flat.reshape(3, 3)  # a view, filled in place by _read_eye
        self._eye_rotvec = np.zeros(3)
        self._tip_eye = np.zeros(3)
        self._tip_vel = np.zeros(6)  # scratch of site_speed_mm_s
        self._prev_progress = 0.0

    def _common_kwargs(self) -> dict:
        """The common arguments this env was made with (to make another like it)."""
        return {"obs_mode": self.obs_mode, "action_mode": self.action_mode, "render_mode": self.render_mode,
                "image_size": self.image_size, "max_episode_steps": self.max_episode_steps,
                "randomize_start": self.randomize_start, "reward_weights": self.reward_weights,
                "obs_set": self.obs_set, "zoom_view": self.zoom_view}

    def _tool_metrics(self, probe: TrocarProbe, tip_eye, rcm_mm: float) -> dict[str, float]:
        """The metrics of one tool inside the eye: tip error, RCM error, scleral force, tip speed, eye
        rotation, tip radius and trocar depth (``tip_eye`` in m, eye frame)."""
        d = self.data
        gx, gy, gz = self.goal_eye.tolist()
        return {
            "tip_error_mm": math.hypot(gx - tip_eye[0], gy - tip_eye[1], gz - tip_eye[2]) * 1e3,
            "rcm_error_mm": rcm_mm,
            "scleral_force_mN": probe.force_mN(d),
            "tip_speed_mm_s": site_speed_mm_s(self.model, d, probe.tip_site, self._tip_vel),
            "eye_rotation_deg": math.degrees(math.hypot(*self._eye_rotvec.tolist())),
            "tip_radius_mm": math.hypot(*tip_eye) * 1e3,
            "trocar_depth_mm": probe.depth_mm(d),
        }

    def _protocol_entries(self, tip_eye, rcm_eye) -> list[float]:
        """The last 15 state entries of every task, from the primary tool's tip and RCM error vector (eye
        frame, m): tip [mm], then the protocol's 12 — goal [mm], goal − tip [mm], RCM error vector [mm],
        eye rotation vector [rad]."""
        t = [x * 1e3 for x in tip_eye]
        g = [x * 1e3 for x in self.goal_eye.tolist()]
        return [*t, *g, g[0] - t[0], g[1] - t[1], g[2] - t[2], *[x * 1e3 for x in rcm_eye], *self._eye_rotvec.tolist()]

    def model_hash(self) -> str:
        """A hash of the compiled model as built (before any reset moved the target site)."""
        return self._model_hash

    # ------------------------------------------------------------------ the templates
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        self._check_reset_options(options or {})
        super().reset(seed=seed)
        mujoco.mj_resetDataKeyframe(self.model, self.data, self._key_home)
        self._reset_episode(dict(options or {}))  # leaves MjData consistent (mj_forward)
        if self.obs_set == "sensors":
            self._force_sensor.reset(self.np_random)
        self._steps = 0
        self._warn0 = warning_count(self.data)
        self._update_metrics()
        self._prev_progress = self._progress_value()
        return self._observation(), self._info({}, None)

    def _check_reset_options(self, options: dict) -> None:
        """A misspelt reset option ("targets" for "target") would draw a random target without a word: a key
        close to one the task takes is a ValueError naming those it takes. Keys like none of them are
        other software's and are left alone (LeRobot's evaluation passes ``lerobot_new_rollout``)."""
        import difflib

        known = self.RESET_OPTIONS + TARGET_OPTIONS
        for k in options:
            if k in known or not isinstance(k, str):
                continue
            close = difflib.get_close_matches(k, known, n=1, cutoff=0.6)
            if close:
                raise ValueError(f"unknown reset option {k!r} for {type(self).__name__} (did you mean {close[0]!r}?); "
                                 f"it takes {', '.join(map(repr, self.RESET_OPTIONS))}")

    def step(self, action):
        a = check_action(action, self.action_space.shape)
        self._apply_action(a)
        self._simulate()
        self._steps += 1
        d = self.data
        fault = None
        warn = warning_count(d)
        if warn != self._warn0:
            self._warn0 = warn
            fault = FAULT_INSTABILITY if state_is_finite(d) else FAULT_NON_FINITE
        elif not state_is_finite(d):
            fault = FAULT_NON_FINITE
        else:
            sync_derived(self.model, d)
            self._update_metrics()
            fault = self._safety_fault() if math.isfinite(sum(self._metrics.values())) else FAULT_NON_FINITE
        if fault in NUMERICAL_FAULTS:
            # the state can no longer be trusted: report the metrics as unknown
            self._metrics = dict.fromkeys(self._metrics, float("nan"))
        success = fault is None and self._task_success()
        terms = self._reward_terms(a, success, fault)
        reward = float(sum(terms.values()))
        terminated = success or fault is not None
        truncated = (not terminated) and self._steps >= self.max_episode_steps
        obs = self._observation() if fault is None else self._safe_observation()
        return obs, reward, terminated, truncated, self._info(terms, fault, success)

    def _simulate(self) -> None:
        """The physics of one control step (a task with per-substep events overrides it)."""
        mujoco.mj_step(self.model, self.data, nstep=self.n_substeps)

    # ------------------------------------------------------------------ hooks
    def _reset_episode(self, options: dict) -> None:
        raise NotImplementedError

    def _apply_action(self, a: np.ndarray) -> None:
        raise NotImplementedError

    def _update_metrics(self) -> None:
        raise NotImplementedError

    def _task_success(self) -> bool:
        raise NotImplementedError

    def _state_vector(self) -> np.ndarray:
        raise NotImplementedError

    def _sensor_vector(self) -> np.ndarray:
        """The state of ``obs_set="sensors"`` (``SENSOR_LABELS``), for a task that has one."""
        raise NotImplementedError

    def _observed_state(self) -> np.ndarray:
        return self._sensor_vector() if self.obs_set == "sensors" else self._state_vector()

    @classmethod
    def fine_inputs_of(cls, obs_set: str) -> tuple[tuple[str, float, float], ...]:
        """The task's fine inputs (label, offset, scale) for ``obs_set``: ``FINE_INPUTS``, or
        ``SENSOR_FINE_INPUTS`` for ``"sensors"``; a ``ValueError`` where the set has none."""
        table = cls.SENSOR_FINE_INPUTS if obs_set == "sensors" else cls.FINE_INPUTS
        if not table:
            raise ValueError(f"--fine-inputs task: {cls.__name__} declares no fine inputs for obs_set={obs_set!r} "
                             f"({'SENSOR_' if obs_set == 'sensors' else ''}FINE_INPUTS)")
        return table

    def fine_input_table(self) -> list[tuple[int, float, float]]:
        """:meth:`fine_inputs_of` this instance's observation set as (state index, offset, scale) rows."""
        return [(self.STATE_LABELS.index(name), float(offset), float(scale))
                for name, offset, scale in self.fine_inputs_of(self.obs_set)]

    def _progress_value(self) -> float:
        """The quantity whose decrease the progress reward pays (default: tip error [mm])."""
        return self._metrics.get("tip_error_mm", 0.0)

    def _reward_terms(self, a: np.ndarray, success: bool, fault: str | None) -> dict[str, float]:
        """Potential-based progress, remaining distance, RCM error, scleral force, action size, success
        bonus, fault penalty (weights ``self.reward_weights``)."""
        w, mt = self.reward_weights, self._metrics
        prog = self._progress_value()
        if not math.isfinite(prog):  # after a numerical fault
            terms = {"reward_progress": 0.0, "reward_tip": 0.0, "reward_rcm": 0.0, "reward_force": 0.0}
        else:
            terms = {"reward_progress": w.progress * (self._prev_progress - prog), "reward_tip": -w.tip * prog,
                     "reward_rcm": -w.rcm * mt["rcm_error_mm"], "reward_force": -w.force * mt["scleral_force_mN"]}
            self._prev_progress = prog
        terms["reward_action"] = -w.action * float(a @ a)
        terms["reward_success"] = w.success if success else 0.0
        terms["reward_fault"] = -w.fault if fault is not None else 0.0
        return terms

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

    # ------------------------------------------------------------------ shared machinery
    def _read_eye(self) -> list[float]:
        """The eye's orientation now: ``_eye_rot`` (world orientation of the eye frame, from its body),
        ``_eye_rotvec`` (rotation in the orbit from rest, from its ball joint); returns the matrix as 9
        floats for :class:`TrocarProbe`."""
        d = self.data
        self._eye_rot_flat[:] = d.xmat[self._eye_body]
        mujoco.mju_quat2Vel(self._eye_rotvec, d.qpos[self._eye_qpos:self._eye_qpos + 4], 1.0)
        return self._eye_rot_flat.tolist()

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return self._render_microscope()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self._zoom_renderer is not None:
            self._zoom_renderer.close()
            self._zoom_renderer = None

    def _observation(self):
        state = self._observed_state()
        if self.obs_mode == "state":
            return state
        obs = {"state": state, "pixels": self._render_microscope()}
        if self.zoom_view:
            obs["pixels_zoom"] = self._render_zoom()
        return obs

    def _safe_observation(self):
        """Observation after a numerical fault: zeros where the state is not finite (all zeros where it
        cannot even be computed)."""
        try:
            state = np.nan_to_num(self._observed_state(), nan=0.0, posinf=0.0, neginf=0.0)
        except (np.linalg.LinAlgError, ValueError):
            state = np.zeros(len(self.STATE_LABELS), np.float32)
        if self.obs_mode == "state":
            return state
        obs = {"state": state, "pixels": np.zeros((self.image_size, self.image_size, 3), np.uint8)}
        if self.zoom_view:
            obs["pixels_zoom"] = np.zeros_like(obs["pixels"])
        return obs

    def _render_microscope(self) -> np.ndarray:
        if self._renderer is None:
            self._renderer = MicroscopeRenderer(self.model, self.image_size, sitegroups=self._marker_sitegroups)
        return self._renderer.render(self.data)

    def _render_zoom(self) -> np.ndarray:
        if self._zoom_renderer is None:
            self._zoom_renderer = ZoomRenderer(self.model, self.image_size, sitegroups=self._marker_sitegroups)
        return self._zoom_renderer.render_at(self.data, self.data.site_xpos[self._tip_site])

    def _info(self, terms: dict, fault: str | None, success: bool = False) -> StepInfo:
        info = StepInfo(terms)
        info.update(self._metrics)
        info["is_success"] = bool(success)
        self._info_extra(info)
        if fault is not None:
            info["fault"] = fault
        return info
