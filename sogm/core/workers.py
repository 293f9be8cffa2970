"""Process pools for the package's parallel stages (annotation, navigation episodes).

Spawned, not forked: a forked child of a process whose torch or open3d threads have started can hang. Each worker
ends when the process that started it is gone: a parent killed outright (not interrupted) would otherwise leave
its workers running jobs nobody reads, on the cores of the next run.
"""

from __future__ import annotations

import os
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context


def spawn_pool(workers: int) -> ProcessPoolExecutor:
    return ProcessPoolExecutor(workers, mp_context=get_context("spawn"), initializer=_exit_with_parent,
                               initargs=(os.getpid(),))


def _exit_with_parent(parent: int) -> None:
    def watch():
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, daemon=True).start()
