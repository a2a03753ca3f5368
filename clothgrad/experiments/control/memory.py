"""Memory and time of one full motion-control sample: a 700-step rollout and its backward pass.

Run as ``python -m clothgrad.experiments.control.memory --checkpoint-every 100 --json PATH``; run
one measurement per process, since the peak resident set size (``ru_maxrss``) never goes down.
The rollout is the open-loop one with the corner forces stored in ``--controls`` (a Table 3
result JSON; default: the gravity-compensating start), a tensor schedule, or the FC policy at its
initialization (``--policy``), a callable one (the simulator checkpoints the two differently).
Reported, as :mod:`clothgrad.benchmarks.memory` measures them: the C heap the recorded graph
holds after the forward pass and the heap's peak, sampled after every step (recomputed ones
included) and after backward, both against the heap before the rollout; and the process's peak
resident set size (which also counts memory freed but kept by the allocator).
"""

from __future__ import annotations

import argparse
import gc
import json
import resource
import sys
import time
from pathlib import Path

import torch

from clothgrad.benchmarks.environment import library_versions, machine_info, write_json
from clothgrad.benchmarks.memory import _sampling_steps, heap_bytes
from clothgrad.experiments.control.fc_policy import make_policy
from clothgrad.experiments.control.open_loop import hover_controls
from clothgrad.experiments.control.task import BasketTask, TaskSettings


def resident_mib() -> float:
    """The process's current resident set size [MiB] (Linux ``/proc/self/status``)."""
    with open("/proc/self/status", encoding="utf-8") as stream:
        for line in stream:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError("VmRSS not found in /proc/self/status")


def peak_resident_mib() -> float:
    """The process's peak resident set size so far [MiB] (``ru_maxrss``, KiB on Linux)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def measure_sample(settings: TaskSettings, *, controls: torch.Tensor | None = None, policy: bool = False) -> dict:
    """Run one rollout with its backward pass and return its memory [MiB] and times [s]."""
    task = BasketTask(settings)
    if policy:
        net = make_policy(task)
        leaves = list(net.parameters())
        run = lambda: task.rollout_closed_loop(lambda step, state: net(net.observe(state.x, state.v)))  # noqa: E731
    else:
        start = hover_controls(task) if controls is None else controls
        leaves = [start.detach().clone().requires_grad_(True)]
        run = lambda: task.rollout_open_loop(leaves[0])  # noqa: E731
    # warm-up: kernels loaded, solver analysed, factor pool filled (as clothgrad.benchmarks.memory)
    warm_up = torch.zeros(20, task.sim.num_vertices, 3, dtype=task.target.dtype, requires_grad=True)
    task.sim.rollout(20, forces=warm_up, checkpoint_every=settings.checkpoint_every).sum().backward()
    gc.collect()
    base, samples = heap_bytes(), []
    before = resident_mib()
    with _sampling_steps(samples):
        clock = time.perf_counter()
        positions = run()
        forward_s = time.perf_counter() - clock
        held = heap_bytes() - base
        loss = task.loss(positions)
        clock = time.perf_counter()
        gradients = torch.autograd.grad(loss, leaves)
        backward_s = time.perf_counter() - clock
        samples.append(heap_bytes())
    peak = max(samples) - base
    mib = 2**20
    return {
        "checkpoint_every": settings.checkpoint_every, "horizon_steps": settings.horizon_steps,
        "rollout": "fc_policy" if policy else "open_loop", "error": task.error(positions),
        "gradient_norm": float(torch.cat([g.reshape(-1) for g in gradients]).norm()),
        "held_mib": held / mib, "peak_mib": max(peak, held) / mib,
        "rss_before_mib": before, "peak_rss_mib": peak_resident_mib(),
        "forward_s": forward_s, "backward_s": backward_s,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint-every", type=int, default=None, help="segment length (default: none)")
    parser.add_argument("--horizon", type=int, default=700, help="rollout steps (default: 700)")
    parser.add_argument("--controls", type=Path, default=None, help="a control_ours JSON whose best controls to use")
    parser.add_argument("--policy", action="store_true", help="the FC policy in the loop instead of open-loop forces")
    parser.add_argument("--json", type=Path, default=None, help="append the measurement to this JSON list")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    settings = TaskSettings(horizon_steps=args.horizon, checkpoint_every=args.checkpoint_every)
    controls = None
    if args.controls is not None:
        stored = json.loads(args.controls.read_text())["results"]["ours"]["controls"]
        controls = torch.tensor(stored, dtype=torch.float64)
    row = measure_sample(settings, controls=controls, policy=args.policy)
    row.update(command=" ".join(sys.argv), machine=machine_info(), versions=library_versions())
    print(json.dumps({k: v for k, v in row.items() if k not in ("machine", "versions")}, indent=1))
    if args.json is not None:
        rows = json.loads(args.json.read_text()) if args.json.exists() else []
        write_json(args.json, [*rows, row])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
