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


@pytest.mark.parametrize("queue_size, unmatched_each", [(None, 0), (30, 20)])
def test_a_stream_trailing_by_a_reliable_repair_keeps_its_pairs(queue_size, unmatched_each):
    """Stream 0 stalls for 50 messages (a repair within a keep-last-50 publisher's history, as
    test_ros_qos.py's), then delivers its backlog in order: the node's default sync_queue_size
    (None here) keeps every pair; 30 lost 20 + 20."""
    from stfm_ros.parameters import SPECS
    size = int(SPECS["sync_queue_size"].default) if queue_size is None else queue_size
    sync, unmatched = make_sync(queue_size=size)
    stamps = [n * 33 * MS for n in range(80)]
    emitted = [sync.add(1, t, f"b{n}") for n, t in enumerate(stamps[:50])]
    for n, t in enumerate(stamps):
        emitted.append(sync.add(0, t, f"a{n}"))
        if n >= 50:
            emitted.append(sync.add(1, t, f"b{n}"))
    pairs = [e for e in emitted if e is not None]
    assert sync.stats.unmatched == [unmatched_each, unmatched_each]
    assert len(pairs) == 80 - unmatched_each and all(a[1:] == b[1:] for a, b in pairs)


@pytest.mark.parametrize("num_streams", [0, -1])
def test_rejects_no_streams(num_streams):
    with pytest.raises(ValueError):
        ApproximateTimeSync(num_streams, 0.01, 4)


# -- pairing: camera_info by stamp --------------------------------------------------------------------

def image(stamp_ms: int, frame_id: str = "cam"):
    from sensor_msgs.msg import Image

    from stfm_ros.conversions import make_header
    return Image(header=make_header(stamp_ms * MS, frame_id), height=1, width=1, encoding="mono8", step=1,
                 data=b"\x00")


def info(stamp_ms: int, fx: float = 100.0):
    from sensor_msgs.msg import CameraInfo

    from stfm_ros.conversions import make_header
    return CameraInfo(header=make_header(stamp_ms * MS, "cam"), k=[fx, 0.0, 0.5, 0.0, fx, 0.5, 0.0, 0.0, 1.0])


def stamp_ms(msg) -> int:
    from stfm_ros.conversions import stamp_to_ns
    return stamp_to_ns(msg.header.stamp) // MS


def make_pairs(queue_size=4, slop_ms=10):
    from stfm_ros.pairing import PairAssembler
    fallbacks: list[tuple[str, int, int]] = []
    assembler = PairAssembler(False, slop_ms * 1e-3, queue_size,
                              on_fallback=lambda role, s, i: fallbacks.append((role, s // MS, i // MS)))
    return assembler, fallbacks


def add_pair_images(assembler, t: int) -> list:
    return assembler.add("image0", image(t)) + assembler.add("image1", image(t))


def test_images_before_their_camera_info_wait_for_it():
    assembler, fallbacks = make_pairs()
    assert add_pair_images(assembler, 100) == []  # complete, but no camera_info of its stamp yet
    assert assembler.add("camera_info0", info(100)) == []
    [pair] = assembler.add("camera_info1", info(100))
    assert stamp_ms(pair.camera_info0) == stamp_ms(pair.camera_info1) == stamp_ms(pair.image0) == 100
    assert not fallbacks


def test_late_camera_info_goes_with_the_image_of_its_stamp_in_order():
    """camera_info 300 ms late at 10 Hz: three pairs wait, each gets its own, the calibration
    change at 200 ms applies from its own stamp on (not to the pair at 100 ms)."""
    assembler, fallbacks = make_pairs(queue_size=5)
    released = []
    for t in range(0, 700, 100):
        released += add_pair_images(assembler, t)
        if t >= 300:
            fx = 100.0 if t - 300 < 200 else 200.0
            for role in ("camera_info0", "camera_info1"):
                released += assembler.add(role, info(t - 300, fx))
    assert [stamp_ms(p.image0) for p in released] == [0, 100, 200, 300]
    assert [stamp_ms(p.camera_info0) for p in released] == [0, 100, 200, 300]
    assert [p.camera_info1.k[0] for p in released] == [100.0, 100.0, 200.0, 200.0]
    assert not fallbacks
    assert [stamp_ms(p.image0) for p in assembler.flush()] == [400, 500, 600]
    assert len(fallbacks) == 6  # flushed without their own camera_info: the latest, said each time


def test_camera_info_stamps_that_never_match_fall_back_to_the_latest():
    assembler, fallbacks = make_pairs(queue_size=2)
    assembler.add("camera_info0", info(0, fx=50.0))
    assembler.add("camera_info1", info(0, fx=50.0))  # a driver that leaves the stamp at zero
    released = []
    for t in range(1000, 1600, 100):
        released += add_pair_images(assembler, t)
    # The first pairs wait until the wait overflows (queue_size pairs); from then on, with no stamp
    # ever matched, the latest is used at once.
    assert [stamp_ms(p.image0) for p in released] == [1000, 1100, 1200, 1300, 1400, 1500]
    assert all(p.camera_info0.k[0] == 50.0 for p in released)
    assert fallbacks[:2] == [("camera_info0", 1000, 0), ("camera_info1", 1000, 0)] and len(fallbacks) == 12


def test_without_any_camera_info_pairs_still_come():
    assembler, fallbacks = make_pairs(queue_size=2)
    released = []
    for t in range(0, 600, 100):
        released += add_pair_images(assembler, t)
    assert [stamp_ms(p.image0) for p in released] == [0, 100, 200, 300, 400, 500]
    assert all(p.camera_info0 is None for p in released)
    assert not fallbacks  # nothing to fall back to: the pipeline reports camera_info_missing


def test_a_newer_camera_info_means_the_own_one_is_not_coming():
    assembler, fallbacks = make_pairs(queue_size=10)
    for role in ("camera_info0", "camera_info1"):
        assembler.add(role, info(100))
    assert [stamp_ms(p.camera_info0) for p in add_pair_images(assembler, 100)] == [100]
    for role in ("camera_info0", "camera_info1"):
        assembler.add(role, info(300, fx=300.0))
    [pair] = add_pair_images(assembler, 200)  # its camera_info was lost; 300 is already here
    assert pair.camera_info0.k[0] == 300.0 and len(fallbacks) == 2


def test_frames_of_one_camera_pair_with_camera_info_by_stamp():
    from stfm_ros.pairing import FrameAssembler
    frames = FrameAssembler(False, 0.01, 4)
    assert frames.add("image", image(100)) == []
    [frame] = frames.add("camera_info", info(100))
    assert stamp_ms(frame.camera_info) == 100 and frame.depth is None
    assert frames.add("camera_info", info(200, fx=7.0)) == []
    [frame] = frames.add("image", image(200))
    assert frame.camera_info.k[0] == 7.0


def test_a_set_waits_at_most_max_wait_for_its_camera_info():
    from stfm_ros.pairing import PairAssembler
    assembler = PairAssembler(False, 0.01, 10, max_wait_s=0.5)
    for role in ("camera_info0", "camera_info1"):
        assembler.add(role, info(0))
    assert assembler.add("image0", image(100), now=10.0) + assembler.add("image1", image(100), now=10.0) == []
    assert assembler.release_stale(now=10.4) == []
    [pair] = assembler.release_stale(now=10.5)  # its camera_info never came: the latest instead
    assert stamp_ms(pair.camera_info0) == 0
