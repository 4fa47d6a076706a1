"""The pose stage's threads (:mod:`loop_core.pose.threads`)."""

import os
import threading

import cv2
import pytest

from loop_core.pose import threads


@pytest.fixture
def cv_threads():
    """Sets OpenCV's number of threads for a test (restored after it)."""
    before = cv2.getNumThreads()
    yield cv2.setNumThreads
    cv2.setNumThreads(before)


@pytest.mark.parametrize("count,wanted,min_share", [(0, 3, 1), (1, 3, 2), (5, 3, 2), (7, 2, 1),
                                                    (10, 4, 2), (9, 1, 1)])
def test_shares_cover_every_item_once(count, wanted, min_share, cv_threads):
    cv_threads(wanted)
    seen, calls, names = [], [], set()
    lock = threading.Lock()

    def run_share(a, b):
        with lock:
            seen.extend(range(a, b))
            calls.append((a, b))
            names.add(threading.current_thread().name)

    threads.in_parallel(run_share, count, min_share)
    assert sorted(seen) == list(range(count))
    shares = max(1, min(wanted, count // min_share))
    assert len(calls) == shares
    assert all(b - a >= min(min_share, count) for a, b in calls)
    assert threading.current_thread().name in names  # the caller runs a share itself
    if shares == 1:  # no helper thread for one share
        assert names == {threading.current_thread().name}


def test_parallel_map_keeps_the_order_and_raises_a_shares_error(cv_threads):
    cv_threads(3)
    assert threads.parallel_map(lambda x: x * x, list(range(11))) == [x * x for x in range(11)]

    def bad(x):
        if x == 9:
            raise ValueError("item 9")
        return x

    with pytest.raises(ValueError, match="item 9"):
        threads.parallel_map(bad, list(range(11)))


def test_one_thread_when_opencv_threading_is_off(cv_threads):
    cv_threads(0)
    assert threads.stage_threads() == 1
    names = set()
    threads.in_parallel(lambda a, b: names.add(threading.current_thread().name), 10, 1)
    assert names == {threading.current_thread().name}


@pytest.mark.skipif(not hasattr(os, "fork"), reason="fork only")
def test_a_forked_child_makes_its_own_helper_threads(cv_threads):
    """A child forked from a process whose helper threads exist shares its work in threads of
    its own (the parent's pool has no threads in the child: a submit to it would never run)."""
    cv_threads(2)
    threads.parallel_map(abs, [1, -2, 3, -4])  # the parent's pool exists
    read, write = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child
        try:
            ok = threads.parallel_map(abs, [1, -2, 3, -4]) == [1, 2, 3, 4]
            os.write(write, b"1" if ok else b"0")
        finally:
            os._exit(0)
    os.close(write)
    _, status = os.waitpid(pid, 0)
    assert os.read(read, 1) == b"1" and status == 0
