"""A modular pixel policy for the iORBIS reach (issue #14's pixel row; an experiment, not yet a `vitreo train` option).

What it sees at test time: the joint positions, the tip as the robot's kinematics computes it from them (on
the nominal iORBIS the state's tip entries are exactly that), the wide microscope view and the zoom view
(``zoom_view=True``) of a cross-hair marker (``target_marker="crosshair"``). No goal coordinates.

Three parts, each trained by behaviour cloning / supervised regression on a `vitreo demos --obs pixels
--zoom-view --target-marker crosshair` dataset:

- ``mlp``: the controller, an MLP from (joints, tip, goal_xy, (goal - tip)_xy) to the expert's action,
  trained on the TRUE entries (teacher forcing; chunk 1).
- ``wide``: a keypoint encoder and head on the wide view predicting goal_xy (normalized by the data's spread).
- ``zoom``: a keypoint encoder and head on the zoom view predicting (goal - tip)_xy / NEAR_MM, clipped radially
  to the unit disc, on the frames whose target lies within 2.8 mm of the tip (``--pool-mm``; the zoom view is
  4 mm across): within NEAR_MM it reads the offset, beyond it it gives the direction.
- ``fine``: the same on the frames within NEAR_MM only (``--pool-mm 1.5``): finer near the target (0.01 mm on
  its training batches against the wider head's 0.04), but trained on no frame beyond 1.5 mm, where it can
  read a wrong offset near zero and hold the tip there.

Acting: the goal from the wide view; once it is within SWITCH_MM of the tip the zoom head's estimate takes
over (goal_xy = tip_xy + its offset), and the fine head's where the zoom head puts the target within FINE_MM
and the two agree to AGREE_MM; the MLP acts on the estimates in the true entries' places.

    uv run python scripts/pixel_handover.py mlp  DATA RUN [--steps 20000]
    uv run python scripts/pixel_handover.py wide DATA RUN [--steps 6000]
    uv run python scripts/pixel_handover.py zoom DATA RUN [--steps 3000] [--pool-mm 2.8]
    uv run python scripts/pixel_handover.py fine DATA RUN [--steps 6000] [--pool-mm 1.5]
    uv run python scripts/pixel_handover.py eval DATA RUN [--episodes 200] [--seed 0]

``eval`` rolls the policy out on seeds ``--seed ...`` of the reach with the dataset's target region (its
meta/vitreo.json), the zoom view and the cross-hair, and prints success, final tip error and the
estimates' errors; it is not `vitreo eval` (the parts are not a vitreo policy).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from torch import nn  # noqa: E402

from vitreo.policies.bc import KeypointEncoder  # noqa: E402

# The zoom head's scale (chosen): its targets are (goal - tip)_xy / NEAR_MM, clipped radially to 1, so it
# resolves offsets up to 1.5 mm (the near-field probe of README point 5: 0.022 mm median after 3000 steps)
NEAR_MM = 1.5
# Where the zoom view's estimate takes over from the wide view's (chosen): well inside NEAR_MM, and several
# times the wide view's error (0.1 mm median on the policy's own rollouts, measured here)
SWITCH_MM = 1.0
# Where the fine head may take over from the zoom head, and how closely the two must agree (chosen on seeds
# 0-199 of the evaluation, README issue #14 point 6; the figures on other seeds are reported beside them)
FINE_MM = 0.75
AGREE_MM = 0.15
STATE_NAMES = {"joints": ("theta1_rad", "theta2_rad", "d3_mm", "theta4_rad"), "tip": ("tip_x_mm", "tip_y_mm", "tip_z_mm"),
               "goal": ("goal_x_mm", "goal_y_mm"), "g2t": ("tip_to_goal_x_mm", "tip_to_goal_y_mm")}


def state_slices(names: list[str]) -> dict[str, list[int]]:
    """Indices of the entries the policy uses, by name (the iORBIS reach's state)."""
    missing = [n for group in STATE_NAMES.values() for n in group if n not in names]
    if missing:
        raise ValueError(f"the dataset's state has no entry {missing[0]!r}: not an iORBIS reach dataset")
    return {k: [names.index(n) for n in v] for k, v in STATE_NAMES.items()}


def mlp_inputs(state: torch.Tensor, ix: dict) -> torch.Tensor:
    return torch.cat([state[:, ix["joints"]], state[:, ix["tip"]], state[:, ix["goal"]], state[:, ix["g2t"]]], -1)


def mlp_net() -> nn.Module:
    return nn.Sequential(nn.Linear(11, 256), nn.GELU(), nn.Linear(256, 256), nn.GELU(), nn.Linear(256, 256), nn.GELU(),
                         nn.Linear(256, 4))


class Head(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.enc = KeypointEncoder()
        self.head = nn.Sequential(nn.Linear(self.enc.out_features, 128), nn.GELU(), nn.Linear(128, 2))

    def forward(self, img: torch.Tensor) -> torch.Tensor:
        return self.head(self.enc(img))


def near_target(g2t: torch.Tensor) -> torch.Tensor:
    """(goal - tip)_xy / NEAR_MM, clipped radially to the unit disc."""
    r = g2t.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    return g2t / NEAR_MM * torch.clamp(NEAR_MM / r, max=1.0)


def handover(tip_xy: torch.Tensor, coarse_goal_xy: torch.Tensor, near: torch.Tensor,
             fine: torch.Tensor | None = None) -> tuple[torch.Tensor, str]:
    """(goal - tip)_xy to act on and which estimate it is: the wide view's goal until it lies within SWITCH_MM
    of the tip, then the zoom head's (``near``, in units of NEAR_MM), and the fine head's (``fine``, the same
    units) where the zoom head's lies within FINE_MM and the two agree to AGREE_MM."""
    if float((coarse_goal_xy - tip_xy).norm()) >= SWITCH_MM:
        return coarse_goal_xy - tip_xy, "wide"
    z = near * NEAR_MM
    if fine is not None and float(z.norm()) < FINE_MM:
        f = fine * NEAR_MM
        if float((f - z).norm()) < AGREE_MM:
            return f, "fine"
    return z, "zoom"


def _cosine(opt, steps):
    return torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.5 * (1 + np.cos(np.pi * min(s, steps) / steps)))


def train(part: str, data_root: Path, run: Path, steps: int, pool_mm: float, seed: int) -> None:
    from vitreo.train.bc import InMemoryDemos

    torch.manual_seed(seed)
    data = InMemoryDemos(data_root, 1)
    if part != "mlp" and (data.images is None or data.zoom_images is None):
        raise ValueError(f"{data_root} has no zoom view: record it with `vitreo demos --obs pixels --zoom-view`")
    ix = state_slices(data.state_names)
    st = data.state
    x = mlp_inputs(st, ix)
    norm = {"x_mean": x.mean(0), "x_std": x.std(0).clamp_min(1e-3), "a_mean": torch.tensor(data.action_mean).float(),
            "a_std": torch.tensor(data.action_std).float(), "g_mean": st[:, ix["goal"]].mean(0),
            "g_std": st[:, ix["goal"]].std(0)}
    run.mkdir(parents=True, exist_ok=True)
    torch.save(norm, run / "norm.pt")
    gen = torch.Generator().manual_seed(seed)
    t0 = time.time()
    if part == "mlp":
        net = mlp_net()
        opt = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=1e-4)
        sched = _cosine(opt, steps)
        xn, an = (x - norm["x_mean"]) / norm["x_std"], (data.actions[:, 0] - norm["a_mean"]) / norm["a_std"]
        for step in range(1, steps + 1):
            idx = torch.randint(0, data.n, (256,), generator=gen)
            loss = ((net(xn[idx]) - an[idx]) ** 2).mean()
            opt.zero_grad(); loss.backward(); opt.step(); sched.step()  # noqa: E702
            if step % 2000 == 0:
                print(f"mlp step {step} loss {loss.item():.5f} ({time.time() - t0:.0f} s)", flush=True)
    else:
        net = Head()
        opt = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=1e-4)
        sched = _cosine(opt, steps)
        g2t = st[:, ix["g2t"]]
        pool = torch.nonzero(g2t.norm(dim=-1) < pool_mm).flatten() if part != "wide" else torch.arange(data.n)
        print(f"{part}: {len(pool)} of {data.n} frames", flush=True)
        for step in range(1, steps + 1):
            idx = pool[torch.randint(0, len(pool), (64,), generator=gen)]
            s, img, zoom, _, _ = data.batch(idx)
            if part == "wide":
                target, pred = (s[:, ix["goal"]] - norm["g_mean"]) / norm["g_std"], net(img)
            else:
                target, pred = near_target(s[:, ix["g2t"]]), net(zoom)  # zoom and fine
            loss = ((pred - target) ** 2).mean()
            opt.zero_grad(); loss.backward(); opt.step(); sched.step()  # noqa: E702
            if step % 500 == 0:
                print(f"{part} step {step} loss {loss.item():.5f} ({time.time() - t0:.0f} s)", flush=True)
    torch.save(net.state_dict(), run / f"{part}.pt")
    (run / f"{part}.json").write_text(json.dumps({"dataset": str(data_root), "steps": steps, "pool_mm": pool_mm,
                                                  "seed": seed, "seconds": round(time.time() - t0, 1)}))


def _region(side: dict) -> str:
    """The target region a dataset's sidecar records (a name, or {"name": ...})."""
    region = side.get("target_region", "visible")
    return region.get("name", "visible") if isinstance(region, dict) else region


def evaluate(data_root: Path, run: Path, episodes: int, seed0: int) -> dict:
    import gymnasium as gym

    import vitreo  # noqa: F401  (registers the envs)
    from vitreo.datasets.store import read_sidecar

    for part in ("mlp", "wide", "zoom", "fine"):
        if not (run / f"{part}.pt").is_file():
            raise ValueError(f"{run} has no {part}.pt: train it first (`pixel_handover.py {part} DATA {run}`)")
    side = read_sidecar(data_root)
    norm = torch.load(run / "norm.pt")
    mlp, wide, zoom, fine = mlp_net(), Head(), Head(), Head()
    for part, net in (("mlp", mlp), ("wide", wide), ("zoom", zoom), ("fine", fine)):
        net.load_state_dict(torch.load(run / f"{part}.pt"))
        net.eval()
    env = gym.make("vitreo/RetinalReach-iORBIS-v0", obs_mode="pixels", zoom_view=True, target_marker="crosshair",
                   target_region=_region(side))
    names = list(env.unwrapped.STATE_LABELS)
    ix = state_slices(names)
    rows = []
    for k in range(episodes):
        obs, info = env.reset(seed=seed0 + k)
        coarse_err, near_err, used = [], [], []
        while True:
            s = torch.as_tensor(obs["state"], dtype=torch.float32)[None]
            with torch.no_grad():
                im = torch.as_tensor(obs["pixels"]).permute(2, 0, 1)[None].float() / 255
                zm = torch.as_tensor(obs["pixels_zoom"]).permute(2, 0, 1)[None].float() / 255
                goal = wide(im)[0] * norm["g_std"] + norm["g_mean"]
                tip = s[0, ix["tip"][:2]]
                g2t, which = handover(tip, goal, zoom(zm)[0], fine(zm)[0])
                near_used = which != "wide"
                true_g2t = s[0, ix["g2t"]].clone()
                coarse_err.append(float((goal - s[0, ix["goal"]]).norm()))
                if near_used:
                    near_err.append(float((g2t - true_g2t).norm()))
                used.append(near_used)
                s = s.clone()
                s[0, ix["goal"]], s[0, ix["g2t"]] = tip + g2t, g2t  # the estimates in the true entries' places
                xn = (mlp_inputs(s, ix) - norm["x_mean"]) / norm["x_std"]
                a = (mlp(xn)[0] * norm["a_std"] + norm["a_mean"]).numpy()
            obs, _, term, trunc, info = env.step(np.clip(a, -1, 1).astype(np.float32))
            if term or trunc:
                break
        rows.append({"seed": seed0 + k, "success": bool(info["is_success"]), "fault": info.get("fault"),
                     "final_tip_error_mm": float(info["tip_error_mm"]),
                     "coarse_error_mm_median": float(np.median(coarse_err)),
                     "near_error_mm_last10": float(np.median(near_err[-10:])) if near_err else float("nan"),
                     "near_share": float(np.mean(used))})
        r = rows[-1]
        print(f"seed {r['seed']}: success {r['success']}, final tip error {r['final_tip_error_mm']:.3f} mm, wide-view "
              f"goal error {r['coarse_error_mm_median']:.3f} mm, zoom estimate error (last 10) "
              f"{r['near_error_mm_last10']:.3f} mm, fault {r['fault']}", flush=True)
    env.close()
    fin = np.array([r["final_tip_error_mm"] for r in rows])
    summary = {"episodes": episodes, "seed0": seed0, "success": int(sum(r["success"] for r in rows)),
               "faults": [r["fault"] for r in rows if r["fault"]], "final_tip_error_mm_mean": float(fin.mean()),
               "final_tip_error_mm_p95": float(np.percentile(fin, 95)), "final_tip_error_mm_max": float(fin.max()),
               "rows": rows}
    (run / f"eval-seed{seed0}-{episodes}.json").write_text(json.dumps(summary, indent=1))
    print(f"success {summary['success']}/{episodes}; faults {len(summary['faults'])}; final tip error mean / p95 / max "
          f"{fin.mean():.3f} / {np.percentile(fin, 95):.3f} / {fin.max():.3f} mm")
    return summary


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("part", choices=("mlp", "wide", "zoom", "fine", "eval"))
    ap.add_argument("data", type=Path, help="the pixel dataset (vitreo demos --obs pixels --zoom-view ...)")
    ap.add_argument("run", type=Path, help="folder for the parts and the evaluation")
    ap.add_argument("--steps", type=int, default=None, help="training steps (mlp 20000, wide 6000, zoom 3000)")
    ap.add_argument("--pool-mm", type=float, default=None,
                    help="zoom / fine: train on the frames whose target is within this of the tip (2.8 / 1.5 mm)")
    ap.add_argument("--seed", type=int, default=0, help="training seed, or eval's first episode seed")
    ap.add_argument("--episodes", type=int, default=200, help="eval: episodes")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    if a.part == "eval":
        evaluate(a.data, a.run, a.episodes, a.seed)
    else:
        steps = a.steps or {"mlp": 20000, "wide": 6000, "zoom": 3000, "fine": 6000}[a.part]
        pool = a.pool_mm if a.pool_mm is not None else {"zoom": 2.8, "fine": NEAR_MM}.get(a.part, 0.0)
        train(a.part, a.data, a.run, steps, pool, a.seed)


if __name__ == "__main__":
    main()
