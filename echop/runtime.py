"""Process-wide settings that make the CPU paths faster without changing a number they compute.

glibc's ``malloc`` serves every block above its mmap threshold (at most 32 MiB) with a fresh ``mmap`` and
hands it back to the kernel on ``free``. PyTorch's CPU tensors come from ``malloc``, so each large activation
of every pass (the paper backbone's layer1 outputs are 90 MiB) is page-faulted in and zeroed by the kernel
again. :func:`keep_freed_memory` keeps freed blocks in the heap for reuse instead, the effect of the
jemalloc/tcmalloc preload that PyTorch's CPU performance guide recommends, with glibc's own allocator; the
process then keeps its peak memory until it exits. ``benchmarks.bench_model`` measures it against glibc's
defaults in separate processes (page faults, system time and seconds per paper-preset forward and training
step); docs/performance.md has the numbers.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import platform

M_TRIM_THRESHOLD, M_MMAP_MAX = -1, -4  # mallopt parameters (glibc's malloc.h)


def keep_freed_memory() -> bool:
    """Large blocks come from the heap and stay there once freed (no mmap'd blocks; the heap's top is never
    trimmed), so the next pass reuses pages that are already mapped. Returns False, and changes nothing, off
    glibc (macOS, musl), whose allocators do not unmap each large block this way."""
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    return libc.mallopt(M_MMAP_MAX, 0) == 1 and libc.mallopt(M_TRIM_THRESHOLD, 2**31 - 1) == 1
