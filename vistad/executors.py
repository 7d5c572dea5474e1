"""Executors vistad hands to components that would otherwise own a thread pool."""

from __future__ import annotations

import concurrent.futures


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
