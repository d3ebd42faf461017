"""Memory handed back between a run's phases (qpbench.core.heap): the collector's scans limited to
what a phase made, nested or inside the caller's own freeze."""

import gc
import weakref

from qpbench.core.heap import frozen, release


class _Cycle:
    """An object in a reference cycle: reference counting never frees it, a collection does."""

    def __init__(self) -> None:
        self.me = self


def test_frozen_leaves_what_was_alive_out_and_collects_what_was_made_inside():
    assert gc.get_freeze_count() == 0  # (nothing before left objects frozen)
    with frozen():
        assert gc.get_freeze_count() > 0
        inside = _Cycle()
        dead = weakref.ref(inside)
        del inside
        release(collect=True)
        assert dead() is None  # made inside: collected
    assert gc.get_freeze_count() == 0  # scanned again on exit


def test_a_nested_frozen_leaves_the_outer_one_frozen():
    with frozen():
        with frozen():
            pass
        assert gc.get_freeze_count() > 0  # the inner exit did not unfreeze the outer block's objects
        made = _Cycle()
        dead = weakref.ref(made)
        del made
        release(collect=True)
        assert dead() is None
    assert gc.get_freeze_count() == 0


def test_the_callers_own_freeze_is_kept():
    gc.freeze()
    try:
        with frozen():
            pass
        assert gc.get_freeze_count() > 0
    finally:
        gc.unfreeze()
