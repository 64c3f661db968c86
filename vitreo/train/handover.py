"""``vitreo train bc --image-feed handover``: the hand-over pixel policy of :mod:`vitreo.policies.handover`,
its four parts trained one after the other in one run.

``--steps N`` is the controller's (``mlp``) gradient steps at ``--batch-size``; the three image heads get
the fractions :data:`PART_STEPS` of N at :data:`HEAD_BATCH` images, so ``--steps 20000`` is the recipe of
README issue #14 point 6 (20,000 / 6000 / 3000 / 6000 steps). The run's step counts through the parts in
the order of :data:`vitreo.policies.handover.PARTS`; ``log.csv`` names the part of every row. Each part has
its own AdamW optimizer, cosine schedule and batch generator (seeded from ``--seed`` and the part's
place), so a run resumed from any checkpoint ends with the weights an uninterrupted run ends with.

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
from vitreo.train.common import (CheckpointError, CsvLog, latest_checkpoint, rng_state, save_checkpoint,
                                 seed_everything, set_rng_state)
from vitreo.train.config import BCConfig

# Each image head's gradient steps per controller step (chosen, README issue #14 point 6: with --steps 20000,
# wide 6000, zoom 3000 and fine 6000 steps, where the heads' losses had levelled off on their training batches)
PART_STEPS = {"mlp": 1.0, "wide": 0.3, "zoom": 0.15, "fine": 0.3}
# Images per gradient step of an image head (chosen: 64 frames of two 128 x 128 views keep a step at about
# 0.1-0.2 s on one core; README point 6)
HEAD_BATCH = 64


def part_plan(steps: int) -> list[tuple[str, int]]:
    """(part, gradient steps) in training order for ``--steps``."""
    return [(p, max(1, round(PART_STEPS[p] * steps))) for p in PARTS]


def check_data(cfg: BCConfig, data) -> dict[str, list[int]]:
    """The state indices the policy uses; a clear error where the dataset (an ``InMemoryDemos``) cannot train it."""
    if data.images is None or data.zoom_images is None:
        raise ValueError(f"--image-feed handover needs the microscope image and the zoom view: record {cfg.dataset} "
                         "with `vitreo demos --obs pixels --zoom-view` (README issue #14 point 6 adds "
                         "--target-marker crosshair --target-region visible)")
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
        x = torch.cat([st[:, ix["joints"]], st[:, ix["tip"]], st[:, ix["goal"]], st[:, ix["g2t"]]], -1)
        net.x_mean.copy_(x.mean(0))
        net.x_std.copy_(x.std(0).clamp_min(1e-3))
        net.a_mean.copy_(torch.as_tensor(data.action_mean, dtype=torch.float32))
        net.a_std.copy_(torch.as_tensor(data.action_std, dtype=torch.float32))
        net.g_mean.copy_(st[:, ix["goal"]].mean(0))
        net.g_std.copy_(st[:, ix["goal"]].std(0).clamp_min(1e-3))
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
        ck = latest_checkpoint(out, ("model.safetensors", "bc_config.json", "trainer.pt"))
        try:
            from safetensors.torch import load_file

            net.load_state_dict(load_file(str(ck / "model.safetensors")))
            saved = torch.load(ck / "trainer.pt", weights_only=False)
        except Exception as exc:  # noqa: BLE001
            raise CheckpointError(f"checkpoint {ck} is unreadable: {type(exc).__name__}: {exc}") from exc
        set_rng_state(saved["rng"])
        step = int(saved["step"])
    log = CsvLog(out / "log.csv", ["step", "part", "part_step", "loss", "lr", "samples_per_s"], keep_until=step)
    bar = tqdm(total=total, initial=step, desc="train bc (handover)", unit="step", disable=not cfg.progress)
    a_mean, a_std = net.a_mean, net.a_std
    losses: dict[str, float] = {}
    start = 0
    for k, (part, n) in enumerate(plan):
        end, first = start + n, start
        start = end
        if step >= end:
            continue
        module = getattr(net, part)
        opt = torch.optim.AdamW(module.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s, n=n: 0.5 * (1 + math.cos(math.pi * min(s, n) / n)))
        gen = torch.Generator().manual_seed(cfg.seed * len(PARTS) + k)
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
            s = data.state[idx]
            if part == "mlp":
                pred, target = net.mlp(net.controller_inputs(s)), (data.actions[idx, 0] - a_mean) / a_std
            elif part == "wide":
                img = data.images[idx].float() / 255.0
                pred, target = net.wide(img), (s[:, ix["goal"]] - net.g_mean) / net.g_std
            else:
                zoom = data.zoom_images[idx].float() / 255.0
                pred, target = module(zoom), near_target(s[:, ix["g2t"]])
            loss = ((pred - target) ** 2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            step += 1
            t_total += time.perf_counter() - t0
            samples += batch
            losses[part] = loss.item()
            bar.update(1)
            if (step - first) % cfg.log_every == 0 or step == end:
                bar.set_postfix(loss=f"{losses[part]:.5f}")
                log.write(step=step, part=part, part_step=step - first, loss=losses[part], lr=sched.get_last_lr()[0],
                          samples_per_s=samples / t_total)
            if step % cfg.save_every == 0 or step == end:
                save_checkpoint(out, step, write_ck)
        module.eval()
    bar.close()
    log.close()
    return {"run": str(out), "steps": step, "final_loss": losses.get("fine", float("nan")),
            "part_losses": losses, "parts": dict(plan), "episodes": data.episodes, "frames": data.n}
