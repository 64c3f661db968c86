"""Rerun dashboards of evaluated episodes: ``vitreo eval ... --rerun DIR/run.rrd``.

Entity paths (``ROLE`` is ``policy`` or ``baseline``; units mm in the eye frame, as in the env):

==========================================  ==========================================================
path                                        content
==========================================  ==========================================================
``/ROLE/eye/sclera``                        the eyeball (wireframe ellipsoid, static)
``/ROLE/eye/retina_grid``                   the grid of visible retinal points, coloured by outcome
                                            (green reached, red missed, grey not evaluated)
``/ROLE/eye/trocars``                       the incision points (static)
``/ROLE/scene/target``                      the episode's retinal target
``/ROLE/scene/tool``                        the instrument shaft (line, per step)
``/ROLE/scene/tip_trajectory``              the tip's path so far in the episode
``/ROLE/metrics/{rcm_error_mm, tip_error_mm, scleral_force_mN, reward}``  time series
``/ROLE/actions/a{i}``                      the commanded (normalized) action components
``/ROLE/microscope``                        the microscope image, when the policy sees pixels
``/ROLE/outcome``                           text log: success / fault / time per episode
==========================================  ==========================================================

Timelines: ``episode`` (episode index) and ``frame`` (control steps counted across all episodes). The
blueprint puts the policy and the baseline side by side, each a 3D view above its time series.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

GREEN, RED, GREY = (40, 200, 90), (230, 60, 50), (110, 110, 120)
SHAFT_SHOWN_MM = 15.0  # length of the shaft drawn from the tip back towards the trocar (chosen)


def entity_paths(role: str) -> list[str]:
    """The documented entity paths of one role (for tests and users' scripts)."""
    base = [f"/{role}/eye/sclera", f"/{role}/eye/retina_grid", f"/{role}/eye/trocars", f"/{role}/scene/target",
            f"/{role}/scene/tool", f"/{role}/scene/tip_trajectory", f"/{role}/outcome"]
    return base + [f"/{role}/metrics/{k}" for k in ("rcm_error_mm", "tip_error_mm", "scleral_force_mN", "reward")]


def blueprint(roles: list[str]):
    import rerun.blueprint as rrb

    cols = [rrb.Vertical(rrb.Spatial3DView(origin=f"/{r}", name=f"{r}: eye and tool"),
                         rrb.TimeSeriesView(origin=f"/{r}/metrics", name=f"{r}: RCM, tip, force, reward"),
                         rrb.TimeSeriesView(origin=f"/{r}/actions", name=f"{r}: actions"),
                         row_shares=[3, 2, 1]) for r in roles]
    return rrb.Blueprint(rrb.Horizontal(*cols), collapse_panels=True)


class Recorder:
    """Streams evaluated episodes into one ``.rrd`` file."""

    def __init__(self, path: str | Path, eye, grid_mm: np.ndarray | None, roles: list[str]) -> None:
        import rerun as rr

        self.rr = rr
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.rec = rr.RecordingStream("vitreo_eval")
        self.rec.save(str(self.path), default_blueprint=blueprint(roles))
        self.eye, self.grid = eye, grid_mm
        self.frame = {r: 0 for r in roles}
        for role in roles:
            r_mm = eye.radius_m * 1e3
            self.rec.log(f"/{role}/eye/sclera", rr.Ellipsoids3D(half_sizes=[[r_mm] * 3], colors=[(200, 200, 190)],
                                                                fill_mode="majorwireframe"), static=True)
            self.rec.log(f"/{role}/eye/trocars", rr.Points3D(eye.trocar_positions() * 1e3, radii=0.4,
                                                             colors=[(80, 140, 255)]), static=True)
            if grid_mm is not None:
                self.rec.log(f"/{role}/eye/retina_grid", rr.Points3D(grid_mm, radii=0.15, colors=[GREY]),
                             static=True)

    def episode(self, role: str, index: int, trace: dict, outcome: dict) -> None:
        rr, rec = self.rr, self.rec
        tips = np.asarray(trace["tip_mm"])
        axes = np.asarray(trace["axis"])
        for t in range(len(tips)):
            rec.set_time("episode", sequence=index)
            rec.set_time("frame", sequence=self.frame[role])
            self.frame[role] += 1
            if t == 0:
                rec.log(f"/{role}/scene/target", rr.Points3D([trace["target_mm"]], radii=0.3, colors=[(255, 220, 0)]))
            rec.log(f"/{role}/scene/tool", rr.LineStrips3D([[tips[t] - SHAFT_SHOWN_MM * axes[t], tips[t]]],
                                                           radii=0.3, colors=[(190, 190, 200)]))
            rec.log(f"/{role}/scene/tip_trajectory", rr.LineStrips3D([tips[: t + 1]], radii=0.05,
                                                                     colors=[(255, 140, 0)]))
            for k in ("rcm_error_mm", "tip_error_mm", "scleral_force_mN", "reward"):
                rec.log(f"/{role}/metrics/{k}", rr.Scalars(float(trace[k][t])))
            for i, a in enumerate(trace["action"][t]):
                rec.log(f"/{role}/actions/a{i}", rr.Scalars(float(a)))
            if trace.get("image") is not None:
                rec.log(f"/{role}/microscope", rr.Image(trace["image"][t]))
        text = (f"episode {index} (seed {outcome['seed']}): " +
                ("success" if outcome["success"] else f"fail ({outcome['fault'] or 'time limit'})") +
                f", {outcome['steps']} steps, final tip error {outcome['final_tip_error_mm']:.4f} mm")
        rec.log(f"/{role}/outcome", rr.TextLog(text, level="INFO" if outcome["success"] else "WARN"))

    def colour_grid(self, role: str, reached: list[bool]) -> None:
        if self.grid is None:
            return
        colours = [GREEN if r else RED for r in reached]
        self.rec.log(f"/{role}/eye/retina_grid", self.rr.Points3D(self.grid, radii=0.15, colors=colours),
                     static=True)

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()
