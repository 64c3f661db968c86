"""vitreo's behaviour-cloning policy: an MLP over the state (and a small CNN over the microscope image
when the dataset has one) that predicts a chunk of future actions.

At run time the policy predicts a chunk of ``chunk`` actions from the current observation and executes the
first ``n_action_steps`` of it before predicting again (receding horizon; 1 by default, which keeps the
closed loop as tight as the expert's).
"""

from __future__ import annotations

import json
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
    n_action_steps: int = 1
    state_mean: list[float] = field(default_factory=list)
    state_std: list[float] = field(default_factory=list)
    action_mean: list[float] = field(default_factory=list)
    action_std: list[float] = field(default_factory=list)
    # 1 per state entry the network sees, 0 per entry it ignores (empty: it sees all). See
    # BCConfig.drop_velocities for why the joint velocities may be left out.
    state_mask: list[float] = field(default_factory=list)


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


class BCNet(nn.Module):
    def __init__(self, cfg: BCNetConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.image = ImageEncoder() if cfg.image_size else None
        d_in = cfg.state_dim + (64 if self.image is not None else 0)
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
        if cfg.state_mask:
            if len(cfg.state_mask) != cfg.state_dim:
                raise ValueError(f"state_mask has {len(cfg.state_mask)} entries for a state of {cfg.state_dim}")
            self.register_buffer("state_mask", torch.tensor(cfg.state_mask).float())
        else:
            self.state_mask = None

    def forward(self, state: torch.Tensor, image: torch.Tensor | None = None) -> torch.Tensor:
        """Normalized action chunk ``(B, chunk, action_dim)`` from raw state (and image in [0, 1])."""
        x = (state - self.state_mean) / self.state_std
        if self.state_mask is not None:
            x = x * self.state_mask
        if self.image is not None:
            x = torch.cat([x, self.image(image)], dim=-1)
        return self.mlp(x).view(-1, self.cfg.chunk, self.cfg.action_dim)

    def unnormalize(self, a: torch.Tensor) -> torch.Tensor:
        return a * self.action_std + self.action_mean


def save_bc(net: BCNet, folder: Path) -> None:
    from safetensors.torch import save_file

    folder = Path(folder)
    save_file({k: v.contiguous() for k, v in net.state_dict().items()}, str(folder / "model.safetensors"))
    (folder / "bc_config.json").write_text(json.dumps(asdict(net.cfg), indent=1))


def load_bc(folder: Path) -> BCNet:
    from safetensors.torch import load_file

    folder = Path(folder)
    try:
        cfg = BCNetConfig(**json.loads((folder / "bc_config.json").read_text()))
        net = BCNet(cfg)
        net.load_state_dict(load_file(str(folder / "model.safetensors")))
    except FileNotFoundError as exc:
        raise ValueError(f"{folder} is not a BC checkpoint: {exc.filename} is missing") from exc
    except Exception as exc:  # noqa: BLE001 - a broken file must be a clear error
        raise ValueError(f"BC checkpoint {folder} is unreadable: {type(exc).__name__}: {exc}") from exc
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
                img = None
                if self.net.image is not None:
                    img = torch.as_tensor(observation["pixels"]).permute(2, 0, 1)[None].float() / 255.0
            else:
                state, img = torch.as_tensor(observation, dtype=torch.float32)[None], None
            chunk = self.net.unnormalize(self.net(state, img))[0].numpy()
            self._queue = list(chunk[: self.net.cfg.n_action_steps])
        return np.clip(self._queue.pop(0), -1.0, 1.0).astype(np.float32)
