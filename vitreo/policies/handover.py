"""The hand-over pixel policy of the iORBIS reach (``vitreo train bc --image-feed handover``; issue #14's
pixel row: the microscope image and the joint state, no goal coordinates).

What it sees: the joint positions, the tip as the robot's kinematics computes it from them (on the nominal
iORBIS the state's tip entries are exactly that forward kinematics), the wide microscope view and the zoom
view over the tool tip (``zoom_view=True``) of the target marker (the dataset's, a cross-hair in the row's
recipe). It never reads the state's goal entries: they are replaced by its own estimates.

Four parts, trained one after the other by :mod:`vitreo.train.handover`:

- ``mlp``: the controller, an MLP from (joints, tip, goal_xy, (goal - tip)_xy) to the expert's action,
  behaviour cloning on the *true* entries (teacher forcing; one action per step);
- ``wide``: a keypoint encoder and head on the wide view regressing goal_xy (normalized by the data's spread);
- ``zoom``: the same on the zoom view regressing (goal - tip)_xy / NEAR_MM clipped radially to the unit disc,
  trained on the frames whose target lies within POOL_MM["zoom"] of the tip: within NEAR_MM it reads the
  offset, beyond it gives the direction;
- ``fine``: the same on the frames within POOL_MM["fine"] only: finer near the target, but shown no frame
  beyond, where it can read a wrong offset near zero.

Acting (:func:`handover`): the wide view's goal until it lies within SWITCH_MM of the tip, then the zoom
head's offset, and the fine head's where the zoom head puts the target within FINE_MM and the two agree to
AGREE_MM; the controller acts on the estimate in the true entries' places. The parts, the pools and the
thresholds are those of README issue #14 point 6, where they were chosen on seeds 0-199 of the reach and
then measured on seeds not used for any choice.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from vitreo.policies.bc import KeypointEncoder, _image, load_net

# The zoom heads' scale (chosen): their targets are (goal - tip)_xy / NEAR_MM, clipped radially to 1, so they
# resolve offsets up to 1.5 mm (README issue #14 point 5: a near-field probe read 0.022 mm median after 3000
# steps); the zoom view is 4 mm across.
NEAR_MM = 1.5
# Where the zoom view's estimate takes over from the wide view's (chosen): well inside NEAR_MM and several
# times the wide view's error (0.1 mm median on the policy's own rollouts, README point 6).
SWITCH_MM = 1.0
# Where the fine head may take over from the zoom head, and how closely the two must agree (chosen on seeds
# 0-199 of the reach, README point 6; figures on other seeds are reported beside them).
FINE_MM = 0.75
AGREE_MM = 0.15
# The frames each zoom head is trained on: those whose target lies within this distance (mm) of the tip
# (chosen, README point 6: 2.8 mm keeps the target inside the 4 mm zoom view; 1.5 mm = NEAR_MM).
POOL_MM = {"zoom": 2.8, "fine": 1.5}
PARTS = ("mlp", "wide", "zoom", "fine")
# The wide head's keypoint that training places on the target marker (the others stay free; vitreo.train.handover
# MARKER_WEIGHT says why)
MARKER_KEYPOINT = 0
# The state entries the policy reads, by name (the iORBIS reach's state). goal and g2t are read only in
# training, as the true values the heads regress and the controller is taught on.
STATE_NAMES = {"joints": ("theta1_rad", "theta2_rad", "d3_mm", "theta4_rad"),
               "tip": ("tip_x_mm", "tip_y_mm", "tip_z_mm"),
               "goal": ("goal_x_mm", "goal_y_mm"), "g2t": ("tip_to_goal_x_mm", "tip_to_goal_y_mm")}
N_INPUTS = 11  # the controller's input: 4 joints, 3 tip, 2 goal_xy, 2 (goal - tip)_xy


def state_slices(names: list[str], groups: dict = STATE_NAMES) -> dict[str, list[int]]:
    """Indices of the entries of ``groups`` (the policy's by default), by name; a clear error where the state is
    not the iORBIS reach's."""
    missing = [n for group in groups.values() for n in group if n not in names]
    if missing:
        raise ValueError(f"--image-feed handover: the dataset's state has no entry {missing[0]!r}; the hand-over "
                         "policy is made for the iORBIS reach (vitreo/RetinalReach-iORBIS-v0)")
    return {k: [names.index(n) for n in v] for k, v in groups.items()}


def near_target(g2t: torch.Tensor) -> torch.Tensor:
    """(goal - tip)_xy / NEAR_MM, clipped radially to the unit disc: what the zoom heads regress."""
    r = g2t.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    return g2t / NEAR_MM * torch.clamp(NEAR_MM / r, max=1.0)


def handover(tip_xy: torch.Tensor, wide_goal_xy: torch.Tensor, near: torch.Tensor,
             fine: torch.Tensor | None = None) -> tuple[torch.Tensor, str]:
    """(goal - tip)_xy to act on and which estimate it is ("wide", "zoom" or "fine"): the wide view's goal
    until it lies within SWITCH_MM of the tip, then the zoom head's (``near``, in units of NEAR_MM), and the
    fine head's (``fine``, the same units) where the zoom head's lies within FINE_MM and the two agree to
    AGREE_MM."""
    if float((wide_goal_xy - tip_xy).norm()) >= SWITCH_MM:
        return wide_goal_xy - tip_xy, "wide"
    z = near * NEAR_MM
    if fine is not None and float(z.norm()) < FINE_MM:
        f = fine * NEAR_MM
        if float((f - z).norm()) < AGREE_MM:
            return f, "fine"
    return z, "zoom"


@dataclass
class HandoverConfig:
    state_dim: int
    action_dim: int
    indices: dict = field(default_factory=dict)  # state_slices of the training data's state
    target_marker: str = "crosshair"  # the training images' marker: the env eval makes shows the same
    kind: str = "handover"  # marks the checkpoint's bc_config.json as this policy's, not a BCNet's
    # the thresholds it acts with, recorded so that a checkpoint says how it was evaluated
    near_mm: float = NEAR_MM
    switch_mm: float = SWITCH_MM
    fine_mm: float = FINE_MM
    agree_mm: float = AGREE_MM


class Head(nn.Module):
    """A keypoint encoder (spatial soft-argmax) and a small MLP regressing a 2-vector from one image."""

    def __init__(self) -> None:
        super().__init__()
        self.enc = KeypointEncoder()
        self.head = nn.Sequential(nn.Linear(self.enc.out_features, 128), nn.GELU(), nn.Linear(128, 2))

    def forward(self, img: torch.Tensor) -> torch.Tensor:  # img: (B, 3, H, W) in [0, 1]
        return self.head(self.enc(img))

    def forward_marker(self, img: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The estimate and the logits (B, h, w) of keypoint MARKER_KEYPOINT, the one training teaches the wide
        head to place on the target marker (:mod:`vitreo.train.handover`); the estimate is :meth:`forward`'s."""
        logits = self.enc.logits(img)
        return self.head(self.enc.soft_argmax(logits)), logits[:, MARKER_KEYPOINT]


class HandoverNet(nn.Module):
    def __init__(self, cfg: HandoverConfig) -> None:
        super().__init__()
        if cfg.action_dim != 4 or set(cfg.indices) != set(STATE_NAMES):
            raise ValueError("the hand-over policy is made for the iORBIS reach's joint actions and state")
        self.cfg = cfg
        self.mlp = nn.Sequential(nn.Linear(N_INPUTS, 256), nn.GELU(), nn.Linear(256, 256), nn.GELU(),
                                 nn.Linear(256, 256), nn.GELU(), nn.Linear(256, cfg.action_dim))
        self.wide, self.zoom, self.fine = Head(), Head(), Head()
        for name, n in (("x_mean", N_INPUTS), ("x_std", N_INPUTS), ("a_mean", cfg.action_dim),
                        ("a_std", cfg.action_dim), ("g_mean", 2), ("g_std", 2)):
            self.register_buffer(name, torch.zeros(n) if name.endswith("mean") else torch.ones(n))
        for k, v in cfg.indices.items():
            self.register_buffer(f"ix_{k}", torch.tensor(v, dtype=torch.long), persistent=False)

    def controller_features(self, state: torch.Tensor) -> torch.Tensor:
        """(joints, tip, goal_xy, (goal - tip)_xy) of a raw state batch, as they are."""
        return torch.cat([state[:, self.ix_joints], state[:, self.ix_tip], state[:, self.ix_goal], state[:, self.ix_g2t]], -1)

    def controller_inputs(self, state: torch.Tensor) -> torch.Tensor:
        """:meth:`controller_features`, normalized by the training data's statistics."""
        return (self.controller_features(state) - self.x_mean) / self.x_std

    @torch.no_grad()
    def act(self, state: torch.Tensor, image: torch.Tensor, zoom: torch.Tensor) -> tuple[np.ndarray, str]:
        """The action for one observation (``state`` 1 x D, images 1 x 3 x H x W in [0, 1]) and which estimate
        of the target it acted on. The state's goal entries are not read."""
        goal = self.wide(image)[0] * self.g_std + self.g_mean
        tip_xy = state[0, self.ix_tip[:2]]
        g2t, which = handover(tip_xy, goal, self.zoom(zoom)[0], self.fine(zoom)[0])
        s = state.clone()
        s[0, self.ix_goal], s[0, self.ix_g2t] = tip_xy + g2t, g2t  # the estimates in the true entries' places
        a = self.mlp(self.controller_inputs(s))[0] * self.a_std + self.a_mean
        return a.numpy(), which


def save_handover(net: HandoverNet, folder: Path) -> None:
    from safetensors.torch import save_file

    folder = Path(folder)
    save_file({k: v.contiguous() for k, v in net.state_dict().items()}, str(folder / "model.safetensors"))
    (folder / "bc_config.json").write_text(json.dumps(asdict(net.cfg), indent=1))


def is_handover_checkpoint(folder: Path) -> bool:
    try:
        return json.loads((Path(folder) / "bc_config.json").read_text()).get("kind") == "handover"
    except (OSError, ValueError):
        return False


def load_handover(folder: Path) -> HandoverNet:
    return load_net(folder, lambda raw: HandoverNet(HandoverConfig(**raw)), "hand-over")


class HandoverPolicy:
    """A trained :class:`HandoverNet` as a vitreo policy (``reset`` / ``act``); ``last_estimate`` says which
    estimate of the target the last action used."""

    name = "bc-handover"
    obs_mode = "pixels"

    def __init__(self, net: HandoverNet) -> None:
        self.net = net
        self.env_kwargs = {"zoom_view": True, "target_marker": net.cfg.target_marker}
        self.last_estimate = None

    @classmethod
    def load(cls, folder: Path) -> "HandoverPolicy":
        return cls(load_handover(folder))

    def reset(self, seed: int | None = None) -> None:
        self.last_estimate = None

    def act(self, observation) -> np.ndarray:
        if not isinstance(observation, dict) or "pixels" not in observation or "pixels_zoom" not in observation:
            raise ValueError("the hand-over policy needs the microscope image and the zoom view: an env made with "
                             "obs_mode='pixels', zoom_view=True")
        state = torch.as_tensor(observation["state"], dtype=torch.float32)[None]
        if state.shape[1] != self.net.cfg.state_dim:
            raise ValueError(f"the hand-over policy was trained on a state of {self.net.cfg.state_dim} entries, "
                             f"the observation's has {state.shape[1]}")
        a, self.last_estimate = self.net.act(state, _image(observation, "pixels"), _image(observation, "pixels_zoom"))
        return np.clip(a, -1.0, 1.0).astype(np.float32)
