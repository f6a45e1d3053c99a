"""``wait_until``: the one bounded poll the tests use to wait for a condition."""

from __future__ import annotations

from collections.abc import Callable

from guidance.runtime.processes import poll_until

__all__ = ["wait_until", "expect_within"]


def wait_until(predicate: Callable[[], object], timeout_s: float = 5.0, interval_s: float = 0.05) -> bool:
    """Poll ``predicate`` every ``interval_s`` (s) until it is true or ``timeout_s`` (s) passes.

    Returns whether it became true; it is checked once more at the deadline, so a condition
    that holds just as time runs out still counts.
    """
    return poll_until(predicate, timeout_s, interval_s)


def expect_within(predicate: Callable[[], object], timeout_s: float = 5.0, what: str = "condition",
                  interval_s: float = 0.005) -> None:
    """:func:`wait_until`, failing the test with ``what`` when ``timeout_s`` (s) passes first."""
    if not wait_until(predicate, timeout_s, interval_s):
        raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
