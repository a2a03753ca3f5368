"""What a benchmark result records about where it ran, and how it is written."""

from __future__ import annotations

import contextlib
import json
import os
import platform
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import scipy
import torch
import warp


def format_columns(cases: list[dict[str, Any]], columns: tuple[tuple[str, str, str], ...]) -> str:
    """Result cases as an aligned text table; ``columns`` are (key, title, format) triples."""
    header = [title for _, title, _ in columns]
    rows = [[fmt.format(case[key]) for key, _, fmt in columns] for case in cases]
    widths = [max(len(row[i]) for row in [header, *rows]) for i in range(len(header))]
    lines = ["  ".join(cell.rjust(width) for cell, width in zip(row, widths)) for row in [header, *rows]]
    lines.insert(1, "  ".join("-" * width for width in widths))
    return "\n".join(lines)


def write_json(path: str | os.PathLike, result: dict[str, Any]) -> None:
    """Write a result as indented JSON, creating parent folders."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")


@contextlib.contextmanager
def thread_limit(threads: int | None) -> Iterator[None]:
    """Run the body with ``threads`` threads in torch and in every BLAS/OpenMP library loaded
    (threadpoolctl: SciPy's and cvxopt's OpenBLAS, whose CHOLMOD calls it); ``None`` changes
    nothing."""
    if threads is None:
        yield
        return
    from threadpoolctl import threadpool_limits

    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        with threadpool_limits(limits=threads):
            yield
    finally:
        torch.set_num_threads(before)


def thread_info() -> dict[str, Any]:
    """The threads in use now: torch's intra-op threads and each loaded BLAS/OpenMP library's."""
    from threadpoolctl import threadpool_info

    import cvxopt.cholmod  # noqa: F401  (its OpenBLAS, CHOLMOD's, is then loaded and listed)

    return {
        "torch": torch.get_num_threads(),
        "libraries": [
            {"library": Path(info["filepath"]).name, "api": info["internal_api"], "threads": info["num_threads"]}
            for info in threadpool_info()
        ],
    }


def machine_info() -> dict[str, Any]:
    """Platform, processor, CPU count, the threads in use and the load when measured.

    The load average is recorded because other processes on a small machine distort the
    timings badly: with torch's default of one intra-op thread per core, a single competing
    busy process slowed a 289-vertex step 5× on 2 cores.
    """
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or _cpu_model_name(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "threads": thread_info(),
        "load_average_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
    }


def _cpu_model_name() -> str:
    """The CPU model from ``/proc/cpuinfo`` (Linux), else ``platform.machine()``."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as stream:
            for line in stream:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.machine()


def library_versions() -> dict[str, str]:
    """Versions of Python and the numerical libraries."""
    return {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "warp": warp.__version__,
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "cvxopt": _version("cvxopt"),
    }


def _version(package: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(package)
    except PackageNotFoundError:
        return "not installed"
