"""Process pools for the package's parallel stages (annotation, navigation episodes).

Spawned, not forked: a forked child of a process whose torch or open3d threads have started can hang. Each worker
ends when the process that started it is gone: a parent killed outright (not interrupted) would otherwise leave
its workers running jobs nobody reads, on the cores of the next run.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

from sogm.core.logs import console_logging


def spawn_pool(workers: int) -> ProcessPoolExecutor:
    """Workers that show the package's messages as the parent does (a spawned process starts without logging set
    up) and end with the parent."""
    shown = logging.getLogger("sogm").handlers
    return ProcessPoolExecutor(workers, mp_context=get_context("spawn"), initializer=_start_worker,
                               initargs=(os.getpid(), bool(shown)))


def _start_worker(parent: int, console: bool) -> None:
    if console:
        console_logging()
    _exit_with_parent(parent)


def _exit_with_parent(parent: int) -> None:
    def watch():
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, daemon=True).start()
