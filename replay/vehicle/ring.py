"""A lock-free ring of fixed-size slots in shared memory: one producer, one consumer,
two processes (the ride's control thread and the log writer, :mod:`replay.vehicle.recorder`).

Layout of the shared file (a ``memfd`` on Linux, passed to the writer by descriptor):
one 64-byte control line holding ``tail`` — the consumer's count of slots released so
far, an aligned 8-byte word — then ``slots`` slots of :data:`SLOT_BYTES`.  An *entry* is
one record in consecutive slots: a 16-byte entry header (``seq``, ``crc``, ``length``,
``span``) and the record's ``length`` bytes.  ``seq`` is the absolute number of the
entry's first slot plus one (so zeroed memory never reads as an entry), ``span`` the
slots it takes, ``crc`` the CRC-32 of ``length``, ``span`` and the record.  An entry never
wraps around the end of the ring: one that would is preceded by a padding entry (length
0) that fills the slots up to the end.  The producer keeps the absolute ``head`` (slots
written) to itself; slots ``tail … head-1`` hold entries not yet taken.

The producer (:meth:`SlotRing.claim`, then packs the record into :attr:`SlotRing.buffer`
at the offset it got, then :meth:`SlotRing.publish`; or nothing, to abandon it) never blocks, never makes a system
call and allocates nothing per record beyond the small objects of a Python call: the
memory is allocated and its pages mapped (``MAP_POPULATE``) when the ring is made.
``claim`` refuses (returns -1) an entry that would leave fewer than ``keep_free`` slots
free: the caller's way of keeping room for records that matter more.

Why it is safe without locks or memory barriers (Python has none):

* Producer → consumer (the records).  The consumer takes the entry at ``tail`` only if
  its ``seq`` is ``tail + 1`` *and* the CRC-32 of the bytes it copied out matches.  The
  producer writes the record, then ``length``/``span``, then ``seq`` and ``crc`` last.
  Whatever order another core sees those stores in (program order on x86-64's total store
  order; any order on weaker CPUs such as AArch64), an entry seen before all of its bytes
  are visible fails the CRC (or the ``seq`` test) and the consumer simply looks again at
  its next poll.  An old entry of an earlier lap carries another ``seq``; payload bytes
  of an earlier multi-slot entry that happen to read as ``seq`` fail the CRC (2⁻³² odds).
* Consumer → producer (the free space).  ``tail`` is written only by the consumer, through
  ctypes as one aligned 8-byte store (single-copy atomic on x86-64 and AArch64), and
  only after it has copied the entry out and checked it — a store that depends on those
  loads through the CRC test, which no CPU makes visible before them.  The producer
  reuses slots only below the ``tail`` it has read, so it never overwrites an entry the
  consumer is still copying; a stale ``tail`` only understates the free space.  A value
  outside ``[last tail read, head]`` (which an atomic store cannot produce) is ignored.
"""

from __future__ import annotations

import ctypes
import mmap
import os
import struct
import tempfile
import zlib

#: bytes per slot: a cycle record (464 B + the 16-byte entry header) takes 4, a truth record 1
SLOT_BYTES = 128
_CONTROL_BYTES = 64  # the tail, alone in its cache line
_ENTRY = struct.Struct("<QIHH")  # seq, crc, length, span
_SEQ_CRC = struct.Struct("<QI")
_LENGTH_SPAN = struct.Struct("<HH")
_CRC_FROM = 12  # the CRC covers length, span and the record
_ENTRY_BYTES = _ENTRY.size
#: the largest record an entry holds [bytes]
MAX_RECORD = 0xFFFF


def slots_for(length: int) -> int:
    """Slots an entry of a ``length``-byte record takes [1]."""
    return (_ENTRY_BYTES + length + SLOT_BYTES - 1) // SLOT_BYTES


def _shared_file(size: int) -> int:
    """A descriptor of ``size`` bytes of anonymous shared memory (not inherited across exec
    unless passed on purpose)."""
    if hasattr(os, "memfd_create"):
        fd = os.memfd_create("htv-recorder-ring", os.MFD_CLOEXEC)
    else:  # not Linux: an unlinked temporary file
        with tempfile.TemporaryFile() as f:
            fd = os.dup(f.fileno())
    try:
        os.ftruncate(fd, size)
    except OSError:
        os.close(fd)
        raise
    return fd


class SlotRing:
    """The ring (module docstring) over the shared file ``fd`` of ``slots`` slots; one
    side of it — the producer's or the consumer's; both ends map the same file.  Use
    :meth:`create` for a new one."""

    def __init__(self, fd: int, slots: int) -> None:
        if slots < 2:
            raise ValueError(f"a slot ring needs at least 2 slots, got {slots}")
        self.fd = fd
        self.slots = slots
        size = _CONTROL_BYTES + slots * SLOT_BYTES
        flags = mmap.MAP_SHARED | getattr(mmap, "MAP_POPULATE", 0)  # every page mapped now, not per record
        self._map = mmap.mmap(fd, size, flags=flags)
        #: the shared memory: records go at the offsets :meth:`claim` gives
        self.buffer = memoryview(self._map)
        self._tail = ctypes.c_uint64.from_buffer(self._map, 0)
        self.head = self.tail = 0   # head: the producer's own; tail: as last read / written here
        self._entry = self._end = self._span = 0  # the entry being written: offset, end, slots
        #: the most slots in use at once that the producer saw [1]
        self.peak = 0

    @classmethod
    def create(cls, slots: int) -> "SlotRing":
        """A new ring of ``slots`` slots in new shared memory (its descriptor :attr:`fd`)."""
        return cls(_shared_file(_CONTROL_BYTES + slots * SLOT_BYTES), slots)

    @property
    def nbytes(self) -> int:
        """Capacity of the slots [bytes]."""
        return self.slots * SLOT_BYTES

    # -- the producer ------------------------------------------------------------------
    def free_slots(self) -> int:
        """Slots free now, as far as the producer knows [1]."""
        return self.slots - (self.head - self._read_tail())

    def _read_tail(self) -> int:
        """The consumer's tail, as last seen (a value it cannot have stored is ignored)."""
        tail = self._tail.value
        if self.tail <= tail <= self.head:
            self.tail = tail
        return self.tail

    def claim(self, length: int, keep_free: int = 0) -> int:
        """Room for a ``length``-byte record, leaving at least ``keep_free`` slots free: the
        offset in :attr:`buffer` to write it at, then :meth:`publish` it; -1 when there is
        no such room (nothing changes then)."""
        span = slots_for(length)
        head, slots = self.head, self.slots
        start = head % slots
        pad = slots - start if start + span > slots else 0
        used = head - self._read_tail() + pad + span
        if used + keep_free > slots or length > MAX_RECORD:
            return -1
        if used > self.peak:
            self.peak = used
        if pad:  # fill the slots up to the end; the entry starts at slot 0
            self._stage(start * SLOT_BYTES + _CONTROL_BYTES, 0, pad)
            self.publish()
            start = 0
        return self._stage(start * SLOT_BYTES + _CONTROL_BYTES, length, span)

    def _stage(self, at: int, length: int, span: int) -> int:
        """Begin the entry at byte ``at``: its length and span; the offset of its record."""
        _LENGTH_SPAN.pack_into(self.buffer, at + _CRC_FROM, length, span)
        self._entry, self._end, self._span = at, at + _ENTRY_BYTES + length, span
        return at + _ENTRY_BYTES

    def publish(self) -> None:
        """Hand the consumer the record written at the last claim's offset: its CRC, then
        its ``seq`` make it visible."""
        at = self._entry
        _SEQ_CRC.pack_into(self.buffer, at, self.head + 1, zlib.crc32(self.buffer[at + _CRC_FROM:self._end]))
        self.head += self._span

    # -- the consumer ------------------------------------------------------------------
    def take(self) -> bytes | None:
        """The next record (a copy), its slots released; None when none is complete.
        Padding entries are skipped."""
        while True:
            at = (self.tail % self.slots) * SLOT_BYTES + _CONTROL_BYTES
            seq, crc, length, span = _ENTRY.unpack_from(self.buffer, at)
            if seq != self.tail + 1 or not 0 < span <= self.slots - self.tail % self.slots \
                    or _ENTRY_BYTES + length > span * SLOT_BYTES:
                return None
            entry = self.buffer[at + _CRC_FROM:at + _ENTRY_BYTES + length].tobytes()
            if zlib.crc32(entry) != crc or _LENGTH_SPAN.unpack_from(entry) != (length, span):
                return None  # still being written (or not yet all visible here): look again later
            self.tail += span
            self._tail.value = self.tail  # the slots are free: only after the copy was checked
            if length:
                return entry[_ENTRY_BYTES - _CRC_FROM:]

    def pending(self) -> bool:
        """An entry has begun at the tail that :meth:`take` cannot take (its producer died
        writing it, once nothing writes any more)."""
        at = (self.tail % self.slots) * SLOT_BYTES + _CONTROL_BYTES
        return _ENTRY.unpack_from(self.buffer, at)[0] == self.tail + 1

    def close(self) -> None:
        """Unmap the ring and close its descriptor (idempotent)."""
        if self._map.closed:
            return
        del self._tail   # ctypes' view of the map must go before the map can close
        self.buffer.release()
        self._map.close()
        try:
            os.close(self.fd)
        except OSError:
            pass
