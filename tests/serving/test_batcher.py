"""The batcher: requests that wait together run together, in order; a lone request does not wait; full is full."""

from __future__ import annotations

import threading
import time

import pytest

from robomutual.serving.batcher import Batcher, Overloaded


class Recorder:
    """A run_batch that records its batches; ``entered`` is set as each batch starts, ``gate`` holds it."""

    def __init__(self, gate: threading.Event | None = None) -> None:
        self.batches: list[list[int]] = []
        self.gate, self.entered = gate, threading.Event()

    def __call__(self, jobs):
        self.batches.append([j.request for j in jobs])
        self.entered.set()
        if self.gate is not None:
            assert self.gate.wait(30), "the test never opened the gate"
        return [10 * j.request if j.request >= 0 else ValueError(f"bad {j.request}") for j in jobs]


@pytest.fixture
def batchers():
    made: list[Batcher] = []
    yield made
    for batcher in made:
        batcher.stop()
        assert not batcher.thread.is_alive(), "the worker did not stop"


def _start(batchers, run, **kw) -> Batcher:
    batcher = Batcher(run, **kw)
    batcher.start()
    batchers.append(batcher)
    return batcher


def test_waiting_requests_are_batched_in_order_and_results_go_to_their_own_request(batchers):
    gate = threading.Event()
    run = Recorder(gate=gate)
    batcher = _start(batchers, run, max_batch=3, max_wait_ms=0, max_queue=16)
    jobs = [batcher.submit(None, 0)]
    assert run.entered.wait(30)  # the worker took job 0 alone and holds it at the gate
    jobs += [batcher.submit(None, i) for i in range(1, 7)]  # these wait together
    gate.set()
    assert [j.future.result(30) for j in jobs] == [10 * i for i in range(7)]
    assert run.batches == [[0], [1, 2, 3], [4, 5, 6]]
    assert [j.batch_size for j in jobs] == [1, 3, 3, 3, 3, 3, 3]


def test_an_error_fails_only_its_own_request(batchers):
    gate = threading.Event()
    run = Recorder(gate=gate)
    batcher = _start(batchers, run, max_batch=4, max_wait_ms=0)
    hold = batcher.submit(None, 0)
    assert run.entered.wait(30)
    bad, good = batcher.submit(None, -1), batcher.submit(None, 2)
    gate.set()
    with pytest.raises(ValueError, match="bad -1"):
        bad.future.result(30)
    assert good.future.result(30) == 20 and hold.future.result(30) == 0
    assert run.batches == [[0], [-1, 2]]  # the bad one shared its batch with the good one


def test_a_lone_client_never_waits_for_company(batchers):
    batcher = _start(batchers, Recorder(), max_batch=8, max_wait_ms=20_000, active_clients=lambda: 1)
    start = time.perf_counter()
    assert batcher.submit(None, 1).future.result(30) == 10
    assert time.perf_counter() - start < 10  # it would take 20 s if the worker waited for a batch


def test_with_other_clients_connected_the_batch_waits_for_them(batchers):
    run = Recorder()
    batcher = _start(batchers, run, max_batch=8, max_wait_ms=20_000, active_clients=lambda: 2)
    first = batcher.submit(None, 1)
    deadline = time.monotonic() + 30
    while batcher.queue.qsize() and time.monotonic() < deadline:  # the worker took the first and waits
        time.sleep(0.01)
    second = batcher.submit(None, 2)
    assert (first.future.result(30), second.future.result(30)) == (10, 20)
    assert run.batches == [[1, 2]]


def test_a_full_queue_answers_overloaded_and_cancelled_requests_are_skipped(batchers):
    gate = threading.Event()
    run = Recorder(gate=gate)
    batcher = _start(batchers, run, max_batch=1, max_wait_ms=0, max_queue=2)
    running = batcher.submit(None, 0)
    assert run.entered.wait(30)  # the worker holds job 0 at the gate; the queue is empty again
    queued = [batcher.submit(None, 1), batcher.submit(None, 2)]
    with pytest.raises(Overloaded, match="queue of 2 requests is full"):
        batcher.submit(None, 3)
    assert queued[0].future.cancel()  # its client went away
    gate.set()
    assert running.future.result(30) == 0 and queued[1].future.result(30) == 20
    assert run.batches == [[0], [2]]


def test_a_failed_load_is_reported_not_hidden(batchers):
    def broken():
        raise FileNotFoundError("model.safetensors is missing")

    reported = []
    batcher = Batcher(Recorder(), initializer=broken)
    batcher.start(on_loaded=reported.append)
    batchers.append(batcher)
    assert batcher.loaded.wait(30)
    assert isinstance(batcher.load_error, FileNotFoundError) and reported == [batcher.load_error]


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")  # the thread dies, as meant
def test_a_dead_worker_fails_every_waiting_request_and_refuses_new_ones():
    gate = threading.Event()

    def dies(jobs):
        assert gate.wait(30)
        raise SystemExit("a BaseException escapes the batch path")  # (an Exception would fail only the batch)

    batcher = Batcher(dies, max_batch=1)
    batcher.start()
    running = batcher.submit(None, 1)
    queued = batcher.submit(None, 2)  # waits in the queue behind the dying batch
    gate.set()
    for job in (running, queued):
        with pytest.raises(RuntimeError, match="inference thread died"):
            job.future.result(timeout=10)
    batcher.thread.join(10)
    assert not batcher.alive and isinstance(batcher.died, SystemExit)
    with pytest.raises(RuntimeError, match="not running"):
        batcher.submit(None, 3)
