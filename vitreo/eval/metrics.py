"""Per-episode metrics and their summary: success with a 95% interval, tip and RCM errors, scleral force."""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import asdict, dataclass, field

import numpy as np

Z_95 = 1.959963984540054  # two-sided 95% normal quantile
COVERAGE_RCM_LIMIT_MM = 0.5  # a target counts as reached only if the RCM error stayed <= 0.5 mm (issue #5)
RCM_SHARE_THRESHOLDS_MM = (0.1, 0.5)


def wilson_interval(successes: int, n: int, z: float = Z_95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion (95% by default)."""
    if n <= 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def stats(values) -> dict[str, float]:
    """``{mean, p95, max}`` of finite values (NaN when there are none)."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if v.size == 0:
        return {"mean": float("nan"), "p95": float("nan"), "max": float("nan")}
    return {"mean": float(v.mean()), "p95": float(np.percentile(v, 95)), "max": float(v.max())}


@dataclass
class EpisodeRecord:
    """What one evaluated episode produced. Per-step series are kept for the summary, not written."""

    seed: int
    success: bool = False
    fault: str | None = None
    steps: int = 0
    time_to_target_s: float | None = None
    final_tip_error_mm: float = float("nan")
    rcm_error_mm: list[float] = field(default_factory=list)
    scleral_force_mN: list[float] = field(default_factory=list)
    tip_error_mm: list[float] = field(default_factory=list)
    ret: float = 0.0
    target_eye_mm: list[float] | None = None
    trace: dict | None = field(default=None, repr=False, compare=False)  # per-step data for dashboards

    def add_step(self, info: dict, reward: float) -> None:
        """Record a step. The RCM error is kept for the steps the tool is inside the eye."""
        self.steps += 1
        self.ret += float(reward)
        if not info.get("trocar_depth_mm", 1.0) <= 0.0:
            self.rcm_error_mm.append(float(info["rcm_error_mm"]))
        self.scleral_force_mN.append(float(info["scleral_force_mN"]))
        self.tip_error_mm.append(float(info["tip_error_mm"]))

    @property
    def reached(self) -> bool:
        """Counts for coverage: success, no fault, RCM error <= 0.5 mm throughout."""
        rcm = [x for x in self.rcm_error_mm if math.isfinite(x)]
        return self.success and self.fault is None and (max(rcm) if rcm else 0.0) <= COVERAGE_RCM_LIMIT_MM

    def finish(self, info: dict, control_dt: float) -> None:
        self.success = bool(info.get("is_success", False))
        self.fault = info.get("fault")
        self.final_tip_error_mm = float(info["tip_error_mm"])
        if self.success:
            self.time_to_target_s = self.steps * control_dt

    def summary(self) -> dict:
        """The per-episode entry of ``metrics.json``."""
        d = asdict(self)
        for k in ("rcm_error_mm", "scleral_force_mN", "tip_error_mm", "trace"):
            d.pop(k)
        d["rcm_error_mm"] = stats(self.rcm_error_mm)
        d["scleral_force_mN"] = stats(self.scleral_force_mN)
        d["return"] = d.pop("ret")
        d["reached"] = self.reached
        return d


def summarize(episodes: list[EpisodeRecord]) -> dict:
    """Summary over episodes. RCM error and scleral force pool every step of every episode; the tip error
    is each episode's final tip-to-goal distance."""
    n = len(episodes)
    k = sum(e.success for e in episodes)
    rcm = [x for e in episodes for x in e.rcm_error_mm]
    force = [x for e in episodes for x in e.scleral_force_mN]
    faults = Counter(e.fault for e in episodes if e.fault)
    ttt = [e.time_to_target_s for e in episodes if e.time_to_target_s is not None]
    return {
        "episodes": n,
        "success_rate": k / n if n else float("nan"),
        "success_ci95": list(wilson_interval(k, n)),
        "tip_error_mm": stats([e.final_tip_error_mm for e in episodes]),
        "rcm_error_mm": stats(rcm),
        "scleral_force_mN": stats(force),
        "time_to_target_s": stats(ttt),
        "rcm_share_over_mm": {f"{t:g}": (float(np.mean([x > t for x in rcm])) if rcm else float("nan"))
                              for t in RCM_SHARE_THRESHOLDS_MM},
        "reached": int(sum(e.reached for e in episodes)),
        "faults": dict(sorted(faults.items())),
        "fault_rate": sum(faults.values()) / n if n else float("nan"),
        "mean_return": float(np.mean([e.ret for e in episodes])) if n else float("nan"),
        "steps": int(sum(e.steps for e in episodes)),
    }
