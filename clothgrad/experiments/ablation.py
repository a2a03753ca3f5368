"""Backward-pass ablation (paper §4.1, Table 1): the QR gradient of the impact-zone QPs against
the dense KKT baseline.

For each resolution the built-in ``pyramid`` scene (the original work's crumpled cloth in an
upside-down pyramid) takes ``steps`` steps from its crumpled state; the loss ``mean |x|`` of the
last positions is backpropagated once. Every zone QP's backward call is recorded (solution,
problem data, incoming gradient) and then timed in both modes on exactly that data, both calling
LAPACK directly with no input checks: ``kkt`` solves the full (n + m) × (n + m) system of the
paper's eq. 13 with LU (``gesv``), ``qr`` does the paper's pivoted QR (``geqp3``) of the kept
constraints. Matrix sizes are n + m (kkt) and the number of kept independent
constraints (qr). The two modes' results are compared on every QP, and the whole backward is run
once per mode to compare the gradients of the loss with respect to the start positions (at 64²
that gradient is ill-conditioned already without collisions, max/median entry ~1e7, so round-off
differences of the QPs show up amplified there).

Per QP the gradients with respect to the target x̃ and the weights W are unique and must agree.
Those with respect to the individual rows of G and h are unique only when the active constraints
are linearly independent. The large crumpled zones are not: in one measured 32² step a zone had
1073 active impacts of rank 1009 (48 of them repeating another row exactly). There the
multipliers along the dependent rows can be split in many ways; the QR method moves the dependent
multipliers onto an independent subset (paper §3.4.2), the dense KKT solve takes another split, so
per-row G, h gradients differ (2.7e-2 relative at 32²) while every combination the rows enter the
loss through — the gradient of the loss — agrees to round-off. Both are reported separately.
"""

from __future__ import annotations

import dataclasses
import os
import statistics
import sys
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import scipy.sparse as sp

from clothgrad import Simulator, State, load_scene
from clothgrad.benchmarks.environment import format_columns, library_versions, machine_info, write_json
from clothgrad.response import ADJOINTS, RecordedBackward, record_backwards
from clothgrad.response.qp import DENSE_ENTRY_LIMIT

PAPER_TABLE_1 = {
    16: {"kkt_size": "599 ± 76", "kkt_runtime": "0.33 ± 0.13", "qr_size": "66 ± 26", "qr_runtime": "0.013 ± 0.0019", "speedup_size": 8.9, "speedup_runtime": 25},
    32: {"kkt_size": "1326 ± 23", "kkt_runtime": "1.2 ± 0.10", "qr_size": "97 ± 24", "qr_runtime": "0.011 ± 0.0023", "speedup_size": 13, "speedup_runtime": 112},
    64: {"kkt_size": "2024 ± 274", "kkt_runtime": "4.6 ± 0.33", "qr_size": "242 ± 47", "qr_runtime": "0.072 ± 0.011", "speedup_size": 8.3, "speedup_runtime": 64},
}
"""The paper's Table 1 (matrix size, seconds per QP backward), for printing beside ours."""

_COLUMNS = (
    ("resolution", "res", "{}"),
    ("num_qps", "QPs", "{}"),
    ("kkt_size", "kkt size", "{}"),
    ("kkt_runtime", "kkt runtime [s]", "{}"),
    ("qr_size", "qr size", "{}"),
    ("qr_runtime", "qr runtime [s]", "{}"),
    ("speedup_size", "speedup size", "{:.1f}"),
    ("speedup_runtime", "speedup runtime", "{:.1f}"),
)


def run_ablation(
    resolutions: Sequence[int] = (16, 32, 64),
    *,
    steps: int = 1,
    repeats: int = 3,
    repulsion: bool = True,
    dialect: str = "diffsim",
    json_path: str | os.PathLike | None = None,
    plot_path: str | os.PathLike | None = None,
    command: str | None = None,
) -> dict[str, Any]:
    """Run the ablation and return (and optionally save) its results.

    Args:
        resolutions: Pyramid cloth resolutions (8, 16, 32 or 64).
        steps: Steps simulated before the loss (>= 1).
        repeats: Timings per QP and mode; the fastest counts (the others are disturbed by the
            machine, not by the method).
        repulsion: Keep the scene's proximity repulsion and friction. Without them every
            contact is an impact.
        dialect: ``"diffsim"`` (default: the paper's experiment, ``demo_collision.json`` as the
            original loaded it — 1000× stretching, 1e-4× bending — with its conventions) or
            ``"arcsim"`` (the same fabric in SI units).
        json_path: Where to write the JSON result.
        plot_path: Where to write the PNG plot (runtime against matrix size, both modes).
        command: The command line to record (default: ``sys.argv``).

    Returns:
        ``{"cases": [{resolution, num_qps, sparse_kkt_qps (QPs whose KKT system was too large to
        solve densely and was timed with sparse LU), dense_baseline: {num_qps, kkt, qr,
        speedup_size, speedup_runtime} (over the others), per_qp: {kkt_size, qr_size, kkt_s,
        qr_s, kkt_dense} lists, kkt: {matrix_size_mean, matrix_size_std,
        runtime_mean, runtime_std}, qr: {...}, speedup_size, speedup_runtime,
        qp_gradient_difference, rank_deficient_qps, qp_multiplier_split_difference,
        gradient_difference, gradient_max, gradient_median, forward_s,
        backward_s, kkt_backward_s, impacts}, ...], "paper", "steps",
        "repeats", "machine", "versions", "command"}``; runtimes in seconds per QP backward.
    """
    if not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps must be a positive int, got {steps!r}")
    if not isinstance(repeats, int) or repeats < 1:
        raise ValueError(f"repeats must be a positive int, got {repeats!r}")
    cases, samples = [], {}
    for resolution in resolutions:
        case, recorded_sizes = _run_resolution(resolution, steps, repeats, repulsion, dialect)
        cases.append(case)
        samples[resolution] = recorded_sizes
    result = {
        "cases": cases,
        "paper": {str(k): v for k, v in PAPER_TABLE_1.items()},
        "steps": steps,
        "repeats": repeats,
        "repulsion": repulsion,
        "dialect": dialect,
        "machine": machine_info(),
        "versions": library_versions(),
        "command": " ".join(sys.argv) if command is None else command,
    }
    if json_path is not None:
        write_json(json_path, result)
    if plot_path is not None:
        _plot(samples, plot_path)
    return result


def format_table(result: dict[str, Any]) -> str:
    """Our table (mean ± std) followed by the paper's."""
    ours = []
    for case in result["cases"]:
        ours.append({
            "resolution": f"{case['resolution']}x{case['resolution']}",
            "num_qps": case["num_qps"],
            "kkt_size": _mean_std(case["kkt"]["matrix_size_mean"], case["kkt"]["matrix_size_std"], "{:.0f}"),
            "kkt_runtime": _mean_std(case["kkt"]["runtime_mean"], case["kkt"]["runtime_std"], "{:.2g}"),
            "qr_size": _mean_std(case["qr"]["matrix_size_mean"], case["qr"]["matrix_size_std"], "{:.0f}"),
            "qr_runtime": _mean_std(case["qr"]["runtime_mean"], case["qr"]["runtime_std"], "{:.2g}"),
            "speedup_size": case["speedup_size"],
            "speedup_runtime": case["speedup_runtime"],
        })
    paper = [{"resolution": f"{r}x{r}", "num_qps": "-", **{k: v for k, v in row.items()}} for r, row in PAPER_TABLE_1.items()]
    contact = "with repulsion" if result["repulsion"] else "without repulsion (every contact an impact)"
    lines = [f"clothgrad (this machine; {result['dialect']} dialect; {result['steps']} step(s), {contact}):", format_columns(ours, _COLUMNS), "", "paper (Liang et al. 2019, Table 1):",
             format_columns(paper, _COLUMNS)]
    for case in result["cases"]:
        lines.append(
            f"{case['resolution']}x{case['resolution']}: {case['impacts']} impacts; "
            f"{case['sparse_kkt_qps']} of {case['num_qps']} QPs too large for the dense KKT baseline (timed with sparse LU; "
            f"over the {case['dense_baseline']['num_qps']} dense ones the speedups are "
            f"{case['dense_baseline']['speedup_size']:.1f} / {case['dense_baseline']['speedup_runtime']:.1f}); "
            f"forward {case['forward_s']:.2f} s, "
            f"backward {case['backward_s']:.2f} s (qr) / {case['kkt_backward_s']:.2f} s (kkt); "
            f"per QP the two modes' unique gradients differ by at most {case['qp_gradient_difference']:.1e} (relative); "
            f"{case['rank_deficient_qps']} QPs have dependent active constraints, whose per-row G, h gradients "
            f"depend on the multipliers' split (differ by {case['qp_multiplier_split_difference']:.1e}); "
            f"∂L/∂x0 by {case['gradient_difference']:.1e} of its largest entry ({case['gradient_max']:.2g}; "
            f"median {case['gradient_median']:.2g})"
        )
    return "\n".join(lines)


def _run_resolution(
    resolution: int, steps: int, repeats: int, repulsion: bool, dialect: str
) -> tuple[dict[str, Any], dict[str, list]]:
    scene = load_scene("pyramid", resolution=resolution, dialect=dialect)
    if not repulsion:
        scene = dataclasses.replace(scene, disable=scene.disable | {"proximity"})
    gradients, timings = {}, {}
    for mode in ("qr", "kkt"):
        sim = Simulator(scene, collision_backward=mode, initial_intersections="warn")
        state = sim.initial_state()
        x0 = state.x.clone().requires_grad_(True)
        clock = time.perf_counter()
        xs = sim.rollout(steps, state=State(x=x0, v=state.v))
        loss = xs[-1].abs().mean()
        forward = time.perf_counter() - clock
        with record_backwards() as calls:
            clock = time.perf_counter()
            loss.backward()
            timings[mode] = (forward, time.perf_counter() - clock)
        gradients[mode] = x0.grad
        if mode == "qr":
            recorded, impacts = calls, sum(sim.stats()["impacts"])
    kkt_sizes, qr_sizes, kkt_times, qr_times, dense_flags = [], [], [], [], []
    unique_differences, split_differences = [], []
    for call in recorded:
        baseline, dense = _dense_baseline(call)
        dense_flags.append(dense)
        kkt, kkt_time = _timed(ADJOINTS["kkt"], baseline, repeats)
        qr, qr_time = _timed(ADJOINTS["qr"], call, repeats)
        kkt = _on_pattern(kkt, call.problem[2])
        kkt_sizes.append(kkt.system_size)
        qr_sizes.append(qr.system_size)
        kkt_times.append(kkt_time)
        qr_times.append(qr_time)
        independent = qr.system_size == int(call.sol.active.sum())
        unique = ("x_tilde", "w_diag", "G", "h") if independent else ("x_tilde", "w_diag")
        unique_differences.append(_relative_difference(qr, kkt, unique))
        if not independent:
            split_differences.append(_relative_difference(qr, kkt, ("G", "h")))
    scale = float(gradients["qr"].abs().max())
    difference = float((gradients["qr"] - gradients["kkt"]).abs().max()) / scale if scale > 0 else 0.0
    forward, backward = timings["qr"]
    kkt_summary, qr_summary = _summary(kkt_sizes, kkt_times), _summary(qr_sizes, qr_times)
    dense_rows = [k for k, dense in enumerate(dense_flags) if dense]
    dense_kkt = _summary([kkt_sizes[k] for k in dense_rows], [kkt_times[k] for k in dense_rows])
    dense_qr = _summary([qr_sizes[k] for k in dense_rows], [qr_times[k] for k in dense_rows])
    case = {
        "resolution": resolution,
        "num_qps": len(recorded),
        "sparse_kkt_qps": len(dense_flags) - len(dense_rows),
        "dense_baseline": {
            "num_qps": len(dense_rows), "kkt": dense_kkt, "qr": dense_qr,
            "speedup_size": _ratio(dense_kkt["matrix_size_mean"], dense_qr["matrix_size_mean"]),
            "speedup_runtime": _ratio(dense_kkt["runtime_mean"], dense_qr["runtime_mean"]),
        },
        "per_qp": {"kkt_size": kkt_sizes, "qr_size": qr_sizes, "kkt_s": kkt_times, "qr_s": qr_times,
                   "kkt_dense": dense_flags},
        "impacts": impacts,
        "kkt": kkt_summary,
        "qr": qr_summary,
        "speedup_size": _ratio(kkt_summary["matrix_size_mean"], qr_summary["matrix_size_mean"]),
        "speedup_runtime": _ratio(kkt_summary["runtime_mean"], qr_summary["runtime_mean"]),
        "qp_gradient_difference": max(unique_differences, default=0.0),
        "rank_deficient_qps": len(split_differences),
        "qp_multiplier_split_difference": max(split_differences, default=0.0),
        "gradient_difference": difference,
        "gradient_max": scale,
        "gradient_median": float(gradients["qr"].abs().median()),
        "forward_s": forward,
        "backward_s": backward,
        "kkt_backward_s": timings["kkt"][1],
    }
    return case, {"kkt_size": kkt_sizes, "kkt_time": kkt_times, "qr_size": qr_sizes, "qr_time": qr_times}


def _dense_baseline(call: RecordedBackward) -> tuple[RecordedBackward, bool]:
    """The call with a dense ``G`` for the paper's baseline (eq. 13 solved densely, as OptNet
    does) where its (n + m)² matrix fits the dense budget; a zone solved sparsely beyond that
    keeps its sparse G, whose KKT system is then solved by sparse LU (a stronger baseline)."""
    x_tilde, w, G, h = call.problem
    if not sp.issparse(G):
        return call, True
    if (G.shape[0] + G.shape[1]) ** 2 > DENSE_ENTRY_LIMIT:
        return call, False
    return dataclasses.replace(call, problem=(x_tilde, w, G.toarray(), h)), True


def _on_pattern(result, G):
    """A backward result whose G gradient is read at a sparse ``G``'s nonzeros (so that a dense
    baseline compares with the sparse QR result)."""
    if not sp.issparse(G) or sp.issparse(result.G):
        return result
    G = G.tocsr()
    rows = np.repeat(np.arange(G.shape[0]), np.diff(G.indptr))
    values = np.asarray(result.G)[rows, G.indices]
    return dataclasses.replace(result, G=sp.csr_matrix((values, G.indices, G.indptr), shape=G.shape))


def _timed(backward, call: RecordedBackward, repeats: int):
    best = float("inf")
    for _ in range(repeats):
        clock = time.perf_counter()
        result = backward(call.sol, *call.problem, call.grad_z)
        best = min(best, time.perf_counter() - clock)
    return result, best


def _relative_difference(a, b, names: tuple[str, ...]) -> float:
    """Largest difference of two backward results' gradients ``names`` (of x̃, G, h, w_diag),
    relative to the largest entry of any of the four in either result (entries that vanish in
    exact arithmetic carry only round-off)."""
    fields = ("x_tilde", "G", "h", "w_diag")

    def values(result, name):
        # a sparse zone's G gradient is a SciPy matrix on G's pattern, the same in both modes
        value = getattr(result, name)
        return value.data if sp.issparse(value) else value

    scale = max(float(np.abs(values(r, name)).max(initial=0.0)) for r in (a, b) for name in fields)
    if scale == 0:
        return 0.0
    return max(float(np.abs(values(a, name) - values(b, name)).max(initial=0.0)) for name in names) / scale


def _summary(sizes: list[int], times: list[float]) -> dict[str, float]:
    def std(values):
        return statistics.pstdev(values) if values else 0.0

    return {
        "matrix_size_mean": float(np.mean(sizes)) if sizes else 0.0,
        "matrix_size_std": float(std(sizes)),
        "runtime_mean": float(np.mean(times)) if times else 0.0,
        "runtime_std": float(std(times)),
    }


def _ratio(a: float, b: float) -> float:
    return float(a / b) if b > 0 else float("nan")


def _mean_std(mean: float, std: float, fmt: str) -> str:
    return f"{fmt.format(mean)} ± {fmt.format(std)}"


def _plot(samples: dict[int, dict[str, list]], path: str | os.PathLike) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(figsize=(6, 4.5))
    markers = dict(zip(sorted(samples), "os^D"))
    for resolution, sample in sorted(samples.items()):
        marker = markers[resolution]
        axes.scatter(sample["kkt_size"], sample["kkt_time"], marker=marker, color="tab:red", s=14, alpha=0.7,
                     label=f"kkt {resolution}x{resolution}")
        axes.scatter(np.maximum(sample["qr_size"], 1), sample["qr_time"], marker=marker, color="tab:blue", s=14,
                     alpha=0.7, label=f"qr {resolution}x{resolution}")
    axes.set_xscale("log")
    axes.set_yscale("log")
    axes.set_xlabel("matrix size (kkt: n + m; qr: kept constraints)")
    axes.set_ylabel("backward time per QP [s]")
    axes.set_title("Impact-zone QP backward: QR (paper) vs dense KKT")
    axes.legend(fontsize=7)
    figure.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    figure.savefig(path, dpi=120)
    plt.close(figure)
