"""``vitreo train bc --image-feed handover``: the hand-over pixel policy of :mod:`vitreo.policies.handover`,
its four parts trained one after the other in one run, then DAgger on its two zoom heads.

``--steps N`` is the controller's (``mlp``) gradient steps at ``--batch-size``; the three image heads and the
DAgger stages get the fractions :data:`PART_STEPS` of N at :data:`HEAD_BATCH` images, so ``--steps 20000``
is the recipe of README issue #14 points 6, 8 and 9 (20,000 / 6000 / 3000 / 6000 steps, then 3000 / 3000 in
each of :data:`HEAD_DAGGER_ROUNDS` rounds). The run's step counts through the stages in the order of
:data:`STAGES` (the four parts, then the DAgger rounds on the two zoom heads: the policy's rollouts, their
frames labelled by the simulator, the heads fine-tuned on every round's frames so far); ``log.csv`` names the
stage of every row. The wide head is also taught where the target marker lies in its image
(:data:`MARKER_WEIGHT`; ``log.csv``'s ``marker_ce``). Each stage has its own AdamW optimizer, cosine schedule
and batch generator (seeded from ``--seed`` and the stage's place), so a run resumed from any checkpoint ends
with the weights an uninterrupted run ends with.

Options of the BC net that the hand-over policy has no use for (chunk, hidden, layers, loss, state input,
image encoder, auxiliary head) are ignored: it predicts one action from its fixed inputs.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import torch
from tqdm import tqdm

from vitreo.policies.handover import (PARTS, POOL_MM, HandoverConfig, HandoverNet, near_target, save_handover,
                                      state_slices)
from vitreo.train.common import CsvLog, load_latest_weights, rng_state, save_checkpoint, seed_everything, set_rng_state
from vitreo.train.config import BCConfig

# Each image head's gradient steps per controller step (chosen, README issue #14 point 6: with --steps 20000,
# wide 6000, zoom 3000 and fine 6000 steps, where the heads' losses had levelled off on their training batches;
# then 3000 steps each of the zoom heads' DAgger fine-tuning in every round, points 8 and 9)
# DAgger on the zoom heads, in HEAD_DAGGER_ROUNDS rounds: in each the policy as trained so far is rolled out,
# every frame it visits is labelled by the simulator's true goal - tip, and the zoom and fine heads are
# fine-tuned on the demonstrations' frames and every round's so far (README issue #14 point 8: the heads had
# learnt the demonstrations' frames, not those of the states their own estimates lead to; point 9: a second
# round, chosen after a scratch trial of it on training seed 2, 0.749 -> 0.882 on the grid)
HEAD_DAGGER_ROUNDS = 2


def dagger_stage(head: str, rnd: int) -> str:
    """The stage name of round ``rnd`` (1, 2, ...) of the ``head``'s DAgger: ``zoom_dagger``, ``zoom_dagger2``."""
    return f"{head}_dagger" + ("" if rnd == 1 else str(rnd))


def stage_head_round(stage: str) -> tuple[str, int]:
    """(head, DAgger round; 0 for the four parts) of a stage name."""
    head, _, rest = stage.partition("_dagger")
    return (head, 0) if head == stage else (head, int(rest or 1))


DAGGER_STAGES = tuple(dagger_stage(h, r) for r in range(1, HEAD_DAGGER_ROUNDS + 1) for h in ("zoom", "fine"))
PART_STEPS = {"mlp": 1.0, "wide": 0.3, "zoom": 0.15, "fine": 0.3} | {st: 0.15 for st in DAGGER_STAGES}
# The training stages in order: the four parts, then the DAgger rounds on the zoom heads
STAGES = ("mlp", "wide", "zoom", "fine", *DAGGER_STAGES)
# DAgger on the heads (chosen, README point 8): the policy's rollouts per round (reach episodes with the dataset's
# target region; round r's episode k of training seed s: seed HEAD_DAGGER_SEED + (r - 1) * ROUND_SEED_STRIDE +
# HEAD_DAGGER_EPISODES * s + k, none of the seeds the README evaluates on) and the fine-tuning's learning rate
# as a fraction of BC's learning rate (BCConfig.lr; a fine-tuning, from trained weights).
HEAD_DAGGER_EPISODES = 100
HEAD_DAGGER_SEED = 20_000
ROUND_SEED_STRIDE = 1_000_000
FINETUNE_LR_FACTOR = 0.3
FRAMES_DIR = "head_dagger"  # in the run folder: round 1's rollouts' zoom frames and labels, kept for --resume


def frames_dir(rnd: int) -> str:
    """The run's folder of round ``rnd``'s rollout frames (``head_dagger``, ``head_dagger2``, ...)."""
    return FRAMES_DIR + ("" if rnd == 1 else str(rnd))


# The wide head's marker keypoint (README issue #14 point 9): besides regressing the goal, the wide head is taught
# where the target marker lies in its image: the softmax of its keypoint MARKER_KEYPOINT is fitted (cross-entropy)
# to a Gaussian of MARKER_SIGMA_CELLS feature-map cells (chosen: one cell, about 0.3 mm on the retina) around
# the marker's projection, computed from the simulator's goal and eye rotation (privileged, as the regression's
# labels are; never read at run time). Without it a keypoint found the marker by chance: the wide head's goal
# loss stalled at 0.04-0.12 in 3 of 6 trainings (0.0003-0.006 in the others); in the two stalled ones looked at
# (seed 2; seed 0 on 200 demos) no keypoint's position followed the marker's (R^2 <= 0.84, against 1.00 for one
# keypoint of seeds 0 and 1), their softmaxes spread over the bright rim of the pupil and the tool. Weight
# (chosen once, not tuned): 1; on seed 2's initialisation the goal loss after 1500 steps was 0.068 without it
# and 0.0013 with it. (Taught to the zoom head the same way it did not help, and is not done: on seed 1 its
# cross-entropy stayed at 3.4-3.5 over 750 steps and its goal loss trailed the plain head's, 0.0071 against
# 0.0027 at step 500; there the target dot is 0.5 mm = 8 cells across, far wider than the one-cell Gaussian,
# and the instrument covers it as the tip closes in.)
MARKER_WEIGHT = 1.0
MARKER_SIGMA_CELLS = 1.0
# Images per gradient step of an image head (chosen: 64 frames of two 128 x 128 views keep a step at about
# 0.1-0.2 s on one core; README point 6)
HEAD_BATCH = 64


def part_plan(steps: int) -> list[tuple[str, int]]:
    """(part, gradient steps) in training order for ``--steps``."""
    return [(p, max(1, round(PART_STEPS[p] * steps))) for p in STAGES]


def _part_seed(seed: int, k: int) -> int:
    """The batch generator's seed of stage ``k`` (the four parts' and round 1's as before later rounds existed)."""
    if k < len(PARTS):
        return seed * len(PARTS) + k
    if k < len(PARTS) + 2:
        return 1_000_000 + seed * len(PARTS) + k
    return 2_000_000 + seed * len(STAGES) + k


def collect_head_frames(cfg: BCConfig, net: HandoverNet, data, out: Path,
                        rnd: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    """The zoom frames (uint8, N x 3 x H x W) and true (goal - tip)_xy of HEAD_DAGGER_EPISODES rollouts of the
    policy ``net`` is now (DAgger round ``rnd``), written to ``out/frames_dir(rnd)`` (atomically: a resumed run
    reads them back rather than rolling out a policy whose heads are part-tuned)."""
    import os

    import gymnasium as gym
    import numpy as np

    import vitreo.envs  # noqa: F401  (registers the envs)
    from vitreo.datasets.store import read_sidecar
    from vitreo.envs.retinal_reach import DEFAULT_TARGET_REGION
    from vitreo.policies.handover import HandoverPolicy

    folder = out / frames_dir(rnd)
    if (folder / "done").is_file():
        return (torch.as_tensor(np.load(folder / "zoom.npy")), torch.as_tensor(np.load(folder / "g2t.npy")))
    side = read_sidecar(Path(cfg.dataset))
    # the region its demonstrations were drawn in (one recorded before the option: the default patch, as
    # vitreo.eval.run.training_region reads it)
    spec = side.get("target_region") or {"name": DEFAULT_TARGET_REGION}
    region = spec["name"] if isinstance(spec, dict) else spec
    net.eval()
    pol = HandoverPolicy(net)
    env = gym.make(side.get("env_id", "vitreo/RetinalReach-iORBIS-v0"), obs_mode="pixels", zoom_view=True,
                   target_marker=data.target_marker, target_region=region)
    g2t_ix = net.ix_g2t.numpy()
    frames, labels = [], []
    try:
        for k in tqdm(range(HEAD_DAGGER_EPISODES), desc=f"handover: round {rnd}'s rollouts for the heads", unit="ep",
                      disable=not cfg.progress, leave=False):
            obs, _ = env.reset(seed=HEAD_DAGGER_SEED + (rnd - 1) * ROUND_SEED_STRIDE
                               + HEAD_DAGGER_EPISODES * cfg.seed + k)
            pol.reset()
            while True:
                frames.append(np.ascontiguousarray(obs["pixels_zoom"].transpose(2, 0, 1)))
                labels.append(np.asarray(obs["state"], dtype=np.float32)[g2t_ix])
                obs, _, term, trunc, _ = env.step(pol.act(obs))
                if term or trunc:
                    break
    finally:
        env.close()
    zoom, g2t = np.stack(frames), np.stack(labels)
    tmp = out / (frames_dir(rnd) + ".tmp")
    if tmp.exists():
        import shutil

        shutil.rmtree(tmp)
    tmp.mkdir()
    np.save(tmp / "zoom.npy", zoom)
    np.save(tmp / "g2t.npy", g2t)
    (tmp / "done").write_text(f"{HEAD_DAGGER_EPISODES} episodes, {len(zoom)} frames\n")
    os.replace(tmp, folder)
    return torch.as_tensor(zoom), torch.as_tensor(g2t)


# The state entries the marker's projection reads (training only; vitreo.envs.retinal_reach's iORBIS state)
MARKER_STATE_NAMES = ("goal_x_mm", "goal_y_mm", "goal_z_mm", "eye_rotvec_x_rad", "eye_rotvec_y_rad",
                      "eye_rotvec_z_rad")


def wide_marker_xy(state: torch.Tensor, names: list[str]) -> torch.Tensor:
    """(N, 2): where the target marker's centre lies in the wide microscope image ([-1, 1] from edge to edge, x
    to the right, y down), for a batch of the iORBIS reach's states.

    The marker sits on the retinal target, STANDOFF_MM below the goal along the eye's radius
    (``eye.standoff_point``); the eye frame turns by the state's rotation vector about the eye centre; the
    microscope camera looks straight down from MICROSCOPE_HEIGHT_M above the eye centre, image up = world +y
    (``vitreo.robots.iorbis.model``), a pinhole of MICROSCOPE_FOVY_DEG."""
    import numpy as np
    from scipy.spatial.transform import Rotation

    from vitreo.envs.retinal_reach import STANDOFF_MM
    from vitreo.robots.iorbis.model import MICROSCOPE_FOVY_DEG, MICROSCOPE_HEIGHT_M

    s = np.asarray(state, dtype=np.float64)[:, state_slices(names, {"marker": MARKER_STATE_NAMES})["marker"]]
    goal = s[:, :3]
    target = goal * (1.0 + STANDOFF_MM / np.linalg.norm(goal, axis=1, keepdims=True))
    world = Rotation.from_rotvec(s[:, 3:]).apply(target)  # mm, from the eye centre
    depth = MICROSCOPE_HEIGHT_M * 1e3 - world[:, 2]
    half = np.tan(np.radians(MICROSCOPE_FOVY_DEG / 2.0))
    return torch.as_tensor(np.stack([world[:, 0] / depth / half, -world[:, 1] / depth / half], axis=1),
                           dtype=torch.float32)


def marker_loss(logits: torch.Tensor, marker_xy: torch.Tensor) -> torch.Tensor:
    """Cross-entropy of the marker keypoint's softmax (``logits``: B x h x w, the encoder's map at half the
    image's resolution) against a Gaussian of MARKER_SIGMA_CELLS cells around the marker (``marker_xy``: B x 2,
    image coordinates in [-1, 1] from :func:`wide_marker_xy`). Map cell ``j`` is centred on image pixel ``2 j``
    (the encoder's 5 x 5 stride-2 convolution, padding 2), pixel ``i`` covering [i, i + 1) of the image's
    2 w pixels."""
    b, h, w = logits.shape
    col = ((marker_xy[:, :1] + 1.0) * w - 0.5) / 2.0  # (B, 1): the marker's place in cells
    row = ((marker_xy[:, 1:] + 1.0) * h - 0.5) / 2.0
    gx = torch.exp(-0.5 * ((torch.arange(w)[None] - col) / MARKER_SIGMA_CELLS) ** 2)
    gy = torch.exp(-0.5 * ((torch.arange(h)[None] - row) / MARKER_SIGMA_CELLS) ** 2)
    q = (gy[:, :, None] * gx[:, None, :]).reshape(b, h * w)
    q = q / q.sum(-1, keepdim=True).clamp_min(1e-12)
    return -(q * torch.log_softmax(logits.reshape(b, h * w), dim=-1)).sum(-1).mean()


def check_data(cfg: BCConfig, data) -> dict[str, list[int]]:
    """The state indices the policy uses; a clear error where the dataset (an ``InMemoryDemos``) cannot train it."""
    if cfg.fine_inputs != "none" or cfg.fine_outputs > 0:
        raise ValueError("--image-feed handover takes no --fine-inputs / --fine-outputs (its controller has its own "
                         "inputs, vitreo.policies.handover)")
    if data.images is None or data.zoom_images is None:
        raise ValueError(f"--image-feed handover needs the microscope image and the zoom view: record {cfg.dataset} "
                         "with `vitreo demos --obs pixels --zoom-view` (README issue #14 point 6 adds "
                         "--target-marker crosshair --target-region visible)")
    state_slices(data.state_names, {"marker": MARKER_STATE_NAMES})  # what the marker's projection reads
    return state_slices(data.state_names)


def check_resumed_steps(out: Path, cfg: BCConfig) -> None:
    """``--resume``: the parts' step counts follow from --steps, so another value would move their bounds."""
    from vitreo.runs import run_config

    was = run_config(out).get("steps")
    if was != cfg.steps:
        raise ValueError(f"--resume: the hand-over run in {out} was started with --steps {was}; its parts' "
                         f"steps follow from it, so resume it with --steps {was}")


def fit(cfg: BCConfig, data, out: Path, resume: bool) -> dict:
    """Train (or, with ``resume``, continue from the latest checkpoint of) the hand-over run in ``out`` on
    ``data`` (an ``InMemoryDemos``); :func:`vitreo.train.bc.train` loads the data, holds the run's lock and
    prepares and checks the run folder."""
    ix = check_data(cfg, data)
    seed_everything(cfg.seed)
    net = HandoverNet(HandoverConfig(state_dim=int(data.state.shape[1]), action_dim=int(data.action_dim),
                                     indices=ix, target_marker=data.target_marker))
    st = data.state
    with torch.no_grad():
        x = net.controller_features(st)
        net.x_mean.copy_(x.mean(0))
        net.x_std.copy_(x.std(0).clamp_min(1e-3))
        net.a_mean.copy_(torch.as_tensor(data.action_mean, dtype=torch.float32))
        net.a_std.copy_(torch.as_tensor(data.action_std, dtype=torch.float32))
        net.g_mean.copy_(st[:, ix["goal"]].mean(0))
        net.g_std.copy_(st[:, ix["goal"]].std(0).clamp_min(1e-3))
    marker = wide_marker_xy(st, data.state_names)
    g2t_dist = st[:, ix["g2t"]].norm(dim=-1)
    pools = {"mlp": torch.arange(data.n), "wide": torch.arange(data.n)}
    for part, mm in POOL_MM.items():
        pools[part] = torch.nonzero(g2t_dist < mm).flatten()
        if len(pools[part]) == 0:
            raise ValueError(f"--image-feed handover: no frame of {cfg.dataset} has its target within {mm} mm of the "
                             f"tip, so the {part} head has nothing to learn from")
    plan = part_plan(cfg.steps)
    total = sum(n for _, n in plan)
    step, saved = 0, None
    if resume:
        saved = load_latest_weights(out, net)
        set_rng_state(saved["rng"])
        step = int(saved["step"])
    log = CsvLog(out / "log.csv", ["step", "part", "part_step", "loss", "marker_ce", "lr", "samples_per_s"],
                 keep_until=step)
    bar = tqdm(total=total, initial=step, desc="train bc (handover)", unit="step", disable=not cfg.progress)
    a_mean, a_std = net.a_mean, net.a_std
    losses: dict[str, float] = {}
    start = 0
    # the demonstrations' and the rollouts' zoom frames and labels of the DAgger rounds so far
    extra, extra_round, log_rollouts = None, 0, 0
    for k, (part, n) in enumerate(plan):
        end, first = start + n, start
        start = end
        if step >= end:
            continue
        head, rnd = stage_head_round(part)
        module = getattr(net, head)
        if rnd:  # DAgger on the zoom heads: the policy's own frames, every round's so far, beside the demos'
            while extra_round < rnd:  # the rounds not yet held: rolled out now, or read back on --resume
                extra_round += 1
                z, g = collect_head_frames(cfg, net, data, out, extra_round)
                frames, labels = extra or (data.zoom_images, st[:, ix["g2t"]])
                extra = (torch.cat([frames, z]), torch.cat([labels, g]))
                log_rollouts += len(z)
            pools[part] = torch.nonzero(extra[1].norm(dim=-1) < POOL_MM[head]).flatten()
        lr = cfg.lr * (FINETUNE_LR_FACTOR if part != head else 1.0)
        opt = torch.optim.AdamW(module.parameters(), lr=lr, weight_decay=cfg.weight_decay)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s, n=n: 0.5 * (1 + math.cos(math.pi * min(s, n) / n)))
        gen = torch.Generator().manual_seed(_part_seed(cfg.seed, k))
        if saved is not None and saved.get("part") == part and step > first:
            opt.load_state_dict(saved["optimizer"])
            sched.load_state_dict(saved["scheduler"])
            gen.set_state(saved["generator"])
        pool, batch = pools[part], (cfg.batch_size if part == "mlp" else HEAD_BATCH)
        bar.set_description(f"train bc (handover: {part})")
        module.train()
        t_total, samples = 0.0, 0

        def write_ck(folder: Path) -> None:
            save_handover(net, folder)
            torch.save({"part": part, "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                        "generator": gen.get_state(), "rng": rng_state(), "step": step}, folder / "trainer.pt")

        while step < end:
            t0 = time.perf_counter()
            idx = pool[torch.randint(0, len(pool), (batch,), generator=gen)]
            s = data.state[idx] if part == head else None
            if part == "mlp":
                pred, target = net.mlp(net.controller_inputs(s)), (data.actions[idx, 0] - a_mean) / a_std
            elif part == "wide":
                img = data.images[idx].float() / 255.0
                pred, logits = net.wide.forward_marker(img)
                target = (s[:, ix["goal"]] - net.g_mean) / net.g_std
                ce = marker_loss(logits, marker[idx])
            elif part != head:
                zoom = extra[0][idx].float() / 255.0
                pred, target = module(zoom), near_target(extra[1][idx])
            else:
                zoom = data.zoom_images[idx].float() / 255.0
                pred, target = module(zoom), near_target(s[:, ix["g2t"]])
            loss = ((pred - target) ** 2).mean()
            opt.zero_grad(set_to_none=True)
            (loss + MARKER_WEIGHT * ce if part == "wide" else loss).backward()
            opt.step()
            sched.step()
            step += 1
            t_total += time.perf_counter() - t0
            samples += batch
            losses[part] = loss.item()
            bar.update(1)
            if (step - first) % cfg.log_every == 0 or step == end:
                bar.set_postfix(loss=f"{losses[part]:.5f}")
                log.write(step=step, part=part, part_step=step - first, loss=losses[part],
                          marker_ce=f"{ce.item():.5f}" if part == "wide" else "", lr=sched.get_last_lr()[0],
                          samples_per_s=samples / t_total)
            if step % cfg.save_every == 0 or step == end:
                save_checkpoint(out, step, write_ck)
        module.eval()
    bar.close()
    log.close()
    return {"run": str(out), "steps": step, "final_loss": losses.get(STAGES[-1], float("nan")),
            "part_losses": losses, "parts": dict(plan), "episodes": data.episodes, "frames": data.n,
            "rollout_frames": log_rollouts}
