"""fsd_common.gcwatch: start-up objects frozen out of every later collection, collections counted."""

from __future__ import annotations

import gc

from fsd_common.gcwatch import GcWatch


def _tracked(obj: object) -> bool:
    """Whether a collection walks `obj` (frozen objects are not among `gc.get_objects()`)."""
    return any(o is obj for o in gc.get_objects())


def test_objects_from_before_entry_are_not_walked_by_later_collections_and_are_again_after_exit():
    startup = [object()]  # a tracked container made during "start-up"
    assert _tracked(startup)
    with GcWatch() as watch:
        assert watch.frozen > 0
        later = [object()]
        assert not _tracked(startup)  # no collection, full ones included, walks it now
        assert _tracked(later)  # what the service creates afterwards is collected as before
    assert _tracked(startup)
    assert gc.get_freeze_count() == 0


def test_collections_while_entered_are_counted_with_their_pauses():
    with GcWatch() as watch:
        before = watch.counters()
        for _ in range(3):
            a: list = []
            a.append(a)  # a cycle: only the collector frees it
            del a
            gc.collect()
        after = watch.counters()
    assert after["gc_collections"] - before["gc_collections"] >= 3
    assert after["gc_full_collections"] - before["gc_full_collections"] >= 3
    assert after["gc_pause_total_us"] >= after["gc_pause_max_us"] >= 0
    gc.collect()
    assert watch.counters() == after  # exited: no longer counting


def test_the_freeze_lasts_until_the_last_watch_of_the_process_exits():
    """Two services in one process (tests run them as threads): the first to stop must not unfreeze
    what the other still relies on."""
    startup = [object()]
    a = GcWatch().__enter__()
    b = GcWatch().__enter__()
    a.__exit__(None, None, None)
    assert not _tracked(startup) and gc.get_freeze_count() > 0
    b.__exit__(None, None, None)
    assert _tracked(startup) and gc.get_freeze_count() == 0


def test_a_stop_without_its_start_is_not_counted_as_a_pause():
    watch = GcWatch()
    watch._on_gc("stop", {"generation": 0})  # entered while a collection was under way
    assert watch.counters() == {"gc_collections": 0, "gc_full_collections": 0, "gc_pause_max_us": 0,
                                "gc_pause_total_us": 0}
    watch._on_gc("start", {"generation": 1})
    watch._on_gc("stop", {"generation": 1})
    watch._on_gc("stop", {"generation": 1})  # a second stop for one start
    c = watch.counters()
    assert c["gc_collections"] == 1 and c["gc_pause_max_us"] < 1_000_000
