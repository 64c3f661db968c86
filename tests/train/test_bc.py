"""Behaviour cloning learns the reach task and its runs save, load and resume exactly."""

import os
import json
import shutil
import signal
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np
import pytest
import torch

import vitreo  # noqa: F401
from vitreo.eval.metrics import summarize
from vitreo.eval.run import rollout
from vitreo.policies import load_policy
from vitreo.policies.bc import BCPolicy, load_bc
from vitreo.train.bc import BCConfig, train
from vitreo.train.common import CheckpointError, latest_checkpoint

ENV_ID = "vitreo/RetinalReach-iORBIS-v0"


@pytest.fixture(scope="module")
def bc_run(demos50, tmp_path_factory):
    out = tmp_path_factory.mktemp("bc") / "run"
    r = train(BCConfig(dataset=str(demos50), out=str(out), steps=3000, progress=False))
    return out, r


def test_bc_on_50_demos_reaches_80_percent(bc_run):
    out, r = bc_run
    assert r["episodes"] == 50 and r["data_wait_fraction"] < 0.1
    policy = load_policy(str(out))
    env = gym.make(ENV_ID)
    s = summarize([rollout(env, policy, 10_000 + i) for i in range(50)])  # seeds unseen in the demos
    assert s["success_rate"] >= 0.8, s
    assert (out / "log.csv").read_text().count("\n") >= 30
    assert (out / "config.json").is_file()


def test_bc_save_load_same_actions(bc_run):
    out, _ = bc_run
    ck = latest_checkpoint(out)
    a, b = BCPolicy.load(ck), BCPolicy.load(ck)
    env = gym.make(ENV_ID)
    obs, _ = env.reset(seed=3)
    for _ in range(20):
        x, y = a.act(obs), b.act(obs)
        np.testing.assert_array_equal(x, y)
        obs, *_ = env.step(x)


def test_bc_resume_is_exact(demos_small, tmp_path):
    full = train(BCConfig(dataset=str(demos_small), out=str(tmp_path / "full"), steps=60, save_every=30,
                          progress=False))
    assert full["steps"] == 60
    # an interruption right after the step-30 checkpoint: the same run folder without its step-60 checkpoint
    part = tmp_path / "part"
    shutil.copytree(tmp_path / "full", part)
    shutil.rmtree(part / "checkpoints" / "step-000000060")
    (part / "checkpoints" / "last").write_text("step-000000030")
    r = train(BCConfig(dataset=str(demos_small), out=str(part), steps=60, save_every=30, progress=False), resume=True)
    assert r["steps"] == 60
    w_full = load_bc(latest_checkpoint(tmp_path / "full")).state_dict()
    w_part = load_bc(latest_checkpoint(part)).state_dict()
    for k in w_full:
        torch.testing.assert_close(w_full[k], w_part[k], rtol=0, atol=0)
    # a resume on other data or with another network is refused by name (not trained on under the old
    # config.json, nor a torch state-dict error); more steps are recorded in config.json
    from vitreo.datasets.demos import DemosConfig, run as run_demos

    other = tmp_path / "other_data"
    run_demos(DemosConfig(root=str(other), episodes=1, seed=5, progress=False))
    for bad, what in ((dict(dataset=str(other)), "was trained on --dataset"), (dict(hidden=128), "has hidden 256"),
                      (dict(chunk=4), "has chunk 8"), (dict(loss="huber"), "has loss 'mse'")):
        kw = dict(dataset=str(demos_small), out=str(part), steps=90, save_every=30, progress=False)
        with pytest.raises(ValueError, match=what):
            train(BCConfig(**{**kw, **bad}), resume=True)
    train(BCConfig(dataset=str(demos_small), out=str(part), steps=90, save_every=30, progress=False), resume=True)
    assert json.loads((part / "config.json").read_text())["steps"] == 90
    # the same data in another folder (a moved or copied run) resumes, and config.json records where it is now
    moved = tmp_path / "moved_data"
    shutil.copytree(demos_small, moved)
    train(BCConfig(dataset=str(moved), out=str(part), steps=120, save_every=30, progress=False), resume=True)
    assert json.loads((part / "config.json").read_text())["dataset"] == str(moved)


def test_bc_errors_are_clear(demos_small, tmp_path):
    with pytest.raises(ValueError, match="not a LeRobotDataset"):
        train(BCConfig(dataset=str(tmp_path), out=str(tmp_path / "x"), steps=5, progress=False))
    with pytest.raises(CheckpointError, match="no checkpoint"):
        train(BCConfig(dataset=str(demos_small), out=str(tmp_path / "none"), steps=5, progress=False), resume=True)
    out = tmp_path / "run"
    train(BCConfig(dataset=str(demos_small), out=str(out), steps=5, save_every=5, progress=False))
    with pytest.raises(ValueError, match="already holds a run"):
        train(BCConfig(dataset=str(demos_small), out=str(out), steps=5, progress=False))
    with pytest.raises(ValueError, match="takes no --fine-inputs / --fine-outputs"):  # not silently ignored
        train(BCConfig(dataset=str(demos_small), out=str(tmp_path / "ho"), steps=5, image_feed="handover",
                       fine_outputs=0.002, progress=False))
    with pytest.raises(ValueError, match="--fine-outputs must be >= 0"):
        train(BCConfig(dataset=str(demos_small), out=str(tmp_path / "neg"), steps=5, fine_outputs=-0.1,
                       progress=False))
    model = latest_checkpoint(out) / "model.safetensors"
    model.write_bytes(model.read_bytes()[:100])  # corrupt
    with pytest.raises(ValueError, match="unreadable"):
        load_policy(str(out))


@pytest.mark.slow
def test_resume_refuses_a_dataset_of_the_same_episodes_with_another_state(tmp_path):
    """The same seeds recorded with obs_set sensors are another dataset (another state): --resume on it is
    refused by name before the run's config.json is touched (a size mismatch deep in torch before)."""
    from vitreo.datasets.demos import DemosConfig, run

    priv, sens = tmp_path / "priv", tmp_path / "sens"
    run(DemosConfig(root=str(priv), episodes=2, progress=False))
    run(DemosConfig(root=str(sens), episodes=2, obs_set="sensors", progress=False))
    out = tmp_path / "bc"
    train(BCConfig(dataset=str(sens), out=str(out), steps=10, save_every=10, progress=False))
    before = (out / "config.json").read_text()
    with pytest.raises(ValueError, match=f"was trained on --dataset {sens}, not {priv}"):
        train(BCConfig(dataset=str(priv), out=str(out), steps=20, save_every=10, progress=False), resume=True)
    assert (out / "config.json").read_text() == before
    copy = tmp_path / "sens_copy"  # a copy of the same data (a moved dataset) still resumes
    shutil.copytree(sens, copy)
    train(BCConfig(dataset=str(copy), out=str(out), steps=20, save_every=10, progress=False), resume=True)


def test_killed_bc_run_resumes_from_its_last_checkpoint(demos_small, tmp_path):
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "vitreo.cli", "train", "bc", "--dataset", str(demos_small), "--out", str(out),
           "--steps", "100000"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env=dict(os.environ, HF_HUB_OFFLINE="1"))
    t0 = time.monotonic()
    while not (out / "checkpoints" / "last").exists():
        assert time.monotonic() - t0 < 300 and proc.poll() is None
        time.sleep(0.2)
    time.sleep(1.0)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    ck = latest_checkpoint(out, ("model.safetensors", "trainer.pt"))
    step = int(ck.name.split("-")[1])
    assert step >= 1000
    r = subprocess.run([sys.executable, "-m", "vitreo.cli", "train", "bc", "--dataset", str(demos_small), "--out",
                        str(out), "--steps", str(step + 200), "--resume"], capture_output=True, text=True,
                       env=dict(os.environ, HF_HUB_OFFLINE="1"))
    assert r.returncode == 0, r.stderr[-2000:]
    assert latest_checkpoint(out).name == f"step-{step + 200:09d}"


def test_csv_log_survives_a_kill_right_after_it_was_created(tmp_path):
    """A run killed before its first row must not leave a header-less log.csv behind: the rows appended
    by the resumed run would be read as the header (and lost)."""
    import csv

    from vitreo.train.common import CsvLog

    path = tmp_path / "log.csv"
    log = CsvLog(path, ["step", "loss"])
    assert path.read_text().startswith("step,loss")  # on disk at once, not only in a buffer
    log.close()
    path.write_text("")  # what a kill before the first flush used to leave
    log = CsvLog(path, ["step", "loss"], keep_until=0)
    log.write(step=100, loss=0.5)
    log.close()
    assert [r["step"] for r in csv.DictReader(open(path))] == ["100"]


def test_drop_velocities_makes_the_policy_blind_to_them(demos_small, tmp_path):
    out = tmp_path / "novel"
    train(BCConfig(dataset=str(demos_small), out=str(out), steps=20, drop_velocities=True, progress=False))
    pol = load_policy(str(out))
    assert pol.net.cfg.state_mask == [0.0 if 4 <= i < 8 else 1.0 for i in range(23)]  # the 4 joint velocities
    obs, _ = gym.make(ENV_ID).reset(seed=1)
    other = obs.copy()
    other[4:8] += np.array([0.5, -0.5, 3.0, 0.2], dtype=np.float32)
    np.testing.assert_array_equal(pol.act(obs), (pol.reset(), pol.act(other))[1])
    other[14] += 1.0  # goal - tip: the policy does see it
    assert not np.array_equal(pol.act(obs), (pol.reset(), pol.act(other))[1])


def test_keypoint_encoder_reports_where_a_marker_is():
    """Its features are positions: a spatial soft-argmax moves with the marker it responds to (at sub-pixel
    resolution, as a weighted mean), which the global average of the avgpool encoder cannot do."""
    from vitreo.policies.bc import KeypointEncoder

    torch.manual_seed(0)
    enc = KeypointEncoder(keypoints=1)
    with torch.no_grad():  # one feature map that is the green channel minus the red one: a green-marker detector
        for m in enc.net:
            if isinstance(m, torch.nn.Conv2d):
                m.weight.zero_(), m.bias.zero_()
        enc.net[0].weight[0, 1, 2, 2], enc.net[0].weight[0, 0, 2, 2] = 1.0, -1.0
        enc.net[2].weight[0, 0, 0, 0] = 1.0
        enc.net[4].weight[0, 0] = 1.0
        enc.log_temperature.fill_(np.log(0.002))  # sharp: the marker (0.2 after the ReLU) outweighs 4096 zeros
    xs = []
    for col in (20, 40, 41, 100):
        img = torch.zeros(1, 3, 128, 128)
        img[0, 0] = 0.8  # the retina's orange
        img[0, 1, 60:63, col:col + 3] = 1.0  # a 3-pixel green marker
        xs.append(enc(img)[0, 0].item())
    assert xs[0] < xs[1] < xs[2] < xs[3]  # x moves with the marker, one pixel included
    assert xs[0] == pytest.approx(2 * 21 / 127 - 1, abs=0.05) and xs[3] == pytest.approx(2 * 101 / 127 - 1, abs=0.05)


def test_state_input_robot_hides_the_task_entries(demos_small, tmp_path):
    """--state-input robot: the policy sees only the joints (iORBIS: 4 positions, 4 velocities) and the image;
    tip, goal, goal - tip, RCM error and eye rotation are masked. On a state-only dataset it is refused."""
    from vitreo.datasets.demos import DemosConfig, run as run_demos

    root = tmp_path / "px"
    run_demos(DemosConfig(root=str(root), episodes=2, obs="pixels", image_size=64, progress=False))
    out = tmp_path / "bc_px"
    train(BCConfig(dataset=str(root), out=str(out), steps=5, state_input="robot", image_encoder="keypoints",
                   progress=False))
    pol = load_policy(str(out))
    assert pol.obs_mode == "pixels" and pol.net.cfg.image_encoder == "keypoints"
    assert pol.net.cfg.state_mask == [1.0] * 8 + [0.0] * 15
    assert pol.net.cfg.aux_indices == list(range(8, 23))  # the image head is trained to tell the hidden entries
    assert "aux_loss" in open(out / "log.csv").readline()
    env = gym.make(ENV_ID, obs_mode="pixels", image_size=64)
    obs, _ = env.reset(seed=1)
    other = {"state": obs["state"].copy(), "pixels": obs["pixels"]}
    other["state"][8:] += 1.0  # tip, goal, goal - tip, RCM error, eye rotation
    np.testing.assert_array_equal(pol.act(obs), (pol.reset(), pol.act(other))[1])
    other["state"][0] += 0.1  # a joint: seen
    assert not np.array_equal(pol.act(obs), (pol.reset(), pol.act(other))[1])
    # --image-aux goal: the head predicts only the goal as the microscope sees it (goal_x/y/z_mm, 11-13)
    goal_out = tmp_path / "bc_px_goal"
    train(BCConfig(dataset=str(root), out=str(goal_out), steps=2, state_input="robot", image_encoder="keypoints",
                   image_aux="goal", progress=False))
    assert load_policy(str(goal_out)).net.cfg.aux_indices == [11, 12, 13]
    with pytest.raises(ValueError, match="image_aux"):  # resumed with the other head: refused by name
        train(BCConfig(dataset=str(root), out=str(goal_out), steps=3, state_input="robot",
                       image_encoder="keypoints", progress=False), resume=True)
    with pytest.raises(ValueError, match="needs --state-input robot"):  # nothing hidden: nothing to predict
        train(BCConfig(dataset=str(root), out=str(tmp_path / "y"), steps=1, image_aux="goal", progress=False))
    assert not (tmp_path / "y").exists()  # refused before the run folder is made
    with pytest.raises(ValueError, match="--obs pixels"):  # a state-only dataset: the goal would be nowhere
        train(BCConfig(dataset=str(demos_small), out=str(tmp_path / "x"), steps=1, state_input="robot",
                       progress=False))


def test_the_action_std_floor_bounds_the_loss_normalization(demos_small, tmp_path):
    """The iORBIS reach's expert never turns theta4 (std 0): the floor is what it is normalized by, and the
    trained policy keeps the floor it was trained with (its outputs are de-normalized with it)."""
    from vitreo.train.bc import InMemoryDemos

    raw = InMemoryDemos(demos_small, chunk=1, action_std_floor=1e-6).action_std
    assert raw.min() < 1e-3  # an axis that does not move
    floored = InMemoryDemos(demos_small, chunk=1, action_std_floor=0.05).action_std
    np.testing.assert_array_equal(floored, np.maximum(raw, 0.05))
    train(BCConfig(dataset=str(demos_small), out=str(tmp_path / "bc"), steps=5, chunk=1, action_std_floor=0.05,
                   progress=False))
    pol = load_bc(latest_checkpoint(tmp_path / "bc"))
    assert float(pol.action_std.min()) == pytest.approx(0.05)


def test_the_huber_loss_squares_small_errors_and_grows_linearly_in_large_ones(demos_small, tmp_path):
    """`--loss huber`: 0.5 e^2 / beta inside the quadratic zone, |e| - beta / 2 outside it (per entry, averaged
    over the action), the mean square for "mse"; a run records its loss and trains other weights with it."""
    from vitreo.train.bc import HUBER_BETA, action_loss

    b = HUBER_BETA
    err = torch.tensor([[[0.5 * b, -0.5 * b, 3.0, -3.0]]])
    zero = torch.zeros_like(err)
    huber = action_loss(err, zero, "huber")
    assert huber.shape == (1, 1)
    expect = (2 * 0.5 * (0.5 * b) ** 2 / b + 2 * (3.0 - 0.5 * b)) / 4
    assert float(huber) == pytest.approx(expect)
    assert float(action_loss(err, zero, "mse")) == pytest.approx((2 * (0.5 * b) ** 2 + 2 * 9.0) / 4)
    with pytest.raises(ValueError, match="loss must be one of"):
        action_loss(err, zero, "l2")
    runs = {}
    for loss in ("mse", "huber"):
        out = tmp_path / loss
        r = train(BCConfig(dataset=str(demos_small), out=str(out), steps=30, loss=loss, progress=False))
        assert json.loads((out / "config.json").read_text())["loss"] == loss
        assert np.isfinite(r["final_loss"])
        runs[loss] = load_bc(latest_checkpoint(out)).state_dict()
    assert any(not torch.equal(runs["mse"][k], runs["huber"][k]) for k in runs["mse"])



def test_zoom_view_and_the_estimate_feed(tmp_path):
    """A dataset with the zoom view trains a BC net with an encoder per image; with --image-feed estimate the
    MLP acts on the image head's estimate of the hidden entries (teacher-forced on the true ones in
    training), and the loaded policy asks eval for an env with the zoom view."""
    from vitreo.datasets.demos import DemosConfig, run as run_demos
    from vitreo.eval.config import EvalConfig
    from vitreo.eval.run import _make
    from vitreo.train.bc import InMemoryDemos

    root = tmp_path / "zoom"
    run_demos(DemosConfig(root=str(root), episodes=2, obs="pixels", zoom_view=True, target_marker="crosshair",
                          image_size=32, progress=False))
    assert json.loads((root / "meta" / "vitreo.json").read_text())["target_marker"] == "crosshair"
    data = InMemoryDemos(root, 1)
    assert data.zoom_images.shape == data.images.shape and data.zoom_images.shape[1:] == (3, 32, 32)
    assert not torch.equal(data.zoom_images, data.images)
    out = tmp_path / "bc_zoom"
    train(BCConfig(dataset=str(root), out=str(out), steps=3, state_input="robot", image_encoder="keypoints",
                   image_aux="view", image_feed="estimate", progress=False))
    pol = load_policy(str(out))
    net = pol.net
    assert net.zoom is not None and pol.env_kwargs == {"zoom_view": True, "target_marker": "crosshair"}
    assert net.cfg.aux_indices == list(range(8, 17))  # tip, goal, goal - tip: what the images show
    assert net.mlp[0].in_features == 23  # the state alone: the estimate sits in the hidden entries' place
    env = gym.make(ENV_ID, obs_mode="pixels", zoom_view=True, target_marker="crosshair", image_size=32)
    obs, _ = env.reset(seed=1)
    a = pol.act(obs)
    other = dict(obs, state=obs["state"].copy())
    other["state"][8:] += 1.0  # the hidden entries themselves are never read
    np.testing.assert_array_equal(a, (pol.reset(), pol.act(other))[1])
    other = dict(obs, pixels_zoom=np.zeros_like(obs["pixels_zoom"]))
    assert not np.array_equal(a, (pol.reset(), pol.act(other))[1])  # the zoom view steers it
    state = torch.as_tensor(obs["state"])[None]
    img = torch.as_tensor(obs["pixels"]).permute(2, 0, 1)[None].float() / 255
    zoom = torch.as_tensor(obs["pixels_zoom"]).permute(2, 0, 1)[None].float() / 255
    with torch.no_grad():  # teacher forcing: the MLP gets the true entries, so the images do not move it
        t1 = net.forward_with_aux(state, img, zoom, teacher=True)[0]
        t2 = net.forward_with_aux(state, img * 0, zoom * 0, teacher=True)[0]
    torch.testing.assert_close(t1, t2)
    pol.reset()
    with pytest.raises(ValueError, match="zoom view"):
        pol.act({"state": obs["state"], "pixels": obs["pixels"]})
    made, _ = _make(EvalConfig(env_id=ENV_ID, policy=str(out), env_kwargs={"image_size": 32}), str(out))
    assert "pixels_zoom" in made.reset(seed=0)[0] and made.unwrapped.target_marker == "crosshair"
    with pytest.raises(ValueError, match="needs --state-input robot"):
        train(BCConfig(dataset=str(root), out=str(tmp_path / "z"), steps=1, image_feed="estimate", progress=False))
    assert not (tmp_path / "z").exists()  # refused before the run folder is made
    with pytest.raises(ValueError, match="--zoom-view"):
        run_demos(DemosConfig(root=str(tmp_path / "zz"), episodes=1, zoom_view=True, progress=False))


@pytest.mark.parametrize("feed", ["features", "detached", "estimate"])
def test_image_feed_decides_what_the_action_loss_trains(feed):
    """features: the action loss trains the encoders too; detached and estimate: the MLP only (the encoders
    learn from the auxiliary head's loss), and estimate's MLP sees no image features, only the state."""
    from vitreo.policies.bc import BCNet, BCNetConfig

    torch.manual_seed(0)
    net = BCNet(BCNetConfig(state_dim=23, action_dim=4, chunk=2, image_size=32, image_encoder="keypoints",
                            zoom_view=True, aux_indices=list(range(8, 17)), image_feed=feed,
                            state_mask=[1.0] * 8 + [0.0] * 15))
    assert net.mlp[0].in_features == (23 if feed == "estimate" else 23 + 2 * 32)
    state, img, zoom = torch.randn(4, 23), torch.rand(4, 3, 32, 32), torch.rand(4, 3, 32, 32)
    pred, aux = net.forward_with_aux(state, img, zoom, teacher=True)
    pred.square().sum().backward(retain_graph=True)
    enc_grads = [p.grad for p in (*net.image.parameters(), *net.zoom.parameters())]
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in net.mlp.parameters())
    if feed == "features":
        assert any(g is not None and g.abs().sum() > 0 for g in enc_grads)
    else:
        assert all(g is None or g.abs().sum() == 0 for g in enc_grads)
    net.zero_grad()
    aux.square().sum().backward()  # the auxiliary loss reaches both encoders whatever the feed
    assert all(any(p.grad is not None and p.grad.abs().sum() > 0 for p in enc.parameters())
               for enc in (net.image, net.zoom))


def test_fine_features_resolve_a_fraction_of_their_scale_near_the_offset():
    from vitreo.policies.bc import fine_features

    x = torch.tensor([[150.0], [150.01], [150.05], [149.95], [160.0], [250.0]])
    f = fine_features(x, torch.tensor([0]), torch.tensor([150.0]), torch.tensor([0.05]))[:, 0]
    assert f[0] == 0.0 and torch.isclose(f[2], -f[3])  # odd about the offset
    assert 0.18 < f[1] < 0.19  # log(1.2): 0.01 mm moves it by a fifth of a unit, where the state's z-score moves 1e-3
    assert 5.2 < f[4] < 5.4 and 7.5 < f[5] < 7.7  # 10 and 100 mm away: log(201), log(2001), a few units


def _fine_input_run(env_id, tmp_path, steps):
    """2 expert episodes of ``env_id`` and a BC run on them with --fine-inputs task: (data, run, bc_config)."""
    from vitreo.datasets.demos import DemosConfig, run

    data = tmp_path / "demos"
    run(DemosConfig(env_id=env_id, root=str(data), episodes=2, progress=False))
    out = tmp_path / "fine"
    train(BCConfig(dataset=str(data), out=str(out), steps=steps, fine_inputs="task", progress=False))
    return data, out, json.loads((latest_checkpoint(out) / "bc_config.json").read_text())


def test_bc_with_the_task_fine_inputs(demos_small, tmp_path):
    """--fine-inputs task adds the task's FINE_INPUTS (the tool change: the stage's offsets from the holders and
    home, ...) beside the state: the rows are in bc_config.json by state index, the policy's action follows a
    0.02 mm stage offset near a holder, and a task that declares none is refused by name."""
    from vitreo.envs import tool_change as tc
    from vitreo.policies.bc import fine_features

    tc_id = "vitreo/ToolChange-iORBIS-v0"
    data, out, cfg = _fine_input_run(tc_id, tmp_path, steps=30)
    names = list(tc.STATE_LABELS)
    assert [[names[int(i)], o, s] for i, o, s in cfg["fine_inputs"]] == [list(r) for r in tc.FINE_INPUTS]
    assert len(cfg["fine_mean"]) == len(cfg["fine_std"]) == len(tc.FINE_INPUTS)
    pol = load_policy(str(out))
    obs, _ = gym.make(tc_id).reset(seed=0)
    near = obs.copy()
    near[8:11] = np.array(tc.tcm.SHELF_STAGE_POSITIONS_M[0]) * 1e3  # at holder 0's docking position ...
    moved = near.copy()
    moved[8] += 0.02  # ... and 0.02 mm beside it
    net = pol.net
    feats = fine_features(torch.as_tensor(np.stack([near, moved])), net.fine_index, net.fine_offset, net.fine_scale)
    assert feats[0, 0] == 0.0 and abs(float(feats[1, 0]) - np.log1p(0.02 / 0.05)) < 1e-3  # what the network sees
    assert not np.array_equal(pol.act(near), (pol.reset(), pol.act(moved))[1])
    with pytest.raises(ValueError, match="declares no fine inputs"):
        train(BCConfig(dataset=str(demos_small), out=str(tmp_path / "reach"), steps=5, fine_inputs="task",
                       progress=False))
    # fine outputs compress the velocity commands, not the clamp switch (ToolChangeTask.SWITCH_ACTIONS)
    train(BCConfig(dataset=str(data), out=str(tmp_path / "fine_out"), steps=5, fine_outputs=0.002, progress=False))
    cfg = json.loads((latest_checkpoint(tmp_path / "fine_out") / "bc_config.json").read_text())
    clamp = list(tc.ACTION_NAMES["joint"]).index("clamp_cmd")
    assert cfg["fine_outputs_mask"] == [0.0 if i == clamp else 1.0 for i in range(8)]
    net = load_bc(latest_checkpoint(tmp_path / "fine_out"))
    a = torch.tensor([[[0.0] * 7 + [-1.0]]])
    assert float(net.unnormalize(net.action_target(a))[0, 0, clamp]) == pytest.approx(-1.0)
    assert float(net.action_target(a)[0, 0, clamp]) == pytest.approx((-1.0 - cfg["action_mean"][clamp])
                                                                    / cfg["action_std"][clamp])


def test_the_tum_reach_fine_inputs_resolve_goal_minus_tip_and_the_rcm_error(tmp_path):
    """The TUM reach declares fine inputs (goal - tip, the RCM error vector its joint-mode policy must hold
    itself): a BC run with --fine-inputs task maps them to the state by name, and what the network sees of a
    0.01 mm step of goal - tip near the goal is a sizeable fraction of a unit."""
    from vitreo.envs.retinal_reach import TUM_FINE_INPUTS, TUM_STATE_LABELS
    from vitreo.policies.bc import fine_features

    env_id = "vitreo/RetinalReach-TUM-v0"
    _, out, cfg = _fine_input_run(env_id, tmp_path, steps=10)
    names = list(TUM_STATE_LABELS)
    assert [names[int(i)] for i, _, _ in cfg["fine_inputs"]] == [
        *(f"tip_to_goal_{ax}_mm" for ax in "xyz"), *(f"rcm_err_{ax}_mm" for ax in "xyz")]
    assert [[names[int(i)], o, s] for i, o, s in cfg["fine_inputs"]] == [list(r) for r in TUM_FINE_INPUTS]
    net = load_policy(str(out)).net
    obs, _ = gym.make(env_id).reset(seed=0)
    at, near = obs.copy(), obs.copy()
    at[16:19] = 0.0  # at the goal ...
    near[16:19] = (0.01, 0.0, 0.0)  # ... and 0.01 mm from it
    feats = fine_features(torch.as_tensor(np.stack([at, near])), net.fine_index, net.fine_offset, net.fine_scale)
    assert feats[0, 0] == 0.0 and abs(float(feats[1, 0]) - np.log1p(0.01 / 0.02)) < 1e-6


def test_compressed_actions_expand_back_and_resolve_small_labels():
    from vitreo.policies.bc import compress_actions, expand_actions

    a = torch.tensor([-1.0, -0.02, -0.002, 0.0, 0.0005, 0.002, 0.02, 1.0])
    z = compress_actions(a, 0.002)
    torch.testing.assert_close(expand_actions(z, 0.002), a)
    assert torch.equal(compress_actions(-a, 0.002), -z)  # odd
    # a fixed error on the compressed target is a fixed fraction of the action: 0.02 and 1.0 alike
    for x in (0.02, 1.0):
        y = compress_actions(torch.tensor([x]), 0.002)
        assert 0.05 < float(expand_actions(y + 0.05, 0.002) / x) - 1 < 0.06


def test_bc_with_fine_outputs_fits_the_small_actions(demos_small, tmp_path):
    """--fine-outputs S: the net fits log-compressed actions (bc_config.json records S, and its action_mean /
    action_std are the compressed targets'), its actions are expanded back, and on the demonstrations' action
    entries under 0.01 of full scale (the final approach) its error relative to the command is smaller than
    with the actions themselves."""
    from vitreo.policies.bc import BCNet, BCNetConfig, compress_actions
    from vitreo.train.bc import InMemoryDemos

    data = InMemoryDemos(demos_small, chunk=1)
    acts = data.actions[:, 0]
    small = (acts.abs() > 1e-4) & (acts.abs() < 0.01)
    assert int(small.sum()) > 50
    rel = {}
    for scale in (0.0, 0.002):
        out = tmp_path / f"s{scale}"
        train(BCConfig(dataset=str(demos_small), out=str(out), steps=1500, chunk=1, drop_velocities=True,
                       fine_outputs=scale, progress=False))
        cfg = json.loads((latest_checkpoint(out) / "bc_config.json").read_text())
        assert cfg["fine_outputs"] == scale
        net = load_bc(latest_checkpoint(out))
        if scale:
            z = compress_actions(acts.double(), scale)
            np.testing.assert_allclose(cfg["action_mean"], z.mean(0).numpy(), rtol=1e-5, atol=1e-9)
        with torch.no_grad():
            pred = net.unnormalize(net(data.state))[:, 0]
        rel[scale] = float(((pred - acts).abs() / acts.abs())[small].median())
    assert rel[0.002] < 0.8 * rel[0.0], rel  # measured over run seeds 0-3: 0.54-0.69 of it
    with pytest.raises(ValueError, match="fine_outputs must be >= 0"):
        BCNet(BCNetConfig(state_dim=3, action_dim=2, fine_outputs=-1.0))
