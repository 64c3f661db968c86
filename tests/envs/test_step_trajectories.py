"""env.step gives the trajectories it gave before its throughput work (issue #16).

``data/step_trajectories.npz`` was recorded with the step loop as it was before (commit e5f90cc): per
environment (and action mode), a few seeded episodes of the analytic expert and of random actions large
enough to end some in faults. Replaying the recorded actions must give the same observations, rewards,
episode ends, info values and faults. Regenerate (only to re-baseline on purpose) with
``uv run python tests/envs/test_step_trajectories.py``.

The two-arm tasks are the exception: their task mode resolves eq. (32), which is now assembled from its
block structure (``kinematics.eq32_system``) rather than from the paper's factor matrices, the same system
to round-off (``tests/robots/two_arm/test_two_arm_eq32.py``). Their replays must end the same way (lengths,
terminations, faults) and stay within ``ROUND_OFF_REL`` of the recording, except late in the constant
full-scale push, where the eye driven against the orbit amplifies a 1e-8 difference (the push's step 142)
to about 1 % by its 240th step: there only its first ``PUSH_CLOSE_STEPS`` steps are compared."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import vitreo  # noqa: F401
from vitreo.envs import make
from vitreo.policies import make_expert

DATA = Path(__file__).parent / "data" / "step_trajectories.npz"
CASES = {  # name: (env id, make kwargs)
    "iorbis": ("vitreo/RetinalReach-iORBIS-v0", {}),
    "iorbis_tip": ("vitreo/RetinalReach-iORBIS-v0", {"action_mode": "tip"}),
    "tool_change": ("vitreo/ToolChange-iORBIS-v0", {}),
    "tum": ("vitreo/RetinalReach-TUM-v0", {}),
    "tum_tip": ("vitreo/RetinalReach-TUM-v0", {"action_mode": "tip"}),
    "eye_rotation": ("vitreo/EyeRotation-TwoArm-v0", {}),
    "two_arm": ("vitreo/RetinalReach-TwoArm-v0", {}),
}
STEPS = 60  # per episode: enough to move, few enough to keep the file and the test small
ROUND_OFF_CASES = {"eye_rotation", "two_arm"}
# of each column's largest magnitude (measured: at most 1.2e-6, two_arm's random full-scale actions; eye_rotation 9e-11)
ROUND_OFF_REL = 1e-5
PUSH_CLOSE_STEPS = 100


def _episodes(env, expert):
    """(seed, policy) of the recorded episodes: the expert, gentle and large random actions, and a constant
    full-scale push (which ends in a fault)."""
    return [(0, "expert"), (1, 0.05), (2, 1.0), (3, "push")]


def rollout(name: str, actions: dict | None = None) -> dict:
    """Run the case's episodes; with ``actions`` (recorded) replay them instead of choosing."""
    env_id, kwargs = CASES[name]
    env = make(env_id, **kwargs)
    expert = make_expert(env_id, env) if kwargs.get("action_mode") is None else None
    out: dict[str, list] = {"obs": [], "reward": [], "terminated": [], "truncated": [], "actions": [],
                            "fault": [], "info": [], "step_of_episode": [], "obs_step_of_episode": [], "push": [],
                            "obs_push": []}
    i = 0
    for seed, policy in _episodes(env, expert):
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        push = rng.choice([-1.0, 1.0], env.action_space.shape).astype(np.float32)
        out["obs"].append(obs)
        out["obs_step_of_episode"].append(0)
        out["obs_push"].append(policy == "push")
        for step in range(STEPS if policy != "push" else 4 * STEPS):
            if actions is not None:
                a = actions[i]
            elif policy == "expert" and expert is not None:
                a = expert.act(obs)
            elif policy == "push":
                a = push
            else:
                scale = 0.05 if policy == "expert" else policy
                a = rng.uniform(-scale, scale, env.action_space.shape).astype(np.float32)
            i += 1
            obs, r, term, trunc, info = env.step(a)
            out["actions"].append(np.asarray(a, np.float32))
            out["obs"].append(obs)
            out["reward"].append(r)
            out["terminated"].append(term)
            out["truncated"].append(trunc)
            out["fault"].append(str(info.get("fault", "")))
            out["info"].append({k: float(v) for k, v in info.items() if k != "fault"})
            out["step_of_episode"].append(step + 1)
            out["push"].append(policy == "push")
            out["obs_step_of_episode"].append(step + 1)
            out["obs_push"].append(policy == "push")
            if term or trunc:
                break
    env.close()
    keys = sorted({k for d in out["info"] for k in d})
    res = {k: np.asarray(out[k]) for k in ("obs", "reward", "terminated", "truncated", "actions", "fault")}
    if actions is not None:  # where each row lies (replays only; not part of the recording)
        res.update({k: np.asarray(out[k]) for k in ("step_of_episode", "obs_step_of_episode", "push", "obs_push")})
    res["info_keys"] = np.asarray(keys)
    res["info"] = np.asarray([[d.get(k, np.nan) for k in keys] for d in out["info"]], dtype=float)
    return res


@pytest.fixture(scope="module")
def recorded():
    with np.load(DATA) as z:
        return {k: z[k] for k in z.files}


@pytest.mark.parametrize("name", sorted(CASES))
def test_replayed_trajectory_is_unchanged(name, recorded):
    rec = {k.split("/", 1)[1]: v for k, v in recorded.items() if k.startswith(name + "/")}
    assert rec, f"no recorded trajectory for {name}"
    now = rollout(name, actions=rec["actions"])
    assert len(now["reward"]) == len(rec["reward"])
    np.testing.assert_array_equal(now["terminated"], rec["terminated"])
    np.testing.assert_array_equal(now["truncated"], rec["truncated"])
    np.testing.assert_array_equal(now["fault"], rec["fault"])
    assert list(now["info_keys"]) == list(rec["info_keys"])
    if name not in ROUND_OFF_CASES:
        # identical, not close: the throughput work reorders no floating-point operation of the step
        np.testing.assert_array_equal(now["obs"], rec["obs"])
        np.testing.assert_array_equal(now["reward"], rec["reward"])
        np.testing.assert_array_equal(now["info"], rec["info"])
        return
    for key, prefix in (("obs", "obs_"), ("reward", ""), ("info", "")):
        got, want = np.asarray(now[key], float), np.asarray(rec[key], float)
        keep = ~now[prefix + "push"] | (now[prefix + "step_of_episode"] <= PUSH_CLOSE_STEPS)
        assert keep.sum() >= len(keep) - (4 * STEPS - PUSH_CLOSE_STEPS)  # only the push's late steps left out
        scale = np.nanmax(np.abs(want), axis=0) + 1e-12
        err = np.abs(got - want)[keep] / scale
        assert np.nanmax(err) <= ROUND_OFF_REL, f"{key}: {np.nanmax(err):.3g} of the column's scale"
        np.testing.assert_array_equal(np.isnan(got), np.isnan(want))


if __name__ == "__main__":
    arrays = {}
    for case in CASES:
        for k, v in rollout(case).items():
            arrays[f"{case}/{k}"] = v
        print(case, len(arrays[f"{case}/reward"]), "steps, faults:", sorted(set(arrays[f"{case}/fault"])))
    DATA.parent.mkdir(exist_ok=True)
    np.savez_compressed(DATA, **arrays)
    print("wrote", DATA)
