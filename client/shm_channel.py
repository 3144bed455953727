"""A one-way channel to a child process that never blocks the sender: a shared-memory ring of slots.

Each slot holds one pickled message and, for a frame, its camera images (copied straight into the
slot, never pickled). The sender writes a slot, counts it sent and posts a semaphore; the receiver
waits on the semaphore, reads the slot and counts it taken. Each count has one writer, so there is
no lock the receiver could hold while the sender waits (the receiver may run in the idle scheduling
class). A full ring refuses the message (the caller drops and counts it) instead of waiting.

The ring's slot size depends on the cameras, known at the first frame: until then messages go
through an ordinary `multiprocessing` queue, and the receiver switches to the ring when told.
"""

from __future__ import annotations

import pickle
import queue
import struct
from dataclasses import dataclass
from multiprocessing import shared_memory
from typing import Any

import numpy as np

META_BYTES = 16 * 1024  # a frame's message (everything but its images) at most
HEADER = struct.Struct("<IB")  # payload length, whether images follow in the slot
IMAGES_AT = -(-(HEADER.size + META_BYTES) // 64) * 64  # where a slot's images begin (64-byte aligned)
Layout = tuple[tuple[tuple[str, tuple[int, ...], str, int], ...], int]  # ((camera, shape, dtype, offset)...), bytes


def layout_of(images: dict[str, np.ndarray]) -> Layout:
    """Where each camera lies in a slot's image area (64-byte aligned), and the area's size."""
    entries, offset = [], 0
    for name, image in images.items():
        entries.append((name, tuple(image.shape), image.dtype.str, offset))
        offset += -(-image.nbytes // 64) * 64
    return tuple(entries), offset


def slot_bytes(layout: Layout) -> int:
    """A slot's size: its header, room for the message, then the cameras."""
    return IMAGES_AT + layout[1]


@dataclass
class _Opened:
    """Sent through the queue: from here on, read the ring."""

    name: str
    layout: Layout
    slots: int


class _Ring:
    """The shared memory and, per slot, views of its header, payload area and cameras."""

    def __init__(self, shm: shared_memory.SharedMemory, layout: Layout, slots: int) -> None:
        self.shm, self.layout, self.slots = shm, layout, slots
        self.slot_bytes = slot_bytes(layout)
        self.views = [
            [
                np.ndarray(shape, dtype, buffer=shm.buf, offset=s * self.slot_bytes + IMAGES_AT + offset)
                for _, shape, dtype, offset in layout[0]
            ]
            for s in range(slots)
        ]

    def close(self) -> None:
        self.views = []  # (views hold the buffer: SharedMemory.close refuses while they live)
        self.shm.close()


class RingSender:
    """The sending side; `receiver()` is what the child process is given."""

    def __init__(self, ctx: Any, max_frames: int, control_slots: int = 16) -> None:
        """At most `max_frames` frames in flight; `control_slots` more for other messages, so a start,
        an event or an end still goes through while frames are being dropped."""
        self.max_frames, self.slots = max_frames, max_frames + control_slots
        self._queue = ctx.Queue()
        self._sem = ctx.Semaphore(0)
        self._counts = ctx.RawArray("q", 2)  # sent (written here only), taken (written by the receiver only)
        self._ring: _Ring | None = None

    def receiver(self) -> RingReceiver:
        return RingReceiver(self._queue, self._sem, self._counts)

    @property
    def in_flight(self) -> int:
        return self._counts[0] - self._counts[1]

    def send(self, message: Any) -> bool:
        """A message without images; False when the ring is full."""
        if self._ring is None:
            self._queue.put(message)
            return True
        return self.in_flight < self.slots and self._write(pickle.dumps(message, protocol=5), None)

    def send_frame(self, message: Any, images: dict[str, np.ndarray]) -> bool:
        """A message and its cameras; False when `max_frames` are in flight, or the cameras are not
        the shape the ring was made for."""
        if self.in_flight >= self.max_frames:
            return False
        layout = layout_of(images)
        if self._ring is None:
            name = self._open(layout)
            self._queue.put(_Opened(name, layout, self.slots))
        assert self._ring is not None
        if layout != self._ring.layout:
            return False
        return self._write(pickle.dumps(message, protocol=5), images)

    def _open(self, layout: Layout) -> str:
        shm = shared_memory.SharedMemory(create=True, size=slot_bytes(layout) * self.slots)
        self._ring = _Ring(shm, layout, self.slots)
        return shm.name

    def _write(self, payload: bytes, images: dict[str, np.ndarray] | None) -> bool:
        ring = self._ring
        assert ring is not None
        room = META_BYTES if images is not None else ring.slot_bytes - HEADER.size
        if len(payload) > room:
            return False
        slot = self._counts[0] % ring.slots
        base = slot * ring.slot_bytes
        HEADER.pack_into(ring.shm.buf, base, len(payload), images is not None)
        ring.shm.buf[base + HEADER.size : base + HEADER.size + len(payload)] = payload
        if images is not None:
            for view, image in zip(ring.views[slot], images.values(), strict=True):
                np.copyto(view, image)
        self._counts[0] += 1
        self._sem.release()
        return True

    def close(self, receiver_alive: bool) -> None:
        """Free the ring; with the receiver gone, do not wait at exit to send what is queued."""
        if not receiver_alive:
            self._queue.cancel_join_thread()
        if self._ring is not None:
            self._ring.close()
            self._ring.shm.unlink()
            self._ring = None


class RingReceiver:
    """The receiving side, in the child process."""

    def __init__(self, q: Any, sem: Any, counts: Any) -> None:
        self._queue, self._sem, self._counts = q, sem, counts
        self._ring: _Ring | None = None

    def get(self, timeout: float) -> tuple[Any, dict[str, np.ndarray] | None]:
        """The next message and its cameras (copied out: the slot is free again once this returns);
        `queue.Empty` after `timeout` seconds without one."""
        while self._ring is None:
            item = self._queue.get(timeout=timeout)
            if not isinstance(item, _Opened):
                return item, None
            self._ring = _Ring(shared_memory.SharedMemory(name=item.name), item.layout, item.slots)
        if not self._sem.acquire(timeout=timeout):
            raise queue.Empty
        ring = self._ring
        slot = self._counts[1] % ring.slots
        base = slot * ring.slot_bytes
        length, has_images = HEADER.unpack_from(ring.shm.buf, base)
        message = pickle.loads(bytes(ring.shm.buf[base + HEADER.size : base + HEADER.size + length]))
        images = None
        if has_images:
            images = {name: view.copy() for (name, *_), view in zip(ring.layout[0], ring.views[slot], strict=True)}
        self._counts[1] += 1
        return message, images

    def close(self) -> None:
        if self._ring is not None:
            self._ring.close()
            self._ring = None
