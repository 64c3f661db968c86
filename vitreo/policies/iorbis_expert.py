"""Analytic RCM expert for the iORBIS, built on the closed-form inverse kinematics (eqs. 5-7).

Plan. The retina is (the inner surface of) a sphere and the goal — the stand-off point 0.5 mm above the
target — lies inside it, as does the tip after insertion. The straight segment between two points inside
a ball stays inside it (convexity), so the expert drives the tip along the straight line from where it
is to the goal: that path can never sweep the tip through the retina. At each control step it picks the
next waypoint on that line — a fixed fraction of the remaining distance, capped at a maximum Cartesian
step — solves the closed-form IK for it, and commands the joint velocity that gets there in one control
period, scaled down uniformly (so the path stays straight) until every joint respects Table 4's speed.
The mechanism keeps the RCM by construction; the expert only has to avoid singularities (eq. 10), which
the IK reports.

The expert acts in the environment's own action space (joint or tip mode), so datasets, evaluation and
dashboards treat it like any learned policy.

**The controller's model of the robot** (``model_errors``). The simulated robot may carry true assembly
errors (``assembly_errors=`` of the environment); the expert uses the nominal mechanism (``None``, the
default and the behaviour above) or a model with given errors — estimated ones
(``vitreo analyze assembly-errors``) or the true ones. With the 4 joints alone the model cannot change the
RCM error: the tool direction is set by theta1, theta2 and the tip position fixes all three of theta1,
theta2, d3, so the line's offset from the trocar is whatever the mechanism makes it; the model then only
changes how a Cartesian step is turned into joint steps (``joint`` mode: the model's forward kinematics and
a fixed-point inverse of it). The iORBIS can move its RCM with its 3-axis stage (Table 4; Chen et al.
use it to align the RCM with the incision port, section 3.2). In ``action_mode="joint_stage"`` the expert
uses it: the model's share of the tip position, ``e(theta1, theta2) = p_model - p_nominal`` (eqs. 2-4: it
does not depend on d3), is cancelled by displacing the stage by ``-e``, so that robot plus stage act as the
nominal mechanism — tool line through the trocar, tip where the nominal kinematics puts it — as far as the
model is right. At setup (:meth:`reset_options`, ``stage_offset_m``) the stage starts at ``-e`` of the home
pose; at every step the expert drives it to ``-e`` of the next joint set-point (a model-based RCM
correction). With the nominal model the stage stays at home, as in ``joint`` mode. The expert never reads the environment's measured
RCM error: a real system cannot measure it during surgery, so the correction is only as good as the model.

**Observation sets.** On ``obs_set="sensors"`` the expert reads goal − tip in the microscope's axes
(the goal the microscope sees, the tip its own model computes: no eye rotation is needed, none is
measured) and, in ``joint_stage`` mode, the stage's measured displacement instead of integrating its own
commands — which makes it a function of the observation there too. In ``tip`` mode it turns the
microscope-axes move into the eye frame as if the eye were at rest (the robot cannot know better).
"""

from __future__ import annotations

import math

import numpy as np

from vitreo.envs.retinal_reach import (IORBIS_S_EYE_ROT, IORBIS_S_JOINTS, IORBIS_S_TIP_TO_GOAL, IORBIS_SS_STAGE,
                                       SS_TIP_TO_GOAL)
from vitreo.robots.iorbis import kinematics as kin
from vitreo.robots.iorbis.control import ControllerModel
from vitreo.spatial import rotate_by_rotvec

# Fraction of the remaining distance covered per control step near the goal (chosen: a 100 ms time
# constant at 50 Hz, fast yet far from the servo's 10 ms lag).
APPROACH_FRACTION = 0.2
# Largest Cartesian step per control step (10 mm/s at 50 Hz; d3's 8.62 mm/s usually binds first).
MAX_STEP_M = 0.2e-3


class IORBISReachExpert:
    """Closed-form-IK expert for ``vitreo/RetinalReach-iORBIS-v0`` (state or pixels observations)."""

    name = "analytic"

    def __init__(self, env, model_errors: kin.AssemblyErrors | None = None) -> None:
        base = env.unwrapped
        self.model = ControllerModel(model_errors)  # raises on a bad model
        self.model_errors = self.model.errors  # None: the nominal mechanism (the behaviour without this option)
        self.action_mode = base.action_mode
        self.control_dt = base.control_dt
        self.vmax = base.vmax.copy()
        self.rcm_world = base.rcm_world.copy()
        self.eye_center = base.eye_center.copy()
        self.tip_speed_max = base.tip_speed_max
        self._with_stage = self.action_mode == "joint_stage"
        if self._with_stage:
            self.stage_vmax = np.array(base.stage_vmax, dtype=float)
            home = np.asarray(base.home_joints, dtype=float)
            self._setup_offset = -self.model.error_part(home[0], home[1])
        else:
            self._setup_offset = np.zeros(3)
        self._stage_cmd = self._setup_offset.copy()  # stage displacement from home, as commanded
        self._sensors = getattr(base, "obs_set", "privileged") == "sensors"
        # DAgger asks an expert for its action at states the learner visited: in joint and tip mode this
        # expert is a function of the observation alone; in joint_stage mode on the privileged state it
        # integrates its own past stage commands (the stage position is not observed there), so its answer at a
        # state it did not drive to is wrong; the sensors state holds the stage's position
        self.stateless = not self._with_stage or self._sensors
        self.stateless_reason = ("" if self.stateless else
                                 "in action_mode='joint_stage' the iORBIS expert integrates its own past stage "
                                 "commands (the stage is not in the observation), so it cannot label a state "
                                 "another policy drove to")

    def reset(self, seed: int | None = None) -> None:
        """The expert is deterministic; ``seed`` is accepted for the policy interface. The stage command it
        integrates restarts from the setup offset of :meth:`reset_options`."""
        self._stage_cmd = self._setup_offset.copy()

    def reset_options(self) -> dict:
        """Options for ``env.reset`` that this controller's setup needs: in ``joint_stage`` mode with a
        model, the stage offset that cancels the model's errors at the home pose (``{}`` otherwise). Pass them to every ``env.reset`` of an episode this expert runs."""
        if not self._with_stage or self.model_errors is None:
            return {}
        return {"stage_offset_m": tuple(self._setup_offset.tolist())}

    def act(self, observation) -> np.ndarray:
        s = observation["state"] if isinstance(observation, dict) else observation
        s = s.tolist() if isinstance(s, np.ndarray) else list(s)
        if self._sensors:  # goal - model tip, already in the world (= RCM frame) axes; the eye taken at rest
            rv = (0.0, 0.0, 0.0)
            dx, dy, dz = (x * 1e-3 for x in s[SS_TIP_TO_GOAL])
            if self._with_stage:
                self._stage_cmd = np.array(s[IORBIS_SS_STAGE]) * 1e-3  # measured, not integrated
        else:
            rv = s[IORBIS_S_EYE_ROT]
            g = s[IORBIS_S_TIP_TO_GOAL]
            # goal - tip, from the eye frame to the world (= RCM frame) axes [m]
            dx, dy, dz = rotate_by_rotvec(rv, (g[0] * 1e-3, g[1] * 1e-3, g[2] * 1e-3))
        dist = math.sqrt(dx * dx + dy * dy + dz * dz)
        f = min(APPROACH_FRACTION, MAX_STEP_M / dist) if dist > 0 else 0.0
        mx, my, mz = dx * f, dy * f, dz * f  # this control step's move of the tip
        if self.action_mode == "tip":
            v = rotate_by_rotvec(rv, (mx, my, mz), inverse=True)
            k = 1.0 / (self.control_dt * self.tip_speed_max)
            a = np.array(v) * k
            n = float(np.max(np.abs(a)))
            return (a / n if n > 1.0 else a).astype(np.float32)

        t1, t2, d3, _ = s[IORBIS_S_JOINTS]
        d3 *= 1e-3
        inv_dt = 1.0 / self.control_dt
        if self.model_errors is None and not self._with_stage:  # the nominal expert, unchanged
            px, py, pz = kin.tip_position_nominal(t1, t2, d3)  # nominal mechanism, RCM frame
            n1, n2, n3 = kin.inverse_kinematics_scalar(px + mx, py + my, pz + mz)
        elif not self._with_stage:
            n1, n2, n3 = self.model.inverse(self.model.tip(t1, t2, d3) + np.array([mx, my, mz]))
        else:
            return self._act_with_stage(t1, t2, d3, (mx, my, mz))
        qd = np.array([(n1 - t1) * inv_dt, (n2 - t2) * inv_dt, (n3 - d3) * inv_dt, 0.0])
        a = qd / self.vmax
        scale = float(np.max(np.abs(a)))
        return (a / scale if scale > 1.0 else a).astype(np.float32)

    def _act_with_stage(self, t1: float, t2: float, d3: float, move) -> np.ndarray:
        """``joint_stage`` mode: the next tip relative to the trocar is ``r`` (the model's tip plus the stage
        displacement, plus this step's move); with the stage at ``-e`` the tip is at the nominal position,
        so the closed-form IK of ``r`` gives the joints and ``-e`` of them the stage's goal."""
        inv_dt = 1.0 / self.control_dt
        r = self._stage_cmd + self.model.tip(t1, t2, d3) + np.asarray(move)
        n1, n2, n3 = kin.inverse_kinematics_scalar(float(r[0]), float(r[1]), float(r[2]))
        stage_goal = -self.model.error_part(n1, n2)
        qd = np.array([(n1 - t1) * inv_dt, (n2 - t2) * inv_dt, (n3 - d3) * inv_dt, 0.0])
        sv = (stage_goal - self._stage_cmd) * inv_dt
        a = np.concatenate([qd / self.vmax, sv / self.stage_vmax])
        scale = float(np.max(np.abs(a)))
        a = (a / scale if scale > 1.0 else a).astype(np.float32)
        self._stage_cmd = self._stage_cmd + a[4:].astype(float) * self.stage_vmax * self.control_dt
        return a
