"""Executors vistad hands to components that would otherwise own a thread pool."""

from __future__ import annotations

import concurrent.futures
import queue
import threading


class InlineExecutor(concurrent.futures.Executor):
    """Runs submitted work synchronously (deterministic tests in virtual time; never in production:
    it would block the loop)."""

    def submit(self, fn, /, *args, **kwargs):
        fut: concurrent.futures.Future = concurrent.futures.Future()
        try:
            fut.set_result(fn(*args, **kwargs))
        except BaseException as e:
            fut.set_exception(e)
        return fut


class DaemonThreadExecutor(concurrent.futures.Executor):
    """A thread pool whose workers are daemon threads, for the pipeline's stage calls.

    The loop abandons a stage call at its deadline (a C call that never returns, a socket
    without a timeout), but ``concurrent.futures.ThreadPoolExecutor`` joins its (non-daemon)
    workers at interpreter exit, so one such call would keep ``vistad run`` alive for ever after
    an orderly shutdown. Here an abandoned call's thread simply dies with the process. Same
    contract otherwise: ``submit`` returns a Future; work runs in order on up to
    ``max_workers`` threads started on demand; ``shutdown(cancel_futures=True)`` cancels the
    queued work."""

    def __init__(self, max_workers: int = 1, thread_name_prefix: str = "vistad") -> None:
        if max_workers < 1:
            raise ValueError("max_workers must be at least 1")
        self._max, self._prefix = max_workers, thread_name_prefix
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._threads: list[threading.Thread] = []
        self._idle = threading.Semaphore(0)
        self._lock = threading.Lock()
        self._shutdown = False

    def submit(self, fn, /, *args, **kwargs):
        with self._lock:
            if self._shutdown:
                raise RuntimeError("cannot schedule new futures after shutdown")
            fut: concurrent.futures.Future = concurrent.futures.Future()
            self._queue.put((fut, fn, args, kwargs))
            if not self._idle.acquire(blocking=False) and len(self._threads) < self._max:
                t = threading.Thread(target=self._work, name=f"{self._prefix}_{len(self._threads)}", daemon=True)
                t.start()
                self._threads.append(t)
            return fut

    def _work(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            fut, fn, args, kwargs = item
            if fut.set_running_or_notify_cancel():
                try:
                    result = fn(*args, **kwargs)
                except BaseException as e:
                    fut.set_exception(e)
                else:
                    fut.set_result(result)
                del fut, fn, args, kwargs, item  # no reference to the work outlives it
            self._idle.release()

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        with self._lock:
            self._shutdown = True
            if cancel_futures:
                while True:
                    try:
                        item = self._queue.get_nowait()
                    except queue.Empty:
                        break
                    if item is not None:
                        item[0].cancel()
            for _ in self._threads:
                self._queue.put(None)
        if wait:
            for t in self._threads:
                t.join()
