"""Fields that outlive their owner: the next owner of the same shape takes them.

Taichi compiles a kernel once per field instance it is given, so an object that allocates new
fields compiles every kernel again (2-20 s here for a Simulation or a Renderer), although reset in
place on an old one of the same shape gives the same results bit for bit (tests/test_lifecycle.py,
tests/test_render.py). A *core* (the fields and the objects that own them) is therefore handed,
when its owner is gone (its finalizer ran), to the next owner of the same key, which configures
and resets it as a reload would. Two live owners never share a core.

``REUSE`` False: every owner allocates its own (what a test compares a reused core against);
``FERRO_ART_REUSE_CORES=0`` in the environment starts a process with it False (to measure the pool).
"""
import gc
import os
import threading
import weakref

import taichi as ti

REUSE = os.environ.get("FERRO_ART_REUSE_CORES", "1") != "0"
STATS = {"built": 0, "reused": 0}  # cores allocated / taken from a pool since the process started

_LOCK = threading.RLock()  # re-entrant: a collection inside it may run a finalizer (_release)
_FREE: dict = {}  # key -> [core, ...]
_IN_USE: dict = {}  # key -> live owners holding a core of this key


def core_key(*shape) -> tuple:
    """The pool key of a shape: fields die with the Taichi runtime they were made in."""
    return (id(ti.lang.impl.get_runtime().prog),) + shape


def acquire(owner, key, build):
    """A core for ``owner``: a gone owner's of this ``key``, else ``build()``'s. The core goes back
    to the pool when ``owner`` is collected, so it must not refer to ``owner`` (hold it weakly)."""
    with _LOCK:
        # an owner of this key may be unreachable but not yet collected (a reference cycle):
        # collecting is ~ms against a compile of seconds (outside the lock: finalizers take it)
        collect = REUSE and not _FREE.get(key) and _IN_USE.get(key, 0) > 0
    if collect:
        gc.collect()
    with _LOCK:
        free = _FREE.get(key) if REUSE else None
        core = free.pop() if free else None
        _IN_USE[key] = _IN_USE.get(key, 0) + 1
    if core is None:
        try:
            core = build()
        except BaseException:
            with _LOCK:
                _IN_USE[key] -= 1
            raise
        STATS["built"] += 1
    else:
        STATS["reused"] += 1
    weakref.finalize(owner, _release, key, core)
    return core


def _release(key, core):
    with _LOCK:
        _IN_USE[key] -= 1
        _FREE.setdefault(key, []).append(core)
