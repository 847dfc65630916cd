"""plumbing.pool: the executor fgo-compare and fgo-report run their jobs on."""

from __future__ import annotations

import os

from plumbing.pool import JobFailure, LocalExecutor, parallel_map


def _square_or_die(x: int) -> int:
    if x == 1:
        os._exit(3)  # what a segmentation fault in native code looks like to the pool
    return x * x


def _square_and_pid(x: int) -> tuple[int, int]:
    return x * x, os.getpid()


def test_a_dying_worker_costs_only_its_own_job():
    res = parallel_map(_square_or_die, [(0,), (1,), (2,), (3,)], jobs=2)
    assert res[0] == 0 and res[2] == 4 and res[3] == 9
    assert isinstance(res[1], JobFailure) and "worker process died" in res[1].reason


def test_one_worker_runs_in_this_process_in_order():
    with LocalExecutor(1) as ex:
        res = ex.map(_square_and_pid, [(3,), (1,), (2,)])
    assert [r for r, _pid in res] == [9, 1, 4]
    assert {pid for _r, pid in res} == {os.getpid()}


def test_progress_counts_every_job_once():
    seen: list[tuple[int, int]] = []
    done: list[int] = []
    with LocalExecutor(2) as ex:
        res = ex.map(_square_and_pid, [(i,) for i in range(5)], on_done=lambda i, r: done.append(i),
                     progress=lambda n, total: seen.append((n, total)))
    assert [r for r, _pid in res] == [0, 1, 4, 9, 16]  # input order, whichever worker finished first
    assert os.getpid() not in {pid for _r, pid in res}
    assert seen == [(n, 5) for n in range(1, 6)] and sorted(done) == list(range(5))


def _fail_first_time(marker_dir: str, x: int) -> int:
    """Raises the first time it runs for ``x`` (leaves a marker file), returns x*x the second."""
    from pathlib import Path

    m = Path(marker_dir) / f"{x}.ran"
    if x == 2 and not m.exists():
        m.write_text("1")
        raise RuntimeError("transient")
    if x == 3:
        raise ValueError("always")
    return x * x


def test_a_raising_job_is_retried_once_on_the_workers(tmp_path, caplog):
    with LocalExecutor(2) as ex, caplog.at_level("WARNING"):
        res = ex.map(_fail_first_time, [(str(tmp_path), i) for i in range(5)], retry_errors=True,
                     labels=[f"square {i}" for i in range(5)])
    assert res[:3] == [0, 1, 4] and res[4] == 16  # the transient failure succeeded on its second run
    assert isinstance(res[3], JobFailure) and res[3].reason == "ValueError: always"
    msgs = [r.getMessage() for r in caplog.records]
    assert sum("running it once more" in m for m in msgs) == 2  # square 2 and square 3, once each
    assert any(m.startswith("square 3 failed again (ValueError: always)") for m in msgs)


def test_without_retry_errors_an_exception_reaches_the_caller():
    import pytest

    with LocalExecutor(1) as ex, pytest.raises(ValueError, match="always"):
        ex.map(_fail_first_time, [("/nonexistent", 3)])


def _torch_threads_after_import() -> tuple[bool, int]:
    import sys

    loaded_before = "torch" in sys.modules
    import torch

    return loaded_before, torch.get_num_threads()


def test_workers_limit_torch_to_one_thread_without_importing_it():
    # the pool must not pay torch's import in every worker, yet a job that uses torch gets one thread
    with LocalExecutor(2) as ex:
        res = ex.map(_torch_threads_after_import, [(), ()])
    assert res == [(False, 1), (False, 1)]


def test_submit_runs_beside_the_caller_and_hands_back_result_or_error():
    import pytest

    with LocalExecutor(2) as ex:
        fut = ex.submit(_square_and_pid, 7)
        bad = ex.submit(_fail_first_time, "/nonexistent", 3)
        assert fut.result()[0] == 49 and fut.result()[1] != os.getpid()
        with pytest.raises(ValueError, match="always"):
            bad.result()
    with LocalExecutor(1) as ex:  # one worker: at once, in this process
        assert ex.submit(_square_and_pid, 3).result() == (9, os.getpid())


def test_close_stops_the_idle_workers_at_once():
    import psutil

    ex = LocalExecutor(2)
    pids = {pid for _r, pid in ex.map(_square_and_pid, [(i,) for i in range(4)])}
    assert pids and all(psutil.pid_exists(p) for p in pids)
    ex.close()
    assert not any(psutil.pid_exists(p) and psutil.Process(p).status() != psutil.STATUS_ZOMBIE for p in pids)


def _started_at(x: int, pause_s: float) -> tuple[int, float]:
    import time

    t = time.monotonic()  # system-wide clock: comparable between the worker processes
    time.sleep(pause_s)
    return x, t


def test_a_job_handed_on_by_on_done_runs_before_the_maps_later_jobs():
    # fgo-compare writes a log's outputs once its last gate has run: that job must not wait
    # behind every gate run still queued (the map submits a few jobs at a time)
    with LocalExecutor(2) as ex:
        ex.map(_started_at, [(-1, 0.0), (-2, 0.0)])  # both workers started
        follow: list = []
        res = ex.map(_started_at, [(i, 0.1) for i in range(12)],
                     on_done=lambda i, r: follow.append(ex.submit(_started_at, 100, 0.0)) if i == 0 else None)
        _x, t_follow = follow[0].result()
    started = sorted(t for _x, t in res)
    # queued behind at most IN_FLIGHT jobs per worker, not behind the other 11
    assert t_follow < started[6]
