"""Fixed blocks of a long location array, processed on a thread pool (NumPy releases the GIL in
its element-wise loops and in bincount), and the cache-sized chunks inside each block."""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor

__all__ = ["CHUNK", "BLOCK", "block_ranges", "map_blocks"]

#: Locations per chunk of the element-wise passes: their temporaries stay in cache, which on
#: a 2-core machine makes a pass over 10^7 values several times cheaper than one big pass.
CHUNK = 1 << 16

#: Locations per parallel block. The blocks are fixed, whatever the thread count, and partial
#: sums are added in block order, so results do not depend on the number of cores.
BLOCK = 1 << 20


def _threads() -> int:
    """Worker threads: ``DRUMJAX_THREADS`` when set, else the usable cores (at most 8)."""
    env = os.environ.get("DRUMJAX_THREADS", "").strip()
    if env.isdigit() and int(env) > 0:
        return int(env)
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:
        n = os.cpu_count() or 1
    return max(1, min(n, 8))


_POOL: dict = {}
_LOCAL = threading.local()


def _pool(n_threads: int) -> ThreadPoolExecutor:
    # A forked child inherits the pool object but not its threads: one pool per process.
    key = (os.getpid(), n_threads)
    if key not in _POOL:
        _POOL.clear()
        _POOL[key] = ThreadPoolExecutor(n_threads, thread_name_prefix="drumjax-blocks")
    return _POOL[key]


def block_ranges(n: int) -> list:
    """The fixed blocks [a, b) covering range(n)."""
    return [(a, min(a + BLOCK, n)) for a in range(0, n, BLOCK)]


def map_blocks(fn, n: int) -> list:
    """``fn(a, b)`` for the fixed blocks [a, b) covering range(n), on a thread pool; results
    in block order. Inside a worker (a nested call) the blocks run serially."""
    blocks = block_ranges(n)
    threads = _threads()
    if len(blocks) <= 1 or threads == 1 or getattr(_LOCAL, "inside", False):
        return [fn(a, b) for a, b in blocks]

    def run(ab):
        _LOCAL.inside = True
        try:
            return fn(*ab)
        finally:
            _LOCAL.inside = False

    return list(_pool(threads).map(run, blocks))
