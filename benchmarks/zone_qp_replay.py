"""Capture the sparse zone QPs of chosen steps of the 64² pyramid, then replay them alone.

A change to the interior-point method (``clothgrad.response.sparse_qp``) is judged in seconds on
the replayed problems instead of minutes of rollouts (where it also changes the trajectory, so
later steps meet other QPs):

    OMP_NUM_THREADS=1 python benchmarks/zone_qp_replay.py capture diffsim 2,4 qps.pkl
    OMP_NUM_THREADS=1 python benchmarks/zone_qp_replay.py replay qps.pkl [OUT.json]

``capture`` runs the steps up to the last one given and keeps, for each sparse zone QP of the
given steps, its problem (x̃, w, G, h), the guess the impact-zone loop passed and the impacts'
identities (``Impacts.keys``: which rows of consecutive passes are the same impact). ``replay``
solves each again with ``solve_sparse_zone_qp`` and prints and writes its size, iterations,
time and relative KKT residual, and the totals. Run from the repository root (or with
PYTHONPATH pointing at another checkout's package, to time that code).
"""
import json
import pickle
import sys
import time
import warnings

import numpy as np
import scipy.sparse as sp
import torch

import clothgrad.response.impact_zones as impact_zones
from clothgrad.benchmarks.collisions import _simulator
from clothgrad.benchmarks.environment import library_versions, machine_info
from clothgrad.response.sparse_qp import solve_sparse_zone_qp


def capture(dialect: str, steps: list[int], path: str) -> None:
    problems: dict[int, list] = {step: [] for step in steps}
    current = {"step": -1, "keys": None}
    zone_constraints, sparse_zone_qp = impact_zones.zone_constraints, impact_zones.sparse_zone_qp

    def constraints_of(impacts, *args, **kwargs):
        current["keys"] = impacts.keys()
        return zone_constraints(impacts, *args, **kwargs)

    def recorded_qp(target, constraints, w, **kwargs):
        if current["step"] in problems:
            m, n = constraints.shape
            indptr = np.searchsorted(constraints.rows.numpy(), np.arange(m + 1))
            values = constraints.values.detach().double().numpy()
            G = sp.csr_matrix((values, constraints.columns.numpy(), indptr), shape=(m, n))
            problems[current["step"]].append({
                "x_tilde": target.detach().numpy().copy(), "w": w.detach().numpy().copy(), "G": G,
                "h": constraints.h.detach().double().numpy().copy(), "guess": kwargs["guess"].detach().numpy().copy(),
                "keys": list(current["keys"]),
            })
        return sparse_zone_qp(target, constraints, w, **kwargs)

    impact_zones.zone_constraints, impact_zones.sparse_zone_qp = constraints_of, recorded_qp
    sim = _simulator(64, dialect)
    state = sim.initial_state()
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for step in range(max(steps) + 1):
            current["step"] = step
            state = sim.step(state)
    with open(path, "wb") as file:
        pickle.dump({"dialect": dialect, "problems": problems}, file)
    print({step: len(qps) for step, qps in problems.items()}, "sparse QPs written to", path)


def replay(path: str, out: str | None) -> None:
    with open(path, "rb") as file:
        captured = pickle.load(file)
    rows, iterations, seconds = [], 0, 0.0
    for step, qps in captured["problems"].items():
        for qp in qps:
            clock = time.perf_counter()
            solution = solve_sparse_zone_qp(qp["x_tilde"], qp["w"], qp["G"], qp["h"], guess=qp["guess"])
            elapsed = time.perf_counter() - clock
            m, n = qp["G"].shape
            rows.append({"step": step, "n": n, "m": m, "iterations": solution.iterations, "seconds": elapsed,
                         "kkt_residual": solution.kkt_residual})
            iterations, seconds = iterations + solution.iterations, seconds + elapsed
            print(f"step {step}  n {n:6d}  m {m:6d}  iterations {solution.iterations:3d}  {elapsed:6.3f} s  "
                  f"residual {solution.kkt_residual:.1e}")
    print(f"{len(rows)} QPs: {iterations} iterations, {seconds:.2f} s")
    if out is not None:
        with open(out, "w") as file:
            json.dump({"dialect": captured["dialect"], "qps": rows, "iterations": iterations, "seconds": seconds,
                       "machine": machine_info(), "versions": library_versions(), "command": " ".join(sys.argv)},
                      file, indent=1)


if __name__ == "__main__":
    if sys.argv[1] == "capture":
        capture(sys.argv[2], [int(s) for s in sys.argv[3].split(",")], sys.argv[4])
    elif sys.argv[1] == "replay":
        replay(sys.argv[2], sys.argv[3] if len(sys.argv) > 3 else None)
    else:
        sys.exit(f"usage: {sys.argv[0]} capture DIALECT STEPS OUT.pkl | replay IN.pkl [OUT.json]")
