"""Where runs execute: this process, a local process pool, or Ray.

Each backend takes the runs still to do and calls ``on_event`` with the progress events and
``on_outcome`` with each run's outcome as it arrives. Workers write the results store
themselves (one run file per worker at a time), so a crash of the driver loses nothing a worker
finished; a Ray worker on another machine returns its evaluation lines instead, and the driver
merges them into its store.

- ``inline`` (``--workers 1``): runs one after the other in this process.
- ``local`` (``--workers N``): a ``spawn`` process pool; each worker sets torch to ``threads``
  CPU threads (1 by default: on a 2-core machine two single-threaded runs beat one run with two
  threads, and tiny models gain nothing from more).
- ``ray`` (``--backend ray [--address ...]``): one Ray task per run with ``num_cpus=1``;
  without ``--address`` a local Ray instance with ``--workers`` CPUs is started. Ray is an
  optional extra: ``pip install -e .[ray]``.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from typing import Any

from pldt_bench.errors import BenchError
from pldt_bench.paths import home
from pldt_bench.runner.execute import CallbackSink, merge_records, run_one
from pldt_bench.runner.runs import RunSpec

OnEvent = Callable[[tuple[Any, ...]], None]
OnOutcome = Callable[[dict[str, Any]], None]
BACKENDS = ("local", "ray")

_EVENTS: Any = None  # the worker process's event queue (set by init_worker)


def init_worker(queue: Any, threads: int | None, driver: int) -> None:
    global _EVENTS
    _EVENTS = queue
    _exit_with_parent(driver)
    if threads:
        import torch

        torch.set_num_threads(threads)
        try:
            torch.set_num_interop_threads(1)
        except RuntimeError:  # already set in this process
            pass


def _exit_with_parent(driver: int, poll_s: float = 0.5) -> None:
    """A worker ends when the driver that started it (pid ``driver``, passed in rather than read
    here, so a driver that died before this ran is noticed too) is gone, even after a SIGKILL:
    an orphan would go on training its run, and a rerun of the suite would then train the same
    run twice. Its run resumes from the last checkpoint like any interrupted run."""
    import threading
    import time

    def watch() -> None:
        while os.getppid() == driver:
            time.sleep(poll_s)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _pool_run(spec: RunSpec, results_root: str, runs_root: str) -> dict[str, Any]:
    return run_one(spec, results_root, runs_root, _EVENTS, threads=None)


def _drain(queue: Any, on_event: OnEvent) -> None:
    import queue as queue_mod

    while True:
        try:
            on_event(queue.get_nowait())
        except queue_mod.Empty:
            return
        except (EOFError, OSError):  # the queue's feeder died with its worker
            return


def run_inline(
    specs: Sequence[RunSpec], results_root: str, runs_root: str, on_event: OnEvent,
    on_outcome: OnOutcome, threads: int | None = 1,
) -> None:  # fmt: skip
    sink = CallbackSink(on_event)
    for spec in specs:
        outcome = run_one(spec, results_root, runs_root, sink, threads=threads)
        on_outcome({**outcome, "suite": spec.suite})


def stop_workers(pool: Any) -> None:
    """Terminate a process pool's workers now (Ctrl-C or SIGTERM reached the driver), with
    those signals blocked so that a second Ctrl-C cannot cut the clean-up short. Futures are
    not cancelled: the pool marks the unstarted ones broken once its workers are gone, and
    CPython 3.11's pool thread raised InvalidStateError (a traceback on stderr) setting that on
    a future already cancelled."""
    import signal

    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
    try:
        workers_now = getattr(pool, "_processes", None) or {}  # pid -> Process (CPython)
        for proc in list(workers_now.values()):
            proc.terminate()
    finally:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})


def run_local(
    specs: Sequence[RunSpec], workers: int, results_root: str, runs_root: str,
    on_event: OnEvent, on_outcome: OnOutcome, threads: int | None = 1,
) -> None:  # fmt: skip
    """A spawn process pool of ``workers`` processes (runs in suite order)."""
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    if workers == 1:
        run_inline(specs, results_root, runs_root, on_event, on_outcome, threads)
        return
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    with ProcessPoolExecutor(
        max_workers=workers,
        mp_context=ctx,
        initializer=init_worker,
        initargs=(queue, threads, os.getpid()),
    ) as pool:
        futures = {pool.submit(_pool_run, s, results_root, runs_root): s for s in specs}
        pending = set(futures)
        try:
            while pending:
                done, pending = wait(pending, timeout=0.25, return_when=FIRST_COMPLETED)
                _drain(queue, on_event)
                for f in done:
                    spec = futures[f]
                    try:
                        outcome = f.result()
                    except BrokenProcessPool as exc:
                        outcome = {"key": spec.key, "status": "failed", "seconds": 0.0,
                                   "written": 0, "records": [],
                                   "error": f"worker process died ({exc}); run the suite again to resume"}  # fmt: skip
                    on_outcome({**outcome, "suite": spec.suite})
        except BaseException:  # Ctrl-C or SIGTERM: stop the workers too, do not wait for runs
            stop_workers(pool)
            raise
        finally:
            _drain(queue, on_event)


def _ray_run(
    spec: RunSpec, results_root: str | None, runs_root: str | None, queue: Any, threads: int | None
) -> dict[str, Any]:
    return run_one(
        spec, results_root or str(home() / "results"), runs_root or str(home() / "runs"),
        queue, threads=threads,
    )  # fmt: skip


def import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise BenchError(
            "the Ray backend needs the ray package: `pip install -e .[ray]` (or "
            '`pip install "ray>=2.9"`), or run with --backend local'
        ) from None
    return ray


def run_ray(
    specs: Sequence[RunSpec], workers: int, results_root: str, runs_root: str,
    on_event: OnEvent, on_outcome: OnOutcome, *, address: str | None = None,
    threads: int | None = 1,
) -> None:  # fmt: skip
    """One Ray task per run. Without ``address``: a local Ray instance of ``workers`` CPUs,
    whose workers see this machine's files (and write the store directly). With ``address``:
    an existing cluster; workers use their own cache and return their results."""
    ray = import_ray()
    from ray.util.queue import Empty, Queue

    local = address is None
    started = False
    if not ray.is_initialized():
        env = {k: v for k, v in os.environ.items() if k.startswith("PLDT_BENCH_")}
        ray.init(
            address=address, num_cpus=workers if local else None, include_dashboard=False,
            log_to_driver=False, configure_logging=False,
            runtime_env={"env_vars": env} if env else None,
        )  # fmt: skip
        started = True
    try:
        queue = Queue()
        task = ray.remote(num_cpus=1, max_retries=0)(_ray_run)
        refs = {
            task.remote(s, results_root if local else None, runs_root if local else None, queue, threads): s
            for s in specs
        }  # fmt: skip

        def drain() -> None:
            while True:
                try:
                    on_event(queue.get_nowait())
                except Empty:
                    return

        while refs:
            ready, _ = ray.wait(list(refs), num_returns=1, timeout=0.25)
            drain()
            for ref in ready:
                spec = refs.pop(ref)
                try:
                    outcome = ray.get(ref)
                except Exception as exc:  # a worker crash (not a run's own error)
                    outcome = {"key": spec.key, "status": "failed", "seconds": 0.0, "written": 0,
                               "records": [], "error": f"Ray task failed: {str(exc).splitlines()[0]}"}  # fmt: skip
                if not local:
                    merge_records(results_root, spec.suite, outcome)
                on_outcome({**outcome, "suite": spec.suite})
        drain()
    finally:
        if started:
            ray.shutdown()
