"""Logging pieces of ``train.py``'s Hydra job logging (``hydra.job_logging`` in
``conf/train.yaml``): status on stdout, warnings and errors on stderr, and a run log file
that a full disk turns off with one warning instead of a traceback per line."""
from __future__ import annotations

import logging


class BelowLevel(logging.Filter):
    """Pass records below ``level`` (the console handler on stdout leaves the rest to the
    stderr handler)."""

    def __init__(self, level="WARNING"):
        super().__init__()
        self.level = logging.getLevelName(level) if isinstance(level, str) else int(level)

    def filter(self, record: logging.LogRecord) -> bool:
        return record.levelno < self.level


class RunLogFileHandler(logging.FileHandler):
    """``logging.FileHandler`` for ``<run dir>/train.log``: the first write that fails (disk
    full, file size limit, I/O error) closes it and says so once on the other handlers; the
    run goes on logging to the console (logging's default prints a traceback per record)."""

    def __init__(self, *args, **kwargs):
        self.failed = None
        super().__init__(*args, **kwargs)

    def emit(self, record):
        if self.failed is None:
            super().emit(record)

    def handleError(self, record):
        import sys
        if self.failed is not None:
            return
        self.failed = sys.exc_info()[1] or RuntimeError("write failed")
        try:
            self.close()
        except Exception:  # noqa: BLE001 - flushing what could not be written fails the same way
            self.stream = None
        why = getattr(self.failed, "strerror", None) or str(self.failed)
        logging.getLogger("train").warning("%s: cannot write the run log (%s); logging to the console only",
                                           self.baseFilename, why)
