"""Wrappers for learning under the RCM constraint: residual actions on top of the expert, and a safety
filter that projects commands before they reach the robot."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np

from vitreo.envs import DEFAULT_ENV_ID
from vitreo.envs.base import check_action
from vitreo.envs.tool_change import ToolChangeIORBISEnv
from vitreo.policies.experts import make_expert
from vitreo.robots.iorbis import control as iorbis_control

RESIDUAL_SCALE = 0.3  # the learned residual spans ±30 % of full speed around the expert (chosen)
# Safety margins (chosen): keep the predicted tip 0.3 mm inside the retina (the goal is 0.5 mm above it)
# and at least 1 mm inside the trocar; allow at most 0.1 mm of predicted RCM error.
RETINA_MARGIN_M = 0.3e-3
MIN_DEPTH_M = 1.0e-3
MAX_RCM_ERROR_M = 0.1e-3
# The reward's price of a correction, per step and per unit of |a - a_safe| (full-scale units) -- a shield
# that also punishes the command it replaced (as in "post-posed" shielding, Alshiekh et al., "Safe
# Reinforcement Learning via Shielding", AAAI 2018). Without it the filter costs the policy nothing, and PPO
# learned to push the tool at full speed into the retina margin and let the filter stop it there, 0.2 mm past
# the goal (0/200 success, measured here, issue #15). 0.1 (chosen): ten steps corrected by one full-scale unit
# cost as much as one millimetre of progress earns, far less than a fault's 20 and the success bonus's 10.
SAFETY_CORRECTION_PENALTY = 0.1
# The tool change's stage interlock also holds the stage while the held instrument's tip is within this distance
# of the incision, outside the eye (chosen): the stage servos follow their integrated set-point with a lag, so a
# stage still moving when the tip enters goes on by its speed times that lag after the lock, and the task counts
# 0.05 mm of stage motion with the tool in the eye as a fault (STAGE_MOVE_TOLERANCE_M). Measured: DAgger
# learners that entered with the stage at 0.6-1.7 mm/s coasted 0.050-0.070 mm on (the 5 of 6 such faults in 200
# episodes that were looked at). The tip
# needs at least 0.12 s for the last millimetre at d3's full 8.62 mm/s, several times the lag.
APPROACH_LOCK_MM = 1.0


def check_correction_penalty(value: float, what: str = "the safety filter's correction penalty") -> float:
    """``value`` as a float, or a ``ValueError`` naming ``what`` unless it is finite and >= 0."""
    if not (math.isfinite(value) and value >= 0):
        raise ValueError(f"{what} must be finite and >= 0, got {value!r}")
    return float(value)


def _iorbis_one_step_safe(b, q: np.ndarray, a: np.ndarray) -> bool:
    """The iORBIS reach env ``b`` after the joint command ``a`` from servo set-points ``q``."""
    qn = q.copy()
    qn[:4] += a * b.vmax * b.control_dt
    return iorbis_control.one_step_safe(qn, b.rcm_world, b.eye_center, b._eye_rot,
                                        b.data.site_xpos[b._trocar_site] - b.eye_center, b.eye.retina_radius_m,
                                        RETINA_MARGIN_M, MIN_DEPTH_M, MAX_RCM_ERROR_M)


# robot -> one-step safety prediction of a joint command (the robots that have one)
SAFETY_PREDICTORS = {"iorbis": _iorbis_one_step_safe}


class ResidualWrapper(gym.Wrapper):
    """The agent's action is added to the analytic expert's: ``a_robot = clip(a_expert + 0.3 * a)``."""

    def __init__(self, env: gym.Env, scale: float = RESIDUAL_SCALE) -> None:
        super().__init__(env)
        self.expert = make_expert(env.unwrapped.spec.id if env.unwrapped.spec else DEFAULT_ENV_ID, env)
        self.scale = scale
        self._obs = None

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.expert.reset(kwargs.get("seed"))
        self._obs = obs
        return obs, info

    def step(self, action):
        a = check_action(action, self.action_space.shape)
        total = np.clip(self.expert.act(self._obs) + self.scale * a, -1.0, 1.0).astype(np.float32)
        obs, r, term, trunc, info = self.env.step(total)
        self._obs = obs
        info["residual_norm"] = float(np.linalg.norm(self.scale * a))
        return obs, r, term, trunc, info


class SafetyFilterWrapper(gym.Wrapper):
    """Project each command so that, one control step ahead, the tool keeps the RCM at the trocar, stays
    inside the eye and clear of the retina.

    On the tool change (``ToolChange-iORBIS-v0``) the filter is the iORBIS's stage interlock: while the
    task reports the tool in the eye, or its tip within ``APPROACH_LOCK_MM`` of the incision outside it, the
    three stage commands are set to zero. Chen et al. 2021 (section 3.3) move the 3-axis stage only to carry
    the robot between the eye and the instrument shelf; during surgery it is locked (our reach env models it
    without stage joints), and the RCM there is the parallelogram's. The joints and the clamp command pass
    unchanged.

    The prediction is the robot's (``vitreo.robots.<robot>.control``; the iORBIS's is
    :func:`~vitreo.robots.iorbis.control.one_step_safe`): the servo set-points move by ``a * vmax * dt``,
    the tip and the tool axis follow from the nominal kinematics. If the command would violate a limit, it
    is scaled down to the largest safe fraction (bisection on ``[0, 1]``; zero velocity is safe from a safe
    state). ``info`` reports ``safety_intervened`` and ``safety_correction`` (|a - a_safe|) every step;
    :meth:`stats` sums them up.
    """

    def __init__(self, env: gym.Env, correction_penalty: float = 0.0) -> None:
        super().__init__(env)
        self.correction_penalty = check_correction_penalty(correction_penalty)
        base = env.unwrapped
        self.base = base
        self.steps = 0
        self.interventions = 0
        self.correction_sum = 0.0
        self.stage_interlock = isinstance(base, ToolChangeIORBISEnv)
        if self.stage_interlock:
            return
        if base.robot not in SAFETY_PREDICTORS:
            raise ValueError(f"no safety filter for the {base.robot!r} robot yet (it has one for: "
                             f"{', '.join(SAFETY_PREDICTORS)})")
        if base.action_mode != "joint":
            raise ValueError("the safety filter works on joint-velocity actions (action_mode='joint')")

    def _safe(self, q: np.ndarray, a: np.ndarray) -> bool:
        return SAFETY_PREDICTORS[self.base.robot](self.base, q, a)

    def filter(self, a: np.ndarray) -> np.ndarray:
        if self.stage_interlock:
            near = self.base._metrics.get("trocar_depth_mm", 0.0) > -APPROACH_LOCK_MM  # in, or about to enter
            if (self.base.inserted or near) and np.any(a[:3] != 0.0):
                a = a.copy()
                a[:3] = 0.0
            return a
        # predict from the servo set-points (the integrated commands), which the joints follow with a lag:
        # predicting from the measured joints would miss the motion still to come
        q = self.base.data.act[:4].copy()
        if self._safe(q, a):
            return a
        lo, hi = 0.0, 1.0
        for _ in range(12):
            mid = 0.5 * (lo + hi)
            if self._safe(q, mid * a):
                lo = mid
            else:
                hi = mid
        return lo * a

    def step(self, action):
        a = check_action(action, self.action_space.shape)
        safe = self.filter(a)
        delta = float(np.linalg.norm(a - safe))
        self.steps += 1
        if delta > 0:
            self.interventions += 1
            self.correction_sum += delta
        obs, r, term, trunc, info = self.env.step(safe.astype(np.float32))
        info["safety_intervened"] = delta > 0
        info["safety_correction"] = delta
        if self.correction_penalty:
            info["reward_safety_correction"] = -self.correction_penalty * delta
            r = float(r) - self.correction_penalty * delta
        return obs, r, term, trunc, info

    def stats(self) -> dict:
        return {"steps": self.steps, "interventions": self.interventions,
                "intervention_rate": self.interventions / max(self.steps, 1),
                "mean_correction": self.correction_sum / max(self.interventions, 1)}


def fine_feature_values(state: np.ndarray, rows: list[tuple[int, float, float]]) -> np.ndarray:
    """sign(x) log(1 + |x| / scale) of x = state[index] - offset for each (index, offset, scale) row of
    :meth:`~vitreo.envs.base.VitreoEnv.fine_input_table` (as BC's fine inputs, ``vitreo.policies.bc``), float32."""
    s = np.asarray(state, dtype=np.float64)
    x = np.array([s[i] - o for i, o, _ in rows])
    return (np.sign(x) * np.log1p(np.abs(x) / np.array([c for _, _, c in rows]))).astype(np.float32)


def with_fine_inputs(observation, rows: list[tuple[int, float, float]]) -> np.ndarray:
    """The state ``observation`` (float32) with :func:`fine_feature_values` of ``rows`` appended: what a run
    of ``--fine-inputs task`` sees, in training (:class:`FineInputsWrapper`) and evaluation (``SB3Policy``)."""
    return np.concatenate([np.asarray(observation, dtype=np.float32), fine_feature_values(observation, rows)])


class FineInputsWrapper(gym.ObservationWrapper):
    """``vitreo train ppo|sac --fine-inputs task``: the state observation with the task's fine inputs for its
    observation set appended (:meth:`~vitreo.envs.base.VitreoEnv.fine_input_table`, log-compressed by
    :func:`fine_feature_values`), so that the network, behind ``VecNormalize``, resolves a fraction of the
    table's scale near its offset (goal - tip at 0.02 mm) where the raw entry spreads over millimetres.
    Evaluation appends the same features in :class:`~vitreo.policies.sb3.SB3Policy` (the evaluated env keeps
    its own observations)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        if not isinstance(env.observation_space, gym.spaces.Box):
            raise ValueError("--fine-inputs: state observations only (obs_mode='state')")
        self.rows = env.unwrapped.fine_input_table()
        sp, k = env.observation_space, len(self.rows)
        self.observation_space = gym.spaces.Box(np.concatenate([sp.low, np.full(k, -np.inf, np.float32)]),
                                                np.concatenate([sp.high, np.full(k, np.inf, np.float32)]),
                                                dtype=np.float32)

    def observation(self, observation):
        return with_fine_inputs(observation, self.rows)


def wrap_for_training(env: gym.Env, residual: bool = False, safety_filter: bool = False,
                      safety_penalty: float = 0.0) -> gym.Env:
    """The wrappers of ``vitreo train ppo|sac --residual / --safety-filter [--safety-penalty W]``, in the
    order training and evaluation both use: the filter next to the robot, the residual on top."""
    if safety_filter:
        env = SafetyFilterWrapper(env, correction_penalty=safety_penalty)
    if residual:
        env = ResidualWrapper(env)
    return env
