"""Where the trials of a sweep run: fresh local processes (default) or Ray tasks.

Both run trials in worker processes of their own (Taichi holds one runtime per process and hangs in forked workers:
local workers are spawned; a worker runs one trial after another, or only one with ``fresh``) with torch's and
Taichi's thread counts pinned to the trial's CPUs before either is imported, so that parallel trials never oversubscribe the cores and a training gives
the same numbers on either backend. This module imports neither torch nor Taichi at the top: a worker imports it
first and pins its threads.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
import time
import traceback
from collections.abc import Callable
from multiprocessing.connection import wait

THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "TI_CPU_MAX_NUM_THREADS")
PROGRESS_EVERY = 0.5  # s between progress messages of one trial


def thread_environment(threads: int) -> dict[str, str]:
    """The environment variables that pin BLAS, OpenMP (torch) and Taichi to ``threads`` threads."""
    return {name: str(threads) for name in THREAD_VARIABLES}


@contextlib.contextmanager
def pinned_environment(threads: int):
    """os.environ with the thread variables set while a worker is started (a spawned child inherits them)."""
    saved = {name: os.environ.get(name) for name in THREAD_VARIABLES}
    os.environ.update(thread_environment(threads))
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


def pin_threads(threads: int) -> None:
    """In a worker, before anything else: pin the thread variables, then torch's intra- and inter-op threads."""
    os.environ.update(thread_environment(threads))
    import torch

    torch.set_num_threads(threads)
    with contextlib.suppress(RuntimeError):  # only settable before the first parallel work of the process
        torch.set_num_interop_threads(1)


def trial_threads(cpus: float) -> int:
    return max(1, int(cpus))


def _die_with_parent(parent: int) -> None:
    """End this worker when the sweep process dies (SIGKILL included): the kernel's parent-death signal on Linux,
    and a watch on the parent id elsewhere (and for a parent that died before the signal was set)."""
    with contextlib.suppress(OSError, AttributeError):
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG

    def watch():
        while os.getppid() == parent:
            time.sleep(1.0)
        os.kill(os.getpid(), signal.SIGKILL)

    threading.Thread(target=watch, daemon=True).start()


def _progress_sender(conn) -> Callable[[int, int, str], None]:
    """A trial's progress callback that sends (steps, total, info) over ``conn`` at most every PROGRESS_EVERY s."""
    last = [0.0]

    def send(steps: int, total: int, info: str) -> None:
        now = time.monotonic()
        if now - last[0] >= PROGRESS_EVERY or steps >= total:
            last[0] = now
            conn.send(("progress", steps, total, info))

    return send


def local_worker(threads: int, parent: int, conn) -> None:
    """The body of a local worker process: pin threads, then run the trials the sweep sends over ``conn`` one
    after another (Taichi compiles its kernels once per process) until it sends None; report each over ``conn``.
    A trial that raises ends the worker (the sweep starts a fresh one)."""
    _die_with_parent(parent)
    pin_threads(threads)
    from cdpr_ti.apps.sweep import run_trial

    while (payload := conn.recv()) is not None:
        try:
            result = run_trial(payload, _progress_sender(conn))
        except BaseException as e:  # noqa: BLE001 - every failure of a trial is reported, the sweep goes on
            conn.send(("failed", f"{type(e).__name__}: {e}", traceback.format_exc()))
            conn.close()
            raise SystemExit(1)
        conn.send(("done", result))
    conn.close()
    _save_kernel_cache()


def _save_kernel_cache() -> None:
    """Write Taichi's offline kernel cache before a worker ends: Taichi saves it when its runtime is reset or at
    interpreter exit, and a multiprocessing child ends without the latter (the next sweep then compiles again)."""
    import sys

    if "taichi" in sys.modules:
        sys.modules["taichi"].reset()


def _death(exitcode: int | None) -> str:
    if exitcode is not None and exitcode < 0:
        return f"worker died from signal {signal.Signals(-exitcode).name}"
    return f"worker exited with status {exitcode} before reporting a result"


class LocalBackend:
    """Up to ``workers`` trials at once, each worker a spawned process with ``threads`` threads that runs trials
    one after another (``fresh=True``: one process per trial).

    A worker that dies (killed, out of memory) fails the trial it was running; a fresh worker takes its place and
    the other trials go on."""

    name = "local"

    def __init__(self, workers: int | None = None, cpus: float = 1.0, fresh: bool = False):
        self.threads = trial_threads(cpus)
        self.workers = workers or max(1, (os.cpu_count() or 1) // self.threads)
        self.fresh = fresh

    def run(self, payloads: list[dict], hear: Callable) -> None:
        import multiprocessing as mp

        from cdpr_ti.apps.sweep import Event

        ctx = mp.get_context("spawn")
        queue = list(payloads)
        idle: list[tuple] = []  # (process, connection) waiting for a trial
        busy: dict[str, tuple] = {}  # trial name -> (process, connection)

        def start_worker() -> tuple:
            mine, theirs = ctx.Pipe()
            proc = ctx.Process(target=local_worker, args=(self.threads, os.getpid(), theirs),
                               name="cdpr-ti sweep worker", daemon=True)
            with pinned_environment(self.threads):
                proc.start()
            theirs.close()
            return proc, mine

        def retire(worker: tuple) -> None:
            proc, conn = worker
            with contextlib.suppress(OSError):
                conn.send(None)
            proc.join(timeout=10)
            if proc.is_alive():
                proc.kill()
                proc.join()
            conn.close()

        try:
            while queue or busy:
                while queue and len(busy) < self.workers:
                    payload = queue.pop(0)
                    worker = idle.pop() if idle else start_worker()
                    worker[1].send(payload)
                    busy[payload["name"]] = worker
                    hear(Event("start", payload["name"], info=f"pid {worker[0].pid}", pid=worker[0].pid))
                wait([c for _, c in busy.values()] + [p.sentinel for p, _ in busy.values()], timeout=1.0)
                for name, (proc, conn) in list(busy.items()):
                    outcome = self._drain(name, conn, hear)
                    if outcome is None and not proc.is_alive():
                        proc.join()
                        outcome = self._drain(name, conn, hear)
                        if outcome is None:
                            hear(Event("failed", name, info=_death(proc.exitcode)))
                            outcome = "failed"
                    if outcome is None:
                        continue
                    del busy[name]
                    if outcome == "done" and not self.fresh:
                        idle.append((proc, conn))
                    else:
                        retire((proc, conn))
        finally:
            for worker in idle:
                retire(worker)
            for proc, conn in busy.values():  # interrupted: stop the workers (their trials resume later)
                proc.kill()
                proc.join()
                conn.close()

    @staticmethod
    def _drain(name: str, conn, hear: Callable) -> str | None:
        """Pass on what a worker has sent; 'done' or 'failed' once it reported the end of its trial."""
        from cdpr_ti.apps.sweep import Event

        while True:
            try:
                if not conn.poll():
                    return None
                msg = conn.recv()
            except Exception:  # noqa: BLE001 - closed, or torn by a worker killed mid-message
                return None
            if msg[0] == "progress":
                hear(Event("progress", name, steps=msg[1], total=msg[2], info=msg[3]))
            elif msg[0] == "done":
                hear(Event("done", name), msg[1])
                return "done"
            else:
                hear(Event("failed", name, info=msg[1]))
                return "failed"


def ray_trial(payload: dict, threads: int) -> dict:
    """The body of a Ray task: pin threads, run the trial, return its result."""
    pin_threads(threads)
    from cdpr_ti.apps.sweep import run_trial

    return run_trial(payload)


class RayBackend:
    """Trials as Ray tasks (``fresh``: ``max_calls=1``, a fresh worker process per trial; else Ray reuses its
    workers and Taichi compiles once per worker) on the cluster at ``address`` or on
    a local Ray started here; each task asks for ``cpus`` CPUs and ``gpus`` GPUs. At most ``workers`` trials are
    submitted at once (default: as many as the cluster's resources run). The sweep directory must be on storage
    that every node sees."""

    name = "ray"

    def __init__(self, address: str | None = None, workers: int | None = None, cpus: float = 1.0, gpus: float = 0.0,
                 fresh: bool = False):
        try:
            import ray  # noqa: F401
        except ImportError:
            raise ImportError('the Ray backend needs Ray: pip install "cdpr-ti[ray]" (or "ray[default]")') from None
        self.address, self.workers, self.cpus, self.gpus, self.fresh = address, workers, cpus, gpus, fresh

    def run(self, payloads: list[dict], hear: Callable) -> None:
        import ray

        from cdpr_ti.apps.sweep import Event

        if not ray.is_initialized():
            local = {} if self.address else {"num_cpus": int(self.cpus * (self.workers or os.cpu_count() or 1))}
            ray.init(address=self.address, include_dashboard=False, log_to_driver=False, **local)
        task = ray.remote(num_cpus=self.cpus, num_gpus=self.gpus, max_calls=1 if self.fresh else 0,
                          max_retries=0)(ray_trial)
        threads = trial_threads(self.cpus)
        queue = list(payloads)
        running: dict = {}  # object ref -> trial name
        try:
            while queue or running:
                while queue and len(running) < (self.workers or len(payloads)):
                    payload = queue.pop(0)
                    running[task.options(name=f"cdpr-ti sweep {payload['name']}").remote(payload, threads)] = payload["name"]
                    hear(Event("start", payload["name"], info="ray task"))
                done, _ = ray.wait(list(running), num_returns=1, timeout=1.0)
                for ref in done:
                    name = running.pop(ref)
                    try:
                        hear(Event("done", name), ray.get(ref))
                    except Exception as e:  # noqa: BLE001 - a failed task (or a dead worker) fails its trial only
                        cause = getattr(e, "cause", None) or e
                        hear(Event("failed", name, info=f"{type(cause).__name__}: {str(cause).splitlines()[0] if str(cause) else ''}"))
        finally:
            for ref in running:
                with contextlib.suppress(Exception):
                    ray.cancel(ref, force=True)


def make_backend(name: str, workers: int | None = None, cpus: float = 1.0, gpus: float = 0.0, address: str | None = None,
                 fresh: bool = False):
    """'local' or 'ray'."""
    if name == "local":
        return LocalBackend(workers, cpus, fresh)
    if name == "ray":
        return RayBackend(address, workers, cpus, gpus, fresh)
    raise ValueError(f"--backend must be 'local' or 'ray', got {name!r}")
