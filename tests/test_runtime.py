import platform
import resource
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from echop.runtime import keep_freed_memory

pytestmark = pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="mallopt is glibc's")


def faults_of_a_second_large_tensor(mib: int = 64) -> int:
    """Minor page faults while a tensor larger than glibc's 32 MiB mmap ceiling is allocated and written,
    right after one of the same size was allocated, written and freed."""
    torch.empty(mib * 2**18).fill_(1.0)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    torch.empty(mib * 2**18).fill_(1.0)
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before


def test_kept_freed_memory_serves_the_next_large_tensor_without_page_faults():
    code = ("from tests.test_runtime import faults_of_a_second_large_tensor as f; "
            "print(min(f() for _ in range(3)))")  # a process with glibc's defaults
    fresh = int(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                               cwd=Path(__file__).parents[1]).stdout)
    assert keep_freed_memory()
    kept = min(faults_of_a_second_large_tensor() for _ in range(6))  # the heap settles within a few rounds
    assert fresh > 0, "with glibc's defaults a freed 64 MiB block goes back to the kernel every time"
    assert kept * 10 <= fresh, (kept, fresh)
