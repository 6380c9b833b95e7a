"""The CPU tile workers (``_execution._map_tiles``) shared by threads that call ``tp.shade`` at different
``torch.set_num_threads`` counts: no call may find its pool shut down under it, results equal a call alone, and
alternating counts do not start new pools."""

from __future__ import annotations

import sys
import threading

import pytest
import torch

import torchphong as tp
import torchphong._execution as execution
from torchphong.testing import random_gbuffer, random_lights, random_material

# Calls per thread. A pool shut down by one thread as the other took it failed about one call in 80 (so most
# runs show it); a pool started for each alternation of counts shows in every run.
CALLS = 30


def _scene():
    # B=4, 64x128, M=8: one tile per worker, so every call at 2 or 3 threads runs on the pool.
    normal, position = random_gbuffer(4, 64, 128, seed=21, dtype=torch.float32)
    lights = random_lights(4, 8, seed=22, dtype=torch.float32)
    material = random_material(4, 64, 128, seed=23, dtype=torch.float32, max_shininess=16.0)
    return normal, position, torch.tensor([0.3, -0.2, 4.0]), lights, material


def _set_own_threads(count: int) -> None:
    # A new thread takes torch's process-wide default at its first parallel op, over a count set before it
    # (which another thread may have changed since): read it first, so that this thread keeps ``count``.
    torch.get_num_threads()
    torch.set_num_threads(count)


class TestThreadPool:
    def test_workers_have_one_thread(self):
        # Each worker takes whole tiles with one intra-op thread; a worker at the caller's count would run
        # count x count threads and wait at the end of every op for its own.
        threads = torch.get_num_threads()
        try:
            for count in (2, 3):
                torch.set_num_threads(count)
                spans = [(i, i + 1) for i in range(2 * count)]
                counts = execution._map_tiles(lambda start, stop: torch.get_num_threads(), spans,
                                              execution._pool_threads())
                assert counts == [1] * len(spans)
                assert torch.get_num_threads() == count
        finally:
            torch.set_num_threads(threads)

    def test_pools_kept_per_count(self, strategy):
        # Alternating counts reuse their pools; past Limits.max_pools the least recently used is shut down.
        strategy(max_pools=2)
        threads = torch.get_num_threads()
        spans = [(i, i + 1) for i in range(6)]
        seen = {}
        try:
            for count in (2, 3, 2, 3, 4):
                torch.set_num_threads(count)
                assert execution._map_tiles(lambda start, stop: start, spans, count) == list(range(6))
                assert seen.setdefault(count, execution._pools[count]) is execution._pools[count]
        finally:
            torch.set_num_threads(threads)
        assert list(execution._pools) == [3, 4]
        assert seen[2]._shutdown and not seen[3]._shutdown

    def test_tiles_in_order_and_errors(self):
        threads = torch.get_num_threads()
        try:
            torch.set_num_threads(2)
            spans = [(i, i + 1) for i in range(7)]
            assert execution._map_tiles(lambda start, stop: start, spans, execution._pool_threads()) == list(range(7))

            def fail(start: int, stop: int) -> int:
                if start == 3:
                    raise ValueError("tile 3")
                return start

            with pytest.raises(ValueError, match="tile 3"):
                execution._map_tiles(fail, spans, execution._pool_threads())
            assert execution._map_tiles(lambda start, stop: start, spans, 2) == list(range(7))  # still usable
        finally:
            torch.set_num_threads(threads)

    def test_threads_at_different_counts(self, monkeypatch):
        started = []

        class CountingPool(execution.ThreadPoolExecutor):
            def __init__(self, *args, **kwargs):
                super().__init__(*args, **kwargs)
                started.append(self)

        monkeypatch.setattr(execution, "ThreadPoolExecutor", CountingPool)
        scene = _scene()
        counts = (2, 3)
        threads, interval = torch.get_num_threads(), sys.getswitchinterval()
        errors, mismatches = [], []
        try:
            expected = {}
            for count in counts:  # each count's result from a call alone, on this thread
                torch.set_num_threads(count)
                with torch.no_grad():
                    expected[count] = tp.shade(*scene)
            started.clear()  # pools that the calls alone started (or found) are not churn

            def loop(count: int, go: threading.Barrier) -> None:
                _set_own_threads(count)
                go.wait()
                for _ in range(CALLS):
                    assert torch.get_num_threads() == count
                    try:
                        with torch.no_grad():
                            out = tp.shade(*scene)
                    except Exception as error:  # reported on the main thread below
                        errors.append(error)
                        continue
                    if not torch.equal(out, expected[count]):
                        mismatches.append(count)

            sys.setswitchinterval(1e-6)  # switch threads as often as possible, to give the race its chance
            go = threading.Barrier(len(counts))
            workers = [threading.Thread(target=loop, args=(count, go)) for count in counts]
            for worker in workers:
                worker.start()
            for worker in workers:
                worker.join()
        finally:
            sys.setswitchinterval(interval)
            torch.set_num_threads(threads)
        assert not errors, f"{len(errors)} of {2 * CALLS} calls failed, the first with {errors[0]!r}"
        assert not mismatches
        assert not started, f"{len(started)} pools started for {2 * CALLS} calls at alternating counts"
