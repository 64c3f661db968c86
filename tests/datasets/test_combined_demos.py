"""A combined LeRobotDataset of reaching and tool-change demonstrations (``vitreo demos --env A --env B``)."""

import json

import numpy as np
import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset

import vitreo  # noqa: F401
from vitreo.cli import main
from vitreo.datasets.check import check_dataset
from vitreo.datasets.combined import CombinedDemosConfig, common_layout, run
from vitreo.datasets.rollout import REACH_TASK
from vitreo.datasets.store import read_sidecar
from vitreo.envs import make
from vitreo.policies import make_expert

REACH = "vitreo/RetinalReach-iORBIS-v0"
CHANGE = "vitreo/ToolChange-iORBIS-v0"


@pytest.fixture(scope="module")
def combined(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds") / "combined"
    # through the command line, as documented in the README
    assert main(["demos", "--env", REACH, "--env", CHANGE, "--episodes", "1", "--root", str(root)]) == 0
    return root


def test_combined_dataset_loads_with_both_task_strings(combined):
    side = read_sidecar(combined)
    ds = LeRobotDataset(side["repo_id"], root=combined, video_backend="pyav")
    assert ds.num_episodes == 2
    starts = ds.meta.episodes["dataset_from_index"]
    tasks = [ds[int(i)]["task"] for i in starts]
    assert tasks[0] == REACH_TASK
    assert tasks[1].startswith("change to instrument ")
    assert [e["env_id"] for e in side["episodes"]] == [REACH, CHANGE]
    assert [e["task"] for e in side["episodes"]] == tasks
    layout = side["layout"]
    n_s, n_a = len(layout["state_labels"]), len(layout["action_names"])
    loader = torch.utils.data.DataLoader(ds, batch_size=64, shuffle=True, num_workers=0)
    n = 0
    for batch in loader:
        assert batch["observation.state"].shape[1:] == (n_s,) and batch["action"].shape[1:] == (n_a,)
        torch.testing.assert_close(batch["observation.environment_state"], batch["observation.state"][:, -12:])
        n += len(batch["action"])
    assert n == ds.num_frames
    problems, _ = check_dataset(combined)
    assert problems == []


def test_frames_are_the_environments_own_in_the_common_layout(combined):
    side = read_sidecar(combined)
    ds = LeRobotDataset(side["repo_id"], root=combined, video_backend="pyav")
    lay = side["layout"]
    labels, actions = lay["state_labels"], lay["action_names"]
    starts = ds.meta.episodes["dataset_from_index"]
    for i, ep in enumerate(side["episodes"]):
        env = make(ep["env_id"])
        base = env.unwrapped
        obs, _ = env.reset(seed=ep["seed"])
        act = make_expert(ep["env_id"], env).act(obs)
        frame = ds[int(starts[i])]
        state, action = frame["observation.state"].numpy(), frame["action"].numpy()
        for j, name in enumerate(base.STATE_LABELS):  # every entry of the env, found by its name
            assert state[labels.index(name)] == pytest.approx(float(obs[j]), abs=1e-6), name
        for j, name in enumerate(base.ACTION_NAMES[base.action_mode]):
            assert action[actions.index(name)] == pytest.approx(float(act[j]), abs=1e-6), name
        missing = [labels.index(x) for x in labels if x not in base.STATE_LABELS]
        assert np.all(state[missing] == 0.0)  # entries this env does not have are padded with 0
        missing_a = [actions.index(x) for x in actions if x not in base.ACTION_NAMES[base.action_mode]]
        assert np.all(action[missing_a] == 0.0)
    # the reaching episodes never command the stage or the clamp
    assert {"stage_x_vel_norm", "clamp_cmd"} <= set(actions)


def test_common_layout_puts_the_protocol_last_and_matches_names():
    envs = {REACH: make(REACH), CHANGE: make(CHANGE)}
    lay = common_layout(envs)
    assert lay.state_labels[-12:] == list(envs[REACH].unwrapped.STATE_LABELS[-12:])
    assert len(lay.state_labels) == len(set(lay.state_labels))
    for env_id, env in envs.items():
        names = list(env.unwrapped.STATE_LABELS)
        assert [lay.state_labels[i] for i in lay.state_index[env_id]] == names
    x = np.arange(39, dtype=np.float32)[None]
    padded = lay.pad_state(CHANGE, x)
    assert padded.shape == (1, len(lay.state_labels)) and padded.sum() == x.sum()


def test_combined_run_resumes_and_rejects_bad_input(combined):
    s = run(CombinedDemosConfig(env_ids=[REACH, CHANGE], episodes=1, root=str(combined), progress=False))
    assert s["written_now"] == 0 and s["episodes"] == 2
    with pytest.raises(ValueError, match="at least two"):
        run(CombinedDemosConfig(env_ids=[REACH], root=str(combined)))
    with pytest.raises(ValueError, match="repeat"):
        run(CombinedDemosConfig(env_ids=[REACH, REACH], root=str(combined)))
    with pytest.raises(ValueError, match="unknown environment id"):
        run(CombinedDemosConfig(env_ids=[REACH, "vitreo/Nope-v0"], root=str(combined)))
    info = json.loads((combined / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 2
