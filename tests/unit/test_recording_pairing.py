"""predict-recording's pairing rule without a recording: each tactile frame with the camera frame
nearest by header stamp within the slop, fed in log-time order (service.client.recordings.pairing)."""

from __future__ import annotations

import random

import pytest

from service.client.recordings.pairing import NO_CAMERA, NOT_AFTER_PREVIOUS, Paired, Pairer, Skipped

MS = 10**6


def run(events: list[tuple[str, int]], slop_ms: float = 50, queue_size: int = 100) -> dict[int, int | None]:
    """Feed ("camera"|"tactile", stamp ms) events in order -> {tactile stamp ms: camera stamp ms or None}."""
    pairer: Pairer[str] = Pairer(round(slop_ms * MS), queue_size)
    decided = []
    for role, stamp in events:
        feed = pairer.camera if role == "camera" else pairer.tactile
        decided += feed(stamp * MS, f"{role}@{stamp}")
    decided += pairer.finish()
    found: dict[int, int | None] = {}
    for d in decided:
        assert d.stamp_ns // MS not in found, "a tactile frame decided twice"
        if isinstance(d, Paired):
            assert d.camera == f"camera@{d.camera_stamp_ns // MS}"  # the frame travels with its stamp
            found[d.stamp_ns // MS] = d.camera_stamp_ns // MS
        else:
            found[d.stamp_ns // MS] = None
    return found


def brute_force(cameras: list[int], tactiles: list[int], slop_ms: float) -> dict[int, int | None]:
    found: dict[int, int | None] = {}
    for t in tactiles:
        best = min(cameras, key=lambda c: (abs(c - t), c), default=None)
        found[t] = best if best is not None and abs(best - t) <= slop_ms else None
    return found


def test_the_nearest_camera_frame_on_either_side_wins_even_when_read_after_the_tactile_frame() -> None:
    # the camera's pipeline is slower: frame 105 is logged after tactile 100, and is nearer than 60
    events = [("camera", 60), ("tactile", 100), ("camera", 105), ("tactile", 140), ("camera", 150)]
    assert run(events) == {100: 105, 140: 150}


def test_off_by_a_few_ms_is_paired_and_beyond_the_slop_is_skipped() -> None:
    events = [("camera", 0), ("tactile", 3), ("camera", 100), ("tactile", 151), ("tactile", 197), ("camera", 260)]
    assert run(events, slop_ms=50) == {3: 0, 151: None, 197: None}  # 151 is 51 ms from 100, 197 63 from 260
    assert run(events, slop_ms=51) == {3: 0, 151: 100, 197: None}


def test_the_slop_is_inclusive_and_a_tie_goes_to_the_earlier_frame() -> None:
    assert run([("camera", 0), ("tactile", 50)], slop_ms=50) == {50: 0}
    assert run([("camera", 0), ("tactile", 51)], slop_ms=50) == {51: None}
    assert run([("camera", 90), ("camera", 110), ("tactile", 100)], slop_ms=50) == {100: 90}


def test_a_camera_frame_serves_several_tactile_frames() -> None:
    """A tactile sensor at twice the camera's rate: every tactile frame gets a pair (ApproximateTime,
    which uses each message once, would drop half of them)."""
    cameras = list(range(0, 400, 66))
    tactiles = list(range(5, 400, 33))
    events = sorted([("camera", c) for c in cameras] + [("tactile", t) for t in tactiles], key=lambda e: e[1])
    found = run(events)
    assert all(v is not None for v in found.values())
    assert len(set(found.values())) < len(found)


def test_a_tactile_frame_stamped_at_or_before_the_previous_one_is_skipped() -> None:
    pairer: Pairer[str] = Pairer(50 * MS)
    decided = pairer.tactile(100 * MS, "a") + pairer.tactile(100 * MS, "b") + pairer.tactile(90 * MS, "c")
    assert decided == [Skipped(100 * MS, NOT_AFTER_PREVIOUS), Skipped(90 * MS, NOT_AFTER_PREVIOUS)]
    assert pairer.finish() == [Skipped(100 * MS, NO_CAMERA)]


def test_a_frame_is_decided_once_the_camera_is_past_its_stamp_plus_the_slop() -> None:
    pairer: Pairer[str] = Pairer(50 * MS)
    assert pairer.camera(0, "c0") == []
    assert pairer.tactile(10 * MS, "t") == []
    assert pairer.camera(60 * MS, "c60") == []  # 60 <= 10 + 50: a nearer frame could still come
    decided = pairer.camera(61 * MS, "c61")
    assert decided == [Paired(10 * MS, "t", 0, "c0")]


def test_a_skipped_frame_says_how_far_its_nearest_camera_frame_was() -> None:
    pairer: Pairer[str] = Pairer(50 * MS)
    pairer.camera(0, "c")
    pairer.tactile(80 * MS, "t")
    assert pairer.finish() == [Skipped(80 * MS, NO_CAMERA, 80 * MS)]


@pytest.mark.parametrize("seed", range(20))
def test_random_recordings_pair_as_the_brute_force_rule_says(seed: int) -> None:
    """Jittered stamps at two rates, dropped camera frames, logged with a latency of their own: the
    streaming pairer agrees with the rule applied to the whole recording at once."""
    rng = random.Random(seed)
    cameras = [c * 66 + rng.randint(-6, 6) for c in range(60) if rng.random() > 0.15]
    tactiles = sorted({t * 40 + rng.randint(-3, 3) for t in range(100)})
    latency = {"camera": rng.randint(0, 30), "tactile": rng.randint(0, 10)}
    events = [("camera", c) for c in cameras] + [("tactile", t) for t in tactiles]
    events.sort(key=lambda e: e[1] + latency[e[0]])  # the order a recorder logs them in
    slop = rng.choice([10, 33, 50])
    assert run(events, slop_ms=slop) == brute_force(cameras, tactiles, slop)


def test_memory_stays_bounded_when_one_topic_falls_silent() -> None:
    """A camera streaming with no tactile frame, then tactile frames with no camera frame: neither side
    holds more than the queue size."""
    pairer: Pairer[str] = Pairer(50 * MS, queue_size=10)
    for c in range(0, 10_000, 33):
        pairer.camera(c * MS, "c")
    assert len(pairer._stamps) <= 10
    decided = []
    for t in range(20_000, 30_000, 33):
        decided += pairer.tactile(t * MS, "t")
    assert len(pairer._pending) <= 10
    assert all(isinstance(d, Skipped) for d in decided + pairer.finish())


def test_bad_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="slop_ns >= 0"):
        Pairer(-1)
    with pytest.raises(ValueError, match="queue_size >= 1"):
        Pairer(0, queue_size=0)
