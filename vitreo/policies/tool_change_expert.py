"""Analytic state-machine expert for ``vitreo/ToolChange-iORBIS-v0`` (Chen et al. 2021, section 3.3).

The procedure of section 3.3, as a sequence of phases, each a target for the seven axes (stage X_o,
Y_o, Z_o and joints θ1, θ2, d3, θ4) and a clamp command:

===============  ===========================================================================================
phase            what happens (and when the next phase starts)
===============  ===========================================================================================
``retract``      d3 withdraws the tip along the tool axis, out through the trocar, 2.5 mm beyond the RCM;
                 θ1, θ2 stay, so the RCM holds (next: the task reports the tool outside the eye)
``to_return``    the initial pose θ1 = θ2 = θ4 = 0 while the stage carries the robot to 20 mm before the
                 current instrument's (empty) holder on the shelf
``dock_return``  the stage connects the holders: a straight 20 mm move to the docking position (next: the
                 stage has settled there)
``release``      clamp command −1: the shelf holder takes the instrument (next: the end effector is empty)
``undock``       the stage backs off 20 mm, then goes to 20 mm before the requested instrument's holder
``dock_pick``    connects the holders as above
``grip``         clamp command +1: the end-effector holder takes the requested instrument
``to_entry``     backs off, then the stage returns to its home (the RCM at the trocar) while the joints
                 go to the goal's θ1, θ2 (closed-form IK, eqs. 5-7) with the tip 2.5 mm outside (next:
                 stage and joints settled)
``insert``       d3 advances the tip along the axis through the trocar to the goal; the stage stays
===============  ===========================================================================================

Speeds (Table 4). The expert keeps its own copy of the servo set-points (the actuators integrate the
commanded velocities, so the set-point is the integral of what the expert sent). Each control step it
moves the set-points toward the phase's target along a straight line in the 7-axis space, at the largest
speed at which no axis exceeds Table 4's maximum (48 °/s, 100 °/s, 8.62 mm/s, 45 °/s; 84.03, 84.03,
9.62 mm/s): the slowest axis of a move runs at its limit, the others in proportion. A phase that ends at
a docking or insertion pose waits until the measured positions have settled on the target; via points are
passed as soon as the set-point reaches them. The stage is commanded only while the task reports the tool
outside the eye.

Both experts compute in plain Python floats on 7-element lists (issue #16: a control step's numpy
operations on such short vectors cost more than the arithmetic); the operations and their order are the
numpy formulation's, so the actions are the same (``tests/policies/test_tool_change_expert_actions.py``).
"""

from __future__ import annotations

import math

import numpy as np

from vitreo.robots.iorbis import kinematics as kin
from vitreo.envs import tool_change as tc
from vitreo.spatial import rotate_by_rotvec

# Settling tolerances before a connection, a transfer or the insertion (chosen): 2 um on the stage (10
# times below its own 20 um repeatability, section 4.4) and 2e-5 rad on the joints (0.1 um at the tip 6 mm
# inside); measured velocities below 0.05 mm/s and 1e-3 rad/s.
STAGE_SETTLE_M = 2e-6
JOINT_SETTLE = (2e-5, 2e-5, 2e-6, 2e-5)  # rad, rad, m, rad
STAGE_SPEED_SETTLE_MM_S = 0.05
JOINT_SPEED_SETTLE = 1e-3
CLAMP_HOLD_STEPS = 2  # control steps the clamp command is held before the transfer is checked (chosen)

PHASES = ("retract", "to_return", "dock_return", "release", "undock_return", "to_pick", "dock_pick", "grip",
          "undock_pick", "to_entry", "insert")


class ToolChangeExpert:
    """State-machine expert of the automatic instrument change (state or pixels observations)."""

    name = "analytic"

    def __init__(self, env) -> None:
        base = env.unwrapped
        self.action_mode = base.action_mode
        self.control_dt = base.control_dt
        self.vmax = np.concatenate([base.stage_vmax, base.vmax])  # 7 axes: stage xyz, joints
        self.stage_home = base.stage_home.copy()
        self.shelf = base.shelf_stage_positions.copy()
        self.approach = base.dock_approach.copy()
        self.dock_joints = base.dock_joints.copy()
        self.rcm_world = base.rcm_world.copy()
        self.eye_center = base.eye_center.copy()
        self.tip_speed_max = base.tip_speed_max
        # the same as plain floats (the per-step arithmetic)
        self._vmax = self.vmax.tolist()
        self._dock = [np.concatenate([h, self.dock_joints]).tolist() for h in self.shelf]
        self._predock = [np.concatenate([h + self.approach, self.dock_joints]).tolist() for h in self.shelf]
        self._home = self.stage_home.tolist()
        self._dock_d3 = float(self.dock_joints[2])
        self._eye_center, self._rcm = self.eye_center.tolist(), self.rcm_world.tolist()
        self.reset()

    # DAgger asks an expert for its action at states the learner visited. This one cannot answer there: its
    # phase, via points and servo set-points are the integral of its own past commands (the set-point is not
    # in the observation, and a phase such as "release" or "dock_pick" is not a function of the state), so
    # its action at a state another policy drove to would follow a procedure that state never went through.
    stateless = False
    stateless_reason = ("the tool-change expert is a state machine (its phase and servo set-points integrate "
                        "its own past commands, which the observation does not hold), so it cannot be queried "
                        "at a state the learner visited")

    def reset(self, seed: int | None = None) -> None:
        """Start a new change; ``seed`` is accepted for the policy interface (the expert is deterministic)."""
        self.phase = "retract"
        self._sp: np.ndarray | None = None
        self._hold = 0
        self._waypoints: list[tuple[np.ndarray, bool]] = []
        self.phase_log: list[tuple[str, int]] = []
        self._t = 0

    # -------------------------------------------------------------- helpers
    @staticmethod
    def _state(observation) -> list[float]:
        s = observation["state"] if isinstance(observation, dict) else observation
        return np.asarray(s, dtype=float).tolist()

    @staticmethod
    def _parse(s: list[float]):
        """7-axis positions (SI) and velocities (mm/s, rad/s; d3 mm/s), held / requested instrument, inserted."""
        pos = [s[8] * 1e-3, s[9] * 1e-3, s[10] * 1e-3, s[0], s[1], s[2] * 1e-3, s[3]]
        vel = [s[11], s[12], s[13], s[4], s[5], s[6], s[7]]
        holds, requested = s[14:17], s[17:20]
        held = holds.index(max(holds)) if max(holds) > 0.5 else -1  # the first largest, as np.argmax
        req = requested.index(max(requested))
        inserted = s[tc.I_INSERTED] > 0.5
        return pos, vel, held, req, inserted

    def _goal_joints(self, s: list[float]) -> tuple[float, float, float]:
        ec, rcm = self._eye_center, self._rcm
        return kin.inverse_kinematics_scalar(*(s[27 + i] * 1e-3 + ec[i] - rcm[i] for i in range(3)))

    def _settled(self, pos, vel, target) -> bool:
        for i in range(7):
            if abs(pos[i] - target[i]) > (STAGE_SETTLE_M if i < 3 else JOINT_SETTLE[i - 3]):
                return False
        return all(abs(vel[i]) < (STAGE_SPEED_SETTLE_MM_S if i < 3 else JOINT_SPEED_SETTLE) for i in range(7))

    def _enter(self, phase: str, waypoints) -> None:
        """Start ``phase`` with its targets: (7-axis target, wait until settled there)."""
        self.phase = phase
        self._waypoints = [(list(target), settle) for target, settle in waypoints]
        self._hold = 0
        self.phase_log.append((phase, self._t))

    def _move(self, pos, vel) -> tuple[list[float], bool]:
        """Velocity (7 axes, SI) toward the current waypoint; True when the last waypoint is reached."""
        dt, vmax = self.control_dt, self._vmax
        while self._waypoints:
            target, settle = self._waypoints[0]
            sp = self._sp
            delta = [target[i] - sp[i] for i in range(7)]
            t_need = max(abs(delta[i]) / vmax[i] for i in range(7))
            if t_need > 1e-12:
                t = max(t_need, dt)
                v = [x / t for x in delta]
                self._sp = [sp[i] + v[i] * dt for i in range(7)]
                return v, False
            if settle and not self._settled(pos, vel, target):
                return [0.0] * 7, False
            self._waypoints.pop(0)
        return [0.0] * 7, True

    # -------------------------------------------------------------- policy
    def act(self, observation) -> np.ndarray:
        s = self._state(observation)
        pos, vel, held, req, inserted = self._parse(s)
        if self._sp is None:
            self._sp = list(pos)
            start = held
            self._start = start
            retract = list(pos)
            retract[5] = self._dock_d3
            self._enter("retract", [(retract, False)])
        clamp = 0.0
        v, done = self._move(pos, vel)
        ph = self.phase
        if ph == "retract" and done and not inserted:
            self._to_holder("to_return", self._start, pos)
        elif ph == "to_return" and done:
            self._enter("dock_return", [(self._dock_target(self._start), True)])
        elif ph == "dock_return" and done:
            self._enter("release", [])
        elif ph == "release":
            clamp = -1.0
            self._hold += 1
            if held < 0 and self._hold >= CLAMP_HOLD_STEPS:
                self._enter("undock_return", [(self._predock_target(self._start), False)])
        elif ph == "undock_return" and done:
            self._to_holder("to_pick", req, pos)
        elif ph == "to_pick" and done:
            self._enter("dock_pick", [(self._dock_target(req), True)])
        elif ph == "dock_pick" and done:
            self._enter("grip", [])
        elif ph == "grip":
            clamp = 1.0
            self._hold += 1
            if held == req and self._hold >= CLAMP_HOLD_STEPS:
                self._enter("undock_pick", [(self._predock_target(req), False)])
        elif ph == "undock_pick" and done:
            q = self._goal_joints(s)
            self._enter("to_entry", [([*self._home, q[0], q[1], self._dock_d3, 0.0], True)])
        elif ph == "to_entry" and done:
            q = self._goal_joints(s)
            self._enter("insert", [([*self._home, q[0], q[1], q[2], 0.0], False)])
        self._t += 1
        if inserted and self.phase not in ("to_entry", "insert"):
            v[0] = v[1] = v[2] = 0.0  # never move the stage with the tool in the eye
        return self._action(v, clamp, s)

    def _dock_target(self, holder: int) -> list[float]:
        return self._dock[holder]

    def _predock_target(self, holder: int) -> list[float]:
        return self._predock[holder]

    def _to_holder(self, phase: str, holder: int, pos) -> None:
        self._enter(phase, [(self._predock_target(holder), False)])

    def _command(self, v: list[float], clamp: float, s: list[float]) -> tuple[np.ndarray, float]:
        """The action of the 7-axis velocity ``v`` (SI) and clamp command, and the factor its motion part was
        divided by to fit the action box (1: it fitted)."""
        vmax = self._vmax
        if self.action_mode == "joint":
            a = [v[i] / vmax[i] for i in range(7)]
        else:
            a = [v[0] / vmax[0], v[1] / vmax[1], v[2] / vmax[2]]
            v_world = kin.jacobian(np.array([s[0], s[1], s[2] * 1e-3])) @ np.array(v[3:6])
            rv = np.array(s[36:39])
            tip = np.array(rotate_by_rotvec(rv, v_world, inverse=True)) / self.tip_speed_max
            a += [*tip.tolist(), v[6] / vmax[6]]
        n = max(abs(x) for x in a)
        if n > 1.0 + 1e-9:
            a = [x / n for x in a]
        else:
            n = 1.0
        a.append(clamp)
        return np.array([min(1.0, max(-1.0, x)) for x in a], dtype=np.float32), n

    def _action(self, v: list[float], clamp: float, s) -> np.ndarray:
        a, n = self._command(v, clamp, s)
        if n > 1.0:  # keep the set-point copy honest when the action had to be scaled (tip mode)
            f, dt = 1.0 - 1.0 / n, self.control_dt
            self._sp = [self._sp[i] - v[i] * dt * f for i in range(7)]
        return a


# ---------------------------------------------------------------------------------------------------------
# The same procedure as a feedback law of the observation (the oracle DAgger queries)
# ---------------------------------------------------------------------------------------------------------

# Time constant of the final approach (chosen): 5 control steps, five times the servos' lag (2 / omega =
# 20 ms at vitreo.robots.iorbis.model.SERVO_OMEGA_RAD_S); measured, at 3 steps the stage overshot the
# holders' seats by over 1 mm. The commanded velocity is
# (target - position) / max(T, the time the slowest axis needs at Table 4's speed): a move runs at the
# speed limits along a straight line until it is within T of the target, then decays. The law reads no
# velocity: DAgger's learner does not see them (DAggerConfig.drop_velocities), and an oracle whose labels
# depend on what the learner cannot see gives it labels it cannot fit.
APPROACH_TIME_S = 0.1
# Where the holders' clips are closed (chosen): the stage within 0.05 mm of the docking position (20 times
# inside the 1 mm capture radius of the task, vitreo.envs.tool_change.CAPTURE_RADIUS_M) and the joints
# within 1e-4 rad / 0.01 mm of the docking pose (the approach is then slower than 1 mm/s). Looser than the
# state machine's 2 um settle: a feedback law cannot wait for a settle it does not remember having started.
CLAMP_STAGE_TOL_M = 0.05e-3
CLAMP_JOINT_TOL = (1e-4, 1e-4, 1e-5, 1e-4)  # rad, rad, m, rad
# The approach corridor of a holder (chosen): the straight 20 mm docking move, 1 mm wide (the capture
# radius) and entered within 0.05 mm of its start; the zone that must be left along the corridor before a
# lateral move: 5 mm wide (the holders are 30 mm apart) up to 1 mm before the corridor's start.
CORRIDOR_RADIUS_M = 1.0e-3
CORRIDOR_ENTRY_M = 0.05e-3
ZONE_RADIUS_M = 5.0e-3
ZONE_EXIT_M = 1.0e-3
# Near the trocar (chosen): with the stage within 1 mm of home, the tip is first withdrawn to the docking
# depth (2.5 mm out of the incision, 0.05 mm tolerance) before any other axis moves.
NEAR_HOME_M = 1.0e-3
RETRACTED_TOL_M = 0.05e-3
# Entering the incision (chosen): the insertion runs while the stage is within 20 um of home and theta1,
# theta2, theta4 within 2e-4 rad of the entry pose (the trocar's bore is 0.3 mm, vitreo.envs.tool_change.
# TROCAR_ENTRY_RADIUS_M); outside, the tool goes back to the entry pose first. One bound, not the state
# machine's 2 um settle then a looser one: without memory the two would flip the label at the tighter one.
ENTRY_STAGE_TOL_M = 20e-6
ENTRY_JOINT_TOL = 2e-4


class ToolChangeFeedbackExpert(ToolChangeExpert):
    """The instrument change of :class:`ToolChangeExpert` as a feedback law of the observation alone.

    The procedure, the poses and the speed limits are the state machine's; what differs is that nothing is
    remembered. The phase follows from what the observation holds — which instrument is on the end effector
    and which is requested, whether the tool is in the eye, where the stage and the joints are — and every
    command is a proportional move from the *measured* position toward the phase's target (Table 4's speeds
    as limits, straight lines in the 7-axis space; no velocity is read). So DAgger can ask it for
    its action at any state a learner drove to, and the answer is the way on from there:

    ==========================================  ===========================================================
    observation                                 command
    ==========================================  ===========================================================
    wrong instrument held, tool in the eye or   withdraw the tip to the docking depth (d3 only)
    stage at home with the tip not withdrawn
    wrong instrument held                       to its own holder: the corridor's start, then along the
                                                corridor to the seat (beside it: back onto its line);
                                                there (settled), clamp −1
    nothing held                                out of a holder's zone along its corridor, then to the
                                                requested instrument's holder as above; clamp +1 there
    requested instrument held, outside          out of the holder's zone, then to the entry pose (stage home,
                                                θ1, θ2 from the goal's IK, tip 2.5 mm out); once there,
                                                d3 toward the goal
    requested instrument held, in the eye       joints toward the goal's IK; the stage never moves
    ==========================================  ===========================================================

    Rollouts take longer than the state machine's (each stop decays over a few tenths of a second instead of
    ending on a set-point), well inside the episode's 15 s.
    """

    stateless = True
    stateless_reason = ""
    # where the clips are closed, the corridor is entered and the incision is entered (the module's constants;
    # ToolChangeTolerantOracle widens them)
    clamp_stage_tol_m = CLAMP_STAGE_TOL_M
    clamp_joint_tol = CLAMP_JOINT_TOL
    corridor_entry_m = CORRIDOR_ENTRY_M
    entry_stage_tol_m = ENTRY_STAGE_TOL_M
    entry_joint_tol = ENTRY_JOINT_TOL

    def __init__(self, env) -> None:
        super().__init__(env)
        self._length = float(np.linalg.norm(self.approach))  # the docking corridor, seat to start
        self._u = self.approach / self._length
        self._u_list, self._shelf = self._u.tolist(), self.shelf.tolist()
        self._clamp_tol = [self.clamp_stage_tol_m] * 3 + list(self.clamp_joint_tol)

    def reset(self, seed: int | None = None) -> None:
        """Nothing to reset: the expert is a function of the observation (``seed`` is for the interface)."""
        self.phase = "retract"

    def _corridor(self, stage, holder: int) -> tuple[float, float]:
        """(distance along the docking corridor from the seat toward its start, distance off its line)."""
        h, u = self._shelf[holder], self._u_list
        r0, r1, r2 = stage[0] - h[0], stage[1] - h[1], stage[2] - h[2]
        along = r0 * u[0] + r1 * u[1] + r2 * u[2]
        o0, o1, o2 = r0 - along * u[0], r1 - along * u[1], r2 - along * u[2]
        return along, math.sqrt(o0 * o0 + o1 * o1 + o2 * o2)

    def _in_zone(self, stage: np.ndarray, holder: int) -> bool:
        along, off = self._corridor(stage, holder)
        return off < ZONE_RADIUS_M and -ZONE_RADIUS_M < along < self._length - ZONE_EXIT_M

    def _in_corridor(self, stage: np.ndarray, holder: int) -> bool:
        along, off = self._corridor(stage, holder)
        return off < CORRIDOR_RADIUS_M and -CORRIDOR_RADIUS_M < along < self._length + self.corridor_entry_m

    def _toward(self, pos, target) -> list[float]:
        """Velocity (7 axes, SI) of the proportional move toward ``target`` along a straight line."""
        vmax = self._vmax
        delta = [target[i] - pos[i] for i in range(7)]
        t = max(max(abs(delta[i]) / vmax[i] for i in range(7)), APPROACH_TIME_S)
        return [x / t for x in delta]

    def _at_dock(self, pos, holder: int) -> bool:
        dock, tol = self._dock[holder], self._clamp_tol
        return all(abs(pos[i] - dock[i]) <= tol[i] for i in range(7))

    def _to_holder_law(self, pos, holder: int, clamp_cmd: float) -> tuple[np.ndarray, float, str]:
        """Dock at ``holder`` (and close the clips there with ``clamp_cmd``), leaving other zones first."""
        stage = pos[:3]
        if self._in_corridor(stage, holder):
            v = self._toward(pos, self._dock_target(holder))
            if self._at_dock(pos, holder):
                return v, clamp_cmd, "release" if clamp_cmd < 0 else "grip"
            return v, 0.0, "dock"
        along, off = self._corridor(stage, holder)
        if off < ZONE_RADIUS_M and -CORRIDOR_RADIUS_M < along < self._length + self.corridor_entry_m:
            # beside the corridor (a learner drifted off it): straight back onto its line, where it stands
            h, u = self._shelf[holder], self._u_list
            line = [h[0] + along * u[0], h[1] + along * u[1], h[2] + along * u[2]]
            return self._toward(pos, [*line, *self._dock[holder][3:]]), 0.0, "align"
        for k in range(len(self.shelf)):
            if k != holder and self._in_zone(stage, k):
                return self._toward(pos, self._predock_target(k)), 0.0, "undock"
        return self._toward(pos, self._predock_target(holder)), 0.0, "to_holder"

    def act(self, observation) -> np.ndarray:
        s = self._state(observation)
        pos, _, held, req, inserted = self._parse(s)  # the velocities are not used
        stage = pos[:3]
        home = self._home
        d0, d1, d2 = stage[0] - home[0], stage[1] - home[1], stage[2] - home[2]
        near_home = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2) < NEAR_HOME_M
        retracted = pos[5] >= self._dock_d3 - RETRACTED_TOL_M
        clamp = 0.0
        if held != req:
            if inserted or (near_home and not retracted):
                target = list(pos)            # hold every axis where it is ...
                target[5] = self._dock_d3     # ... and withdraw the tip
                v, phase = self._toward(pos, target), "retract"
                v[0] = v[1] = v[2] = 0.0
            elif held >= 0:
                v, clamp, phase = self._to_holder_law(pos, held, -1.0)
            else:
                v, clamp, phase = self._to_holder_law(pos, req, +1.0)
        else:
            q = self._goal_joints(s)
            entry = [*home, q[0], q[1], self._dock_d3, 0.0]
            final = [*home, q[0], q[1], q[2], 0.0]
            zones = [k for k in range(len(self._shelf)) if self._in_zone(stage, k)]
            if inserted:
                v, phase = self._toward(pos, final), "insert"
                v[0] = v[1] = v[2] = 0.0  # never move the stage with the tool in the eye
            elif zones:
                v, phase = self._toward(pos, self._predock_target(zones[0])), "undock"
            else:
                err = [abs(pos[i] - entry[i]) for i in range(7)]
                ang = max(err[3], err[4], err[6])
                if max(err[:3]) <= self.entry_stage_tol_m and ang <= self.entry_joint_tol:
                    v, phase = self._toward(pos, final), "insert"
                else:
                    v, phase = self._toward(pos, entry), "to_entry"
        self.phase = phase
        return self._command(v, clamp, s)[0]


# The tolerant oracle's tolerances (chosen from the task's physics, vitreo.envs.tool_change, rather than from
# the feedback law's own precision). Clips closed with the stage within 0.4 mm of the docking position (0.4 of
# the 1 mm capture radius, CAPTURE_RADIUS_M; within 0.2 mm HOLD_TOLERANCE_M once the weld has pulled the
# coupler into its seat) and the joints within 2e-3 rad / 0.2 mm of the docking pose (0.2 mm at the
# coupler, 100 mm from the tip); the corridor entered within 0.4 mm of its start. The incision entered with
# the stage within 0.15 mm of home (half the trocar's 0.3 mm bore, TROCAR_ENTRY_RADIUS_M: a stage offset
# moves the tool axis by as much at the incision, whatever the joints) and theta1, theta2, theta4 within
# 0.02 rad of the entry pose (about the RCM the tool turns about the incision, so the angles do not move the
# point of entry; the insertion then corrects them, 0.12 mm at the 6 mm deep tip at most).
TOLERANT_CLAMP_STAGE_TOL_M = 0.4e-3
TOLERANT_CLAMP_JOINT_TOL = (2e-3, 2e-3, 0.2e-3, 2e-3)  # rad, rad, m, rad
TOLERANT_CORRIDOR_ENTRY_M = 0.4e-3
TOLERANT_ENTRY_STAGE_TOL_M = 0.15e-3
TOLERANT_ENTRY_JOINT_TOL = 0.02


class ToolChangeTolerantOracle(ToolChangeFeedbackExpert):
    """:class:`ToolChangeFeedbackExpert` with the tolerances the task's physics accepts (the
    ``TOLERANT_*`` constants): the oracle ``vitreo train dagger`` queries on the tool change.

    A learner comes to rest a little short of every docking and entry pose (its command error divided by the
    law's gain: ``scripts/tool_change_precision.py``); the feedback law's own tolerances (0.05 mm, 1e-4 rad)
    are tighter than a learner gets, so its labels there say "go on" to a learner already inside the
    capture radius, and it never learns to close the clips (README, issue #14). This oracle closes them
    wherever the holders would take the instrument with a margin, and enters the incision wherever the tool
    passes inside the trocar's bore. Since the stage may then stand up to 0.15 mm from home and the eye turns
    as the tool drags it, the insertion's target follows the measured goal - tip (:meth:`_goal_joints`).
    On its own, from the task's start states, it changes the instrument as the feedback law does
    (tests/policies/test_tool_change_feedback_expert.py).
    """

    clamp_stage_tol_m = TOLERANT_CLAMP_STAGE_TOL_M
    clamp_joint_tol = TOLERANT_CLAMP_JOINT_TOL
    corridor_entry_m = TOLERANT_CORRIDOR_ENTRY_M
    entry_stage_tol_m = TOLERANT_ENTRY_STAGE_TOL_M
    entry_joint_tol = TOLERANT_ENTRY_JOINT_TOL

    def _goal_joints(self, s: list[float]) -> tuple[float, float, float]:
        """The joints that put the tip on the goal, from the measured goal - tip: the nominal tip plus that
        error (eye frame to world axes by the eye's rotation) through the closed-form IK (eqs. 5-7), as the
        reach expert does. The feedback law's goal IK about the trocar at rest is off by what the stage's
        offset and the eye's turn move: taking over from 8 learners' states inside the eye (the stage 0.01-0.05
        mm off home, the eye turned 0.3-0.7 deg), with that IK about the stage-shifted RCM it came to rest
        0.055-0.087 mm from the goal on 7, outside the 0.05 mm success bound; with this target it succeeded
        on all 8 (final tip error 0.007-0.010 mm)."""
        px, py, pz = kin.tip_position_nominal(s[0], s[1], s[2] * 1e-3)
        gx, gy, gz = rotate_by_rotvec(s[36:39], (s[30] * 1e-3, s[31] * 1e-3, s[32] * 1e-3))
        return kin.inverse_kinematics_scalar(px + gx, py + gy, pz + gz)
