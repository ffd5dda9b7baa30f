"""A bounded queue and one worker thread that runs requests in batches, off the event loop.

Inference on the event loop would stall every other client and the health checks (openpi #717). Here the
event loop only decodes and checks a request, then ``submit``s it; the worker takes the oldest request, adds
every request already waiting (up to ``max_batch``), and waits up to ``max_wait_ms`` for more only while
other connections may still send (so a lone client never pays the wait). A full queue answers
``Overloaded`` at once instead of queueing without bound. FIFO order keeps clients' shares equal.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any

log = logging.getLogger(__name__)


class Overloaded(RuntimeError):
    """The server's request queue is full."""


@dataclass
class Job:
    session: Any
    request: Any
    future: Future = field(default_factory=Future)
    queued_at: float = field(default_factory=time.perf_counter)
    started_at: float = 0.0  # perf_counter seconds, set by the worker
    finished_at: float = 0.0
    batch_size: int = 0


RunBatch = Callable[[Sequence[Job]], list[Any]]  # one result (or an Exception to raise) per job, in order


class Batcher:
    def __init__(self, run_batch: RunBatch, max_batch: int = 16, max_wait_ms: float = 5.0, max_queue: int = 64,
                 active_clients: Callable[[], int] = lambda: 1, initializer: Callable[[], None] | None = None) -> None:
        if max_batch < 1 or max_queue < 1 or max_wait_ms < 0:
            raise ValueError(f"max_batch={max_batch} and max_queue={max_queue} must be >= 1, "
                             f"max_wait_ms={max_wait_ms} >= 0")
        self.run_batch, self.max_batch, self.max_wait = run_batch, max_batch, max_wait_ms / 1000.0
        self.active_clients = active_clients
        self.queue: queue.Queue[Job | None] = queue.Queue(maxsize=max_queue)
        self.thread = threading.Thread(target=self._loop, name="robomutual-inference", daemon=True)
        # the engine loads on this thread (torch's thread settings are per thread); `loaded` is set when it
        # has, or when it failed (then `load_error` says why), and `on_loaded(load_error)` is called
        self.initializer = initializer
        self.loaded = threading.Event()
        self.load_error: BaseException | None = None
        self._on_loaded: Callable[[BaseException | None], None] | None = None
        self.died: BaseException | None = None  # why the worker thread ended, if it died

    @property
    def alive(self) -> bool:
        """The worker runs (or loads) and has not died."""
        return self.died is None and self.thread.is_alive()

    def start(self, on_loaded: Callable[[BaseException | None], None] | None = None) -> None:
        """Start the worker; ``on_loaded(None or the load's exception)`` is called from it once loading ends."""
        self._on_loaded = on_loaded
        self.thread.start()

    def stop(self, timeout: float = 10.0) -> None:
        """Let the worker finish its batch and exit (queued jobs not yet taken are left unanswered)."""
        if not self.thread.is_alive():
            return
        while True:
            try:
                self.queue.put_nowait(None)
                break
            except queue.Full:  # make room for the sentinel: the jobs it displaces are failed, not dropped
                with contextlib.suppress(queue.Empty):
                    job = self.queue.get_nowait()
                    if job is not None and job.future.set_running_or_notify_cancel():
                        job.future.set_exception(RuntimeError("the server is shutting down"))
        self.thread.join(timeout=timeout)

    def submit(self, session: Any, request: Any, on_done: Callable[[Future], None] | None = None) -> Job:
        """Queue a request; its ``job.future`` gets the engine's result (or exception). ``on_done(future)`` is
        attached before the job is queued, so it runs (on the worker thread) however fast the job finishes."""
        if self.died is not None or (self.loaded.is_set() and not self.thread.is_alive()):
            raise RuntimeError(f"the inference thread is not running ({self.died!r}); restart the server")
        job = Job(session, request)
        if on_done is not None:
            job.future.add_done_callback(on_done)
        try:
            self.queue.put_nowait(job)
        except queue.Full:
            raise Overloaded(f"the server's queue of {self.queue.maxsize} requests is full; retry after a short "
                             "wait, or start the server with a larger --max_queue / --max_batch") from None
        if self.died is not None:  # the worker died after the check above: nobody will take the job
            self._fail_queued(RuntimeError(f"the inference thread died ({self.died!r}); restart the server"))
        return job

    def _collect(self, batch: list[Job]) -> None:
        """Add to ``batch`` (holding the first job) what arrives within max_wait; in place, so that the jobs taken
        so far stay visible to the worker's failure handler whatever raises here."""
        deadline = time.perf_counter() + self.max_wait
        while len(batch) < self.max_batch:
            try:
                job = self.queue.get_nowait()
            except queue.Empty:
                # wait only if some other connection has no request queued yet and may send one soon
                remaining = deadline - time.perf_counter()
                if remaining <= 0 or self.active_clients() <= len(batch):
                    break
                try:
                    job = self.queue.get(timeout=remaining)
                except queue.Empty:
                    break
            if job is None:
                self.queue.put(None)  # let the loop see the stop sentinel after this batch
                break
            batch.append(job)

    def _loop(self) -> None:
        try:
            if self.initializer is not None:
                self.initializer()
        except BaseException as exc:  # reported by the server, which then exits with it
            self.load_error = exc
            return
        finally:
            self.loaded.set()
            if self._on_loaded is not None:
                self._on_loaded(self.load_error)
        batch: list[Job] = []
        try:
            while True:
                batch = []
                first = self.queue.get()
                if first is None:
                    return
                batch.append(first)
                self._collect(batch)
                # a job whose client disconnected while it was queued was cancelled by the server: skip its work
                running = [j for j in batch if j.future.set_running_or_notify_cancel()]
                if running:
                    self._run(running)
        except BaseException as exc:  # the thread dies: no job may wait for it forever
            log.critical("the inference thread died (%s: %s); failing every waiting request", type(exc).__name__, exc)
            self.died = exc
            dead = RuntimeError(f"the inference thread died ({type(exc).__name__}: {exc}); restart the server")
            for job in batch:
                if not job.future.done():
                    job.future.set_exception(dead)
            self._fail_queued(dead)
            raise

    def _fail_queued(self, error: Exception) -> None:
        while True:
            try:
                job = self.queue.get_nowait()
            except queue.Empty:
                return
            if job is not None and job.future.set_running_or_notify_cancel():
                job.future.set_exception(error)

    def _run(self, batch: list[Job]) -> None:
        started = time.perf_counter()
        try:
            results = self.run_batch(batch)
            if len(results) != len(batch):
                raise RuntimeError(f"run_batch returned {len(results)} results for {len(batch)} jobs")
        except Exception as exc:  # a bug in the batch path fails every job of the batch, loudly
            log.exception("inference batch failed")
            results = [exc] * len(batch)
        finished = time.perf_counter()
        for job, result in zip(batch, results, strict=True):
            job.started_at, job.finished_at, job.batch_size = started, finished, len(batch)
            if isinstance(result, Exception):
                job.future.set_exception(result)
            else:
                job.future.set_result(result)
