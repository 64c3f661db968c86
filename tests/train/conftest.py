import pytest

from vitreo.datasets.demos import DemosConfig, run


@pytest.fixture(scope="session")
def demos50(tmp_path_factory):
    """50 expert demonstrations of the reach task (two workers)."""
    root = tmp_path_factory.mktemp("train") / "demos50"
    run(DemosConfig(root=str(root), episodes=50, workers=2, progress=False))
    return root


@pytest.fixture(scope="session")
def demos_small(tmp_path_factory):
    root = tmp_path_factory.mktemp("train") / "demos_small"
    run(DemosConfig(root=str(root), episodes=3, progress=False))
    return root


@pytest.fixture
def small_dagger_reach(tmp_path):
    """A function that trains a small DAgger run on a reach task (2 rounds of 10 episodes, ``bc_steps``)
    and evaluates it on ``episodes`` seeded targets from ``eval_seed`` (none a rollout or log seed of the
    run); returns the metrics and each episode's start and final tip-to-goal distance [mm]."""
    import numpy as np

    import vitreo.envs as venvs
    from vitreo.eval.config import EvalConfig
    from vitreo.eval.run import run as run_eval
    from vitreo.train.config import DAggerConfig
    from vitreo.train.dagger import train

    def go(env_id: str, bc_steps: int = 2000, episodes: int = 20, eval_seed: int = 1000, **env_kwargs):
        out = tmp_path / "dagger"
        train(DAggerConfig(env_id=env_id, out=str(out), rounds=2, bc_steps=bc_steps, episodes_per_round=10,
                           initial_episodes=10, eval_episodes=0, progress=False))
        m = run_eval(EvalConfig(env_id=env_id, policy=str(out), baseline=None, episodes=episodes, seed=eval_seed,
                                out=str(tmp_path / "eval"), progress=False))
        env = venvs.make(env_id, **env_kwargs)
        ix = [list(env.unwrapped.STATE_LABELS).index(f"tip_to_goal_{a}_mm") for a in "xyz"]
        start = [float(np.linalg.norm(env.reset(seed=e["seed"])[0][ix])) for e in m["per_episode"]]
        env.close()
        return m, start, [e["final_tip_error_mm"] for e in m["per_episode"]]

    return go
