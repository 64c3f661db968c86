"""stable-baselines3 PPO / SAC on the reach task: learning, wrappers, save/load and resume."""

import json

import gymnasium as gym
import numpy as np
import pytest

import vitreo  # noqa: F401
from vitreo.eval.metrics import summarize
from vitreo.eval.run import rollout
from vitreo.policies import make_expert
from vitreo.policies.wrappers import ResidualWrapper, SafetyFilterWrapper
from vitreo.train.common import latest_checkpoint
from vitreo.policies.sb3 import SB3Policy
from vitreo.train.sb3 import SB3Config, train

ENV_ID = "vitreo/RetinalReach-iORBIS-v0"
PPO_MARGIN = 15.0  # return improvement over the initial policy required after 30k steps (stated margin)


def mean_return(policy, seeds):
    env = policy.wrap_env(gym.make(ENV_ID))
    return summarize([rollout(env, policy, s) for s in seeds])["mean_return"]


@pytest.mark.slow
def test_ppo_improves_the_return_within_a_short_budget(tmp_path):
    out = tmp_path / "ppo"
    # the constant rate: over so short a run PPO's default linear schedule (3e-4 -> 0) gives half the mean step
    # size (measured: +14.0 instead of the margin's 15 here); the schedule's own test is in test_obs_set_runs.py
    train(SB3Config(algo="ppo", out=str(out), steps=30_000, save_every=15_000, lr_schedule="constant",
                    progress=False))
    seeds = range(500, 510)
    initial = mean_return(SB3Policy.load(out, out / "checkpoints" / "step-000000000"), seeds)
    final = mean_return(SB3Policy.load(out), seeds)
    assert final >= initial + PPO_MARGIN, (initial, final)


def test_sac_checkpoint_resume_restores_buffer_normalization_and_step(tmp_path, monkeypatch):
    import tempfile

    from stable_baselines3 import SAC

    # SB3's default logger would make an empty SB3-<date-time> folder in the temporary folder per learn()
    systmp = tmp_path / "systmp"
    systmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(systmp))
    out = tmp_path / "sac"
    cfg = SB3Config(algo="sac", out=str(out), steps=1200, save_every=1200, n_envs=2, progress=False)
    train(cfg)
    ck = latest_checkpoint(out)
    assert ck.name == "step-000001200"
    m = SAC.load(ck / "model.zip")
    m.load_replay_buffer(ck / "replay_buffer.pkl")
    assert m.replay_buffer.size() * 2 == 1200  # 2 envs: 600 slots of 2 transitions
    r = train(SB3Config(algo="sac", out=str(out), steps=1600, save_every=1200, n_envs=2, progress=False), resume=True)
    assert r["steps"] == 1600
    m2 = SAC.load(latest_checkpoint(out) / "model.zip")
    m2.load_replay_buffer(latest_checkpoint(out) / "replay_buffer.pkl")
    assert m2.replay_buffer.size() * 2 == 1600  # the buffer carried over and grew
    # Adam's step count carried over: one gradient step per vector step after learning_starts=1000, i.e.
    # (1200-1000)/2 = 100 before the resume and 300 after it (only 200 were taken since the resume)
    st = m2.policy.actor.optimizer.state_dict()["state"]
    assert int(next(iter(st.values()))["step"]) == 300
    rows = (out / "log.csv").read_text().strip().splitlines()
    assert rows[-1].startswith("1600,")
    assert list(systmp.glob("SB3-*")) == []  # neither the new run nor the resumed one left a folder behind
    # save -> load -> same actions
    a, b = SB3Policy.load(out), SB3Policy.load(out)
    obs, _ = gym.make(ENV_ID).reset(seed=4)
    np.testing.assert_array_equal(a.act(obs), b.act(obs))
    # a corrupt checkpoint is a clear error
    (latest_checkpoint(out) / "model.zip").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="unreadable"):
        SB3Policy.load(out)


def test_sb3_save_load_same_actions(tmp_path):
    out = tmp_path / "ppo_small"
    train(SB3Config(algo="ppo", out=str(out), steps=1024, save_every=1024, n_envs=2, progress=False))
    a, b = SB3Policy.load(out), SB3Policy.load(out)
    env = gym.make(ENV_ID)
    obs, _ = env.reset(seed=1)
    for _ in range(10):
        x, y = a.act(obs), b.act(obs)
        np.testing.assert_array_equal(x, y)
        obs, *_ = env.step(x)


def test_safety_filter_keeps_the_tool_off_the_retina():
    env = SafetyFilterWrapper(gym.make(ENV_ID))
    env.reset(seed=0)
    for _ in range(300):  # full-speed insertion: unfiltered this hits the retina in under 3 s
        _, _, term, trunc, info = env.step(np.array([0.0, 0.0, -1.0, 0.0]))
        assert info.get("fault") is None
        if term or trunc:
            break
    s = env.stats()
    assert s["interventions"] > 0 and 0 < s["intervention_rate"] <= 1 and s["mean_correction"] > 0
    assert info["tip_radius_mm"] < env.unwrapped.eye.retina_radius_m * 1e3
    # and pulling out: the filter keeps the tip inside the trocar
    env.reset(seed=0)
    for _ in range(150):
        _, _, term, _, info = env.step(np.array([0.0, 0.0, 1.0, 0.0]))
        assert info.get("fault") is None
    assert info["trocar_depth_mm"] >= 0.9


def test_the_safety_filter_prices_its_corrections_in_the_reward(tmp_path):
    """`--safety-penalty` (default 0.1 with --safety-filter): each step's reward loses the penalty times
    the correction |a - a_safe|, so a policy cannot lean on the filter for free."""
    from vitreo.policies.wrappers import SAFETY_CORRECTION_PENALTY

    push = np.array([0.0, 0.0, -1.0, 0.0])  # full-speed insertion: the filter stops it before the retina
    plain, priced = SafetyFilterWrapper(gym.make(ENV_ID)), SafetyFilterWrapper(gym.make(ENV_ID), 0.5)
    plain.reset(seed=0)
    priced.reset(seed=0)
    corrected = 0
    for _ in range(200):
        _, r0, *_, i0 = plain.step(push)
        _, r1, *_, i1 = priced.step(push)
        assert i0["safety_correction"] == i1["safety_correction"]  # the same commands reach the robot
        assert r1 == pytest.approx(r0 - 0.5 * i1["safety_correction"])
        corrected += i1["safety_correction"] > 0
    assert corrected > 0 and "reward_safety_correction" not in i0
    with pytest.raises(ValueError, match="finite and >= 0"):
        SafetyFilterWrapper(gym.make(ENV_ID), -1.0)
    # the run's configuration: the default with the filter, recorded; refused without it
    run = tmp_path / "ppo"
    train(SB3Config(algo="ppo", out=str(run), steps=256, n_envs=1, workers=1, safety_filter=True, progress=False))
    assert json.loads((run / "config.json").read_text())["safety_penalty"] == SAFETY_CORRECTION_PENALTY
    assert SB3Policy.load(run).wrap_env(gym.make(ENV_ID)).correction_penalty == SAFETY_CORRECTION_PENALTY
    with pytest.raises(ValueError, match="has safety_penalty 0.1, not 0.0"):
        train(SB3Config(algo="ppo", out=str(run), steps=512, n_envs=1, workers=1, safety_filter=True,
                        safety_penalty=0.0, progress=False), resume=True)
    with pytest.raises(ValueError, match="only with --safety-filter"):
        train(SB3Config(algo="ppo", out=str(tmp_path / "x"), steps=256, safety_penalty=0.1, progress=False))


def test_residual_with_zero_action_is_the_expert():
    env = ResidualWrapper(gym.make(ENV_ID))
    zero = type("Zero", (), {"reset": lambda self, seed=None: None, "act": lambda self, o: np.zeros(4)})()
    s = summarize([rollout(env, zero, i) for i in range(5)])
    assert s["success_rate"] == 1.0
    plain = gym.make(ENV_ID)
    exp = summarize([rollout(plain, make_expert(ENV_ID, plain), i) for i in range(5)])
    assert s["mean_return"] == pytest.approx(exp["mean_return"])


def test_a_short_residual_run_keeps_the_expert_s_success(tmp_path):
    """Issue #15: a residual PPO starts with a small action noise (RESIDUAL_PPO_LOG_STD_INIT), so its training
    episodes succeed as the expert's do and the policy learns to keep them; with SB3's std of 1 (+-30 % of full
    speed on the expert's commands) none met the task's 0.2 mm/s rule and 10k steps left 0.23 of 30 episodes
    (measured). The run records the value; a resumed run keeps its own, and a different one is refused."""
    import torch

    from vitreo.train.sb3 import RESIDUAL_PPO_LOG_STD_INIT

    out = tmp_path / "res"
    train(SB3Config(algo="ppo", out=str(out), steps=10_240, residual=True, workers=1, progress=False))
    assert json.loads((out / "config.json").read_text())["log_std_init"] == RESIDUAL_PPO_LOG_STD_INIT
    policy = SB3Policy.load(out)
    env = policy.wrap_env(gym.make(ENV_ID))
    assert summarize([rollout(env, policy, 100_000 + i) for i in range(20)])["success_rate"] >= 0.95
    initial = SB3Policy.load(out, out / "checkpoints" / "step-000000000")
    assert torch.allclose(initial.model.policy.log_std, torch.full((4,), RESIDUAL_PPO_LOG_STD_INIT))
    with pytest.raises(ValueError, match="has log_std_init -2.0, not 0.0"):
        train(SB3Config(algo="ppo", out=str(out), steps=20_480, residual=True, workers=1, log_std_init=0.0,
                        progress=False), resume=True)
    plain = tmp_path / "plain"  # PPO from scratch keeps SB3's default
    train(SB3Config(algo="ppo", out=str(plain), steps=256, n_envs=1, workers=1, progress=False))
    assert json.loads((plain / "config.json").read_text())["log_std_init"] == 0.0


def test_env_worker_processes_give_the_same_learning_as_one_process():
    """Issue #16: `--workers K` splits the run's environments over K processes; each environment sees the
    same actions as in one process, so PPO learns the same parameters (and the VecEnv answers its queries
    in environment order)."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import VecNormalize

    from vitreo.train.sb3 import _new_model, make_vec_env

    cfg = SB3Config(algo="ppo", seed=3)
    params = []
    threads = torch.get_num_threads()
    torch.set_num_threads(cfg.torch_threads)  # as `vitreo train` runs (2 threads contend with the envs)
    for workers in (1, 2):
        torch.manual_seed(3)
        venv = make_vec_env(cfg, workers=workers)
        if workers == 2:
            assert venv.env_is_wrapped(Monitor) == [True] * 4
            assert venv.get_attr("n_substeps", indices=[3, 0]) == [20, 20]
            assert len(venv.env_method("model_hash")) == 4
        venv = VecNormalize(venv, norm_obs=True, norm_reward=False, clip_obs=10.0)
        model = _new_model(cfg, venv)
        assert isinstance(model, PPO)
        model.learn(total_timesteps=1024)
        params.append(torch.nn.utils.parameters_to_vector(model.policy.parameters()).detach().clone())
        venv.close()
    torch.set_num_threads(threads)
    assert torch.equal(params[0], params[1])


def test_a_failed_step_in_the_training_process_leaves_the_workers_in_step():
    """The training process steps environment group 0 itself: a bad action there raises the environment's
    own error, and the workers' answers to that step are read, so the next step gets this step's results."""
    from vitreo.train.sb3 import make_vec_env

    venv = make_vec_env(SB3Config(algo="ppo", n_envs=2), workers=2)
    try:
        venv.seed(0)
        first = venv.reset()
        bad = np.zeros((2, *venv.action_space.shape), np.float32)
        bad[0, 0] = np.nan  # env 0: this process
        with pytest.raises(ValueError, match="(?i)nan|finite"):
            venv.step(bad)
        obs, rew, done, info = venv.step(np.zeros_like(bad))
        assert obs.shape == first.shape and rew.shape == (2,) and len(info) == 2
        # env 1 (the worker) has taken two steps since the reset: its answers are not one step behind
        assert venv.env_method("get_total_steps", indices=[1])[0] == 2  # SB3 Monitor counts steps
    finally:
        venv.close()


def test_workers_are_checked():
    from vitreo.train.sb3 import resolved_workers

    assert 1 <= resolved_workers(SB3Config()) <= 4
    assert resolved_workers(SB3Config(workers=2)) == 2
    with pytest.raises(ValueError, match="between 1 and the number of environments"):
        resolved_workers(SB3Config(workers=5))


def test_fine_inputs_append_goal_minus_model_tip_log_compressed(tmp_path):
    """--fine-inputs task on the sensors set: the training env's observation gains sign(x) log(1 + |x| / 0.02)
    of goal - the model's tip (SENSOR_FINE_INPUTS), so 0.05 mm from the goal is log(3.5) ~ 1.25 (the raw entry
    spans mm); the run records the option, evaluation appends the same features to the env's
    own observation, a resumed run keeps it and a different one is refused, and a set without a table is a
    clear error before anything is written."""
    from vitreo.envs.retinal_reach import IORBIS_SENSOR_LABELS, SENSOR_FINE_INPUTS
    from vitreo.policies.wrappers import FineInputsWrapper, fine_feature_values

    env = FineInputsWrapper(gym.make(ENV_ID, obs_set="sensors"))
    names = [IORBIS_SENSOR_LABELS[i] for i, _, _ in env.rows]
    assert names == [n for n, _, _ in SENSOR_FINE_INPUTS] == [f"tip_to_goal_w_{a}_mm" for a in "xyz"]
    obs, _ = env.reset(seed=3)
    assert obs.shape == (len(IORBIS_SENSOR_LABELS) + 3,) == env.observation_space.shape
    x = obs[[i for i, _, _ in env.rows]].astype(np.float64)
    np.testing.assert_allclose(obs[-3:], np.sign(x) * np.log1p(np.abs(x) / 0.02), rtol=1e-6)
    near = np.zeros(len(IORBIS_SENSOR_LABELS))
    near[env.rows[0][0]] = 0.05  # 0.05 mm of goal - tip on x: the success bound
    assert fine_feature_values(near, env.rows)[0] == pytest.approx(np.log1p(2.5), rel=1e-6)

    out = tmp_path / "fine"
    train(SB3Config(algo="ppo", out=str(out), steps=512, n_envs=1, workers=1, obs_set="sensors",
                    fine_inputs="task", progress=False))
    assert json.loads((out / "config.json").read_text())["fine_inputs"] == "task"
    policy = SB3Policy.load(out)
    assert policy.model.observation_space.shape == (len(IORBIS_SENSOR_LABELS) + 3,)
    plain = gym.make(ENV_ID, obs_set="sensors")
    with pytest.raises(ValueError, match="wrap_env"):
        policy.act(plain.reset(seed=1)[0])
    eval_env = policy.wrap_env(plain)
    o, _ = eval_env.reset(seed=1)
    assert o.shape == (len(IORBIS_SENSOR_LABELS),)  # the evaluated env keeps its own observations
    wide = np.concatenate([o, fine_feature_values(o, env.rows)])
    normed = np.clip((wide - policy.obs_rms.mean) / np.sqrt(policy.obs_rms.var + policy.epsilon), -10, 10)
    np.testing.assert_array_equal(policy.act(o), policy.model.predict(normed.astype(np.float32),
                                                                      deterministic=True)[0])
    train(SB3Config(algo="ppo", out=str(out), steps=1024, n_envs=1, workers=1, obs_set="sensors", progress=False),
          resume=True)  # keeps its fine inputs
    assert json.loads((out / "config.json").read_text())["fine_inputs"] == "task"
    with pytest.raises(ValueError, match="has fine_inputs 'task', not 'none'"):
        train(SB3Config(algo="ppo", out=str(out), steps=1536, n_envs=1, workers=1, obs_set="sensors",
                        fine_inputs="none", progress=False), resume=True)
    with pytest.raises(ValueError, match="declares no fine inputs for obs_set='privileged'"):
        train(SB3Config(algo="ppo", out=str(tmp_path / "priv"), steps=512, fine_inputs="task", progress=False))
    assert not (tmp_path / "priv").exists()
