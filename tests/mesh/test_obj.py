"""Tests of the ARCSim/plain OBJ reader and writer (clothgrad.mesh.obj, clothgrad.mesh.io)."""

from pathlib import Path

import numpy as np
import pytest

from clothgrad.mesh import TriMesh, grid_mesh, read_mesh, read_obj, write_mesh, write_obj

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
MESHES = DATA / "meshes"

# Node and triangle counts of the shared meshes (data/README.md §2; quads count twice).
EXPECTED_COUNTS = {
    "demo_wind.obj": (289, 512),
    "demo_collision8x8.obj": (81, 128),
    "demo_collision16x16.obj": (289, 512),
    "demo_collision32x32.obj": (1089, 2048),
    "demo_collision64x64.obj": (4225, 8192),
    "0000_00.obj": (4225, 8192),
    "0003_00.obj": (4225, 8192),
    "0050_00.obj": (4225, 8192),
    "contain.obj": (5, 4),
    "containdeep.obj": (5, 4),
    "big_flag.obj": (81, 128),
    "large_flag.obj": (289, 512),
    "larger_flag.obj": (1089, 2048),
    "largest_flag.obj": (4225, 8192),
    "bucket.obj": (8, 10),
    "bucketobs.obj": (4, 2),
    "bucketobs_hard.obj": (24, 12),
    "table.obj": (8, 12),
    "ground.obj": (4, 2),
    "square.obj": (88, 150),
    "square4.obj": (5, 4),
}

needs_data = pytest.mark.skipif(
    not MESHES.is_dir(), reason=f"shared mesh data not found at {MESHES}"
)


def write_text(tmp_path: Path, text: str, name: str = "mesh.obj") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


@needs_data
def test_every_shared_mesh_is_listed():
    """Every OBJ in shared/data/meshes has an expected node/face count in this test."""
    assert sorted(p.name for p in MESHES.glob("*.obj")) == sorted(EXPECTED_COUNTS)


@needs_data
@pytest.mark.parametrize("file_name", sorted(EXPECTED_COUNTS))
def test_shared_mesh_counts(file_name):
    """Each shared mesh reads with the node and triangle counts of data/README.md §2."""
    mesh = read_obj(MESHES / file_name)
    assert (mesh.vertex_count, mesh.face_count) == EXPECTED_COUNTS[file_name]
    assert mesh.vertices.dtype == np.float64 and mesh.faces.dtype == np.int64
    assert mesh.name == str(MESHES / file_name)


@needs_data
def test_demo_wind_has_velocities_and_uv():
    """demo_wind.obj carries per-node velocities (nv after each v) and material coordinates."""
    mesh = read_obj(MESHES / "demo_wind.obj")
    assert mesh.uv.shape == (289, 2) and mesh.face_uv.shape == (512, 3)
    assert mesh.velocities.shape == (289, 3)
    # Node 0 is `v -0.501205 -0.520348 -0.536193` followed by this `nv` line.
    np.testing.assert_array_equal(mesh.velocities[0], [0.000505815, 0.00219932, -0.000116704])
    np.testing.assert_array_equal(mesh.vertices[3], [-0.399249, -0.500002, 0.497217])
    assert np.abs(mesh.velocities).max() < 1e-2
    np.testing.assert_array_equal(mesh.uv.min(axis=0), [0.0, 0.0])
    np.testing.assert_array_equal(mesh.uv.max(axis=0), [1.0, 1.0])


@needs_data
def test_big_flag_corner_nodes():
    """Nodes 0-3 of big_flag.obj are the four corners of its 1 m square."""
    mesh = read_obj(MESHES / "big_flag.obj")
    np.testing.assert_array_equal(mesh.vertices[:4], [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    assert mesh.velocities is None


@needs_data
def test_bucket_quads_are_triangulated():
    """bucket.obj's 5 quads become 10 triangles, fanned from each quad's first corner."""
    mesh = read_obj(MESHES / "bucket.obj")
    assert mesh.uv is None and mesh.face_uv is None
    np.testing.assert_array_equal(mesh.faces[:2], [[0, 1, 2], [0, 2, 3]])


def test_polygons_fan_triangulated(tmp_path):
    """A quad and a pentagon become fans (c0, ci, ci+1) with matching uv corners."""
    text = "".join(f"v {x} {y} 0\nvt {x} {y}\n" for x, y in
                   [(0, 0), (1, 0), (2, 1), (1, 2), (0, 1), (3, 3)])
    text += "f 1/1 2/2 3/3 4/4\nf 2/2 3/3 6/6 4/4 5/5\n"
    mesh = read_obj(write_text(tmp_path, text))
    expected = [[0, 1, 2], [0, 2, 3], [1, 2, 5], [1, 5, 3], [1, 3, 4]]
    np.testing.assert_array_equal(mesh.faces, expected)
    np.testing.assert_array_equal(mesh.face_uv, expected)


def test_corner_token_forms_and_relative_indices(tmp_path):
    """Corners n, n/t, n/t/k, n//k and negative relative indices give the same triangle."""
    head = "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nvn 0 0 1\n"
    with_uv = ["f 1/1 2/2 3/3\n", "f 1/1/1 2/2/1 3/3/1\n", "f -3/-3 -2/-2 -1/-1\n"]
    for i, face in enumerate(with_uv):
        mesh = read_obj(write_text(tmp_path, head + face, f"uv{i}.obj"))
        np.testing.assert_array_equal(mesh.faces, [[0, 1, 2]])
        np.testing.assert_array_equal(mesh.face_uv, [[0, 1, 2]])
    plain = "v 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 0 1\n"
    for i, face in enumerate(["f 1 2 3\n", "f 1//1 2//1 3//1\n", "f -3 -2 -1\n"]):
        mesh = read_obj(write_text(tmp_path, plain + face, f"plain{i}.obj"))
        np.testing.assert_array_equal(mesh.faces, [[0, 1, 2]])
        assert mesh.uv is None and mesh.face_uv is None


def test_ignored_keywords_and_comments(tmp_path):
    """ARCSim records (ny, nl, vl, tl, e, ea, ed, el, ts, td, vv) and OBJ statements are skipped."""
    text = (
        "# comment\nmtllib x.mtl\no obj\ng grp\ns off\nusemtl m\n"
        "v 0 0 0  # trailing comment\nny 0 0 0\nnl label\nvv 0 0 0\n"
        "v 1 0 0\nv 0 1 0\nvn 0 0 1\nvl 1\ntl 1\n"
        "f 1 2 3\ne 1 2\nea 0\ned 0\nel 1\nts 0 0 0\ntd 0\n\n"
    )
    mesh = read_obj(write_text(tmp_path, text))
    assert (mesh.vertex_count, mesh.face_count) == (3, 1)


def test_partial_velocities_default_to_zero(tmp_path):
    """Nodes without an nv line get zero velocity when other nodes have one."""
    text = "v 0 0 0\nv 1 0 0\nnv 1 2 3\nv 0 1 0\nf 1 2 3\n"
    mesh = read_obj(write_text(tmp_path, text))
    np.testing.assert_array_equal(mesh.velocities, [[0, 0, 0], [1, 2, 3], [0, 0, 0]])


def test_third_vt_component_ignored(tmp_path):
    """A `vt u v w` line (as in square4.obj) keeps only (u, v)."""
    text = "v 0 0 0\nvt 0 0 7\nv 1 0 0\nvt 1 0 7\nv 0 1 0\nvt 0 1 7\nf 1/1 2/2 3/3\n"
    mesh = read_obj(write_text(tmp_path, text))
    np.testing.assert_array_equal(mesh.uv, [[0, 0], [1, 0], [0, 1]])


def seamed_mesh() -> TriMesh:
    """A two-triangle mesh whose material space is cut along the shared edge (6 uv for 4 nodes)."""
    rng = np.random.default_rng(0)
    return TriMesh(
        vertices=rng.normal(size=(4, 3)),
        faces=np.array([[0, 1, 2], [0, 2, 3]]),
        uv=rng.normal(size=(6, 2)) / 3.0,
        face_uv=np.array([[0, 1, 2], [3, 4, 5]]),
        velocities=rng.normal(size=(4, 3)) * 1e-7,
        name="seamed",
    )


@pytest.mark.parametrize("make_mesh", [seamed_mesh, lambda: grid_mesh(3, 2, width=0.7)])
def test_write_read_round_trip_is_exact(tmp_path, make_mesh):
    """read_obj(write_obj(mesh)) returns bit-identical arrays (17 significant digits)."""
    mesh = make_mesh()
    path = tmp_path / "round.obj"
    write_obj(path, mesh)
    back = read_obj(path)
    for field in ("vertices", "faces", "uv", "face_uv", "velocities"):
        original, read = getattr(mesh, field), getattr(back, field)
        if original is None:
            assert read is None
        else:
            assert read.dtype == original.dtype
            np.testing.assert_array_equal(read, original)


def test_write_positions_override(tmp_path):
    """`positions` replaces the written node positions; faces and uv stay the mesh's."""
    mesh = grid_mesh(2, 2)
    frame = mesh.vertices + np.array([0.1, -0.2, 1.0 / 3.0])
    write_obj(tmp_path / "frame.obj", mesh, positions=frame)
    back = read_obj(tmp_path / "frame.obj")
    np.testing.assert_array_equal(back.vertices, frame)
    np.testing.assert_array_equal(back.uv, mesh.uv)
    with pytest.raises(ValueError, match="positions have shape"):
        write_obj(tmp_path / "bad.obj", mesh, positions=frame[:3])


def test_write_rejects_non_finite(tmp_path):
    """write_obj refuses NaN positions (read_obj would reject the file)."""
    mesh = grid_mesh(1, 1)
    mesh.vertices[0, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite positions"):
        write_obj(tmp_path / "nan.obj", mesh)


@pytest.mark.parametrize(
    ("text", "line", "message"),
    [
        ("v 0 0 0\nv 1 0 0\nfoo 1 2\n", 3, "unknown keyword 'foo'"),
        ("v 0 0 0\nv 1 0 x\n", 2, "bad number in 'v' line"),
        ("v 0 0\n", 1, "'v' needs 3 numbers, got 2"),
        ("v 0 0 nan\n", 1, "non-finite number"),
        ("nv 0 0 0\nv 0 0 0\n", 1, "'nv' line before any 'v' line"),
        ("v 0 0 0\nnv 0 0 0\nnv 1 1 1\n", 3, "second 'nv' line"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n", 4, "node index 4 out of range"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n", 4, "index 0"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 -5 2\n", 4, "points before the first entry"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 a 3\n", 4, "bad index"),
        ("v 0 0 0\nv 1 0 0\nf 1 2\n", 3, "at least 3 corners"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2/1 3\n", 5, "mixes corners"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2/1 3/1\nf 1 2 3\n", 6, "without '/t'"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2/2 3/1\n", 5, "vt index 2 out of range"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1/1 2/1 3/1\n", 4, "vt index 1 out of range"),
    ],
)
def test_errors_name_file_and_line(tmp_path, text, line, message):
    """Malformed files raise ValueError naming the file, the line and the problem."""
    path = write_text(tmp_path, text, "bad.obj")
    with pytest.raises(ValueError, match=rf"bad\.obj:{line}: .*{message}"):
        read_obj(path)


def test_read_write_mesh_dispatch_obj(tmp_path):
    """read_mesh/write_mesh use the OBJ format for .obj (any case) and reject other suffixes."""
    mesh = seamed_mesh()
    write_mesh(tmp_path / "m.OBJ", mesh)
    back = read_mesh(tmp_path / "m.OBJ")
    np.testing.assert_array_equal(back.uv, mesh.uv)
    with pytest.raises(ValueError, match="unsupported mesh suffix '.stl'"):
        read_mesh(tmp_path / "m.stl")
    with pytest.raises(ValueError, match="unsupported mesh suffix ''"):
        write_mesh(tmp_path / "m", mesh)
