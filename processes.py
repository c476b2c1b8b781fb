"""Worker processes that start from any place a user runs Python.

rectify's own process pools (the synthetic generator, ``reproduce``'s trainings and evaluations)
use the ``spawn`` start method: a forked child of a process whose torch / OpenMP threads hold a
lock can deadlock (seen in the test suite), and ``import torchrl`` switches the whole process to
spawn anyway. A spawned child, though, first re-runs the parent's ``__main__`` (so that functions
pickled from it can be found). From a script without an ``if __name__ == "__main__":`` guard that
re-runs the script's own pool start in every child: multiprocessing raises its "bootstrapping
phase" error there, the child dies and a ``Pool`` replaces it without end (the README's first
snippet hung this way); from ``python - < file`` the child looks for a file named ``<stdin>``.

rectify's workers run module-level functions of rectify on picklable rectify configs: they need
nothing of ``__main__``. :func:`spawn_context` is a spawn context whose children are told there is
no main module to re-run, so a pool starts the same from a guarded command, an unguarded script,
``python -``, ``python -c``, the REPL and a Jupyter kernel. (Jupyter's and the REPL's ``__main__``
have no file: plain spawn already skips them.) A worker handed a function or class defined in the
caller's ``__main__`` would not find it: use the plain spawn context for such work.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import multiprocessing.context
import sys
import threading
import types

_HIDE_LOCK = threading.Lock()


@contextlib.contextmanager
def main_hidden():
    """``sys.modules["__main__"]`` replaced by an empty module while children are started.

    multiprocessing reads the main module's ``__spec__`` and ``__file__`` when it pickles a
    spawned child's preparation data (``multiprocessing.spawn.get_preparation_data``, called
    synchronously by ``Process.start``); an empty module has neither, so the child runs no main.
    For third-party code that starts its workers in a constructor (torchrl's multi-process
    collectors): wrap the constructor, and only when nothing it pickles comes from ``__main__``.
    """
    with _HIDE_LOCK:
        real = sys.modules.get("__main__")
        stand_in = types.ModuleType("__main__")
        stand_in.__spec__ = None
        sys.modules["__main__"] = stand_in
        try:
            yield
        finally:
            if real is None:
                sys.modules.pop("__main__", None)
            else:
                sys.modules["__main__"] = real


class _NoMainSpawnProcess(multiprocessing.context.SpawnProcess):
    """A spawned process that does not re-run the parent's ``__main__`` (every start, also a
    ``Pool``'s replacement of a dead worker)."""

    @staticmethod
    def _Popen(process_obj):
        with main_hidden():
            return multiprocessing.context.SpawnProcess._Popen(process_obj)


class _NoMainSpawnContext(multiprocessing.context.SpawnContext):
    Process = _NoMainSpawnProcess


_CONTEXT = _NoMainSpawnContext()


def spawn_context() -> multiprocessing.context.BaseContext:
    """The start method of rectify's own pools: ``spawn``, without re-running ``__main__``.

    Pass it as ``mp_context=`` to ``ProcessPoolExecutor`` or call its ``Pool``.
    """
    return _CONTEXT


def defined_in_main(*objects) -> bool:
    """Whether any of ``objects`` (or, for ``torch.nn.Module``s, any submodule) has a class
    defined in ``__main__``: a child that does not re-run ``__main__`` could not unpickle it."""
    for obj in objects:
        parts = obj.modules() if hasattr(obj, "modules") and callable(obj.modules) else (obj,)
        if any(type(part).__module__ == "__main__" for part in parts):
            return True
    return False


__all__ = ["defined_in_main", "main_hidden", "spawn_context"]
