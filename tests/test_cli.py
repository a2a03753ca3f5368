"""Tests of the command line (clothgrad.cli), run in-process."""

import json
import subprocess
import sys
from pathlib import Path

import imageio.v2 as imageio
import pytest

from clothgrad.cli import main


def test_simulate_writes_frames_strip_and_summary(tmp_path: Path):
    """``simulate drop --steps 3`` (2 steps per frame) writes the frames of steps 0, 2 and 3,
    the strip and a summary of 3 steps."""
    out = tmp_path / "drop"
    assert main(["simulate", "drop", "--steps", "3", "--out", str(out), "--no-video"]) == 0
    frames = sorted(p.name for p in (out / "frames").iterdir())
    assert frames == [f"frame_{k:04d}.obj" for k in range(3)]
    assert (out / "strip.png").stat().st_size > 0
    assert not (out / "video.mp4").exists()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] == 3 and summary["vertices"] == 289 and summary["scene"] == "drop"
    assert summary["saved_steps"] == [0, 2, 3] and summary["frame_time"] == 0.04
    assert len(summary["final_bounding_box"]["min"]) == 3


def test_video_plays_in_real_time(tmp_path: Path):
    """The video has one frame per frame time of the scene and plays at 1 / frame time
    (basket: 0.04 s, 4 steps per frame: 25 fps, not one frame per step at 50 fps)."""
    out = tmp_path / "basket"
    assert main(["simulate", "basket", "--steps", "8", "--out", str(out)]) == 0
    with imageio.get_reader(out / "video.mp4") as reader:
        fps = reader.get_meta_data()["fps"]
        count = sum(1 for _ in reader)
    assert fps == pytest.approx(25.0) and count == 3


def test_unknown_scene_exits_2_naming_it(capsys):
    """An unknown scene name exits with code 2 and a one-line message naming it."""
    with pytest.raises(SystemExit) as exit_info:
        main(["simulate", "no-such-scene", "--no-video"])
    assert exit_info.value.code == 2
    message = capsys.readouterr().err
    assert "no-such-scene" in message and message.count("\n") == 1


def test_bad_scene_file_exits_2(tmp_path: Path, capsys):
    """A scene file that is not valid JSON exits with code 2, without a traceback."""
    bad = tmp_path / "bad.json"
    bad.write_text("{ not json")
    with pytest.raises(SystemExit) as exit_info:
        main(["simulate", str(bad), "--out", str(tmp_path / "out")])
    assert exit_info.value.code == 2
    assert "Traceback" not in capsys.readouterr().err


def test_bench_physics_writes_documented_json(tmp_path: Path):
    """``bench physics`` writes one case per resolution plus 'wind', with the documented keys."""
    path = tmp_path / "b.json"
    argv = ["bench", "physics", "--resolutions", "4", "--steps", "2", "--json", str(path)]
    assert main(argv) == 0
    result = json.loads(path.read_text())
    assert {"cases", "machine", "versions", "command", "dtype"} <= result.keys()
    assert [case["name"] for case in result["cases"]] == ["hanging4x4", "wind"]
    assert result["cases"][0]["vertices"] == 25
    case_keys = {
        "name", "vertices", "forward_s_mean", "forward_s_std", "forward_backward_s_per_step",
        "backward_over_forward", "first_call_s", "assembly_s", "analysis_s", "factorization_s", "solve_s",
        "backward_s_per_step", "first_forward_backward_s_per_step",
    }
    assert all(case_keys <= case.keys() for case in result["cases"])
    for case in result["cases"]:
        parts = case["assembly_s"] + case["analysis_s"] + case["factorization_s"] + case["solve_s"]
        assert 0 < case["factorization_s"] and 0 < parts <= case["forward_s_mean"] * (1 + 1e-9)
    assert {"platform", "processor", "cpu_count", "threads"} <= result["machine"].keys()
    assert result["machine"]["threads"]["torch"] >= 1 and result["machine"]["threads"]["libraries"]
    assert {"python", "torch", "warp", "numpy", "scipy"} <= result["versions"].keys()
    assert result["dtype"] == "float64" and result["command"].startswith("clothgrad bench physics")


def test_bench_collisions_reports_impacts_and_time_shares(tmp_path: Path):
    """``bench collisions`` on the 8×8 pyramid records impacts, zones and time shares per case."""
    path = tmp_path / "c.json"
    assert main(["bench", "collisions", "--resolutions", "8", "--steps", "1", "--json", str(path)]) == 0
    result = json.loads(path.read_text())
    (case,) = result["cases"]
    assert case["resolution"] == 8 and case["vertices"] == 81
    assert case["impacts_mean"] > 0 and case["zones_mean"] >= 1
    assert 0 < case["physics_share"] + case["detection_share"] + case["qp_share"] <= 1.0 + 1e-9
    assert case["dialect"] == "arcsim" and case["fallback_steps"] == 0 and case["linear_solvers"] == ["cholesky"]
    assert case["qp_count"] >= case["sparse_qps"] >= 0 and case["backward_s_per_step"] is None


def test_experiment_ablation_quick_writes_table_json_and_plot(tmp_path: Path, capsys):
    """``experiment ablation --quick`` runs the paper's setting (the diffsim dialect) by default,
    prints the table beside the paper's and writes the documented JSON fields and a plot; both
    backward modes agree."""
    path = tmp_path / "ablation.json"
    assert main(["experiment", "ablation", "--quick", "--json", str(path)]) == 0
    out = capsys.readouterr().out
    assert "paper (Liang et al. 2019, Table 1)" in out and "8x8" in out and "diffsim dialect" in out
    result = json.loads(path.read_text())
    assert result["dialect"] == "diffsim"
    (case,) = result["cases"]
    assert case["resolution"] == 8 and case["num_qps"] >= 1
    for mode in ("kkt", "qr"):
        assert set(case[mode]) == {"matrix_size_mean", "matrix_size_std", "runtime_mean", "runtime_std"}
        assert case[mode]["runtime_mean"] > 0
    assert case["kkt"]["matrix_size_mean"] > case["qr"]["matrix_size_mean"]
    assert case["speedup_size"] > 1 and case["speedup_runtime"] > 0
    assert case["qp_gradient_difference"] < 1e-8 and case["gradient_difference"] < 1e-8
    assert case["rank_deficient_qps"] >= 0 and case["qp_multiplier_split_difference"] >= 0
    assert path.with_suffix(".png").stat().st_size > 0


def test_simulate_warns_about_an_intersecting_start_and_runs(tmp_path: Path):
    """A scene whose initial state has a crossing is simulated by the CLI, with a warning."""
    scene = {
        "frame_time": 0.01, "frame_steps": 1, "end_time": 0.02,
        "cloths": [{"mesh": str(tmp_path / "sheet.obj"), "materials": [{"data": "materials/gray-interlock.json"}]}],
        "obstacles": [{"mesh": str(tmp_path / "box.obj")}],
    }
    (tmp_path / "sheet.obj").write_text(
        "v -0.2 -0.2 0\nv 0.2 -0.2 0\nv 0.2 0.2 0\nv -0.2 0.2 0\nf 1 2 3\nf 1 3 4\n"
    )
    (tmp_path / "box.obj").write_text(
        "v -0.1 -0.1 -0.1\nv 0.1 -0.1 -0.1\nv 0 0.1 -0.1\nv 0 0 0.1\nf 1 3 2\nf 1 2 4\nf 2 3 4\nf 3 1 4\n"
    )
    path = tmp_path / "crossing.json"
    path.write_text(json.dumps(scene))
    with pytest.warns(UserWarning, match="not intersection-free"):
        assert main(["simulate", str(path), "--steps", "1", "--out", str(tmp_path / "out"), "--no-video"]) == 0


def _python(code: str) -> subprocess.CompletedProcess:
    """Runs ``code`` in a fresh interpreter (what a user's shell sees)."""
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True)


def test_cli_imports_neither_torch_nor_warp_until_a_command_needs_them():
    """``--help`` and input errors do not import torch, Warp or the simulator (they used to take
    2–4 s to start; now ~0.1 s)."""
    probe = _python(
        "import sys\nfrom clothgrad.cli import main\n"
        "try:\n    main(['simulate', 'no-such-scene'])\nexcept SystemExit:\n    pass\n"
        "print(sorted(m for m in ('torch', 'warp', 'clothgrad.simulator') if m in sys.modules))"
    )
    assert probe.stdout.strip() == "[]" and "no-such-scene" in probe.stderr


def test_import_prints_no_cuda_driver_warning():
    """Importing the simulator (which initialises Warp) writes nothing to stderr, in particular
    not Warp's "Could not find or load the NVIDIA CUDA driver" on a machine without one."""
    probe = _python("import clothgrad\nclothgrad.Simulator\nimport warp\nprint(warp.is_cuda_available())")
    assert probe.stderr == ""


def test_lazy_package_still_offers_every_public_name():
    """After a plain ``import clothgrad`` every name of ``__all__`` and the subpackages
    (``clothgrad.collision.ccd_vertex_face``, ``clothgrad.nn``) resolve; unknown names raise."""
    probe = _python(
        "import clothgrad as cg\n"
        "assert all(getattr(cg, name) is not None for name in cg.__all__)\n"
        "assert set(cg.__all__) <= set(dir(cg))\n"
        "print(cg.collision.ccd_vertex_face.__name__, cg.nn.ClothSimulator.__name__)\n"
        "try:\n    cg.no_such_name\nexcept AttributeError as error:\n    print(error)"
    )
    assert probe.stdout.splitlines() == ["ccd_vertex_face ClothSimulator", "module 'clothgrad' has no attribute 'no_such_name'"]


def test_material_method_choices_are_the_experiments_methods():
    """The command line lists the material methods itself (it loads without torch): the same
    names, in the same order, as ``clothgrad.experiments.material.METHODS``."""
    from clothgrad.cli import _build_parser
    from clothgrad.experiments.material import METHODS

    parser = _build_parser()
    experiments = parser._subparsers._group_actions[0].choices["experiment"]._subparsers._group_actions[0]
    material = experiments.choices["material"]
    methods = next(a for a in material._actions if a.dest == "methods")
    assert tuple(methods.choices) == METHODS
