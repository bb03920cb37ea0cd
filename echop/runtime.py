"""Process-wide settings that make the CPU paths faster without changing a number they compute.

glibc's ``malloc`` serves every block above its mmap threshold (at most 32 MiB) with a fresh ``mmap`` and
hands it back to the kernel on ``free``. PyTorch's CPU tensors come from ``malloc``, so each large activation
of every forward pass (the paper backbone's layer1 outputs are 94 MiB) is page-faulted in and zeroed by the
kernel again: 150-220 k page faults and 0.5-0.7 s of system CPU time per paper-preset forward on this
project's 2-core machine, 1.4 M faults with grid_sample attention (``benchmarks.bench_model`` counts them). :func:`keep_freed_memory` keeps freed blocks in the
heap for reuse instead, the effect of the jemalloc/tcmalloc preload that PyTorch's CPU performance guide
recommends, with glibc's own allocator. The process then keeps its peak memory until it exits.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import platform

# mallopt parameters (glibc's malloc.h). glibc starts at a 128 KiB mmap threshold and raises it to the size of
# each mmap'd block freed, up to 32 MiB on 64-bit systems, with the trim threshold at twice it: GLIBC_DEFAULTS
# is where that rule settles once blocks of 32 MiB or more have been freed (any paper-preset pass).
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD, M_MMAP_MAX = -1, -3, -4
GLIBC_DEFAULTS = {M_MMAP_THRESHOLD: 32 * 2**20, M_TRIM_THRESHOLD: 64 * 2**20, M_MMAP_MAX: 65536}
KEEP = {M_MMAP_MAX: 0, M_TRIM_THRESHOLD: 2**31 - 1}  # no mmap'd blocks; never trim the heap's top


def keep_freed_memory(enable: bool = True) -> bool:
    """``enable``: large blocks come from the heap and stay there once freed, so the next pass reuses pages
    that are already mapped. ``enable=False`` sets glibc's default behaviour again, as its dynamic thresholds
    settle (``GLIBC_DEFAULTS``; they stay fixed from then on). Returns False, and changes nothing,
    off glibc (macOS, musl), whose allocators do not unmap per block this way."""
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    settings = KEEP if enable else GLIBC_DEFAULTS
    return all(libc.mallopt(param, value) == 1 for param, value in settings.items())
