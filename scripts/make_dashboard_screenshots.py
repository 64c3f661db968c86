"""Make the dashboard screenshots of the README (``docs/dashboard_*.png``); anyone can rerun it.

    uv run python scripts/make_dashboard_screenshots.py [--out docs] [--work outputs/screenshots]

What it records (real runs, nothing staged), then opens in the rerun web viewer (``vitreo view --web``)
in headless Chromium (Debian package ``chromium``) at 1600 x 1000 and screenshots:

1. ``dashboard_eval_episode.png`` and ``dashboard_eval_summary.png``: behaviour cloning (20 expert
   demonstrations, 1,500 steps) against the analytic baseline on the grid of visible retinal targets of
   ``vitreo/RetinalReach-iORBIS-v0`` — an episode tab (policy | baseline) and the summary tab;
2. ``dashboard_two_arm.png``: the analytic expert on ``vitreo/EyeRotation-TwoArm-v0`` (both tools and
   incisions, the eye turning);
3. ``dashboard_tool_change.png``: the analytic expert on ``vitreo/ToolChange-iORBIS-v0`` (shelf, instruments,
   clamp events).

300 s measured on 2 cores with the BC run already trained (it is kept in --work and reused); the first run
also writes the demonstrations and trains BC.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

SIZE = (1600, 1000)
RETINA = (245, 150, 94)  # the retina's colour in the microscope image (measured)


def _record_eval(cfg, tabs: dict[str, str]) -> None:
    """Evaluate ``cfg`` once and write one recording per tab (the same data, another tab shown first)."""
    import vitreo.envs as venvs
    from vitreo.eval.run import episode_plan, evaluate, write_dashboard

    cfg = replace(cfg, rerun=next(iter(tabs.values())))  # evaluate() traces the first rerun_episodes
    plan = episode_plan(cfg)
    recs = evaluate(cfg, cfg.policy, plan, f"eval {cfg.policy}")
    base = evaluate(cfg, cfg.baseline, plan, f"eval {cfg.baseline}") if cfg.baseline else None
    env = venvs.make(cfg.env_id)
    eye = env.unwrapped.eye
    env.close()
    for tab, path in tabs.items():
        write_dashboard(replace(cfg, rerun=path, rerun_tab=tab), eye, plan, recs, base)
    for name, rs in (("policy", recs), ("baseline", base or [])):
        if rs:
            print(f"  {name}: {sum(r.success for r in rs)}/{len(rs)} successes")


def _drawn(kind: str, roles: int):
    from vitreo.eval import browser, dashboard

    def done(png: bytes) -> bool:
        img = browser.rgb(png)
        w = img.shape[1]
        if kind == "summary":
            return int(browser.colour_mask(img, dashboard.GREEN, 12).sum()) > 2000
        rcm = browser.colour_mask(img, dashboard.RCM_COLOURS[0], 40)
        retina = browser.colour_mask(img, RETINA, 30)
        cols = [slice(i * w // roles, (i + 1) * w // roles) for i in range(roles)]
        return all(rcm[:, c].sum() > 30 and retina[:, c].sum() > 3000 for c in cols)

    return done


def screenshot(rrd: Path, png: Path, kind: str, roles: int, timeout: float = 300.0) -> float:
    from vitreo.eval import browser

    with browser.viewer(rrd, *SIZE) as (page, url, _):
        shot, seconds = browser.screenshot_when(page, url, _drawn(kind, roles), timeout, settle_s=12.0)
    if shot is None or seconds is None:
        raise RuntimeError(f"the viewer did not draw {rrd} within {timeout} s")
    png.write_bytes(shot)
    return seconds


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="docs", help="folder of the PNGs")
    p.add_argument("--work", default="outputs/screenshots", help="folder of the runs and recordings")
    p.add_argument("--demos", type=int, default=20)
    p.add_argument("--bc-steps", type=int, default=1500)
    args = p.parse_args(argv)

    from vitreo.eval import browser

    if browser.chromium() is None:
        print("Chromium is not installed (Debian package 'chromium')", file=sys.stderr)
        return 2
    from vitreo.datasets.demos import DemosConfig
    from vitreo.datasets.demos import run as run_demos
    from vitreo.eval.run import EvalConfig
    from vitreo.train.bc import BCConfig
    from vitreo.train.bc import train as train_bc

    out, work = Path(args.out), Path(args.work)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    demos, bc = work / "demos", work / "bc"
    if not (bc / "checkpoints" / "last").exists():
        shutil.rmtree(demos, ignore_errors=True)
        print(f"[1/4] {args.demos} expert demonstrations and BC ({args.bc_steps} steps)")
        run_demos(DemosConfig(episodes=args.demos, root=str(demos), workers=2, progress=False))
        train_bc(BCConfig(dataset=str(demos), out=str(bc), steps=args.bc_steps, save_every=args.bc_steps,
                          progress=False))
    print("[2/4] BC vs the analytic baseline on the grid of visible targets")
    cfg = EvalConfig(policy=str(bc), baseline="analytic", targets="grid", out=str(work / "eval"), workers=2,
                     rerun_episodes=3, progress=False)
    ep_rrd, sum_rrd = work / "eval_episode.rrd", work / "eval_summary.rrd"
    _record_eval(cfg, {"episode 1": str(ep_rrd), "summary": str(sum_rrd)})
    print("[3/4] the analytic experts on the two-arm eye rotation and the tool change")
    two = EvalConfig(env_id="vitreo/EyeRotation-TwoArm-v0", policy="analytic", episodes=1, out=str(work / "two"),
                     rerun_episodes=1, progress=False)
    two_rrd = work / "two_arm.rrd"
    _record_eval(two, {"episode 0": str(two_rrd)})
    tc = EvalConfig(env_id="vitreo/ToolChange-iORBIS-v0", policy="analytic", episodes=1, out=str(work / "tc"),
                    rerun_episodes=1, progress=False)
    tc_rrd = work / "tool_change.rrd"
    _record_eval(tc, {"episode 0": str(tc_rrd)})
    print("[4/4] screenshots in the web viewer")
    for rrd, name, kind, roles in ((ep_rrd, "dashboard_eval_episode.png", "episode", 2),
                                   (sum_rrd, "dashboard_eval_summary.png", "summary", 2),
                                   (two_rrd, "dashboard_two_arm.png", "episode", 1),
                                   (tc_rrd, "dashboard_tool_change.png", "episode", 1)):
        s = screenshot(rrd, out / name, kind, roles)
        print(f"  {out / name} (drawn after {s:.0f} s)")
    print(f"done in {time.monotonic() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
