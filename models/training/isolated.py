"""Run one kernel job in a forked child, so that a crash (OpenCASCADE can segfault on bad geometry) or a hang
costs that job only, never the batch that runs it."""
from __future__ import annotations

import multiprocessing as mp
import os
import traceback


def _child(fn, args):
    try:
        fn(*args)
    except BaseException:
        traceback.print_exc()
        os._exit(1)
    os._exit(0)


def run_isolated(fn, *args, timeout_s=600.0):
    """fn(*args) in a child process (it must leave its result on disk). Returns 'ok', 'timeout' or 'exit <code>'."""
    p = mp.get_context("fork").Process(target=_child, args=(fn, args))
    p.start()
    p.join(timeout_s)
    if p.is_alive():
        p.kill()
        p.join()
        return "timeout"
    return "ok" if p.exitcode == 0 else f"exit {p.exitcode}"
