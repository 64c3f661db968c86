"""How precise must a learned tool-change policy be? ``python scripts/tool_change_precision.py [--eps E,E,...]
[--episodes N] [--loose] [--json OUT]``.

A learner of ``ToolChangeFeedbackExpert`` (the oracle DAgger queries on ``vitreo/ToolChange-iORBIS-v0``)
errs a little in every command. This script stands in for such a learner with the oracle itself plus a
constant command error: ε (in full-scale units) on each of the seven motion axes, with a sign drawn per
axis and episode (seeded), the clamp command exact, and the stage interlock of ``--safety-filter`` (stage
commands zeroed while the tool is in the eye). A proportional law comes to rest where its command equals
−ε, i.e. ε · v_max · 0.1 s from its target (``APPROACH_TIME_S``), so ε says directly how far short of
every docking and entry pose such a learner stops; the oracle closes the clips and enters the incision only
inside its tolerances there. ``--loose`` widens those tolerances to what the task's physics accepts
(clips closed within 0.4 mm of the seat, inside the 1 mm capture radius; entry with the stage within
0.1 mm of home, a third of the trocar's 0.3 mm bore; joints within 2e-3 rad / 0.2 mm) and inserts with the
inverse kinematics about where the RCM then is (the stage's offset from home added to it; the oracle's own
insertion assumes the stage at home, as its 20 um entry tolerance guarantees), to ask how much a more
tolerant oracle would buy. It changes nothing of the task or its success rule.
"""

from __future__ import annotations

import argparse
import json
import sys

import gymnasium as gym
import numpy as np

import vitreo.envs  # noqa: F401  (registers the environments)
from vitreo.envs import tool_change as tc
from vitreo.policies import tool_change_expert as tce

ENV_ID = "vitreo/ToolChange-iORBIS-v0"
# the --loose tolerances (chosen, see the docstring), as ToolChangeFeedbackExpert's tolerance attributes (the
# oracle `vitreo train dagger` queries, vitreo.policies.tool_change_expert.ToolChangeTolerantOracle, has its own)
LOOSE = {
    "clamp_stage_tol_m": 0.4e-3,
    "clamp_joint_tol": (2e-3, 2e-3, 0.2e-3, 2e-3),
    "corridor_entry_m": 0.4e-3,
    "entry_stage_tol_m": 0.1e-3,
    "entry_joint_tol": 2e-3,
}


class TolerantOracle(tce.ToolChangeFeedbackExpert):
    """The feedback law with the ``LOOSE`` tolerances and its insertion solved about the RCM's actual
    position (the goal as seen from an RCM that moved with the stage is the goal less the stage's offset from
    home)."""

    clamp_stage_tol_m = LOOSE["clamp_stage_tol_m"]
    clamp_joint_tol = LOOSE["clamp_joint_tol"]
    corridor_entry_m = LOOSE["corridor_entry_m"]
    entry_stage_tol_m = LOOSE["entry_stage_tol_m"]
    entry_joint_tol = LOOSE["entry_joint_tol"]

    def _goal_joints(self, s: list[float]) -> tuple[float, float, float]:
        # the goal IK about the stage-shifted RCM, as these figures were measured (DAgger's tolerant oracle
        # follows the measured goal - tip instead); called explicitly so a test can lend it to another class
        s = list(s)
        for i in range(3):
            s[27 + i] -= s[8 + i] - self._home[i] * 1e3  # mm
        return tce.ToolChangeFeedbackExpert._goal_joints(self, s)


def run(eps: float, episodes: int, oracle_class=tce.ToolChangeFeedbackExpert) -> dict:
    """Success, faults and where the failed episodes stopped, for the oracle plus an ε command error."""
    env = gym.make(ENV_ID)
    successes, faults, stopped, tip = 0, {}, {}, []
    try:
        for seed in range(episodes):
            obs, _ = env.reset(seed=seed)
            oracle = oracle_class(env)
            bias = np.random.default_rng(seed).choice([-1.0, 1.0], size=7) * eps
            info: dict = {}
            done = False
            while not done:
                a = oracle.act(obs).copy()
                a[:7] += bias
                if obs[tc.I_INSERTED] > 0.5:
                    a[:3] = 0.0  # the stage interlock (vitreo train dagger --safety-filter on this task)
                obs, _, term, trunc, info = env.step(np.clip(a, -1.0, 1.0).astype(np.float32))
                done = term or trunc
            if info.get("is_success"):
                successes += 1
            else:
                stopped[oracle.phase] = stopped.get(oracle.phase, 0) + 1
            if info.get("fault"):
                faults[info["fault"]] = faults.get(info["fault"], 0) + 1
            tip.append(float(info.get("tip_error_mm", float("nan"))))
    finally:
        env.close()
    return {"eps": eps, "episodes": episodes, "successes": successes, "faults": faults,
            "failed_in_phase": stopped, "final_tip_error_mm_median": float(np.median(tip))}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    p.add_argument("--eps", default="0,0.0003,0.001,0.003,0.01", help="command errors, full-scale units")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--loose", action="store_true", help="the oracle's tolerances widened (see above)")
    p.add_argument("--json", default="", help="write the rows to this JSON file too")
    args = p.parse_args(argv)
    try:
        eps = [float(x) for x in args.eps.split(",")]
    except ValueError:
        p.error(f"--eps takes comma-separated numbers, got {args.eps!r}")
    if args.episodes < 1 or any(not (0.0 <= e < 1.0) for e in eps):
        p.error("--episodes must be >= 1 and every --eps in [0, 1)")
    oracle = TolerantOracle if args.loose else tce.ToolChangeFeedbackExpert
    rows = [run(e, args.episodes, oracle) for e in eps]
    print(f"oracle tolerances: {'loose' if args.loose else 'default'}")
    print("| ε (full scale) | success | failed episodes stopped in | median final tip error [mm] | faults |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['eps']:g} | {r['successes']}/{r['episodes']} | {r['failed_in_phase'] or '-'} | "
              f"{r['final_tip_error_mm_median']:.3f} | {r['faults'] or 'none'} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"loose": args.loose, "rows": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
