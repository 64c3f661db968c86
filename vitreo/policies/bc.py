"""vitreo's behaviour-cloning policy: an MLP over the state (and a small CNN over the microscope image
when the dataset has one) that predicts a chunk of future actions.

At run time the policy predicts a chunk of ``chunk`` actions from the current observation and executes the
first ``n_action_steps`` of it before predicting again (receding horizon; 1 by default, which keeps the
closed loop as tight as the expert's).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn


@dataclass
class BCNetConfig:
    state_dim: int
    action_dim: int
    chunk: int = 8
    hidden: int = 256
    layers: int = 3
    image_size: int | None = None  # None: state only
    image_encoder: str = "avgpool"  # "avgpool" (ImageEncoder) | "keypoints" (KeypointEncoder); see BCConfig
    n_action_steps: int = 1
    state_mean: list[float] = field(default_factory=list)
    state_std: list[float] = field(default_factory=list)
    action_mean: list[float] = field(default_factory=list)
    action_std: list[float] = field(default_factory=list)
    # 1 per state entry the network sees, 0 per entry it ignores (empty: it sees all). See
    # BCConfig.drop_velocities for why the joint velocities may be left out.
    state_mask: list[float] = field(default_factory=list)
    # Training only: indices of state entries hidden from the network that a head predicts from the image
    # features (BCConfig.image_aux_weight); empty: no such head.
    aux_indices: list[int] = field(default_factory=list)
    # A second image, the zoom view over the tool tip (observation "pixels_zoom"), with its own encoder.
    zoom_view: bool = False
    # "features": image features beside the state ("detached": the encoder not trained by the action loss);
    # "estimate": the aux head's estimate in place of the aux_indices entries of the state, no image features
    # (BCConfig.image_feed)
    image_feed: str = "features"
    # how the training images marked the target (the dataset's target_marker): the env eval makes shows the same
    target_marker: str = "dot"
    # Fine inputs beside the state (BCConfig.fine_inputs; vitreo.envs.base.VitreoEnv.FINE_INPUTS): rows
    # [state index, offset, scale], each the feature sign(x) log(1 + |x| / scale) of x = state[index] - offset,
    # then normalized by fine_mean / fine_std (the training data's). Empty: none.
    fine_inputs: list[list[float]] = field(default_factory=list)
    fine_mean: list[float] = field(default_factory=list)
    fine_std: list[float] = field(default_factory=list)
    # Fine outputs (BCConfig.fine_outputs): > 0, the network predicts each action entry a that
    # fine_outputs_mask marks (1; empty: every entry) as sign(a) log(1 + |a| / fine_outputs), normalized by
    # action_mean / action_std (then that compressed target's), and unnormalize expands it back; 0: the
    # actions themselves.
    fine_outputs: float = 0.0
    fine_outputs_mask: list[float] = field(default_factory=list)


class ImageEncoder(nn.Module):
    """Three strided convolutions and a global average: 128x128x3 -> 64 features."""

    def __init__(self, out: int = 64) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(3, 16, 5, stride=2, padding=2), nn.ReLU(),
            nn.Conv2d(16, 32, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(32, 64, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(64, out, 3, stride=2, padding=1), nn.ReLU(),
            nn.AdaptiveAvgPool2d(1), nn.Flatten(),
        )

    def forward(self, img: torch.Tensor) -> torch.Tensor:  # img: (B, 3, H, W) in [0, 1]
        return self.net(img)


INITIAL_TEMPERATURE = 0.05  # KeypointEncoder's initial softmax temperature (see there)


class KeypointEncoder(nn.Module):
    """Convolutions kept at half resolution (one 5x5, then per-pixel 1x1 ones), then a spatial soft-argmax per channel: 128x128x3 -> the expected
    image (x, y) of ``keypoints`` feature maps, in [-1, 1] (Levine, Finn, Darrell & Abbeel 2016, "End-to-end
    training of deep visuomotor policies", section 4.2). Unlike the global average of :class:`ImageEncoder`,
    its output *is* a position, at sub-pixel resolution: what the reach needs to know of a target marker a
    few pixels wide."""

    def __init__(self, keypoints: int = 16) -> None:
        super().__init__()
        self.keypoints = keypoints
        self.net = nn.Sequential(
            nn.Conv2d(3, 16, 5, stride=2, padding=2), nn.ReLU(),
            nn.Conv2d(16, 16, 1), nn.ReLU(),  # 1x1: colour features per pixel (a marker is told by its colour)
            nn.Conv2d(16, keypoints, 1),
        )
        # Initial softmax temperature (chosen; learned from there): at 1 the soft-argmax of a marker covering 4 of
        # the 4096 positions is the image's centre whatever the marker does, and the goal is not learned
        # (measured here: the auxiliary goal loss stayed at 0.47-0.65 over 800 steps); at 0.05 the strongest
        # responses dominate from the start (a goal-regression probe: median goal error 3.9 -> 1.2 mm in 400
        # steps).
        self.log_temperature = nn.Parameter(torch.tensor(float(np.log(INITIAL_TEMPERATURE))))

    @property
    def out_features(self) -> int:
        return 2 * self.keypoints

    def logits(self, img: torch.Tensor) -> torch.Tensor:
        """The keypoints' softmax logits over the feature map, (B, keypoints, h, w) (half the image's side): the
        softmax over each map's h * w positions, at image coordinates ``linspace(-1, 1)`` along x (to the
        right) and y (down), is what :meth:`forward` averages."""
        return self.net(img) / self.log_temperature.exp()

    def forward(self, img: torch.Tensor) -> torch.Tensor:  # img: (B, 3, H, W) in [0, 1]
        return self.soft_argmax(self.logits(img))

    @staticmethod
    def soft_argmax(logits: torch.Tensor) -> torch.Tensor:
        """(B, 2K): the expected x of each keypoint's softmax over its map, then the expected y."""
        b, k, h, w = logits.shape
        p = torch.softmax(logits.reshape(b, k, h * w), dim=-1).view(b, k, h, w)
        ys = torch.linspace(-1.0, 1.0, h, device=logits.device)
        xs = torch.linspace(-1.0, 1.0, w, device=logits.device)
        return torch.cat([(p.sum(2) * xs).sum(-1), (p.sum(3) * ys).sum(-1)], dim=-1)


IMAGE_ENCODERS = ("avgpool", "keypoints")


def fine_features(state: torch.Tensor, index: torch.Tensor, offset: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """sign(x) log(1 + |x| / scale) of x = state[:, index] - offset (BCNetConfig.fine_inputs): linear within a
    scale of the offset, logarithmic beyond, so a network resolves a fraction of ``scale`` near the offset
    however far the coordinate ranges."""
    x = state[:, index] - offset
    return torch.sign(x) * torch.log1p(x.abs() / scale)


def check_fine_outputs(scale: float, name: str = "fine_outputs") -> None:
    """A clear error where a fine-outputs scale (BCNetConfig.fine_outputs) is negative or not finite."""
    if not (math.isfinite(scale) and scale >= 0):
        raise ValueError(f"{name} must be >= 0 (a scale in full-scale units; 0: none), got {scale!r}")


def compress_actions(a: torch.Tensor, scale: float) -> torch.Tensor:
    """sign(a) log(1 + |a| / scale) (BCNetConfig.fine_outputs): a network's error of a fixed size on this is a
    fixed fraction of the action, so a label of a hundredth of full scale is fitted as closely, relatively, as one
    of full scale."""
    return torch.sign(a) * torch.log1p(a.abs() / scale)


def expand_actions(y: torch.Tensor, scale: float) -> torch.Tensor:
    """The inverse of :func:`compress_actions`."""
    return torch.sign(y) * scale * torch.expm1(y.abs())


class BCNet(nn.Module):
    def __init__(self, cfg: BCNetConfig) -> None:
        super().__init__()
        self.cfg = cfg
        if cfg.image_encoder not in IMAGE_ENCODERS:
            raise ValueError(f"image_encoder must be one of {', '.join(IMAGE_ENCODERS)}, got {cfg.image_encoder!r}")
        if cfg.image_feed not in ("features", "detached", "estimate"):
            raise ValueError(f"image_feed must be features, detached or estimate, got {cfg.image_feed!r}")
        check_fine_outputs(cfg.fine_outputs)
        if cfg.fine_outputs_mask and len(cfg.fine_outputs_mask) != cfg.action_dim:
            raise ValueError(f"fine_outputs_mask has {len(cfg.fine_outputs_mask)} entries for an action of "
                             f"{cfg.action_dim}")
        self.image = self.zoom = None
        if cfg.image_size:
            self.image = self._encoder(cfg)
            if cfg.zoom_view:
                self.zoom = self._encoder(cfg)
        elif cfg.zoom_view:
            raise ValueError("zoom_view needs the microscope image (image_size)")
        per_img = 0 if self.image is None else (self.image.out_features if cfg.image_encoder == "keypoints" else 64)
        n_img = per_img * (2 if self.zoom is not None else 1)
        self.aux = None
        if cfg.aux_indices:
            if self.image is None:
                raise ValueError("aux_indices needs an image encoder (a dataset recorded with --obs pixels)")
            self.aux = nn.Sequential(nn.Linear(n_img, 64), nn.GELU(), nn.Linear(64, len(cfg.aux_indices)))
        if cfg.image_feed != "features" and self.aux is None:
            raise ValueError(f"image_feed {cfg.image_feed!r} needs the auxiliary head (an image and aux_indices)")
        d_in = cfg.state_dim + (0 if cfg.image_feed == "estimate" else n_img) + len(cfg.fine_inputs)
        mods: list[nn.Module] = []
        for i in range(cfg.layers):
            mods += [nn.Linear(d_in if i == 0 else cfg.hidden, cfg.hidden), nn.GELU()]
        mods.append(nn.Linear(cfg.hidden, cfg.chunk * cfg.action_dim))
        self.mlp = nn.Sequential(*mods)
        for name, vals in (("state_mean", cfg.state_mean), ("state_std", cfg.state_std),
                           ("action_mean", cfg.action_mean), ("action_std", cfg.action_std)):
            n = cfg.state_dim if name.startswith("state") else cfg.action_dim
            v = torch.tensor(vals if vals else ([0.0] * n if name.endswith("mean") else [1.0] * n))
            self.register_buffer(name, v.float())
        mask = cfg.fine_outputs_mask or [1.0] * cfg.action_dim
        self.register_buffer("fine_out_mask", torch.tensor(mask).bool(), persistent=False)
        if cfg.state_mask:
            if len(cfg.state_mask) != cfg.state_dim:
                raise ValueError(f"state_mask has {len(cfg.state_mask)} entries for a state of {cfg.state_dim}")
            self.register_buffer("state_mask", torch.tensor(cfg.state_mask).float())
        else:
            self.state_mask = None
        self.register_buffer("aux_index", torch.tensor(cfg.aux_indices, dtype=torch.long), persistent=False)
        if cfg.fine_inputs:
            rows = np.asarray(cfg.fine_inputs, dtype=np.float64).reshape(-1, 3)
            if len(cfg.fine_mean) != len(rows) or len(cfg.fine_std) != len(rows):
                raise ValueError(f"fine_inputs has {len(rows)} rows but fine_mean / fine_std "
                                 f"{len(cfg.fine_mean)} / {len(cfg.fine_std)} entries")
            if not ((rows[:, 0] >= 0) & (rows[:, 0] < cfg.state_dim)).all() or not (rows[:, 2] > 0).all():
                raise ValueError("fine_inputs rows must be [state index, offset, scale > 0] within the state")
            self.register_buffer("fine_index", torch.tensor(rows[:, 0].astype(np.int64)), persistent=False)
            for name, vals in (("fine_offset", rows[:, 1]), ("fine_scale", rows[:, 2]),
                               ("fine_mean", cfg.fine_mean), ("fine_std", cfg.fine_std)):
                self.register_buffer(name, torch.tensor(np.asarray(vals, dtype=np.float64)).float(),
                                     persistent=False)

    @staticmethod
    def _encoder(cfg: BCNetConfig) -> nn.Module:
        return KeypointEncoder() if cfg.image_encoder == "keypoints" else ImageEncoder()

    def forward(self, state: torch.Tensor, image: torch.Tensor | None = None,
                zoom: torch.Tensor | None = None) -> torch.Tensor:
        """Normalized action chunk ``(B, chunk, action_dim)`` from raw state (and images in [0, 1]: the
        microscope's and, for a net with ``zoom_view``, the zoom view's)."""
        return self.forward_with_aux(state, image, zoom)[0]

    def forward_with_aux(self, state: torch.Tensor, image: torch.Tensor | None = None,
                         zoom: torch.Tensor | None = None, teacher: bool = False):
        """The action chunk and, where the net has the auxiliary head, its prediction of the normalized
        hidden state entries ``cfg.aux_indices`` from the image features (else None). ``teacher`` (training
        with ``image_feed`` "estimate"): the MLP gets the true entries rather than the estimate."""
        z = (state - self.state_mean) / self.state_std
        x = z * self.state_mask if self.state_mask is not None else z
        if self.cfg.fine_inputs:
            x = torch.cat([x, (fine_features(state, self.fine_index, self.fine_offset, self.fine_scale)
                               - self.fine_mean) / self.fine_std], dim=-1)
        aux = None
        if self.image is not None:
            feats = self.image(image)
            if self.zoom is not None:
                if zoom is None:
                    raise ValueError("this BC policy needs the zoom view too (an env made with zoom_view=True)")
                feats = torch.cat([feats, self.zoom(zoom)], dim=-1)
            aux = self.aux(feats) if self.aux is not None else None
            if self.cfg.image_feed == "features":
                x = torch.cat([x, feats], dim=-1)
            elif self.cfg.image_feed == "detached":  # the action loss does not reach the encoder
                x = torch.cat([x, feats.detach()], dim=-1)
            else:
                x = x.clone()
                x[:, self.aux_index] = z[:, self.aux_index] if teacher else aux.detach()
        return self.mlp(x).view(-1, self.cfg.chunk, self.cfg.action_dim), aux

    def unnormalize(self, a: torch.Tensor) -> torch.Tensor:
        """The network's normalized output as actions (expanded from the compressed target with fine outputs)."""
        a = a * self.action_std + self.action_mean
        if self.cfg.fine_outputs > 0:
            a = torch.where(self.fine_out_mask, expand_actions(a, self.cfg.fine_outputs), a)
        return a

    def action_target(self, a: torch.Tensor) -> torch.Tensor:
        """What the network is trained to output for the actions ``a`` (normalized; compressed first with
        fine outputs): the inverse of :meth:`unnormalize`."""
        if self.cfg.fine_outputs > 0:
            a = torch.where(self.fine_out_mask, compress_actions(a, self.cfg.fine_outputs), a)
        return (a - self.action_mean) / self.action_std


def save_bc(net: BCNet, folder: Path) -> None:
    from safetensors.torch import save_file

    folder = Path(folder)
    save_file({k: v.contiguous() for k, v in net.state_dict().items()}, str(folder / "model.safetensors"))
    (folder / "bc_config.json").write_text(json.dumps(asdict(net.cfg), indent=1))


def load_bc(folder: Path) -> BCNet:
    return load_net(folder, lambda raw: BCNet(BCNetConfig(**raw)), "BC")


def load_net(folder: Path, make, what: str) -> nn.Module:
    """The network ``make(config)`` builds from a checkpoint folder's ``bc_config.json``, with the weights of
    its ``model.safetensors``, in eval mode; a clear error naming the ``what`` checkpoint where a file is
    missing or broken."""
    from safetensors.torch import load_file

    folder = Path(folder)
    try:
        net = make(json.loads((folder / "bc_config.json").read_text()))
        net.load_state_dict(load_file(str(folder / "model.safetensors")))
    except FileNotFoundError as exc:
        raise ValueError(f"{folder} is not a {what} checkpoint: {exc.filename} is missing") from exc
    except Exception as exc:  # noqa: BLE001 - a broken file must be a clear error
        raise ValueError(f"{what} checkpoint {folder} is unreadable: {type(exc).__name__}: {exc}") from exc
    net.eval()
    return net


class BCPolicy:
    """A trained :class:`BCNet` as a vitreo policy (``reset`` / ``act``)."""

    name = "bc"

    def __init__(self, net: BCNet) -> None:
        self.net = net
        self._queue: list[np.ndarray] = []

    @classmethod
    def load(cls, folder: Path) -> "BCPolicy":
        return cls(load_bc(folder))

    def reset(self, seed: int | None = None) -> None:
        self._queue = []

    @torch.no_grad()
    def act(self, observation) -> np.ndarray:
        if not self._queue:
            if isinstance(observation, dict):
                state = torch.as_tensor(observation["state"], dtype=torch.float32)[None]
                img = zoom = None
                if self.net.image is not None:
                    img = _image(observation, "pixels")
                if self.net.zoom is not None:
                    zoom = _image(observation, "pixels_zoom")
            else:
                state, img, zoom = torch.as_tensor(observation, dtype=torch.float32)[None], None, None
            chunk = self.net.unnormalize(self.net(state, img, zoom))[0].numpy()
            self._queue = list(chunk[: self.net.cfg.n_action_steps])
        return np.clip(self._queue.pop(0), -1.0, 1.0).astype(np.float32)


def _image(observation: dict, key: str) -> torch.Tensor:
    if key not in observation:
        what = "the zoom view (an env made with zoom_view=True)" if key == "pixels_zoom" else "the microscope image"
        raise ValueError(f"this BC policy needs {what}: the observation has no {key!r}")
    return torch.as_tensor(observation[key]).permute(2, 0, 1)[None].float() / 255.0
