"""The e-stop latch on disk: ``estop.json`` in the state directory.

An e-stop must not be cleared by a daemon restart (a crash, SIGKILL, a reboot): the moment the
latch is taken it is written here (atomically, fsynced); a daemon that starts with this file
present starts latched, and only an explicit release (docs/daemon.md, "E-stop") removes it.
The file says who pressed it (``by``: the client's CURVE key, or its connection without CURVE)
and when (``t_wall``, for people).  A file that cannot be read counts as latched: when in
doubt, stand.
"""

from __future__ import annotations

import contextlib
import json
import logging
import time
from pathlib import Path
from typing import Any

from carslam.daemon.persist import atomic_write, fsync_dir

log = logging.getLogger(__name__)

FILE_NAME = "estop.json"


class EstopLatchFile:
    """``EstopLatchFile(path)``: :meth:`load` on start, :meth:`save` on latch, :meth:`clear`."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)

    def load(self) -> dict[str, Any] | None:
        """The latch as saved (``{"by": ..., "t_wall": ...}``) or None when not latched."""
        try:
            text = self.path.read_text("utf-8")
        except FileNotFoundError:
            return None
        except OSError as exc:
            log.error("%s cannot be read (%s): starting with the e-stop latched", self.path, exc)
            return {"by": "", "t_wall": None, "error": str(exc)}
        try:
            data = json.loads(text)
            if not isinstance(data, dict):
                raise ValueError("not an object")
        except ValueError as exc:
            log.error("%s is not valid (%s): starting with the e-stop latched", self.path, exc)
            return {"by": "", "t_wall": None, "error": str(exc)}
        return data

    def save(self, by: str) -> None:
        """Latched by ``by`` (atomic, fsynced: a SIGKILL right after leaves it latched)."""
        text = json.dumps({"latched": True, "by": by, "t_wall": time.time()}) + "\n"
        atomic_write(self.path, lambda p: p.write_text(text, "utf-8"))

    def clear(self) -> None:
        """Released: the file goes (and the removal is made durable)."""
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()
        fsync_dir(self.path.parent)
