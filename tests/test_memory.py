"""node.memory: malloc_trim returns freed heap pages; the Trimmer's rate limit."""

from __future__ import annotations

import pytest
from remmerg.node.memory import Trimmer, malloc_trim, rss_mib

glibc = pytest.mark.skipif(malloc_trim() is None, reason="the C library has no malloc_trim")


@glibc
def test_malloc_trim_returns_the_pages_of_freed_heap_chunks() -> None:
    # 64 KiB blocks sit below glibc's mmap threshold: they are heap chunks, and
    # keeping every 16th one pinned stops the heap from shrinking at its top
    blocks = [bytearray(b"x" * 65536) for _ in range(2048)]  # 128 MiB, pages touched
    kept = blocks[::16]
    del blocks
    before = rss_mib()
    assert before is not None
    assert malloc_trim() is True
    after = rss_mib()
    assert after is not None
    assert before - after > 64, (before, after)  # most of the 120 MiB freed
    assert all(b[:1] == b"x" and len(b) == 65536 for b in kept)  # live blocks intact


@glibc
def test_trimmer_trims_once_per_pause_after_the_idle_time() -> None:
    now = [100.0]
    t = Trimmer(2.0, clock=lambda: now[0])
    assert t.enabled
    assert t.maybe() is False  # nothing ran yet: nothing to give back
    t.busy()
    now[0] += 1.0
    assert t.maybe() is False  # the next iteration may come: keep the pages
    t.busy()  # it came
    now[0] += 1.9
    assert t.maybe() is False
    now[0] += 0.2
    assert t.maybe() is True  # 2 s without an iteration
    now[0] += 10.0
    assert t.maybe() is False  # once per pause
    t.busy()
    now[0] += 2.0
    assert t.maybe() is True
    assert t.trims == 2 and t.seconds >= 0.0 and t.cpu_seconds >= 0.0
    s = t.stats()
    assert s["trims"] == 2 and s["malloc_trim"] is True and s["rss_mib"] > 0


def test_a_zero_idle_time_never_trims() -> None:
    t = Trimmer(0)
    assert not t.enabled
    t.busy()
    assert [t.maybe() for _ in range(3)] == [False] * 3
    assert t.trims == 0
