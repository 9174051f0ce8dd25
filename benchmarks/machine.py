"""One line naming the machine a benchmark ran on (CPU model, cores, threads), printed above its
tables: absolute seconds differ up to 2x between machines of one class; ratios in one run do not."""

from __future__ import annotations

import os
import platform
from pathlib import Path


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo (Linux), else `platform.processor()`, else "unknown CPU"."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def describe() -> str:
    """e.g. "machine: AMD EPYC, 2 logical cores, torch 2 threads, Linux 6.1"."""
    parts = [f"machine: {cpu_model()}", f"{os.cpu_count()} logical cores"]
    try:
        import torch

        parts.append(f"torch {torch.get_num_threads()} threads")
    except ImportError:
        pass
    parts.append(f"{platform.system()} {platform.release().split('-')[0]}")
    return ", ".join(parts)
