"""The export's terminal: its own progress bars and messages only; library chatter goes to a log.

SVT-AV1 and FFmpeg write their banners from C straight to file descriptors 1 and 2, Taichi
prints to stdout and HF datasets draws a "Map" bar per episode. Inside `chatter_to(log)` both
descriptors and sys.stdout point at the log (worker processes started inside inherit that);
only sys.stderr, where tqdm draws the export's bars and its messages go, stays on the terminal.
"""

from __future__ import annotations

import contextlib
import os
import sys
from pathlib import Path


@contextlib.contextmanager
def chatter_to(log_path: Path):
    import datasets

    bars_were_on = datasets.is_progress_bar_enabled()
    datasets.disable_progress_bars()
    sys.stdout.flush()
    sys.stderr.flush()
    saved = {fd: os.dup(fd) for fd in (1, 2)}
    stderr = sys.stderr
    terminal = os.fdopen(os.dup(saved[2]), "w", buffering=1, encoding="utf-8", errors="replace")
    with open(log_path, "ab") as log:
        os.dup2(log.fileno(), 1)
        os.dup2(log.fileno(), 2)
        sys.stderr = terminal
        try:
            yield
        finally:
            sys.stdout.flush()
            terminal.flush()
            sys.stderr = stderr
            for fd, copy in saved.items():
                os.dup2(copy, fd)
                os.close(copy)
            terminal.close()
            if bars_were_on:
                datasets.enable_progress_bars()
