"""The ``clothgrad`` command line: run scenes, the paper's experiments and benchmarks.

Each subcommand is a pair of functions: ``_add_<name>`` declares its arguments on a subparser
and sets ``run`` to ``_run_<name>``, which does the work and returns the exit code. Input
errors (unknown scene, bad scene file, bad option) print one line to stderr and exit with
code 2; a simulation blow-up exits with code 1.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

# torch, Warp and the simulator load inside the commands that use them: `--help` and input
# errors come back without them
from clothgrad.errors import SimulationError
from clothgrad.scene import load_scene, scene_names

if TYPE_CHECKING:
    import torch

    from clothgrad import Scene, Simulator

_MAX_DEFAULT_STEPS = 200
_STEPS_WITHOUT_END_TIME = 50


class _InputError(Exception):
    """A problem with the user's input, reported as one line and exit code 2."""


def main(argv: Sequence[str] | None = None) -> int:
    """Runs the command line.

    Args:
        argv: Arguments after the program name (default: ``sys.argv[1:]``).

    Returns:
        Exit code 0 on success (``SystemExit`` is raised for errors: code 2 for bad input,
        1 for a failed simulation).
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = _build_parser()
    args = parser.parse_args(argv)
    args.command_line = shlex.join(["clothgrad", *argv])
    try:
        return args.run(args)
    except _InputError as error:
        parser.exit(2, f"clothgrad: error: {error}\n")
    except SimulationError as error:
        parser.exit(1, f"clothgrad: {error}\n")


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="clothgrad", description="Differentiable cloth simulation: run scenes, experiments and benchmarks."
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_simulate(commands)
    experiment = commands.add_parser("experiment", help="run one of the paper's experiments")
    experiments = experiment.add_subparsers(dest="experiment", required=True, metavar="EXPERIMENT")
    _add_experiment_ablation(experiments)
    _add_experiment_control(experiments)
    _add_experiment_fidelity(experiments)
    _add_experiment_material(experiments)
    bench = commands.add_parser("bench", help="run a benchmark")
    benchmarks = bench.add_subparsers(dest="benchmark", required=True, metavar="BENCHMARK")
    _add_bench_physics(benchmarks)
    _add_bench_collisions(benchmarks)
    _add_bench_memory(benchmarks)
    return parser


# ------------------------------------------------------------------------------- simulate
def _add_simulate(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser(
        "simulate",
        help="run a scene and write frames, a PNG strip, an MP4 and a summary",
        description="Run a scene; write DIR/frames/frame_*.obj|ply, DIR/strip.png, "
        "DIR/video.mp4 and DIR/summary.json.",
    )
    parser.add_argument(
        "scene", metavar="SCENE",
        help=f"a built-in scene ({', '.join(scene_names())}) or a JSON scene file",
    )
    parser.add_argument(
        "--steps", type=_positive_int, default=None,
        help=f"number of steps (default: the scene's duration, at most {_MAX_DEFAULT_STEPS}; "
        f"{_STEPS_WITHOUT_END_TIME} without one)",
    )
    parser.add_argument(
        "--out", type=Path, default=None, help="output folder (default: ./out/SCENE)"
    )
    parser.add_argument("--resolution", type=int, default=None, help="cloth resolution (pyramid)")
    parser.add_argument("--material", default=None, help="a built-in material name or file")
    parser.add_argument("--dialect", choices=("arcsim", "diffsim"), default=None)
    parser.add_argument("--format", choices=("obj", "ply"), default="obj", help="frame files")
    parser.add_argument("--no-video", action="store_true", help="do not write video.mp4")
    parser.add_argument("--float32", action="store_true", help="simulate in float32")
    parser.set_defaults(run=_run_simulate)


def _run_simulate(args: argparse.Namespace) -> int:
    scene = _load_scene(args)
    import torch

    from clothgrad import Simulator
    from clothgrad.viz import render_strip, render_video, write_frames

    try:
        sim = Simulator(
            scene,
            dtype=torch.float32 if args.float32 else torch.float64,
            # e.g. the original 64 × 64 pyramid state: show it, with a warning (the API raises)
            initial_intersections="warn",
        )
    except ValueError as error:
        raise _InputError(str(error)) from None
    steps = args.steps if args.steps is not None else _default_steps(scene)
    out = args.out if args.out is not None else Path("out") / scene.name
    out.mkdir(parents=True, exist_ok=True)

    start = time.perf_counter()
    positions = _simulate(sim, steps)
    wall_time_s = time.perf_counter() - start

    faces = sim.faces
    saved = _saved_steps(steps, scene.frame_steps)
    frames = positions[saved]
    # all obstacles as one mesh, posed at every saved step (scripted motion)
    obstacles = (
        [(sim.obstacle_trajectory(steps)[saved], sim.obstacle_faces)] if sim.num_obstacle_vertices else []
    )
    mesh = sim.model.mesh if args.format == "obj" else None
    write_frames(out / "frames", frames, faces, fmt=args.format, mesh=mesh)
    times = [k * sim.dt for k in saved]
    render_strip(out / "strip.png", frames, faces, obstacles=obstacles, title=scene.name, times=times)
    if not args.no_video:
        # one video frame per saved frame (the last one too, if steps is not a multiple of
        # frame_steps): real time plays at 1 / frame_time
        render_video(
            out / "video.mp4", frames, faces, fps=1.0 / scene.frame_time, obstacles=obstacles, times=times
        )
    summary = _summary(scene, sim, positions, steps, wall_time_s)
    summary.update(frame_time=scene.frame_time, saved_steps=saved)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    print(f"{scene.name}: {steps} steps in {wall_time_s:.2f} s; wrote {out}")
    return 0


def _load_scene(args: argparse.Namespace) -> Scene:
    """The scene with the options the user gave; input errors become ``_InputError``."""
    options = {
        name: value
        for name, value in (("resolution", args.resolution), ("material", args.material),
                            ("dialect", args.dialect))
        if value is not None
    }
    try:
        return load_scene(args.scene, **options)
    except (ValueError, TypeError, OSError) as error:
        message = str(error)
        if args.scene not in message:
            message = f"scene {args.scene!r}: {message}"
        raise _InputError(message) from error


def _saved_steps(steps: int, frame_steps: int) -> list[int]:
    """The steps written as frames: every ``frame_steps``-th (the scene's frame time, as ARCSim
    saves them) and the last."""
    saved = list(range(0, steps + 1, frame_steps))
    return saved if saved[-1] == steps else saved + [steps]


def _default_steps(scene: Scene) -> int:
    """The scene's duration in steps, capped; a fixed count for scenes without an end."""
    if scene.end_time == float("inf"):
        return _STEPS_WITHOUT_END_TIME
    return max(1, min(_MAX_DEFAULT_STEPS, round(scene.end_time / scene.dt)))


def _simulate(sim: Simulator, steps: int) -> torch.Tensor:
    """Positions [m], [steps + 1, V, 3], stepping with a progress bar (no autograd graph)."""
    import torch
    from tqdm import tqdm

    state = sim.initial_state()
    positions = [state.x]
    with torch.no_grad():
        for _ in tqdm(range(steps), desc=sim.scene.name, unit="step"):
            state = sim.step(state)
            positions.append(state.x)
    return torch.stack(positions)


def _summary(
    scene: Scene, sim: Simulator, positions: torch.Tensor, steps: int, wall_time_s: float
) -> dict:
    """What ``summary.json`` holds (times in s, lengths in m)."""
    final = positions[-1]
    return {
        "scene": scene.name,
        "steps": steps,
        "dt": sim.dt,
        "vertices": sim.num_vertices,
        "dtype": str(sim.dtype).removeprefix("torch."),
        "wall_time_s": wall_time_s,
        "final_bounding_box": {
            "min": final.min(dim=0).values.tolist(),
            "max": final.max(dim=0).values.tolist(),
        },
    }


# ----------------------------------------------------------------------- experiment ablation
def _add_experiment_ablation(experiments: argparse._SubParsersAction) -> None:
    parser = experiments.add_parser(
        "ablation",
        help="backward-pass ablation, paper Table 1 (QR vs dense KKT gradient of the zone QPs)",
        description="Crumpled cloth in the pyramid: backpropagate mean |x| through a step and time "
        "every impact-zone QP backward with the paper's QR method and with the dense KKT baseline; "
        "print the table beside the paper's, write JSON and a plot.",
    )
    parser.add_argument(
        "--resolutions", type=int, nargs="+", choices=[8, 16, 32, 64], default=None,
        help="pyramid resolutions (default: 16 32 64; --quick: 8)",
    )
    parser.add_argument("--steps", type=_positive_int, default=1, help="steps before the loss (default: 1)")
    parser.add_argument("--repeats", type=_positive_int, default=3, help="timings per QP and mode; the fastest counts")
    parser.add_argument(
        "--repulsion", action=argparse.BooleanOptionalAction, default=True,
        help="keep the scene's proximity repulsion (--no-repulsion: every contact is an impact)",
    )
    parser.add_argument(
        "--dialect", choices=("diffsim", "arcsim"), default="diffsim",
        help="diffsim (default): the paper's run, demo_collision.json as the original loaded it "
        "(1000x stretching, 1e-4x bending); arcsim: the same fabric in SI units",
    )
    parser.add_argument("--quick", action="store_true", help="a seconds-long run: resolution 8, one timing")
    parser.add_argument("--json", type=Path, default=Path("results/ablation.json"), help="result file")
    parser.add_argument("--plot", type=Path, default=None, help="plot file (default: the JSON path with .png)")
    parser.set_defaults(run=_run_experiment_ablation)


def _run_experiment_ablation(args: argparse.Namespace) -> int:
    from clothgrad.experiments.ablation import format_table, run_ablation

    resolutions = args.resolutions or ([8] if args.quick else [16, 32, 64])
    plot = args.plot or args.json.with_suffix(".png")
    result = run_ablation(
        tuple(resolutions), steps=args.steps, repeats=1 if args.quick else args.repeats, repulsion=args.repulsion,
        dialect=args.dialect, json_path=args.json, plot_path=plot, command=args.command_line,
    )
    print(format_table(result))
    print(f"wrote {args.json} and {plot}")
    return 0


# ------------------------------------------------------------------------ experiment control
def _add_experiment_control(experiments: argparse._SubParsersAction) -> None:
    parser = experiments.add_parser(
        "control",
        help="motion control, paper Table 3 (drop the cloth into the basket)",
        description="Basket scene: corner forces by gradient descent through the simulator (ours), an FC "
        "policy trained through it (ours_fc), the point-mass baseline and PPO (stable-baselines3); print "
        "the table beside the paper's, write JSON, a plot of error against samples and an MP4 of the best rollout.",
    )
    parser.add_argument(
        "--methods", nargs="+", choices=["ours", "ours_fc", "point_mass", "ppo"], default=None,
        help="methods to run (default: all four)",
    )
    parser.add_argument(
        "--budget", type=_positive_int, default=None,
        help="samples for every selected method: rollouts for ours / ours_fc, environment steps for ppo "
        "(default: 50 / 100 / 10000; --quick: 2 / 2 / 20)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the FC policy and PPO (default: 0)")
    parser.add_argument("--quick", action="store_true", help="a seconds-long run: 0.6 s horizon, tiny budgets")
    parser.add_argument("--json", type=Path, default=Path("results/control.json"), help="result file")
    parser.add_argument("--plots", type=Path, default=None, help="folder of the plot, named as the JSON with .png (default: the JSON's)")
    parser.add_argument("--video", type=Path, default=None, help="folder of the MP4 (default: the JSON's)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.set_defaults(run=_run_experiment_control)


def _run_experiment_control(args: argparse.Namespace) -> int:
    from clothgrad.experiments.control import METHODS, QUICK_BUDGETS, QUICK_SETTINGS, TaskSettings, format_table, run_control

    methods = tuple(args.methods or METHODS)
    budgets = dict(QUICK_BUDGETS) if args.quick else {}
    if args.budget is not None:
        budgets.update({method: args.budget for method in methods})
    plot = (args.plots or args.json.parent) / args.json.with_suffix(".png").name
    result = run_control(
        methods, settings=QUICK_SETTINGS if args.quick else TaskSettings(), budgets=budgets, seed=args.seed,
        json_path=args.json, plot_path=plot, video_dir=args.video or args.json.parent,
        command=args.command_line, progress=not args.no_progress,
    )
    print(format_table(result))
    print(f"wrote {args.json}, {plot}" + (f" and {result['video']}" if "video" in result else ""))
    return 0


# ---------------------------------------------------------------------- experiment fidelity
def _add_experiment_fidelity(experiments: argparse._SubParsersAction) -> None:
    parser = experiments.add_parser(
        "fidelity",
        help="compare a scene's simulation with an observed trajectory (paper eq. 23 per frame)",
        description="Simulate SCENE from the observed frame 0 and print the simulation error "
        "(mean vertex distance / cloth size) of every frame, E(X) over all frames and the first "
        "frame's mean and max distance; write JSON and a plot.",
    )
    parser.add_argument("--scene", required=True, help="a JSON scene file (or a built-in scene)")
    parser.add_argument("--dialect", choices=("arcsim", "diffsim"), default="diffsim",
                        help="the scene file's conventions (default: diffsim, the original simulator)")
    parser.add_argument("--material", default=None, help="a built-in scene's material")
    parser.add_argument("--observed-frames", type=Path, required=True, metavar="DIR",
                        help="folder of 0000_00.obj, 0001_00.obj, ... in the scene's vertex order")
    parser.add_argument("--frames", type=_positive_int, default=None, help="frames to compare (default: all)")
    parser.add_argument("--cloth-size", type=float, default=None,
                        help="L [m] (default: the larger side of the cloth's material space)")
    parser.add_argument("--json", type=Path, default=Path("results/fidelity.json"), help="result file")
    parser.add_argument("--plot", type=Path, default=None, help="plot file (default: the JSON path with .png)")
    parser.set_defaults(run=_run_experiment_fidelity)


def _run_experiment_fidelity(args: argparse.Namespace) -> int:
    from clothgrad.experiments.fidelity import format_report, run_fidelity

    plot = args.plot or args.json.with_suffix(".png")
    try:
        result = run_fidelity(
            args.scene, args.observed_frames, dialect=args.dialect, frames=args.frames, cloth_size=args.cloth_size,
            scene_options={} if args.material is None else {"material": args.material},
            json_path=args.json, plot_path=plot, command=args.command_line,
        )
    except (ValueError, OSError) as error:
        raise _InputError(str(error)) from None
    print(format_report(result))
    print(f"wrote {args.json} and {plot}")
    return 0


# ---------------------------------------------------------------------- experiment material
def _add_experiment_material(experiments: argparse._SubParsersAction) -> None:
    from clothgrad.materials import FABRICS

    parser = experiments.add_parser(
        "material",
        help="material estimation, paper Table 2 (ours vs finite-difference L-BFGS vs the physical baseline)",
        description="Estimate density, stretching and bending of each fabric from the wind scene's "
        "motion (simulated with the true fabric, or read from OBJ frames); print Table 2 beside the "
        "paper's, write JSON and plots.",
    )
    parser.add_argument("--fabrics", nargs="+", choices=FABRICS, default=None,
                        help="true fabrics (default: all 10; --quick: gray-interlock)")
    parser.add_argument("--methods", nargs="+", choices=("baseline", "lbfgs_fd", "ours", "ours_lbfgs", "ours_adam"),
                        default=["ours", "lbfgs_fd", "baseline"],
                        help="the paper's three (default), and ours_lbfgs / ours_adam: L-BFGS / Adam on the "
                        "simulator's gradients")
    parser.add_argument("--dialect", choices=("arcsim", "diffsim"), default="arcsim")
    parser.add_argument("--observed-frames", type=Path, default=None, metavar="DIR",
                        help="read observations from 0000_00.obj, 0001_00.obj, ... (or frame_0000.obj, ...) "
                        "in DIR (one fabric) or DIR/<fabric>/")
    parser.add_argument("--frames-input", type=_positive_int, default=None, help="input frames (default 25; --quick 3)")
    parser.add_argument("--frames-eval", type=_positive_int, default=None, help="evaluated frames (default 50; --quick 6)")
    parser.add_argument("--max-iterations", type=_positive_int, default=None,
                        help="iterations per run, every method (default 150; --quick 6)")
    parser.add_argument("--max-rollouts", type=_positive_int, default=None, help="simulations per run (default: no limit)")
    parser.add_argument("--loss-threshold", type=float, default=None,
                        help="add a frame to the horizon below this loss [m^2] (default 1e-5)")
    parser.add_argument("--workers", type=_positive_int, default=None,
                        help="run the (fabric, method) tasks on a local Ray instance with N CPUs")
    parser.add_argument("--ray-address", default=None, metavar="ADDR", help="run them on this Ray cluster")
    parser.add_argument("--quick", action="store_true", help="a short run: one fabric, 3 input frames, 6 iterations")
    parser.add_argument("--json", type=Path, default=Path("results/material.json"), help="result file")
    parser.add_argument("--plots", type=Path, default=None, metavar="DIR",
                        help="plot folder (default: the JSON path without its suffix, + _plots)")
    parser.set_defaults(run=_run_experiment_material)


def _run_experiment_material(args: argparse.Namespace) -> int:
    from clothgrad.experiments.material import EstimationSettings, format_table, run_material_experiment

    quick = {"frames_input": 3, "frames_eval": 6, "max_iterations": 6} if args.quick else {}
    given = {"frames_input": args.frames_input, "frames_eval": args.frames_eval, "max_iterations": args.max_iterations,
             "max_rollouts": args.max_rollouts, "loss_threshold": args.loss_threshold}
    fabrics = args.fabrics or (["gray-interlock"] if args.quick else None)
    plots = args.plots or args.json.with_name(args.json.stem + "_plots")
    try:
        settings = EstimationSettings(**{**quick, **{k: v for k, v in given.items() if v is not None}})
        result = run_material_experiment(
            **({"fabrics": fabrics} if fabrics else {}), methods=args.methods, dialect=args.dialect, settings=settings,
            observed_frames=args.observed_frames, workers=args.workers,
            ray_address=args.ray_address, json_path=args.json, plots=plots, command=args.command_line,
        )
    except (ValueError, OSError) as error:
        raise _InputError(str(error)) from None
    print(format_table(result))
    print(f"wrote {args.json} and {plots}/")
    return 0


# ---------------------------------------------------------------------------- bench physics
def _add_bench_physics(benchmarks: argparse._SubParsersAction) -> None:
    parser = benchmarks.add_parser(
        "physics",
        help="forward and backward time per step of hanging cloth",
        description="Time forward and forward + backward steps of hanging n × n cloth and of "
        "the 'wind' scene; print a table and write JSON.",
    )
    parser.add_argument(
        "--resolutions", type=_positive_int, nargs="+", default=[16, 32, 64],
        help="cells per side of the hanging sheets (default: 16 32 64)",
    )
    parser.add_argument("--steps", type=_positive_int, default=10, help="steps per measurement")
    parser.add_argument(
        "--json", type=Path, default=Path("results/bench_physics.json"), help="result file"
    )
    parser.add_argument("--float32", action="store_true", help="benchmark float32")
    _add_threads(parser)
    parser.set_defaults(run=_run_bench_physics)


def _run_bench_physics(args: argparse.Namespace) -> int:
    import torch

    from clothgrad.benchmarks import format_table, run_physics_benchmark

    result = run_physics_benchmark(
        tuple(args.resolutions),
        steps=args.steps,
        dtype=torch.float32 if args.float32 else torch.float64,
        threads=args.threads,
        json_path=args.json,
        command=args.command_line,
    )
    print(format_table(result))
    print(f"wrote {args.json}")
    return 0


# ------------------------------------------------------------------------- bench collisions
def _add_bench_collisions(benchmarks: argparse._SubParsersAction) -> None:
    parser = benchmarks.add_parser(
        "collisions",
        help="forward step time with collisions (pyramid scene) and its parts",
        description="Time forward steps of the crumpled cloth in the pyramid: physics, "
        "detection and QP shares, impacts and zones per step; print a table and write JSON.",
    )
    parser.add_argument(
        "--resolutions", type=int, nargs="+", choices=[8, 16, 32, 64], default=[16, 32],
        help="pyramid resolutions (default: 16 32)",
    )
    parser.add_argument("--steps", type=_positive_int, default=3, help="steps per resolution")
    parser.add_argument("--dialect", choices=("arcsim", "diffsim"), default="arcsim", help="scene dialect")
    parser.add_argument("--backward", action="store_true", help="also time the backward of a recorded rollout")
    parser.add_argument(
        "--json", type=Path, default=Path("results/bench_collisions.json"), help="result file"
    )
    _add_threads(parser)
    parser.set_defaults(run=_run_bench_collisions)


def _run_bench_collisions(args: argparse.Namespace) -> int:
    from clothgrad.benchmarks import format_collision_table, run_collision_benchmark

    result = run_collision_benchmark(
        tuple(args.resolutions), steps=args.steps, dialect=args.dialect, backward=args.backward,
        threads=args.threads, json_path=args.json, command=args.command_line,
    )
    print(format_collision_table(result))
    print(f"wrote {args.json}")
    return 0


# ----------------------------------------------------------------------------- bench memory
def _add_bench_memory(benchmarks: argparse._SubParsersAction) -> None:
    parser = benchmarks.add_parser(
        "memory",
        help="heap memory of recorded rollouts with and without checkpointing (wind scene)",
        description="Measure the heap held by recorded 'wind' rollouts and their peak through "
        "backward, for T steps and checkpoint_every=K; print a table and write JSON.",
    )
    parser.add_argument(
        "--cases", nargs="+", default=["100:-", "100:10", "100:20", "400:10", "400:20", "700:10", "700:20"],
        help="T:K pairs, K '-' for no checkpointing (default: 100:- 100:10 100:20 400:10 400:20 700:10 700:20)",
    )
    parser.add_argument("--json", type=Path, default=Path("results/bench_memory.json"), help="result file")
    parser.set_defaults(run=_run_bench_memory)


def _run_bench_memory(args: argparse.Namespace) -> int:
    from clothgrad.benchmarks.memory import HEAP_COUNTED, format_memory_table, run_memory_benchmark

    if not HEAP_COUNTED:
        raise _InputError("bench memory needs glibc's mallinfo2 (Linux, glibc >= 2.33) to count heap bytes")
    cases = []
    for text in args.cases:
        steps, _, every = text.partition(":")
        try:
            cases.append((_positive_int(steps), None if every in ("", "-") else _positive_int(every)))
        except argparse.ArgumentTypeError as error:
            raise _InputError(f"--cases {text!r}: {error}") from None
    result = run_memory_benchmark(cases, json_path=args.json, command=args.command_line)
    print(format_memory_table(result))
    print(f"wrote {args.json}")
    return 0


def _add_threads(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--threads", type=_positive_int, default=None,
        help="threads for torch and the BLAS libraries (default: as set, e.g. by OMP_NUM_THREADS)",
    )


def _positive_int(text: str) -> int:
    """An argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value
