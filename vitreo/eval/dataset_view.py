"""``vitreo dataset view DIR [--episode K]``: a LeRobotDataset of ours in the evaluation dashboard's layout.

The dataset is read through LeRobot's own ``LeRobotDataset`` (as training reads it). Each episode becomes a
tab of :mod:`vitreo.eval.dashboard` under the role ``demonstration``: the per-frame RCM error, scleral
force and tip error the datasets store (``rcm_error_mm``, ``scleral_force_mN``, ``tip_error_mm``), the
reward, the actions and state entries by the names in the dataset's features, the eye turned by the
recorded eye rotation, the tool(s) and target (the goal of the state vector), and the microscope video
(every ``IMAGE_EVERY``-th frame) with the goal marked, projected with the environment's microscope
camera. A dataset stores no shaft direction: the shaft is drawn from the incision through the tip (its
error is the RCM error, hundredths of a millimetre). The summary tab covers the episodes shown.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

import vitreo.envs as venvs
from vitreo.datasets.columns import frame_columns
from vitreo.keys import IMAGE_KEY
from vitreo.eval import dashboard
from vitreo.eval.config import DatasetViewConfig  # noqa: F401  (the configuration of this entry point)
from vitreo.spatial import rotvec_to_matrix


def _cols(names: list[str], prefix: str) -> list[int] | None:
    try:
        return [names.index(f"{prefix}_{c}_{'rad' if 'rotvec' in prefix else 'mm'}") for c in "xyz"]
    except ValueError:
        return None


def _sensor_cols(names: list[str], prefix: str) -> list[int] | None:
    """Columns of an ``obs_set="sensors"`` vector entry (``goal_w_x_mm``, ``model_tip_w_x_mm``)."""
    try:
        return [names.index(f"{prefix}_w_{c}_mm") for c in "xyz"]
    except ValueError:
        return None


def _camera(env_id: str):
    """Microscope camera pose, fovy and the eye centre of the environment's home scene (the camera is
    fixed in the world)."""
    import mujoco

    env = venvs.make(env_id)
    try:
        env.reset(seed=0)
        m, d = env.unwrapped.model, env.unwrapped.data
        mujoco.mj_forward(m, d)
        cam = m.camera("microscope").id
        return (d.cam_xpos[cam].copy(), d.cam_xmat[cam].reshape(3, 3).copy(), float(m.cam_fovy[cam]),
                d.xpos[m.body("eye").id].copy(), dashboard.env_meta(env, env_id))
    finally:
        env.close()


def episode_trace(frames: dict, names: list[str], meta: dashboard.EnvMeta, fps: float, camera, images=None) -> dict:
    """A dashboard trace (see :class:`vitreo.eval.dashboard.Tracer`) from one episode's frames.

    ``frames``: column name -> per-frame array; ``images``: (frame index, HWC uint8) pairs or None."""
    state = np.asarray(frames["observation.state"], dtype=float)
    n = len(state)
    i_tip, i_goal, i_rot = _cols(names, "tip"), _cols(names, "goal"), _cols(names, "eye_rotvec")
    i_tip2 = _cols(names, "tip2")
    i_tg = _cols(names, "tip_to_goal")
    goal = state[:, i_goal] if i_goal else np.zeros((n, 3))
    tip = state[:, i_tip] if i_tip else (goal - state[:, i_tg] if i_tg else np.zeros((n, 3)))
    s_tip, s_goal = _sensor_cols(names, "model_tip"), _sensor_cols(names, "goal")
    if i_tip is None and s_tip and s_goal:
        # a dataset of obs_set="sensors": what the robot believed (its model's tip, the microscope's goal, both
        # from the registered incision in the microscope's axes), drawn with the eye at rest, which is all the
        # recorded state knows of it
        trocar = np.asarray(meta.trocars_mm[0], dtype=float)
        tip, goal = state[:, s_tip] + trocar, state[:, s_goal] + trocar
    rots = np.stack([rotvec_to_matrix(r) for r in (state[:, i_rot] if i_rot else np.zeros((n, 3)))])
    tips = [tip] + ([state[:, i_tip2]] if i_tip2 and len(meta.trocars_mm) > 1 else [])
    tools = []
    for k in range(n):
        row = []
        for j, tp in enumerate(tips):
            tw = rots[k] @ tp[k]
            tro = rots[k] @ np.asarray(meta.trocars_mm[min(j, len(meta.trocars_mm) - 1)])
            axis = tw - tro
            axis = axis / max(np.linalg.norm(axis), 1e-9)
            row.append(np.concatenate([tw, axis, tw]).tolist())
        tools.append(row)
    info = {}
    for key in ("rcm_error_mm", "tip_error_mm", "scleral_force_mN"):
        if key in frames:
            info[key] = np.asarray(frames[key], dtype=float).ravel().tolist()
    info["reward"] = np.asarray(frames.get("next.reward", np.zeros(n)), dtype=float).ravel().tolist()
    info["eye_rotation_deg"] = [math.degrees(float(np.linalg.norm(state[k, i_rot]))) if i_rot else 0.0
                                for k in range(n)]
    dt = 1.0 / fps
    tr = {"t_s": [(k + 1) * dt for k in range(n)], "step": list(range(1, n + 1)), "info": info,
          "action": np.asarray(frames["action"], dtype=float).tolist(), "state": state.tolist(),
          "eye_rot": rots.reshape(n, 9).tolist(), "tools": tools, "tip_mm": tip.tolist(), "instruments": [],
          "holder_of": [], "images": [], "target_mm": goal[0].tolist(), "task": frames.get("task")}
    if images:
        cam_pos, cam_mat, fovy, eye_c, _ = camera
        for k, img in images:
            size = img.shape[0]
            pts = np.array([eye_c + rots[k] @ goal[k] * 1e-3, eye_c + rots[k] @ tip[k] * 1e-3])
            uv = dashboard._project(pts, cam_pos, cam_mat, fovy, size)
            tr["images"].append({"step_index": k, "jpeg": dashboard._jpeg(img), "target_px": uv[0].tolist(),
                                 "tip_px": uv[1].tolist(), "size": size})
    return tr


def run(cfg: DatasetViewConfig) -> Path:
    """Write the dashboard of the dataset's episodes; return the path of the ``.rrd``."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from vitreo.datasets.check import local_only, require_intact
    from vitreo.datasets.store import read_sidecar

    root = Path(cfg.dir)
    if not (root / "meta" / "info.json").is_file():
        raise ValueError(f"{root} is not a LeRobotDataset (no meta/info.json)")
    require_intact(root, "dataset")  # `vitreo dataset check`'s findings, before LeRobot reads it
    side = read_sidecar(root)
    repo_id = side.get("repo_id") or f"local/{root.resolve().name}"
    with local_only():
        probe = LeRobotDataset(repo_id, root=root, video_backend="pyav", episodes=[0])
    total = probe.meta.total_episodes
    if cfg.episode is not None:
        if not 0 <= cfg.episode < total:
            raise ValueError(f"--episode {cfg.episode}: the dataset has episodes 0..{total - 1}")
        wanted = [cfg.episode]
    else:
        wanted = list(range(min(total, cfg.max_episodes)))
    with local_only():
        ds = LeRobotDataset(repo_id, root=root, video_backend="pyav", episodes=wanted)
    names = list(ds.meta.features["observation.state"]["names"])
    act_names = list(ds.meta.features["action"]["names"] or [])
    fps = float(ds.meta.fps)
    ep_meta = {e["episode_index"]: e for e in side.get("episodes", [])}
    frame_keys = [c for c in ("observation.state", "action", "rcm_error_mm", "tip_error_mm", "scleral_force_mN",
                              "next.reward", "next.success") if c in ds.hf_dataset.column_names]
    cols = frame_columns(ds.hf_dataset, ["episode_index", *frame_keys])
    ep_col = np.asarray(cols["episode_index"]).ravel()
    cameras: dict[str, tuple] = {}
    traced, summaries, rcm_all = [], [], []
    meta0 = None
    for k in wanted:
        env_id = ep_meta.get(k, {}).get("env_id") or side.get("env_id")
        if env_id is None:
            raise ValueError(f"{root}: meta/vitreo.json names no environment id for episode {k}")
        if env_id not in cameras:
            cameras[env_id] = _camera(env_id)
        camera = cameras[env_id]
        meta = camera[4]
        meta.state_labels, meta.action_names = names, act_names or meta.action_names
        meta0 = meta0 or meta
        rows = np.flatnonzero(ep_col == k)
        frames = {c: cols[c][rows] if len(rows) else np.asarray([]) for c in frame_keys}
        frames["task"] = ep_meta.get(k, {}).get("task")
        images = None
        if IMAGE_KEY in ds.meta.features:
            images = []
            for j in range(0, len(rows), dashboard.IMAGE_EVERY):
                img = ds[int(rows[j])][IMAGE_KEY]  # CHW float in [0, 1]
                images.append((j, (img.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)))
        tr = episode_trace(frames, names, meta, fps, camera, images)
        e = ep_meta.get(k, {})
        success = bool(e.get("success", bool(np.asarray(frames.get("next.success", [False]))[-1:].any())))
        n = len(rows)
        s = {"seed": e.get("seed", k), "success": success, "fault": e.get("fault"), "steps": n,
             "time_to_target_s": n / fps if success else None,
             "final_tip_error_mm": float(tr["info"]["tip_error_mm"][-1]) if tr["info"].get("tip_error_mm") else
             float("nan")}
        traced.append((k, tr, s))
        summaries.append(s)
        rcm_all += [x for x in tr["info"].get("rcm_error_mm", []) if math.isfinite(x)]
    label = f"dataset {root.resolve().name}"
    runs = [dashboard.RoleRun(role="demonstration", label=label, traced=traced, summaries=summaries,
                              rcm_steps_mm=rcm_all)]
    out = Path(cfg.out) if cfg.out else root.parent / f"{root.resolve().name}.rrd"
    return dashboard.write_recording(out, meta0, runs, None, application_id="vitreo_dataset")
