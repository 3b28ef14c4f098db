"""Allocator settings for processes that move big messages (a KITTI point cloud is 14.5 MB).

glibc serves allocations above its mmap threshold (128 KiB at start, raised dynamically up to
32 MiB) with fresh ``mmap`` pages and returns them with ``munmap``, and gives the top of the heap
back to the system beyond its trim threshold. A graph that takes, copies and publishes several
10-20 MB buffers per frame then pays page faults for every one of them each frame (measured with
``perf`` on ``mvg-ros run`` of KITTI with ``stereo_node``: ~15 % of the samples in the page-fault
path). :func:`keep_big_buffers` raises both thresholds so freed big buffers are reused:
``mvg-ros bench graph`` measured the recorder's takes 13 -> 8 ms and the cloud's publish 6 -> 4.5 ms
per frame. Memory that was in use stays with the process (at most ``trim_bytes`` of it free).
"""

from __future__ import annotations

import ctypes
import os
import sys

__all__ = ['keep_big_buffers']

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_USER_SETTINGS = ('MALLOC_MMAP_THRESHOLD_', 'MALLOC_TRIM_THRESHOLD_', 'GLIBC_TUNABLES')
_done: list[bool] = []


def keep_big_buffers(mmap_bytes: int = 64 << 20, trim_bytes: int = 256 << 20) -> bool:
    """Set glibc's mmap and trim thresholds (once per process); False where not done.

    Not done off Linux/glibc, or when the user set the allocator's environment variables.
    """
    if _done:
        return _done[0]
    ok = False
    if sys.platform.startswith('linux') and not any(k in os.environ for k in _USER_SETTINGS):
        try:
            mallopt = ctypes.CDLL(None).mallopt
        except (OSError, AttributeError):
            mallopt = None
        if mallopt is not None:
            ok = bool(mallopt(_M_MMAP_THRESHOLD, mmap_bytes)) and bool(mallopt(_M_TRIM_THRESHOLD, trim_bytes))
    _done.append(ok)
    return ok
