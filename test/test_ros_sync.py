"""stfm_ros.sync: approximate-time pairing of N streams and the latest-only slot."""

from __future__ import annotations

import threading

import pytest

from stfm_ros.sync import ApproximateTimeSync, LatestSlot

MS = 1_000_000  # ns


def make_sync(num_streams=2, slop_ms=10, queue_size=4):
    unmatched: list[tuple[int, int]] = []
    sync = ApproximateTimeSync(num_streams, slop_ms * 1e-3, queue_size,
                               on_unmatched=lambda s, stamp, msg: unmatched.append((s, stamp)))
    return sync, unmatched


def test_pairs_within_slop_in_any_arrival_order():
    sync, unmatched = make_sync()
    assert sync.add(0, 100 * MS, "a0") is None
    assert sync.add(1, 104 * MS, "a1") == ["a0", "a1"]
    assert sync.add(1, 200 * MS, "b1") is None  # stream 1 first this time
    assert sync.add(0, 195 * MS, "b0") == ["b0", "b1"]
    assert sync.stats.emitted == 2 and sync.stats.received == [2, 2] and not unmatched


def test_no_pair_beyond_slop_and_queue_overflow_counts_unmatched():
    sync, unmatched = make_sync(queue_size=3)
    for i in range(5):
        assert sync.add(0, i * 100 * MS, f"x{i}") is None
    assert sync.add(1, 250 * MS, "far") is None  # 50 ms from its neighbours, slop 10 ms
    assert unmatched == [(0, 0), (0, 100 * MS)]
    assert sync.stats.unmatched == [2, 0] and sync.pending(0) == 3


def test_older_messages_leave_when_a_newer_set_is_emitted():
    sync, unmatched = make_sync(queue_size=10)
    for stamp in (100, 133, 166):
        sync.add(0, stamp * MS, stamp)
    assert sync.add(1, 167 * MS, "r") == [166, "r"]
    assert unmatched == [(0, 100 * MS), (0, 133 * MS)] and sync.pending(0) == 0


def test_picks_the_closest_partner():
    sync, _ = make_sync(slop_ms=20)
    sync.add(0, 100 * MS, "far")
    sync.add(0, 108 * MS, "near")
    assert sync.add(1, 110 * MS, "r") == ["near", "r"]


def test_four_streams_choose_the_tightest_combination():
    # The partner closest to the pivot (stream 1 at 110) would break the spread; a search over all
    # candidates finds the set within slop.
    sync, _ = make_sync(num_streams=4, slop_ms=10)
    sync.add(0, 100 * MS, "i0")
    sync.add(2, 104 * MS, "d0-near-i0")
    sync.add(2, 111 * MS, "d0-near-pivot")
    sync.add(3, 105 * MS, "d1")
    assert sync.add(1, 108 * MS, "i1") == ["i0", "i1", "d0-near-i0", "d1"]


def test_settings_change_between_calls():
    sync, _ = make_sync(slop_ms=1)
    sync.add(0, 100 * MS, "a")
    assert sync.add(1, 105 * MS, "b") is None
    sync.slop_s = 0.01
    assert sync.add(1, 106 * MS, "c") == ["a", "c"]


def test_latest_slot_keeps_only_the_newest_and_counts_drops():
    slot: LatestSlot[int] = LatestSlot()
    assert slot.put(1) is False
    assert slot.put(2) is True and slot.put(3) is True
    assert slot.take(timeout=0) == 3 and slot.dropped == 2
    assert slot.take(timeout=0.01) is None


def test_latest_slot_hands_over_between_threads_and_closes():
    slot: LatestSlot[int] = LatestSlot()
    got: list[int] = []
    took = threading.Event()

    def consume() -> None:
        while (item := slot.take()) is not None:
            got.append(item)
            took.set()

    consumer = threading.Thread(target=consume)
    consumer.start()
    slot.put(7)
    assert took.wait(timeout=5)
    slot.close()  # wakes the consumer blocked in take() for good
    consumer.join(timeout=5)
    assert not consumer.is_alive() and got == [7] and slot.dropped == 0
    assert slot.take() is None


@pytest.mark.parametrize("num_streams", [0, -1])
def test_rejects_no_streams(num_streams):
    with pytest.raises(ValueError):
        ApproximateTimeSync(num_streams, 0.01, 4)
