"""Speed limits every robot's control laws share."""

from __future__ import annotations

import numpy as np


def scale_to_limits(qd: np.ndarray, vmax: np.ndarray) -> np.ndarray:
    """Scale joint rates uniformly into their speed limits (``|qd_i| <= vmax_i``), keeping the direction
    of the motion (so an RCM-consistent command stays RCM-consistent)."""
    scale = float(np.max(np.abs(qd) / vmax))
    return qd / scale if scale > 1.0 else qd
