"""The papers' own analyses, reproduced as ``vitreo analyze NAME --out DIR``.

Every analysis is a module here with

- a dataclass config (saved as ``DIR/config.json``),
- ``add_arguments(parser)`` adding its command-line options to ``vitreo analyze NAME``,
- ``config_from_args(args) -> Config``,
- ``run(config) -> dict`` doing the work and writing, through :func:`write_outputs`,
  ``DIR/<name>.json`` (every number of its tables), ``DIR/<name>.md`` (the tables) and its plots (PNG).

:data:`ANALYSES` maps the command name to the module; modules are imported only when their command runs.
"""

from __future__ import annotations

import importlib
import json
from dataclasses import asdict, is_dataclass
from pathlib import Path

from vitreo import fileio

ANALYSES = {
    # name: (module, one-line help)
    "coverage": ("vitreo.eval.analyses.coverage", "TUM reachability / visibility / coverage (Nasseri et al.)"),
    "kci": ("vitreo.eval.analyses.kci", "two-arm Stewart + IODR kinematic conditioning index (Wei et al. 2007)"),
    "rcm-sensitivity": ("vitreo.eval.analyses.rcm_sensitivity",
                        "iORBIS RCM precision / accuracy under assembly errors (Chen et al. 2021, eq. 11)"),
    "assembly-errors": ("vitreo.eval.analyses.assembly_errors",
                        "iORBIS assembly-error estimation from contour distortion and correction (Chen et al. 2021)"),
    "tool-change-repeatability": ("vitreo.eval.analyses.tool_change_repeatability",
                                  "iORBIS automatic instrument changer: repeatability and time per change "
                                  "(Chen et al. 2021, section 4.4, Table 5)"),
}


def load(name: str):
    """The module of analysis ``name`` (clear error for unknown names)."""
    if name not in ANALYSES:
        raise ValueError(f"unknown analysis {name!r}; known: {', '.join(sorted(ANALYSES))}")
    return importlib.import_module(ANALYSES[name][0])


def _json_default(o):
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if is_dataclass(o):
        return asdict(o)
    raise TypeError(f"not JSON serializable: {type(o).__name__}")


def write_outputs(out_dir, name: str, config, result: dict, markdown: str,
                  figures: dict[str, bytes] | None = None) -> Path:
    """Write ``config.json``, ``<name>.json`` (``result``), ``<name>.md`` (``markdown``) and each
    ``figures[filename]`` (PNG bytes) into ``out_dir``, every file atomically. Returns ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cfg = asdict(config) if is_dataclass(config) else dict(config)
    fileio.atomic_write(out / "config.json", json.dumps({"kind": type(config).__name__, **cfg}, indent=2,
                                                       default=_json_default).encode())
    fileio.atomic_write(out / f"{name}.json", fileio.json_text(result, default=_json_default).encode())
    fileio.atomic_write(out / f"{name}.md", markdown.encode())
    for fname, data in (figures or {}).items():
        fileio.atomic_write(out / fname, data)
    return out


def figure_png(fig) -> bytes:
    """PNG bytes of a matplotlib figure (closed afterwards)."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()
