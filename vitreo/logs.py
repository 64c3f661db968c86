"""Library log noise that vitreo turns into one line.

LeRobot (``lerobot.utils.import_utils.get_safe_default_video_backend``) logs, as one WARNING, torchcodec's
whole library-loading traceback (one per FFmpeg version it tries, ~200 lines) whenever torchcodec cannot
find system FFmpeg libraries, and then decodes with PyAV. :func:`quieten_torchcodec` replaces that record
by one line saying what is missing and what it costs, the first time only.
"""

from __future__ import annotations

import logging

_LOGGER = "lerobot.utils.import_utils"
ONE_LINE = ("torchcodec cannot load FFmpeg (the system FFmpeg libraries are missing; Debian: apt install ffmpeg): "
            "LeRobot decodes video with PyAV instead, which is slower; nothing else changes")


class _TorchcodecFilter(logging.Filter):
    def __init__(self) -> None:
        super().__init__()
        self.said = False

    def filter(self, record: logging.LogRecord) -> bool:
        try:
            text = record.getMessage()
        except Exception:  # noqa: BLE001 - a record we cannot format is not ours to judge
            return True
        if "torchcodec" not in text or "cannot be loaded" not in text:
            return True
        if self.said:
            return False
        self.said = True
        record.msg, record.args = ONE_LINE, ()
        return True


def quieten_torchcodec() -> None:
    """Install the one-line filter on LeRobot's import-utils logger (idempotent)."""
    logger = logging.getLogger(_LOGGER)
    if not any(isinstance(f, _TorchcodecFilter) for f in logger.filters):
        logger.addFilter(_TorchcodecFilter())
