"""The iORBIS's control laws (Chen et al. 2021), once: the environments' tip action mode, the analytic
experts' model-based stepping and the safety filter's one-step prediction all call these.

- :func:`tip_joint_rates` — a tool-tip velocity resolved to (θ1, θ2, d3) rates through the Jacobian of
  eq. (9) (the parallelogram keeps the RCM mechanically, so any such command keeps it);
- :class:`ControllerModel` — the controller's belief of the mechanism (nominal, or with assembly errors
  φ, δ, ε of eqs. 1-4): its forward kinematics, its share of the tip position that the 3-axis stage can
  cancel, and its inverse kinematics (closed form, eqs. 5-7, with a fixed-point correction);
- :func:`one_step_safe` — whether a joint command keeps the tool at the incision, inside the trocar and
  clear of the retina one control step ahead (nominal kinematics of eqs. 2-4).
"""

from __future__ import annotations

import math

import numpy as np

from vitreo.robots.iorbis import kinematics as kin

# Fixed-point passes of the model's inverse kinematics (chosen: with errors of a few mm against an insertion
# of >= 5 mm each pass gains more than a decade; three give sub-micrometre steps).
MODEL_IK_PASSES = 3


def tip_joint_rates(q: np.ndarray, v_world: np.ndarray, errors: kin.AssemblyErrors = kin.NO_ERRORS) -> np.ndarray:
    """(θ1, θ2, d3) rates [rad/s, rad/s, m/s] that move the tip at ``v_world`` (RCM frame = world axes),
    by the inverse of the Jacobian of eq. (9); at a singularity (eq. 10) the least-squares solution."""
    jac = kin.jacobian(np.asarray(q[:3], dtype=float), errors)
    try:
        return np.linalg.solve(jac, v_world)
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(jac, v_world, rcond=1e-9)[0]


class ControllerModel:
    """A controller's model of the iORBIS: the nominal mechanism (``errors=None``) or one with assembly
    errors (estimated by ``vitreo.robots.iorbis.calibration``, or the true ones)."""

    def __init__(self, errors: kin.AssemblyErrors | None = None) -> None:
        if errors is not None and not isinstance(errors, kin.AssemblyErrors):
            raise ValueError(f"model errors must be an AssemblyErrors or None, got {type(errors).__name__}")
        if errors is not None and not all(math.isfinite(x) for x in (errors.phi, errors.delta, errors.epsilon)):
            raise ValueError(f"model errors must be finite, got {errors}")
        self.errors = None if errors is None or errors.is_zero else errors

    @property
    def nominal(self) -> bool:
        return self.errors is None

    def tip(self, t1: float, t2: float, d3: float) -> np.ndarray:
        """Tip relative to the mechanism's origin (the nominal RCM) by this model (eqs. 2-4)."""
        if self.errors is None:
            return np.array(kin.tip_position_nominal(t1, t2, d3))
        return kin.tip_position(np.array([t1, t2, d3]), self.errors)

    def error_part(self, t1: float, t2: float) -> np.ndarray:
        """The model's errors' share of the tip position, ``p_model - p_nominal`` (independent of d3): the
        stage displacement ``-error_part`` makes robot plus stage act as the nominal mechanism."""
        if self.errors is None:
            return np.zeros(3)
        return self.tip(t1, t2, kin.L_P_M) - np.array(kin.tip_position_nominal(t1, t2, kin.L_P_M))

    def inverse(self, p: np.ndarray) -> tuple[float, float, float]:
        """Joints that put this model's tip at ``p`` (mechanism frame). The errors' share of eqs. (2)-(4)
        depends on θ1, θ2 only, and slowly: a few fixed-point passes over the closed-form IK of
        eqs. (5)-(7) converge (each pass shrinks the residual by about |error| / insertion depth)."""
        q = kin.inverse_kinematics_scalar(float(p[0]), float(p[1]), float(p[2]))
        if self.errors is None:
            return q
        for _ in range(MODEL_IK_PASSES):
            r = p - (self.tip(*q) - np.array(kin.tip_position_nominal(*q)))
            q = kin.inverse_kinematics_scalar(float(r[0]), float(r[1]), float(r[2]))
        return q


def one_step_safe(q_next: np.ndarray, rcm_world: np.ndarray, eye_center: np.ndarray, eye_rot: np.ndarray,
                  trocar_eye_world: np.ndarray, retina_radius_m: float, retina_margin_m: float,
                  min_depth_m: float, max_rcm_error_m: float) -> bool:
    """Whether the nominal mechanism at joint set-points ``q_next`` keeps the tip ``retina_margin_m``
    inside the retina, at least ``min_depth_m`` below the trocar and the tool axis within
    ``max_rcm_error_m`` of it (``trocar_eye_world``: the trocar relative to the eye centre, world axes;
    the eye's rotation is held over the step)."""
    tip = kin.tip_position(q_next, kin.NO_ERRORS) + rcm_world - eye_center
    tip_eye = tip @ eye_rot
    if math.sqrt(float(tip_eye @ tip_eye)) > retina_radius_m - retina_margin_m:
        return False
    u = kin.tool_axis(q_next)
    w = trocar_eye_world - tip
    depth = -float(w @ u)  # distance from the trocar down the shaft to the tip
    if depth < min_depth_m:
        return False
    perp = w + depth * u
    return math.sqrt(float(perp @ perp)) <= max_rcm_error_m
