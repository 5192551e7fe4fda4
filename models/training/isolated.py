"""Run one kernel job in a forked child, so that a crash (OpenCASCADE can segfault on bad geometry) or a hang
costs that job only, never the batch that runs it."""
from __future__ import annotations

import multiprocessing as mp
import os
import time
import traceback


def _child(fn, args):
    try:
        fn(*args)
    except BaseException:
        traceback.print_exc()
        os._exit(1)
    os._exit(0)


def start_isolated(fn, *args):
    """fn(*args) started in a child process (it must leave its result on disk); `finished` tells how it ended."""
    p = mp.get_context("fork").Process(target=_child, args=(fn, args))
    p.start()
    return p


def finished(p, started_at, timeout_s, now):
    """None while `p` runs within its time, else 'ok', 'timeout' (it is killed) or 'exit <code>'."""
    if p.is_alive():
        if now - started_at < timeout_s:
            return None
        p.kill()
        p.join()
        return "timeout"
    p.join()
    return "ok" if p.exitcode == 0 else f"exit {p.exitcode}"


def run_isolated(fn, *args, timeout_s=600.0):
    """fn(*args) in a child process, waited for. Returns 'ok', 'timeout' or 'exit <code>'."""
    started = time.monotonic()
    p = start_isolated(fn, *args)
    p.join(timeout_s)
    return finished(p, started, timeout_s, time.monotonic())
