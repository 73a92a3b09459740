"""Process-wide memory settings for the core's own processes (the `intercmdm` command, the worker).

glibc only; everywhere else these are no-ops. A library user's own process is left alone: nothing
here runs on import.

- `single_malloc_arena()`: one malloc arena for every thread. glibc gives each thread that allocates
  while another holds the heap lock an arena of its own (up to 8 per core), and freed memory in one
  arena is not reused by another; with torch's intra-op threads that kept 17 MiB more resident in a
  long Base take on a 2-core CPU (docs/ENGINE.md, "Peak RSS"), at the same speed. Call it first thing,
  before any other thread exists.
- `return_freed_memory()`: `malloc_trim(0)`, handing freed heap pages back to the OS (glibc keeps them
  otherwise). The engine calls it after replacing the model's weights (Base: +32 MB RSS without it,
  +2 MB with it) and at every segment start, for the last segment's cache (7 MiB off the peak of a
  3840-frame Base take).
"""
from __future__ import annotations

_M_ARENA_MAX = -8          # mallopt's parameter number in glibc's malloc.h


def _libc():
    import ctypes
    try:
        return ctypes.CDLL("libc.so.6")
    except OSError:
        return None


def single_malloc_arena() -> bool:
    """mallopt(M_ARENA_MAX, 1); True where it took effect."""
    libc = _libc()
    try:
        return bool(libc is not None and libc.mallopt(_M_ARENA_MAX, 1) == 1)
    except AttributeError:
        return False


def return_freed_memory() -> None:
    """malloc_trim(0) where glibc is present."""
    libc = _libc()
    try:
        if libc is not None:
            libc.malloc_trim(0)
    except AttributeError:
        pass
