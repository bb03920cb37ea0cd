"""What every benchmark writes besides its numbers: the machine and the day, and the JSON file that
``benchmarks.perf_page`` turns into docs/performance.md's tables (``runs/bench/<name>.json`` by default)."""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from pathlib import Path

RESULTS = Path("runs/bench")


def host() -> dict:
    """The CPU's model name and flags of note, its cores, torch's version and the day."""
    import torch

    cpu = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else ""
    name = next((line.split(":", 1)[1].strip() for line in cpu.splitlines() if line.startswith("model name")),
                platform.processor())
    flags = set(next((line.split(":", 1)[1].split() for line in cpu.splitlines() if line.startswith("flags")), []))
    return {"cpu": name, "cores": os.cpu_count(), "avx512f": "avx512f" in flags, "avx512_bf16": "avx512_bf16" in flags,
            "amx": "amx_tile" in flags, "torch": torch.__version__, "date": time.strftime("%Y-%m-%d")}


def save(result: dict, name: str, path: str | None = None, argv: list[str] | None = None) -> Path:
    """``result`` with the host and the command line, as JSON at ``path`` (default ``runs/bench/<name>.json``)."""
    out = Path(path) if path else RESULTS / f"{name}.json"
    args = sys.argv[1:] if argv is None else argv
    full = {"host": host(), "command": " ".join([f"python -m benchmarks.bench_{name}", *args])} | result
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(full, indent=1))
    print(f"written: {out}", file=sys.stderr)
    return out
