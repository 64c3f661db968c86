"""Rerun dashboards of evaluated episodes (``vitreo eval ... --rerun DIR/run.rrd``) and of datasets
(``vitreo dataset view DIR``): one recording, one blueprint, laid out for a surgical-robotics reader.

Layout (the default blueprint, top-level tabs):

- **summary**: the per-episode outcome table (success / fault kind / time limit, time to target) for
  every role side by side, the summary figure (RCM-error distribution per role as box plots on a log axis
  and as histograms on common bins, with the 0.05 mm target and the 1 mm fault line, time to target per
  episode, outcome strip) and the coverage map image;
- **episode K (seed S)**, one tab per recorded episode: one column per role (policy | baseline), each a
  3D view of the eye (turned by its rotation) with the tool(s), incision(s) and target, the microscope
  image with the target and tip marked, and one time-series panel per quantity — RCM error [mm] (0.05 mm
  target and 1 mm fault drawn), scleral force [mN] (fault limit drawn), tip error [mm] (success
  threshold drawn), eye rotation [deg], the tool change's instrument panel — then tabs with the named
  actions, the reward and the named state entries grouped by unit. Every panel title starts with the
  role's policy name; the y ranges of a quantity are the same in both columns.

Timelines: ``sim_time`` (simulated seconds from the episode's start; the default), ``step`` (control
step in the episode) and ``episode`` (episode index). Each episode lives under its own entity path, so
the plots of episode K are never mixed with another's, and the tab of episode K shows the policy's and
the baseline's episode K side by side.

Entity paths (``ROLE`` ``policy`` | ``baseline`` | ``demonstration``; ``EP`` ``episode_007``; mm in
the eye-centred, world-aligned frame):

=================================================  ======================================================
path                                               content
=================================================  ======================================================
``/ROLE/EP/eye``                                   the eye's rotation (``Transform3D`` per step); under it,
                                                   in the eye frame: ``sclera``, ``trocars``, ``target``,
                                                   ``retina_grid`` (coloured by the role's outcomes)
``/ROLE/EP/scene/tool{i}``                         instrument ``i``: shaft (15 mm) and, for the two-arm
                                                   robot, the bent tube to the tip (per step)
``/ROLE/EP/scene/tip_trajectory``                  the tip's path so far
``/ROLE/EP/scene/{shelf,instruments,clamp_events}``  tool change: holders, the three instruments, clamps
``/ROLE/EP/microscope/{image,target,tip}``         the microscope image (10 Hz) with target and tip marked
``/ROLE/EP/plots/PANEL/SERIES``                    time series: ``rcm_error``, ``scleral_force``,
                                                   ``tip_error``, ``eye_rotation``, ``instrument``,
                                                   ``reward``; limit lines are series named ``limit_*``
``/ROLE/EP/actions/NAME``                          the commanded action, by the env's ``ACTION_NAMES``
``/ROLE/EP/state/UNIT/LABEL``                      the state vector, by the env's ``STATE_LABELS``
``/ROLE/EP/outcome``                               text log: outcome, clamp events
``/summary/{outcomes,figure,coverage_map}``        the summary tab
=================================================  ======================================================
"""

from __future__ import annotations

import io
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vitreo.envs import base as common
from vitreo.envs.base import MicroscopeRenderer
from vitreo.eye import EYE_ROTATION_LIMIT_RAD, visible_target_grid

GREEN, RED, GREY = (40, 200, 90), (230, 60, 50), (110, 110, 120)
SHAFT_SHOWN_MM = 15.0  # length of the shaft drawn from the tool body back towards the trocar (chosen)
RCM_TARGET_MM = 0.05  # the project's RCM-error target (README, issues #5 and #8)
IMAGE_SIZE = 256  # microscope image of the recording [px] (the models' off-screen buffer is 256)
IMAGE_EVERY = 5  # steps between microscope images (10 Hz at 50 Hz control; chosen for file size)
TRAJECTORY_EVERY = 5  # steps between updates of the drawn tip path
# Colours used only for the RCM-error series and its target line (the browser test looks for them).
RCM_COLOURS = ((255, 0, 200), (0, 200, 255))  # tool 1 (magenta), tool 2 (cyan)
TARGET_COLOUR, FAULT_COLOUR = (60, 220, 60), (255, 60, 40)
TOOL_COLOURS = ((80, 80, 90), (30, 120, 255))  # tool 1 dark grey, tool 2 blue (readable on light and dark)
ROLE_COLOURS = {"policy": (255, 150, 0), "baseline": (90, 160, 255), "demonstration": (180, 120, 255)}


# ----------------------------------------------------------------------------- what an env tells us
@dataclass
class EnvMeta:
    """What the dashboard needs to know about an environment (read from the env object)."""

    env_id: str
    state_labels: list[str]
    action_names: list[str]
    control_dt: float
    eye_radius_mm: float
    trocars_mm: list[list[float]]
    rcm_fault_mm: float
    force_fault_mN: float
    tip_success_mm: float | None  # None when success is not a tip position (eye rotation)
    rotation_success_deg: float | None
    eye_rotation_stop_deg: float
    tool_change: bool
    shelf_mm: list[list[float]] = field(default_factory=list)  # holder seats, eye-centred world frame
    grid_mm: list[list[float]] | None = None


def _env_module_constant(base, name: str, default=None):
    return getattr(sys.modules.get(type(base).__module__), name, default)


def env_meta(env, env_id: str) -> EnvMeta:
    """The :class:`EnvMeta` of a made (and reset or not) environment."""
    base = env.unwrapped
    m, d = base.model, base.data
    rot_success = _env_module_constant(base, "SUCCESS_ROTATION_ERROR_DEG") if hasattr(base, "eye_goal_rot") else None
    shelf = []
    tool_change = hasattr(base, "holder_of")
    if tool_change:
        import mujoco

        mujoco.mj_forward(m, d)
        eye_c = d.xpos[m.body("eye").id]
        k = 0
        while True:
            try:
                sid = m.site(f"holder{k}_seat").id
            except KeyError:
                break
            shelf.append(((d.site_xpos[sid] - eye_c) * 1e3).tolist())
            k += 1
    grid = None
    if getattr(base, "GRID_TARGETS", True):
        grid = (visible_target_grid(base.eye) * 1e3).tolist()
    names = list(base.ACTION_NAMES[base.action_mode])
    return EnvMeta(env_id=env_id, state_labels=list(base.STATE_LABELS), action_names=names,
                   control_dt=float(base.control_dt), eye_radius_mm=base.eye.radius_m * 1e3,
                   trocars_mm=(base.eye.trocar_positions() * 1e3).tolist(), rcm_fault_mm=common.RCM_ERROR_LIMIT_MM,
                   force_fault_mN=common.SCLERAL_FORCE_LIMIT_MN,
                   tip_success_mm=None if rot_success else _env_module_constant(base, "SUCCESS_TIP_ERROR_MM"),
                   rotation_success_deg=rot_success, eye_rotation_stop_deg=math.degrees(
                       getattr(base.eye, "rotation_limit_rad", EYE_ROTATION_LIMIT_RAD)),
                   tool_change=tool_change, shelf_mm=shelf, grid_mm=grid)


def policy_label(spec: str | None) -> str:
    """A short name for a ``--policy`` argument: "analytic expert", or "ALGO (folder)" for a run folder."""
    if spec is None:
        return "none"
    if spec == "analytic":
        return "analytic expert"
    import json

    p = Path(spec)
    algo = None
    for cfg in (p / "config.json", p.parent / "config.json"):
        try:
            c = json.loads(cfg.read_text())
            kind = c.get("kind")
            algo = c.get("algo") or c.get("policy") or (kind.removesuffix("Config").lower()
                                                         if isinstance(kind, str) else None)
            break
        except (OSError, ValueError, AttributeError):
            continue
    name = "/".join(p.parts[-2:]) if len(p.parts) > 1 else p.name
    return f"{algo} ({name})" if isinstance(algo, str) and algo != spec else name


# ----------------------------------------------------------------------------- tracing an episode
def _project(points_w: np.ndarray, cam_pos: np.ndarray, cam_mat: np.ndarray, fovy_deg: float, size: int):
    """Pixel coordinates (u right, v down) of world points in a MuJoCo camera image of ``size``²; NaN
    behind the camera. The camera looks along its -z axis with +y up."""
    f = 0.5 * size / math.tan(math.radians(fovy_deg) / 2.0)
    pc = (np.atleast_2d(points_w) - cam_pos) @ cam_mat  # camera coordinates (columns of cam_mat: its axes)
    depth = -pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = 0.5 * size + f * pc[:, 0] / depth
        v = 0.5 * size - f * pc[:, 1] / depth
    uv = np.stack([u, v], axis=1)
    uv[depth <= 0] = np.nan
    return uv


def _jpeg(img: np.ndarray, quality: int = 85) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(img)).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


class Tracer:
    """Per-step data of one episode for its dashboard (a picklable dict from :meth:`finish`).

    Reads the environment as it is after each step: every numeric ``info`` entry, the state vector, the
    tools (shaft axis, cannula end, tip; both arms of the two-arm robot), the eye's rotation, the tool
    change's instruments and holders, and every ``IMAGE_EVERY`` steps the microscope image rendered at
    ``IMAGE_SIZE`` (whatever the policy observes) with the pixel positions of the target and the tip."""

    def __init__(self, env, image_every: int = IMAGE_EVERY, image_size: int = IMAGE_SIZE) -> None:
        import mujoco

        self.base = b = env.unwrapped
        m = b.model
        self.image_every = image_every
        self.size = min(image_size, m.vis.global_.offwidth, m.vis.global_.offheight)
        self._renderer = None
        self._cam = m.camera("microscope").id
        self._eye_body = m.body("eye").id
        self._target_site = m.site("target").id
        self._tools = list(getattr(b, "_tool_bodies", [b._tool_body]))
        tips = getattr(b, "_tip_sites", None)
        self._tip_sites = list(tips) if tips is not None else None
        self._inst = []
        k = 0
        while hasattr(b, "holder_of"):
            try:
                self._inst.append((m.site(f"instrument{k}_tip").id, m.site(f"instrument{k}_coupler").id))
            except KeyError:
                break
            k += 1
        self._mj = mujoco
        self.t = {"t_s": [], "step": [], "info": {}, "action": [], "state": [], "eye_rot": [], "tools": [],
                  "tip_mm": [], "instruments": [], "holder_of": [], "images": []}

    def _eye(self):
        d = self.base.data
        return d.xpos[self._eye_body].copy(), d.xmat[self._eye_body].reshape(3, 3).copy()

    def start(self) -> None:
        """After ``reset``: the episode's target."""
        self.t["target_mm"] = (np.asarray(self.base.target_eye, dtype=float) * 1e3).tolist()
        self.t["task"] = getattr(self.base, "task_string", None)

    def step(self, obs, action, info: dict, reward: float) -> None:
        b, d, tr = self.base, self.base.data, self.t
        n = len(tr["t_s"])
        tr["t_s"].append((n + 1) * float(b.control_dt))
        tr["step"].append(n + 1)
        vals = {k: float(v) for k, v in info.items()
                if isinstance(v, (bool, int, float, np.floating, np.integer)) and not isinstance(v, str)}
        vals["reward"] = float(reward)
        for k, v in vals.items():
            tr["info"].setdefault(k, [float("nan")] * n).append(v)
        for series in tr["info"].values():  # keys this step lacks
            if len(series) < n + 1:
                series.append(float("nan"))
        tr["action"].append(np.asarray(action, dtype=float).ravel().tolist())
        state = obs["state"] if isinstance(obs, dict) else obs
        tr["state"].append(np.asarray(state, dtype=float).ravel().tolist())
        eye_c, eye_r = self._eye()
        tr["eye_rot"].append(eye_r.ravel().tolist())
        tools = []
        for i, body in enumerate(self._tools):
            axis = d.xmat[body][2::3]
            end = d.xpos[body] - eye_c
            if self._tip_sites is not None:
                tip = d.site_xpos[self._tip_sites[i]] - eye_c
            elif i == 0:
                tip = eye_r @ np.asarray(b._tip_eye)
            else:
                tip = end
            tools.append(np.concatenate([end, axis * 1.0, tip]) * np.array([1e3] * 3 + [1.0] * 3 + [1e3] * 3))
        tr["tools"].append(np.asarray(tools).tolist())
        tr["tip_mm"].append((np.asarray(b._tip_eye) * 1e3).tolist())  # eye frame, as in the env
        if self._inst:
            tr["instruments"].append([((d.site_xpos[a] - eye_c) * 1e3).tolist() + ((d.site_xpos[c] - eye_c) * 1e3)
                                      .tolist() for a, c in self._inst])
            tr["holder_of"].append(list(b.holder_of))
        if n % self.image_every == 0:
            self._image(n)

    def _image(self, n: int) -> None:
        b, d = self.base, self.base.data
        if self._renderer is None:
            self._renderer = MicroscopeRenderer(b.model, self.size)
        img = self._renderer.render(d)
        pts = np.array([d.site_xpos[self._target_site],
                        (d.site_xpos[self._tip_sites[0]] if self._tip_sites is not None
                         else d.xpos[self._eye_body] + d.xmat[self._eye_body].reshape(3, 3) @ np.asarray(b._tip_eye))])
        uv = _project(pts, d.cam_xpos[self._cam], d.cam_xmat[self._cam].reshape(3, 3),
                      float(b.model.cam_fovy[self._cam]), self.size)
        self.t["images"].append({"step_index": n, "jpeg": _jpeg(img), "target_px": uv[0].tolist(),
                                 "tip_px": uv[1].tolist(), "size": self.size})

    def finish(self) -> dict:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        return self.t


# ----------------------------------------------------------------------------- the recording
@dataclass
class RoleRun:
    """One role's episodes: ``traced`` are ``(index, trace, summary)`` for the episode tabs, ``summaries``
    every evaluated episode's ``EpisodeRecord.summary()`` (for the summary tab), ``rcm_steps_mm`` the
    per-step RCM errors of all episodes (tool inside), ``reached`` the grid outcome per target or None."""

    role: str
    label: str
    traced: list
    summaries: list[dict]
    rcm_steps_mm: list[float]
    reached: list[bool] | None = None


def _ep(index: int) -> str:
    return f"episode_{index:03d}"


def _unit_of(label: str) -> str:
    for suffix, unit in (("_rad_s", "rad/s"), ("_mm_s", "mm/s"), ("_rad", "rad"), ("_mm", "mm"), ("_deg", "deg")):
        if label.endswith(suffix):
            return unit
    return "flag"


def _unit_slug(unit: str) -> str:
    return unit.replace("/", "_per_")


def outcome_text(s: dict) -> str:
    if s.get("success"):
        t = s.get("time_to_target_s")
        return f"success in {t:.2f} s" if t is not None else "success"
    return f"fault: {s['fault']}" if s.get("fault") else "time limit"


def series_values(tr: dict, key: str) -> np.ndarray:
    """The per-step values of info ``key``; RCM errors are NaN (a gap) while the tool is outside the eye
    (``trocar_depth_mm`` <= 0: there is no incision to hold, as in the metrics)."""
    v = np.asarray(tr["info"].get(key, []), dtype=float)
    depth = tr["info"].get("trocar_depth_mm")
    if key.startswith("rcm_error") and depth is not None and len(depth) == len(v):
        v = np.where(np.asarray(depth, dtype=float) <= 0.0, np.nan, v)
    return v


def _panels(meta: EnvMeta, traces: list[dict]) -> list[dict]:
    """The time-series panels of an episode tab: id, title (without the policy name), series
    ``(name, info key, colour)``, limit lines ``(name, value, colour)`` and the y range."""
    info0 = traces[0]["info"] if traces else {}
    two = "rcm_error_arm1_mm" in info0

    def top(keys, floor, fault=None):
        vals = [v for tr in traces for k in keys for v in series_values(tr, k) if math.isfinite(v)]
        hi = max([floor] + [1.25 * max(vals)] if vals else [floor])
        if fault is not None and hi >= 0.6 * fault:
            hi = 1.1 * fault
        return (0.0, hi)

    rcm_keys = ["rcm_error_arm1_mm", "rcm_error_arm2_mm"] if two else ["rcm_error_mm"]
    force_keys = ["scleral_force_arm1_mN", "scleral_force_arm2_mN"] if two else ["scleral_force_mN"]
    names = ("arm 1", "arm 2") if two else ("",)
    panels = [
        {"id": "rcm_error", "title": "RCM error [mm] (tool inside)",
         "series": [(f"RCM error {n}".strip(), k, RCM_COLOURS[i]) for i, (n, k) in enumerate(zip(names, rcm_keys))],
         "limits": [(f"target {RCM_TARGET_MM:g} mm", RCM_TARGET_MM, TARGET_COLOUR),
                    (f"fault {meta.rcm_fault_mm:g} mm", meta.rcm_fault_mm, FAULT_COLOUR)],
         "range": top(rcm_keys, 1.2 * RCM_TARGET_MM, meta.rcm_fault_mm)},
        {"id": "scleral_force", "title": "scleral force [mN]",
         "series": [(f"force {n}".strip(), k, ((255, 200, 0), (0, 230, 160))[i])
                    for i, (n, k) in enumerate(zip(names, force_keys))],
         "limits": [(f"fault {meta.force_fault_mN:g} mN", meta.force_fault_mN, FAULT_COLOUR)],
         "range": top(force_keys, 1.0, meta.force_fault_mN)},
    ]
    tip_series = [("tip error", "tip_error_mm", (255, 140, 0))]
    if "tip2_error_mm" in info0:
        tip_series.append(("tip 2 hold error", "tip2_error_mm", (0, 230, 160)))
    panels.append({"id": "tip_error", "title": "tip error [mm]", "series": tip_series,
                   "limits": ([(f"success {meta.tip_success_mm:g} mm", meta.tip_success_mm, TARGET_COLOUR)]
                              if meta.tip_success_mm else []), "range": None})
    rot_series = [("eye rotation", "eye_rotation_deg", (200, 160, 255))]
    rot_limits = []
    if "eye_rotation_error_deg" in info0:
        rot_series += [("rotation error", "eye_rotation_error_deg", (255, 140, 0)),
                       ("view angle of target", "view_angle_deg", (0, 200, 255))]
        rot_limits.append((f"success {meta.rotation_success_deg:g} deg", meta.rotation_success_deg, TARGET_COLOUR))
    panels.append({"id": "eye_rotation", "title": "eye rotation [deg]", "series": rot_series, "limits": rot_limits,
                   "range": None})
    if meta.tool_change:
        panels.append({"id": "instrument", "title": "instrument held (-1 none), inserted, requested",
                       "series": [("instrument on end effector", "ee_instrument", (255, 200, 0)),
                                  ("requested instrument", "requested_instrument", (90, 160, 255)),
                                  ("tool inserted", "inserted", (60, 220, 60))],
                       "limits": [], "range": (-1.2, 2.2)})
    return panels


def _state_groups(meta: EnvMeta) -> dict[str, list[tuple[int, str]]]:
    groups: dict[str, list[tuple[int, str]]] = {}
    for i, lab in enumerate(meta.state_labels):
        groups.setdefault(_unit_of(lab), []).append((i, lab))
    return groups


RCM_BINS_MM = np.array([0.0, 0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, np.inf])


def _summary_figure(runs: list[RoleRun], meta: EnvMeta) -> bytes:
    """PNG: RCM error per step as box plots per role (log axis, target and fault lines) and as histograms
    (common bins), time to target per episode, outcome strip per role."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(17.0, 4.0), dpi=100, gridspec_kw={"width_ratios": [1, 1.3, 1.3, 1.3]})
    colours = [np.array(ROLE_COLOURS.get(r.role, (150, 150, 150))) / 255 for r in runs]
    short = [r.label.replace(" (", "\n(") for r in runs]
    tcol, fcol = np.array(TARGET_COLOUR) / 255, np.array(FAULT_COLOUR) / 255
    ax = axes[0]
    data = [np.clip([x for x in r.rcm_steps_mm if math.isfinite(x)] or [np.nan], 1e-5, None) for r in runs]
    ax.boxplot(data, whis=(5, 95), showfliers=False)
    ax.set_xticks(range(1, len(runs) + 1), short, fontsize=7)
    ax.set_yscale("log")
    ax.axhline(RCM_TARGET_MM, color=tcol, ls="--", label=f"target {RCM_TARGET_MM:g} mm")
    ax.axhline(meta.rcm_fault_mm, color=fcol, ls="--", label=f"fault {meta.rcm_fault_mm:g} mm")
    ax.set_ylabel("RCM error per step, tool inside [mm]", fontsize=8)
    ax.set_title("RCM error: box 25-75 %, whiskers 5-95 %\n(below 1e-5 mm drawn at 1e-5)", fontsize=8)
    ax.legend(fontsize=7, loc="upper left")
    ax = axes[1]
    width = 0.8 / max(1, len(runs))
    for j, r in enumerate(runs):
        h = histogram(r.rcm_steps_mm, RCM_BINS_MM)
        share = h / max(1, h.sum())
        ax.bar(np.arange(len(h)) + (j - (len(runs) - 1) / 2) * width, share, width=width, color=colours[j],
               label=r.label)
    edges = [f"{x:g}" for x in RCM_BINS_MM[1:-1]]
    ax.set_xticks(np.arange(len(RCM_BINS_MM) - 1) + 0.5, edges + [""], fontsize=6, rotation=60)
    t_bin = int(np.searchsorted(RCM_BINS_MM, RCM_TARGET_MM))
    f_bin = int(np.searchsorted(RCM_BINS_MM, meta.rcm_fault_mm))
    ax.axvline(t_bin - 0.5, color=tcol, ls="--")
    ax.axvline(f_bin - 0.5, color=fcol, ls="--")
    ax.set_xlabel("RCM error bin edge [mm]", fontsize=8)
    ax.set_ylabel("share of steps", fontsize=8)
    ax.set_title("RCM-error histogram (dashed: target, fault)", fontsize=8)
    ax.legend(fontsize=7)
    ax = axes[2]
    for j, r in enumerate(runs):
        xs = np.arange(len(r.summaries)) + (j - (len(runs) - 1) / 2) * 0.15
        ys = [s.get("time_to_target_s") if s.get("time_to_target_s") is not None else np.nan for s in r.summaries]
        ax.plot(xs, ys, "o", ms=4, color=colours[j], label=r.label)
    ax.set_xlabel("episode", fontsize=8)
    ax.set_ylabel("time to target [s]", fontsize=8)
    ax.set_title("time to target per episode (none: no success)", fontsize=8)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax = axes[3]
    faults = sorted({s["fault"] for r in runs for s in r.summaries if s.get("fault")})
    palette = plt.get_cmap("tab10")
    for j, r in enumerate(runs):
        for i, s in enumerate(r.summaries):
            if s.get("success"):
                c = np.array(GREEN) / 255
            elif s.get("fault"):
                c = palette((faults.index(s["fault"]) + 3) % 10)
            else:
                c = np.array(GREY) / 255
            ax.add_patch(plt.Rectangle((i, j), 0.9, 0.8, color=c))
    n = max((len(r.summaries) for r in runs), default=1)
    ax.set_xlim(0, n)
    ax.set_ylim(-0.1, len(runs) + 0.6)
    ax.set_yticks([j + 0.4 for j in range(len(runs))], short, fontsize=7)
    ax.set_xlabel("episode", fontsize=8)
    ax.set_title("outcome per episode", fontsize=8)
    handles = [plt.Rectangle((0, 0), 1, 1, color=np.array(GREEN) / 255, label="success"),
               plt.Rectangle((0, 0), 1, 1, color=np.array(GREY) / 255, label="time limit")]
    handles += [plt.Rectangle((0, 0), 1, 1, color=palette((i + 3) % 10), label=f) for i, f in enumerate(faults)]
    ax.legend(handles=handles, fontsize=7, loc="upper center", ncol=3)
    fig.suptitle(f"{meta.env_id}: " + " vs ".join(r.label for r in runs), fontsize=10)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


def _outcome_table(runs: list[RoleRun]) -> str:
    lines = ["| episode | seed | " + " | ".join(r.label for r in runs) + " |",
             "|---|---|" + "---|" * len(runs)]
    n = max(len(r.summaries) for r in runs)
    for i in range(n):
        seed = next((r.summaries[i].get("seed") for r in runs if i < len(r.summaries)), "")
        cells = [outcome_text(r.summaries[i]) if i < len(r.summaries) else "" for r in runs]
        lines.append(f"| {i} | {seed} | " + " | ".join(cells) + " |")
    head = []
    for r in runs:
        k = sum(bool(s.get("success")) for s in r.summaries)
        rcm = [x for x in r.rcm_steps_mm if math.isfinite(x)]
        head.append(f"- **{r.label}** ({r.role}): {k}/{len(r.summaries)} successes"
                    + (f", RCM error max {max(rcm):.4f} mm, p95 {np.percentile(rcm, 95):.4f} mm" if rcm else ""))
    return "\n".join(["## Outcomes per episode", ""] + head + [""] + lines) + "\n"


def histogram(values, bins: np.ndarray) -> np.ndarray:
    v = np.asarray([x for x in values if math.isfinite(x)], dtype=float)
    return np.histogram(np.clip(v, bins[0], bins[-1]), bins=bins)[0]


def blueprint(meta: EnvMeta, runs: list[RoleRun], panels: dict[int, list[dict]], active_tab: str | None = None,
              coverage: bool = True):
    """The default blueprint (see the module docstring). ``panels``: episode index -> its panels;
    ``active_tab``: "summary" or "episode K" (default: the first episode's tab)."""
    import rerun.blueprint as rrb

    summary = rrb.Vertical(
        rrb.Horizontal(
            rrb.TextDocumentView(origin="/summary/outcomes", name="outcome per episode: " +
                                 " vs ".join(r.label for r in runs)),
            *([rrb.Spatial2DView(origin="/summary/coverage_map", name="coverage map: " +
                                 " | ".join(r.label for r in runs))] if coverage else []),
            column_shares=[1, 1] if coverage else None),
        rrb.Spatial2DView(origin="/summary/figure", name="RCM-error distribution, time to target, outcome: " +
                          " vs ".join(r.label for r in runs)),
        row_shares=[1, 1], name="summary")
    tabs = [summary]
    traced = {}
    for r in runs:
        for index, trace, s in r.traced:
            traced.setdefault(index, {})[r.role] = (r, trace, s)
    for index in sorted(traced):
        cols = []
        for role, (r, trace, s) in traced[index].items():
            o = f"/{role}/{_ep(index)}"
            lab = r.label
            rows = [rrb.Horizontal(
                rrb.Spatial3DView(origin=o, contents=[f"+ {o}/eye/**", f"+ {o}/scene/**"],
                                  name=f"{lab}: eye and tool(s) — {outcome_text(s)}",
                                  eye_controls=rrb.EyeControls3D(
                                      position=[0.0, -3.2 * meta.eye_radius_mm, 2.2 * meta.eye_radius_mm]
                                      if not meta.tool_change else [-120.0, -30.0, 95.0],
                                      look_target=[0.0, 0.0, 0.0] if not meta.tool_change else [0.0, 30.0, 50.0],
                                      eye_up=[0.0, 0.0, 1.0])),
                rrb.Spatial2DView(origin=f"{o}/microscope", name=f"{lab}: microscope (yellow ring: target)"),
                column_shares=[3, 2])]
            shares = [3.0]
            for p in panels[index]:
                kw = {}
                if p["range"] is not None:
                    kw["axis_y"] = rrb.ScalarAxis(range=p["range"], zoom_lock=False)
                rows.append(rrb.TimeSeriesView(origin=f"{o}/plots/{p['id']}", name=f"{lab}: {p['title']}",
                                               plot_legend=rrb.PlotLegend(corner="RightTop"), **kw))
                shares.append(1.3 if p["id"] == "rcm_error" else 1.0)
            extra = [rrb.TimeSeriesView(origin=f"{o}/actions", name=f"{lab}: actions (normalized, -1..1)",
                                        axis_y=rrb.ScalarAxis(range=(-1.05, 1.05))),
                     rrb.TimeSeriesView(origin=f"{o}/plots/reward", name=f"{lab}: reward and its terms")]
            for unit in _state_groups(meta):
                extra.append(rrb.TimeSeriesView(origin=f"{o}/state/{_unit_slug(unit)}", name=f"{lab}: state [{unit}]"))
            extra.append(rrb.TextLogView(origin=f"{o}/outcome", name=f"{lab}: events"))
            rows.append(rrb.Tabs(*extra))
            shares.append(1.4)
            cols.append(rrb.Vertical(*rows, row_shares=shares))
        seed = next(iter(traced[index].values()))[2].get("seed")
        tabs.append(rrb.Horizontal(*cols, name=f"episode {index} (seed {seed})"))
    names = ["summary"] + [f"episode {i}" for i in sorted(traced)]
    if active_tab is None:
        active = 1 if len(tabs) > 1 else 0
    elif active_tab in names:
        active = names.index(active_tab)
    else:
        raise ValueError(f"no tab {active_tab!r}; tabs: {', '.join(names)}")
    return rrb.Blueprint(rrb.Tabs(*tabs, active_tab=active),
                         rrb.TimePanel(timeline="sim_time", state="collapsed"),
                         collapse_panels=True)


def write_recording(path: str | Path, meta: EnvMeta, runs: list[RoleRun], coverage_png: bytes | None = None,
                    application_id: str = "vitreo_eval", active_tab: str | None = None) -> Path:
    """Write the dashboard of ``runs`` (one per role) to ``path`` (.rrd) with its default blueprint."""
    import rerun as rr

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    panels = {}
    for r in runs:
        for index, trace, _ in r.traced:
            panels.setdefault(index, []).append(trace)
    panels = {i: _panels(meta, trs) for i, trs in panels.items()}
    rec = rr.RecordingStream(application_id)
    rec.save(str(path), default_blueprint=blueprint(meta, runs, panels, active_tab, coverage_png is not None))
    try:
        _log_summary(rec, meta, runs, coverage_png)
        # episode by episode, every role's episode K before episode K + 1: a viewer streaming the file
        # has the first tab complete first
        order = sorted(((index, j, trace, s) for j, r in enumerate(runs) for index, trace, s in r.traced),
                       key=lambda x: (x[0], x[1]))
        for index, j, trace, s in order:
            _log_episode(rec, meta, runs[j], index, trace, s, panels[index])
    finally:
        rec.flush()
        rec.disconnect()
    return path


def _log_summary(rec, meta: EnvMeta, runs: list[RoleRun], coverage_png: bytes | None) -> None:
    import rerun as rr

    rec.log("/summary/outcomes", rr.TextDocument(_outcome_table(runs), media_type="text/markdown"), static=True)
    rec.log("/summary/figure", rr.EncodedImage(contents=_summary_figure(runs, meta), media_type="image/png"),
            static=True)
    if coverage_png is not None:
        rec.log("/summary/coverage_map", rr.EncodedImage(contents=coverage_png, media_type="image/png"), static=True)


def _series_style(rec, path: str, name: str, colour, width: float = 1.5) -> None:
    import rerun as rr

    rec.log(path, rr.SeriesLines(colors=[colour], names=[name], widths=[width]), static=True)


def _log_episode(rec, meta: EnvMeta, r: RoleRun, index: int, tr: dict, s: dict, panels: list[dict]) -> None:
    import rerun as rr

    o = f"/{r.role}/{_ep(index)}"
    t = np.asarray(tr["t_s"], dtype=float)
    n = len(t)
    if n == 0:
        return
    steps = np.asarray(tr["step"], dtype=np.int64)
    idx = [rr.TimeColumn("sim_time", duration=t), rr.TimeColumn("step", sequence=steps),
           rr.TimeColumn("episode", sequence=np.full(n, index, dtype=np.int64))]

    def column(p: str, values) -> None:
        rec.send_columns(p, indexes=idx, columns=rr.Scalars.columns(scalars=np.asarray(values, dtype=float)))

    # ---- static scene in the eye frame (under the eye's rotation)
    rec.log(f"{o}/eye/sclera", rr.Ellipsoids3D(half_sizes=[[meta.eye_radius_mm] * 3], colors=[(200, 200, 190)],
                                               fill_mode="majorwireframe"), static=True)
    rec.log(f"{o}/eye/trocars", rr.Points3D(meta.trocars_mm, radii=0.4, colors=[(80, 140, 255)],
                                            labels=[f"incision {i + 1}" for i in range(len(meta.trocars_mm))]),
            static=True)
    rec.log(f"{o}/eye/target", rr.Points3D([tr["target_mm"]], radii=0.35, colors=[(255, 220, 0)], labels=["target"]),
            static=True)
    if meta.grid_mm is not None:
        cols = [GREY] * len(meta.grid_mm)
        if r.reached is not None and len(r.reached) == len(meta.grid_mm):
            cols = [GREEN if x else RED for x in r.reached]
        rec.log(f"{o}/eye/retina_grid", rr.Points3D(meta.grid_mm, radii=0.15, colors=cols), static=True)
    rec.log(f"{o}/scene/microscope_axis", rr.Arrows3D(origins=[[0, 0, meta.eye_radius_mm + 2]], vectors=[[0, 0, 8]],
                                                      colors=[(150, 150, 160)], labels=["microscope"]), static=True)
    if meta.shelf_mm:
        rec.log(f"{o}/scene/shelf", rr.Boxes3D(centers=meta.shelf_mm, half_sizes=[[4, 4, 4]] * len(meta.shelf_mm),
                                               colors=[(160, 120, 80)],
                                               labels=[f"holder {k}" for k in range(len(meta.shelf_mm))]),
                static=True)

    # ---- time series, as columns
    for p in panels:
        for name, key, colour in p["series"]:
            if key in tr["info"]:
                sp = f"{o}/plots/{p['id']}/{key}"
                _series_style(rec, sp, name, colour, 2.0)
                column(sp, series_values(tr, key))
        for name, value, colour in p["limits"]:
            lp = f"{o}/plots/{p['id']}/limit_{name.split()[0]}"
            _series_style(rec, lp, name, colour, 1.0)
            column(lp, np.full(n, value))
    for k in ["reward"] + sorted(k for k in tr["info"] if k.startswith("reward_")):
        _series_style(rec, f"{o}/plots/reward/{k}", k, (255, 255, 255) if k == "reward" else _hash_colour(k),
                      2.0 if k == "reward" else 1.0)
        column(f"{o}/plots/reward/{k}", tr["info"][k])
    act = np.asarray(tr["action"], dtype=float)
    for i, name in enumerate(meta.action_names[: act.shape[1]]):
        _series_style(rec, f"{o}/actions/{name}", name, _hash_colour(name))
        column(f"{o}/actions/{name}", act[:, i])
    st = np.asarray(tr["state"], dtype=float)
    for unit, entries in _state_groups(meta).items():
        for i, lab in entries:
            if i < st.shape[1]:
                sp = f"{o}/state/{_unit_slug(unit)}/{lab}"
                _series_style(rec, sp, lab, _hash_colour(lab), 1.0)
                column(sp, st[:, i])

    # ---- per-step scene
    rots = np.asarray(tr["eye_rot"], dtype=float).reshape(n, 3, 3)
    rec.send_columns(f"{o}/eye", indexes=idx, columns=rr.Transform3D.columns(mat3x3=rots))
    tools = np.asarray(tr["tools"], dtype=float)  # (n, tools, 9): cannula end, axis, tip
    tip_w = tools[:, 0, 6:9]
    for j in range(tools.shape[1]):
        end, axis, tip = tools[:, j, 0:3], tools[:, j, 3:6], tools[:, j, 6:9]
        strips = [[[e - SHAFT_SHOWN_MM * a, e, tp]] for e, a, tp in zip(end, axis, tip)]
        colour = TOOL_COLOURS[j % len(TOOL_COLOURS)]
        for k in range(n):
            rec.set_time("sim_time", duration=t[k])
            rec.set_time("step", sequence=int(steps[k]))
            rec.set_time("episode", sequence=index)
            rec.log(f"{o}/scene/tool{j + 1}", rr.LineStrips3D(strips[k], radii=0.35, colors=[colour],
                                                               labels=[f"tool {j + 1}" if tools.shape[1] > 1 else
                                                                       "tool"]))
    for k in range(0, n, TRAJECTORY_EVERY):
        rec.set_time("sim_time", duration=t[k])
        rec.set_time("step", sequence=int(steps[k]))
        rec.set_time("episode", sequence=index)
        path = tip_w[: k + 1]
        if len(path) > 200:
            path = path[np.linspace(0, len(path) - 1, 200).astype(int)]
        rec.log(f"{o}/scene/tip_trajectory", rr.LineStrips3D([path], radii=0.06, colors=[ROLE_COLOURS.get(
            r.role, (255, 140, 0))]))
    if tr.get("instruments"):
        inst = np.asarray(tr["instruments"], dtype=float)  # (n, N, 6): tip, coupler
        for k in range(n):
            rec.set_time("sim_time", duration=t[k])
            rec.set_time("step", sequence=int(steps[k]))
            rec.set_time("episode", sequence=index)
            rec.log(f"{o}/scene/instruments", rr.LineStrips3D(
                [[row[:3], row[3:]] for row in inst[k]], radii=0.6,
                colors=[(255, 200, 0) if h == -1 else (170, 170, 180) for h in tr["holder_of"][k]],
                labels=[f"instrument {i}" for i in range(inst.shape[1])]))
        _log_clamp_events(rec, o, tr, t, steps, index, inst)

    # ---- microscope
    for im in tr.get("images", []):
        k = im["step_index"]
        rec.set_time("sim_time", duration=t[k])
        rec.set_time("step", sequence=int(steps[k]))
        rec.set_time("episode", sequence=index)
        rec.log(f"{o}/microscope/image", rr.EncodedImage(contents=im["jpeg"], media_type="image/jpeg"))
        size = im["size"]
        for name, uv, colour, radius in (("target", im["target_px"], (255, 220, 0), 0.035 * size),
                                         ("tip", im["tip_px"], (255, 255, 255), 0.015 * size)):
            if all(math.isfinite(x) for x in uv):
                rec.log(f"{o}/microscope/{name}", rr.Ellipses2D(centers=[uv], half_sizes=[[radius, radius]],
                                                                 colors=[colour], line_radii=[1.0], labels=[name]))
            else:
                rec.log(f"{o}/microscope/{name}", rr.Clear(recursive=False))

    # ---- outcome
    rec.set_time("sim_time", duration=t[-1])
    rec.set_time("step", sequence=int(steps[-1]))
    rec.set_time("episode", sequence=index)
    task = f" — task: {tr['task']}" if tr.get("task") else ""
    text = (f"{r.label}, episode {index} (seed {s.get('seed')}){task}: {outcome_text(s)}, {s.get('steps')} steps, "
            f"final tip error {s.get('final_tip_error_mm', float('nan')):.4f} mm")
    rec.log(f"{o}/outcome", rr.TextLog(text, level="INFO" if s.get("success") else "WARN"))


def _log_clamp_events(rec, o: str, tr: dict, t, steps, index: int, inst) -> None:
    """Tool change: a text event, a 3D marker and a point on the instrument plot at every clamp hand-over."""
    import rerun as rr

    holders = tr["holder_of"]
    ev_path = f"{o}/plots/instrument/clamp_events"
    rec.log(ev_path, rr.SeriesPoints(colors=[(255, 60, 40)], names=["clamp event"], markers=["diamond"],
                                     marker_sizes=[6.0]), static=True)
    prev = holders[0]
    events = []
    for k in range(1, len(holders)):
        cur = holders[k]
        for i, (a, b) in enumerate(zip(prev, cur)):
            if a != b:
                what = (f"instrument {i} taken from holder {a}" if b == -1 else
                        f"instrument {i} handed over to holder {b}")
                events.append((k, i, what))
        prev = cur
    for k, i, what in events:
        rec.set_time("sim_time", duration=t[k])
        rec.set_time("step", sequence=int(steps[k]))
        rec.set_time("episode", sequence=index)
        rec.log(ev_path, rr.Scalars(float(i)))
        rec.log(f"{o}/scene/clamp_events", rr.Points3D([inst[k, i, 3:]], radii=2.0, colors=[(255, 60, 40)]))
        rec.log(f"{o}/outcome", rr.TextLog(f"{t[k]:.2f} s: clamp: {what}", level="INFO"))


def _hash_colour(name: str) -> tuple[int, int, int]:
    """A stable, bright colour per series name (not the RCM colours)."""
    import colorsys
    import zlib

    h = (zlib.crc32(name.encode()) % 997) / 997.0
    r, g, b = colorsys.hsv_to_rgb(h, 0.55, 0.95)
    return int(r * 255), int(g * 255), int(b * 255)


def entity_paths(role: str, index: int = 0, tool_change: bool = False, two_tools: bool = False) -> list[str]:
    """The documented entity paths of one role's episode (for tests and users' scripts)."""
    o = f"/{role}/{_ep(index)}"
    base = [f"{o}/eye", f"{o}/eye/sclera", f"{o}/eye/trocars", f"{o}/eye/target", f"{o}/scene/tool1",
            f"{o}/scene/tip_trajectory", f"{o}/microscope/image", f"{o}/microscope/target", f"{o}/outcome",
            f"{o}/plots/rcm_error/limit_target", f"{o}/plots/rcm_error/limit_fault",
            f"{o}/plots/scleral_force/limit_fault", f"{o}/plots/eye_rotation/eye_rotation_deg",
            f"{o}/plots/reward/reward"]
    if two_tools:
        base += [f"{o}/scene/tool2", f"{o}/plots/rcm_error/rcm_error_arm1_mm", f"{o}/plots/rcm_error/rcm_error_arm2_mm",
                 f"{o}/plots/scleral_force/scleral_force_arm2_mN"]
    else:
        base += [f"{o}/plots/rcm_error/rcm_error_mm", f"{o}/plots/scleral_force/scleral_force_mN"]
    if tool_change:
        base += [f"{o}/scene/shelf", f"{o}/scene/instruments", f"{o}/scene/clamp_events",
                 f"{o}/plots/instrument/ee_instrument", f"{o}/plots/instrument/clamp_events"]
    base += [f"{o}/plots/tip_error/tip_error_mm"]
    return base


# ----------------------------------------------------------------------------- reading a recording back
# a blueprint view in `rerun rrd print -vvv`: class, display name, space origin
_VIEW_ROW = r"\[(\w+)\]\s+┆ \[([^┆]*?)\]\s+┆ \[(/[^\]]*)\]"


def rrd_print(rrd: str | Path, verbose: int = 3) -> str:
    """``rerun rrd print -vvv FILE``: every chunk of the recording and of its blueprint, as text."""
    import os
    import subprocess

    exe = str(Path(sys.executable).with_name("rerun"))
    p = subprocess.run([exe, "rrd", "print", "-" + "v" * verbose, str(rrd)], capture_output=True, text=True,
                       timeout=120, env=dict(os.environ, RERUN_ANALYTICS="false"))
    if p.returncode != 0:
        raise RuntimeError(f"rerun rrd print {rrd} failed: {p.stderr[-2000:]}")
    return p.stdout


def blueprint_views(text: str) -> dict[str, tuple[str, str]]:
    """origin -> (view class, title) of every view of the blueprint in ``rrd_print`` output."""
    import re

    return {m.group(3): (m.group(1), m.group(2)) for m in re.finditer(_VIEW_ROW, text)}
