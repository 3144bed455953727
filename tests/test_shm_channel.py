"""The recorder's shared-memory ring: order and contents across many wrap-arounds, room kept for
control messages while frames are refused, and refusal (never waiting) when full."""

from __future__ import annotations

import multiprocessing as mp
import queue
import threading
import time

import numpy as np
import pytest
from svvla.client.shm_channel import META_BYTES, RingSender


def _images(i: int) -> dict[str, np.ndarray]:
    return {"a": np.full((16, 16, 3), i % 251, np.uint8), "b": np.full((8, 4), float(i), np.float32)}


def test_messages_and_cameras_arrive_in_order_and_intact_across_many_wraparounds() -> None:
    sender = RingSender(mp.get_context("spawn"), max_frames=3, control_slots=2)
    receiver = sender.receiver()
    sender.send("before the ring")  # through the queue: the ring needs the first frame's cameras
    got: list[tuple[object, dict[str, np.ndarray] | None]] = []

    def drain() -> None:
        while len(got) < 402:
            got.append(receiver.get(timeout=10.0))

    thread = threading.Thread(target=drain)
    thread.start()
    sent = 0
    deadline = time.monotonic() + 30.0
    while sent < 400 and time.monotonic() < deadline:  # 400 messages through 5 slots: 80 wrap-arounds
        if sent % 4 == 3:
            sent += sender.send({"event": sent})
        else:
            sent += sender.send_frame({"frame": sent}, _images(sent))
    sender.send(None)
    thread.join(30.0)
    assert not thread.is_alive() and sent == 400
    assert got[0] == ("before the ring", None) and got[-1] == (None, None)
    for i, (message, images) in enumerate(got[1:-1]):
        if i % 4 == 3:
            assert message == {"event": i} and images is None
        else:
            assert message == {"frame": i} and images is not None
            np.testing.assert_array_equal(images["a"], _images(i)["a"])
            np.testing.assert_array_equal(images["b"], _images(i)["b"])
    receiver.close()
    sender.close(receiver_alive=True)


def test_a_full_ring_refuses_frames_first_then_everything_and_never_waits() -> None:
    sender = RingSender(mp.get_context("spawn"), max_frames=2, control_slots=3)
    receiver = sender.receiver()
    start = time.perf_counter()
    frames = [sender.send_frame({"frame": i}, _images(i)) for i in range(5)]  # nobody reads
    controls = [sender.send({"event": i}) for i in range(5)]
    assert time.perf_counter() - start < 2.0
    assert frames == [True, True, False, False, False]  # the last three slots are kept for control
    assert controls == [True, True, True, False, False]
    received = [receiver.get(timeout=5.0) for _ in range(5)]
    assert [m for m, _ in received] == [{"frame": 0}, {"frame": 1}, {"event": 0}, {"event": 1}, {"event": 2}]
    with pytest.raises(queue.Empty):
        receiver.get(timeout=0.1)
    assert not sender.send_frame({"frame": 9}, {"a": np.zeros((2, 2), np.uint8)})  # not the ring's cameras
    assert sender.send_frame({"frame": 5}, _images(5))  # read slots are free again
    message, images = receiver.get(timeout=5.0)
    assert message == {"frame": 5} and images is not None and images["a"][0, 0, 0] == 5
    receiver.close()
    sender.close(receiver_alive=True)


def test_a_message_larger_than_a_slot_is_refused() -> None:
    sender = RingSender(mp.get_context("spawn"), max_frames=2)
    receiver = sender.receiver()
    assert sender.send_frame({"frame": 0}, _images(0))
    assert not sender.send_frame({"blob": b"x" * (META_BYTES + 1)}, _images(1))  # a frame's room is META_BYTES
    assert sender.send({"blob": b"x" * (META_BYTES + 1)})  # a control message may use the image area too
    assert receiver.get(timeout=5.0)[0] == {"frame": 0}
    assert receiver.get(timeout=5.0)[0] == {"blob": b"x" * (META_BYTES + 1)}
    receiver.close()
    sender.close(receiver_alive=True)
