"""Memory benchmark: heap bytes of a recorded rollout and its backward, with and without checkpointing.

For each (T, K) case a rollout of T steps of the built-in ``wind`` scene records for backward
(``params.density`` requires grad; K = ``checkpoint_every``, ``None``: no checkpointing), then the
loss ``Σ x_T²`` is backpropagated. Memory is the C heap in use (glibc's ``mallinfo2``: the bytes
malloc has handed out and not got back, small blocks and mmapped ones; torch's CPU tensors, NumPy
arrays and the sparse factorizations all live there), measured against the heap before the
rollout: ``held_bytes`` after the forward (what the graph keeps), ``peak_bytes`` the largest
value sampled after every step (recomputed ones included) and after backward. Unlike the resident
set size it does not count memory that was freed but kept by the process.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import gc
import os
import sys
import time
from collections.abc import Iterator, Sequence
from typing import Any

import clothgrad.simulator as simulator_module
from clothgrad import Simulator, load_scene
from clothgrad.benchmarks.environment import format_columns, library_versions, machine_info, write_json

_TABLE_COLUMNS = (
    ("steps", "T", "{}"),
    ("checkpoint_every", "K", "{}"),
    ("held_mib", "held [MiB]", "{:.1f}"),
    ("peak_mib", "peak [MiB]", "{:.1f}"),
    ("forward_s", "forward [s]", "{:.2f}"),
    ("backward_s", "backward [s]", "{:.2f}"),
)


class _MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in (
        "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost",
    )]


def _mallinfo2():
    try:
        function = ctypes.CDLL(ctypes.util.find_library("c")).mallinfo2
    except (OSError, AttributeError, TypeError):
        return None
    function.restype = _MallInfo2
    return function


_MALLINFO2 = _mallinfo2()
HEAP_COUNTED = _MALLINFO2 is not None
"""Whether this C library reports its heap (glibc 2.33 or later)."""


def heap_bytes() -> int:
    """Bytes of the C heap in use now (``mallinfo2``: small blocks plus mmapped ones).

    Raises:
        RuntimeError: Where the C library has no ``mallinfo2`` (``HEAP_COUNTED`` is False).
    """
    if _MALLINFO2 is None:
        raise RuntimeError("heap_bytes needs glibc's mallinfo2 (glibc >= 2.33)")
    info = _MALLINFO2()
    return info.uordblks + info.hblkhd


@contextlib.contextmanager
def _sampling_steps(samples: list[int]) -> Iterator[None]:
    """Append ``heap_bytes()`` to ``samples`` after every simulator step while active."""
    step = simulator_module.Simulator._step

    def sampled(self, *args, **kwargs):
        result = step(self, *args, **kwargs)
        samples.append(heap_bytes())
        return result

    simulator_module.Simulator._step = sampled
    try:
        yield
    finally:
        simulator_module.Simulator._step = step


def rollout_memory(sim: Simulator, steps: int, checkpoint_every: int | None) -> dict[str, Any]:
    """Heap growth of one recorded rollout and its backward (see the module docstring).

    Returns:
        ``{steps, checkpoint_every, held_bytes, peak_bytes, held_mib, peak_mib, forward_s,
        backward_s}``.
    """
    gc.collect()
    base = heap_bytes()
    samples: list[int] = []
    params = sim.params
    params.density.requires_grad_(True)
    with _sampling_steps(samples):
        clock = time.perf_counter()
        xs = sim.rollout(steps, params=params, checkpoint_every=checkpoint_every)
        loss = xs[-1].square().sum()
        forward_s = time.perf_counter() - clock
        held = heap_bytes() - base
        clock = time.perf_counter()
        loss.backward()
        backward_s = time.perf_counter() - clock
        samples.append(heap_bytes())
    peak = max(samples + [held + base]) - base
    del xs, loss
    gc.collect()
    return {
        "steps": steps,
        "checkpoint_every": checkpoint_every,
        "held_bytes": held,
        "peak_bytes": peak,
        "held_mib": held / 2**20,
        "peak_mib": peak / 2**20,
        "forward_s": forward_s,
        "backward_s": backward_s,
    }


def run_memory_benchmark(
    cases: Sequence[tuple[int, int | None]] = ((100, None), (100, 10), (100, 20), (400, 10), (400, 20), (700, 10), (700, 20)),
    *,
    json_path: str | os.PathLike | None = None,
    command: str | None = None,
) -> dict[str, Any]:
    """Heap memory of recorded ``wind`` rollouts, one case per ``(T, K)`` (K ``None``: not
    checkpointed), in one simulator after a warm-up rollout.

    Returns:
        ``{"cases": [rollout_memory(...), ...], "scene", "machine", "versions", "command"}``.
    """
    sim = Simulator(load_scene("wind"))
    rollout_memory(sim, 20, None)  # kernels loaded, solver analysed, factor pool filled
    rollout_memory(sim, 20, 10)
    result = {
        "cases": [rollout_memory(sim, steps, every) for steps, every in cases],
        "scene": "wind",
        "machine": machine_info(),
        "versions": library_versions(),
        "command": " ".join(sys.argv) if command is None else command,
    }
    if json_path is not None:
        write_json(json_path, result)
    return result


def format_memory_table(result: dict[str, Any]) -> str:
    """The cases of a :func:`run_memory_benchmark` result as an aligned text table."""
    cases = [{**case, "checkpoint_every": case["checkpoint_every"] or "-"} for case in result["cases"]]
    return format_columns(cases, _TABLE_COLUMNS)
