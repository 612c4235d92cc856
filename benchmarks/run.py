"""``make bench``: run every benchmark module and print its figures (Markdown tables)."""

from __future__ import annotations

import importlib
import os
import platform
import sys
import time

import torch

from tools.cli import quiet_libraries

MODULES = ("bench_generation", "bench_training", "bench_eval", "bench_tracking")


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, torch {torch.__version__}"


def main(argv: list[str] | None = None) -> int:
    quiet_libraries()
    names = (argv if argv is not None else sys.argv[1:]) or MODULES
    print(f"# cilm benchmarks\n\nmachine: {machine()}\n")
    for name in names:
        started = time.perf_counter()
        print(f"## {name}\n")
        importlib.import_module(f"benchmarks.{name}").main([])
        print(f"\n({name} took {time.perf_counter() - started:.0f} s)\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
