"""Time forward steps of the 64² pyramid as `clothgrad bench collisions` does, and count the
edge–triangle crossings of every state with the tests' independent checker (outside the timing).

    OMP_NUM_THREADS=1 python benchmarks/pyramid_intersections.py DIALECT STEPS OUT.json

Run from the repository root (or with PYTHONPATH pointing at another checkout's package, to time
that code: the JSON's ``code`` says which ran).
"""
import json, os, statistics, sys, time, warnings
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests", "collision"))
import torch
from intersections import intersections
import clothgrad
from clothgrad.benchmarks.collisions import _simulator
from clothgrad.benchmarks.environment import machine_info, library_versions

dialect, steps, out = sys.argv[1], int(sys.argv[2]), sys.argv[3]
torch.set_num_threads(1)
sim = _simulator(64, dialect)
state = sim.initial_state()
sim.rollout(0)
durations, crossings, loads = [], [], []
import numpy as np
from intersections import edge_triangle_crossings, _edges

def _grouped(points, edges, faces, skip_shared):
    """The tests' checker on size groups of faces and edges (one huge element makes its single
    search radius cover the whole mesh): the same pairs, found group by group."""
    tri = points[faces]
    face_radius = np.linalg.norm(tri - tri.mean(axis=1)[:, None], axis=2).max(axis=1)
    edge_length = np.linalg.norm(points[edges[:, 0]] - points[edges[:, 1]], axis=1)
    def bins(size):
        level = np.floor(np.log2(np.maximum(size, 1e-12) / max(size.min(), 1e-12))).astype(int)
        return [np.flatnonzero(level == b) for b in np.unique(level)]
    total = 0
    for face_group in bins(face_radius):
        for edge_group in bins(edge_length):
            total += len(edge_triangle_crossings(points, edges[edge_group], faces[face_group], skip_shared=skip_shared))
    return total

def count(x, k):
    cloth_x, cloth_faces = x.numpy().astype(float), sim.faces.numpy()
    obstacle_x, obstacle_faces = sim.obstacle_vertices(k).numpy().astype(float), sim.obstacle_faces.numpy()
    points = np.concatenate([cloth_x, obstacle_x])
    shifted = obstacle_faces + len(cloth_x)
    return {
        "self": _grouped(cloth_x, _edges(cloth_faces), cloth_faces, True),
        "cloth_edge_obstacle": _grouped(points, _edges(cloth_faces), shifted, False),
        "obstacle_edge_cloth": _grouped(points, _edges(shifted), cloth_faces, False),
    }
crossings.append(count(state.x.detach(), 0))
with torch.no_grad(), warnings.catch_warnings():
    warnings.simplefilter("ignore")
    for k in range(steps):
        loads.append(os.getloadavg()[0])
        clock = time.perf_counter()
        state = sim.step(state)
        durations.append(time.perf_counter() - clock)
        crossings.append(count(state.x.detach(), k + 1))
        s = sim.stats()
        print(f"step {k}: {durations[-1]:.2f} s qp {s['qp_seconds'][-1]:.2f} det {s['detection_seconds'][-1]:.2f} "
              f"passes {s['zone_iterations'][-1]} zones {s['zones'][-1]} crossings {crossings[-1]} load {loads[-1]:.2f}", flush=True)
stats = sim.stats()
mean = statistics.fmean
sizes = [size for sizes in stats["qp_sizes"] for size in sizes]
solvers = [solver for step_solvers in stats["qp_solvers"] for solver in step_solvers]
result = {
    "code": os.path.dirname(os.path.dirname(clothgrad.__file__)),
    "resolution": 64, "dialect": dialect, "steps": steps, "vertices": sim.num_vertices,
    "step_s_mean": mean(durations), "step_s_max": max(durations), "step_s": durations,
    "physics_s_mean": mean(stats["physics_seconds"]), "detection_s_mean": mean(stats["detection_seconds"]),
    "qp_s_mean": mean(stats["qp_seconds"]), "qp_s": stats["qp_seconds"], "detection_s": stats["detection_seconds"],
    "impacts_mean": mean(stats["impacts"]), "zones_mean": mean(stats["zones"]),
    "zone_iterations_mean": mean(stats["zone_iterations"]), "qp_count": len(sizes),
    "sparse_qps": solvers.count("sparse"), "largest_qp": list(max(sizes, key=lambda s: s[0] * s[1])) if sizes else None,
    "fallback_steps": sum(1 for uses in stats["fallbacks"] if uses), "fallbacks": [u for u in stats["fallbacks"] if u],
    "rigid_zones": stats.get("rigid_zones"),
    "intersections_per_state": crossings,
    "load_average_1min_per_step": loads,
    "machine": machine_info(), "versions": library_versions(),
    "command": f"OMP_NUM_THREADS=1 python benchmarks/pyramid_intersections.py {dialect} {steps} {out}",
}
json.dump(result, open(out, "w"), indent=1)
print(json.dumps({k: result[k] for k in ("step_s_mean", "qp_s_mean", "detection_s_mean", "fallback_steps", "qp_count", "sparse_qps", "largest_qp")}))
