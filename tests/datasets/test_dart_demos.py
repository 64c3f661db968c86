"""`vitreo demos --action-noise` (DART): noisy executed commands, the expert's clean commands as labels."""

import json

import numpy as np
import pytest

from vitreo.datasets.check import check_dataset
from vitreo.datasets.demos import DemosConfig, run
from vitreo.datasets.rollout import NoisyCommands


def _side(root):
    return json.loads((root / "meta" / "vitreo.json").read_text())


def _actions(root):
    import pyarrow.parquet as pq

    return np.concatenate([np.stack(pq.read_table(f, columns=["action"]).column("action").to_numpy(zero_copy_only=False))
                           for f in sorted((root / "data").rglob("*.parquet"))])


def test_noisy_demos_label_the_way_back_and_record_their_noise(tmp_path):
    kw = dict(episodes=3, target_region="visible", seed=100000, progress=False)
    plain, noisy, again = tmp_path / "plain", tmp_path / "noisy", tmp_path / "again"
    run(DemosConfig(root=str(plain), **kw))
    run(DemosConfig(root=str(noisy), action_noise=0.1, **kw))
    assert _side(plain)["action_noise"] == 0.0 and _side(noisy)["action_noise"] == 0.1
    eps = _side(noisy)["episodes"]
    assert len(eps) == 3 and all(e["fault"] is None for e in eps)  # kept when fault-free, success or not
    assert all(e.get("kept_failure", False) == (not e["success"]) for e in eps)  # the unsuccessful are flagged
    assert "DART" in (noisy / "README.md").read_text() and "DART" not in (plain / "README.md").read_text()
    assert check_dataset(noisy)[0] == []  # `vitreo dataset check`: no problem
    # the expert decelerates onto the goal, so its own demos never command the insertion (d3) outward; the
    # noisy rollouts pass the goal and their labels are the expert's way back
    a_plain, a_noisy = _actions(plain), _actions(noisy)
    assert a_plain[:, 2].max() < 0 < a_noisy[:, 2].max()
    assert np.abs(a_noisy).max() <= 1.0
    # the noise is drawn from the episode's seed: the same recording again is the same data
    run(DemosConfig(root=str(again), action_noise=0.1, **kw))
    np.testing.assert_array_equal(_actions(again), a_noisy)
    # a dataset's noise cannot change mid-way, nor be added to one recorded without it
    with pytest.raises(ValueError, match="action_noise"):
        run(DemosConfig(root=str(noisy), action_noise=0.0, **{**kw, "episodes": 4}))
    with pytest.raises(ValueError, match="action_noise"):
        run(DemosConfig(root=str(plain), action_noise=0.1, **{**kw, "episodes": 4}))


class _Constant:
    def __init__(self, a):
        self.a, self.seeds = np.asarray(a, dtype=np.float32), []

    def reset(self, seed=None):
        self.seeds.append(seed)

    def act(self, obs):
        return self.a


def test_noisy_commands_are_seeded_clipped_and_centred_on_the_policy():
    base = _Constant([0.0, 0.99, -0.5])
    noisy = NoisyCommands(base, 0.1)
    draws = []
    for _ in range(2):
        noisy.reset(7)
        draws.append(np.array([noisy.act(None) for _ in range(2000)]))
    np.testing.assert_array_equal(draws[0], draws[1])  # the episode's seed fixes the noise
    assert base.seeds == [7, 7]  # the wrapped policy is reset with the episode
    d = draws[0]
    assert d.max() <= 1.0 and (d[:, 1] == 1.0).any()  # clipped to the action space
    np.testing.assert_allclose(d[:, 0].mean(), 0.0, atol=0.01)
    np.testing.assert_allclose(d[:, 0].std(), 0.1, rtol=0.05)
    noisy.reset(8)
    assert not np.array_equal(np.array([noisy.act(None) for _ in range(2000)]), d)
    np.testing.assert_array_equal(NoisyCommands(base, 0.0).act(None), base.a)


def test_the_label_is_the_clean_command_of_the_same_call():
    class Counting(_Constant):
        calls = 0

        def act(self, obs):
            self.calls += 1
            return self.a + np.float32(self.calls)  # a stateful policy: each call differs

    base = Counting([0.0, 0.0])
    noisy = NoisyCommands(base, 0.1)
    label = noisy.labeler()
    noisy.reset(3)
    label.reset(3)
    for k in range(1, 4):
        noisy.act(None)
        np.testing.assert_array_equal(label.act(None), [k, k])  # the command of this step, not a second call
    assert base.calls == 3
