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


def start_isolated(fn, *args):
    """fn(*args) started in a child process; `finished` tells how it ended."""
    p = mp.get_context("fork").Process(target=_child, args=(fn, args))
    p.start()
    return p


def finished(p, started_at, timeout_s, now):
    """None while `p` runs within its time, else 'ok', 'timeout' (it is killed) or 'exit <code>'."""
    if p.is_alive():
        if now - started_at <= timeout_s:
            return None
        p.kill()
        p.join()
        return "timeout"
    p.join()
    return "ok" if p.exitcode == 0 else f"exit {p.exitcode}"
