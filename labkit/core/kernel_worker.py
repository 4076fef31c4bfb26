"""Compiled kernels got ready in another process while this one is busy, then run there.

numba compiles a kernel the first time it is called, and with an empty cache the calibration's
kernels take several seconds of one core: too long to wait for after a record. `start(module)`
starts a process that imports `module` and calls its `warm()` (which compiles the kernels, or
loads them from numba's on-disk cache, for the argument types the caller will pass), while this
process does something else (a run records). `call(kernel, *args)` then runs the kernel in that
process, where it is ready: this one never loads numba's compiler nor the kernel's machine code.
The machine code is the same in both processes (one source, one cache), so are the results.

Without a worker for the kernel's module, or when the worker cannot answer (it failed to
start, died, or the arguments are too large to be worth sending), `call` runs the kernel here:
the worker only ever saves time. The worker is its own process group (a Ctrl-C at the terminal
is this process's to handle), reads its calls from a pipe, and ends when the pipe closes or this
process ends, compiling or not.
"""
from __future__ import annotations

import atexit
import gc
import importlib
import os
import pickle
import subprocess
import sys
import threading
import time
from typing import IO, cast

# Larger calls run here: pickling them through a pipe would cost more than it saves.
MAX_CALL_BYTES = 256 * 2 ** 20
# A worker that has not said it is ready by then is given up (its compile would be as slow here).
READY_TIMEOUT_S = 600.0

_WORKERS: dict[str, "_Worker"] = {}


class _Worker:
    def __init__(self, module: str, log_path=None):
        self.module = module
        self.error: str | None = None
        self.ready = False
        self.calls = 0                  # answered
        # Its own process group: out of the terminal's foreground group, which Ctrl-C signals.
        group = {"process_group": 0} if sys.version_info >= (3, 11) else {"start_new_session": True}
        with open(log_path or os.devnull, "ab") as log:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "labkit.core.kernel_worker", module, str(os.getpid())],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log, env=_worker_env(),
                **group)
        self._to = cast(IO[bytes], self.proc.stdin)
        self._from = cast(IO[bytes], self.proc.stdout)

    def wait_ready(self) -> bool:
        if not self.ready and self.error is None:
            reply = self._receive(READY_TIMEOUT_S)
            if reply is not None and reply[0] == "ready":
                self.ready = True
            elif self.error is None:
                self._fail(f"not ready: {reply[1] if reply else 'no answer'}")
        return self.ready

    def call(self, name: str, args: tuple):
        """(True, result) or (False, None) when the worker could not run it."""
        if not self.wait_ready():
            return False, None
        try:
            pickle.dump((name, args), self._to, protocol=pickle.HIGHEST_PROTOCOL)
            self._to.flush()
        except (OSError, ValueError) as e:
            self._fail(f"cannot send: {e}")
            return False, None
        reply = self._receive(None)
        if reply is None or reply[0] != "ok":
            self._fail(f"{name}: {reply[1] if reply else 'no answer'}")
            return False, None
        self.calls += 1
        return True, reply[1]

    def _receive(self, timeout_s):
        if timeout_s is not None and not _readable(self._from, timeout_s):
            self._fail(f"no answer within {timeout_s:g} s")
            return None
        try:
            return pickle.load(self._from)
        except (EOFError, OSError, pickle.UnpicklingError) as e:
            self._fail(f"ended ({type(e).__name__})")
            return None

    def _fail(self, why: str) -> None:
        self.error = why
        self.stop()

    def stop(self) -> None:
        for f in (self._to, self._from):
            try:
                f.close()
            except OSError:
                pass
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def _worker_env() -> dict:
    # numba's typing raises and formats thousands of errors while it tries overloads; with
    # highlighting on, each one sets up and tears down colorama on stdout and stderr. Nobody
    # reads the worker's messages in colour.
    return {**os.environ, "NUMBA_DISABLE_ERROR_MESSAGE_HIGHLIGHTING": "1"}


def _readable(f, timeout_s: float) -> bool:
    import selectors

    with selectors.DefaultSelector() as sel:
        sel.register(f, selectors.EVENT_READ)
        return bool(sel.select(timeout_s))


def start(module: str, log_path=None) -> None:
    """Start the worker for `module` (a module with a `warm()`), once per process."""
    w = _WORKERS.get(module)
    if w is None or w.error is not None:
        _WORKERS[module] = _Worker(module, log_path)


def status(module: str) -> dict | None:
    """The worker for `module`: {"pid", "ready", "calls" (answered), "error"}; None without one."""
    w = _WORKERS.get(module)
    if w is None:
        return None
    return {"pid": w.proc.pid, "ready": w.ready, "calls": w.calls, "error": w.error}


def call(kernel, *args):
    """kernel(*args): in the worker started for the kernel's module when there is one and it
    can, else here."""
    fn = getattr(kernel, "py_func", kernel)
    w = _WORKERS.get(fn.__module__)
    if w is not None and w.error is None and _nbytes(args) <= MAX_CALL_BYTES:
        done, result = w.call(fn.__name__, args)
        if done:
            return result
    return kernel(*args)


def stop_all() -> None:
    for w in _WORKERS.values():
        w.stop()
    _WORKERS.clear()


atexit.register(stop_all)


def _nbytes(args) -> int:
    return sum(getattr(a, "nbytes", 0) for a in args)


def _serve(module: str, parent: int) -> None:
    """The worker's side: warm the module's kernels, say so, then run calls until the pipe
    closes. Replies go through a copy of stdout; anything printed goes to stderr. It ends with
    its parent, even halfway through a compile."""
    threading.Thread(target=_end_with, args=(parent,), daemon=True).start()
    out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    inp = sys.stdin.buffer
    t0 = time.perf_counter()
    gc.disable()        # numba's compiler makes millions of objects: a tenth of its time is GC
    try:
        mod = importlib.import_module(module)
        mod.warm()
    except Exception as e:  # noqa: BLE001 - said to the caller, which then runs the kernel itself
        _reply(out, ("failed", f"{type(e).__name__}: {e}"))
        return
    gc.enable()
    print(f"{module}: ready in {time.perf_counter() - t0:.2f} s", file=sys.stderr, flush=True)
    _reply(out, ("ready", None))
    while True:
        try:
            name, args = pickle.load(inp)
        except EOFError:
            return
        try:
            reply = ("ok", getattr(mod, name)(*args))
        except Exception as e:  # noqa: BLE001 - the caller runs it itself and sees the error
            reply = ("error", f"{type(e).__name__}: {e}")
        _reply(out, reply)


def _end_with(parent: int) -> None:
    while os.getppid() == parent:
        time.sleep(0.2)
    os._exit(0)


def _reply(out, obj) -> None:
    pickle.dump(obj, out, protocol=pickle.HIGHEST_PROTOCOL)
    out.flush()


if __name__ == "__main__":
    _serve(sys.argv[1], int(sys.argv[2]))
