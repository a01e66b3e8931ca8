"""lvmd.heap: a running daemon's full garbage collections walk what it made since it started, not
its imports and compiled kernels."""

from __future__ import annotations

import gc

from lvmd.heap import freeze_startup_objects


def test_start_up_objects_are_frozen_out_of_full_collections():
    made_before = [[i] for i in range(1000)]  # objects alive before the freeze: start-up
    try:
        frozen = freeze_startup_objects()
        assert frozen == gc.get_freeze_count() >= len(made_before)
        tracked = {id(o) for o in gc.get_objects()}
        assert not any(id(o) in tracked for o in made_before), "a start-up object is still walked"
        made_after = [[i] for i in range(10)]
        tracked = {id(o) for o in gc.get_objects()}
        assert all(id(o) in tracked for o in made_after), "objects made later are collected as before"
    finally:
        gc.unfreeze()  # the other tests run in this process
