"""`puup reconstruct` through typer's CliRunner: exit codes, one-line errors, files written or not."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from puup.cli import app
from puup.io import read_mesh, write_points

runner = CliRunner()

# Poisson depth of these tests: small meshes, a fraction of a second each.
DEPTH = "6"


def sphere(n: int = 3000, seed: int = 0) -> np.ndarray:
    p = np.random.default_rng(seed).normal(size=(n, 3))
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def run(*args: str):
    return runner.invoke(app, ["reconstruct", *map(str, args)])


def one_error_line(res, code: int, prefix: str = "Error:") -> str:
    """The exit code, and stderr being exactly one line starting with ``prefix``."""
    assert res.exit_code == code, (res.exit_code, res.stdout, res.stderr)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(prefix), res.stderr
    assert res.stdout == ""
    return lines[0]


@pytest.fixture
def cloud(tmp_path):
    return write_points(tmp_path / "scan.xyz", sphere())


def test_help_lists_reconstruct():
    res = runner.invoke(app, ["--help"])
    assert res.exit_code == 0 and "reconstruct" in res.stdout
    res = runner.invoke(app, ["reconstruct", "--help"])
    assert res.exit_code == 0
    for option in ("--depth", "--scale", "--linear-fit", "--trim-quantile", "--normals", "--orient-k", "--force"):
        assert option in res.stdout


def test_defaults_write_a_ply_mesh_beside_the_input(cloud):
    res = run(cloud, "--depth", DEPTH)
    assert res.exit_code == 0, res.stderr
    out = cloud.with_name("scan_mesh.ply")
    assert res.stdout == f"{out}\n"
    mesh = read_mesh(out)
    assert len(mesh.vertices) > 500 and len(mesh.faces) > 1000
    summary = res.stderr.strip().splitlines()[-1]
    assert summary.startswith(f"Wrote {out} (") and f"{len(mesh.faces):,} faces" in summary
    assert "watertight" in summary and summary.endswith(" s)")


@pytest.mark.parametrize("suffix", [".ply", ".obj", ".stl"])
def test_output_format_by_extension(cloud, tmp_path, suffix):
    out = tmp_path / f"mesh{suffix}"
    res = run(cloud, "-o", out, "--depth", DEPTH, "--quiet")
    assert res.exit_code == 0, res.stderr
    assert res.stdout == f"{out}\n" and res.stderr == ""
    assert len(read_mesh(out).faces) > 1000


def test_json_summary(cloud, tmp_path):
    res = run(cloud, "-o", tmp_path / "m.ply", "--depth", DEPTH, "--trim-quantile", "0", "--json", "--quiet")
    assert res.exit_code == 0, res.stderr
    info = json.loads(res.stdout)
    assert info["output"] == str(tmp_path / "m.ply") and info["input_points"] == 3000
    assert info["watertight"] is True and info["trimmed_vertices"] == 0
    assert (info["normals"], info["orientation"]) == ("estimated", "tangent-plane")
    assert info["faces"] == len(read_mesh(tmp_path / "m.ply").faces)


def test_trim_quantile_changes_the_mesh(cloud, tmp_path):
    counts = []
    for q in ("0", "0.1"):
        res = run(cloud, "-o", tmp_path / f"m{q}.ply", "--depth", DEPTH, "--trim-quantile", q, "--json", "-q")
        assert res.exit_code == 0, res.stderr
        counts.append(json.loads(res.stdout)["vertices"])
    assert counts[1] < 0.95 * counts[0]


def test_keep_normals_from_the_file(tmp_path):
    points = sphere()
    src = write_points(tmp_path / "n.ply", points, attributes={"normals": -points})
    res = run(src, "--normals", "keep", "--depth", DEPTH, "--json", "-q")
    assert res.exit_code == 0, res.stderr
    assert (json.loads(res.stdout)["normals"], json.loads(res.stdout)["orientation"]) == ("file", "file")


def test_planar_cloud_warns_of_the_orientation_fallback(tmp_path):
    xy = np.random.default_rng(0).random((2000, 2))
    src = write_points(tmp_path / "plane.xyz", np.c_[xy, np.zeros(2000)])
    res = run(src, "--depth", DEPTH)
    assert res.exit_code == 0, res.stderr
    warning, summary = res.stderr.strip().splitlines()
    assert warning.startswith("Warning: tangent-plane orientation failed (")
    assert warning.endswith("normals point along the flat cloud's thinnest axis instead")
    assert summary.startswith("Wrote ")


def test_refuses_to_overwrite_without_force(cloud):
    out = cloud.with_name("scan_mesh.ply")
    out.write_bytes(b"keep me")
    line = one_error_line(run(cloud, "--depth", DEPTH), 2)
    assert line == f"Error: {out} exists; pass --force to overwrite or choose another -o"
    assert out.read_bytes() == b"keep me"
    res = run(cloud, "--depth", DEPTH, "--force", "-q")
    assert res.exit_code == 0, res.stderr
    assert len(read_mesh(out).faces) > 1000


def test_refuses_to_overwrite_the_input(tmp_path):
    src = write_points(tmp_path / "scan.ply", sphere())
    before = src.read_bytes()
    line = one_error_line(run(src, "-o", src, "--force"), 2)
    assert line == f"Error: output {src} is the input file; choose another -o"
    assert src.read_bytes() == before


def _write_mesh_files(tmp_path):
    from puup.io import write_mesh

    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=float)
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    return write_mesh(tmp_path / "tetra.ply", v, f), write_mesh(tmp_path / "tetra.obj", v, f)


BAD_INPUTS = {
    "too few points": (lambda d: write_points(d / "few.xyz", sphere(40)), "has 40 finite points; Poisson reconstruction needs at least 100"),
    "collinear": (lambda d: write_points(d / "line.xyz", np.outer(np.linspace(0, 1, 500), [1, 2, 3]) + 1), "all 500 points are collinear"),
    "one location": (lambda d: write_points(d / "same.xyz", np.ones((500, 3))), "all 500 points are at one location"),
    "ply mesh": (lambda d: _write_mesh_files(d)[0], r"tetra.ply looks like a mesh (4 faces); give a point cloud"),
    "obj mesh": (lambda d: _write_mesh_files(d)[1], r"tetra.obj looks like a mesh (4 faces); give a point cloud"),
    "missing": (lambda d: d / "nope.xyz", "does not exist; check the path"),
    "e57": (lambda d: (d / "scan.e57").write_bytes(b"ASTM-E57") and d / "scan.e57", "unsupported extension '.e57'"),
    "no normals to keep": (lambda d: write_points(d / "p.xyz", sphere()), "has no normals; use --normals estimate"),
}


@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_bad_input_is_one_line_and_writes_nothing(tmp_path, case):
    make, message = BAD_INPUTS[case]
    src = make(tmp_path)
    before = sorted(p.name for p in tmp_path.iterdir())
    extra = ["--normals", "keep"] if case == "no normals to keep" else []
    line = one_error_line(run(src, "-o", tmp_path / "out.ply", "--depth", DEPTH, *extra), 2)
    assert message in line
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # no output, no temporary file


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--depth", "13"], "--depth must be an integer in 1..12, got 13"),
        (["--scale", "0.5"], "--scale must be a number >= 1"),
        (["--trim-quantile", "1"], "--trim-quantile must be in [0, 1)"),
        (["--orient-k", "1"], "--orient-k must be an integer >= 3, got 1"),
        (["--threads", "0"], "--threads must be an integer >= 1, got 0"),
        (["--normals", "estimated"], "--normals must be one of estimate, keep, got 'estimated'; did you mean 'estimate'?"),
        (["-o", "OUT.off"], "give a mesh file name ending in .ply, .obj, .stl"),
    ],
)
def test_bad_options_are_one_line_and_write_nothing(cloud, tmp_path, args, message):
    args = [str(tmp_path / a) if a == "OUT.off" else a for a in args]
    line = one_error_line(run(cloud, *args), 2)
    assert message in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scan.xyz"]


def test_runtime_failure_is_exit_1_and_writes_nothing(cloud, tmp_path, monkeypatch):
    from puup import meshing as rc
    from puup.errors import PuupError

    def fail(*args, **kwargs):
        raise PuupError("Poisson reconstruction at depth 6 produced no surface; check the normals")

    monkeypatch.setattr(rc, "poisson_surface", fail)
    line = one_error_line(run(cloud, "--depth", DEPTH), 1, prefix="Failed:")
    assert "produced no surface" in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scan.xyz"]


def test_failed_write_leaves_no_file(cloud, tmp_path, monkeypatch):
    from puup.io import MESH_FORMATS

    def broken_writer(vertices, faces):
        def write(file):
            file.write(b"ply\n")
            raise OSError("No space left on device")

        return write

    monkeypatch.setitem(MESH_FORMATS, ".ply", MESH_FORMATS[".ply"]._replace(write=broken_writer))
    line = one_error_line(run(cloud, "--depth", DEPTH), 1, prefix="Failed:")
    assert "No space left on device" in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scan.xyz"]


# ----------------------------------------------------------------------------- real data


def test_upsampled_val_shape_gives_a_mesh(shared_data, tmp_path):
    from puup.sampling import normalise_mesh_vertices, sample_poisson_disk

    mesh = read_mesh(shared_data / "meshes" / "val" / "knight.off")
    points = sample_poisson_disk(normalise_mesh_vertices(mesh.vertices), mesh.faces, 2048, rng=np.random.default_rng(0))
    src = write_points(tmp_path / "knight.xyz", points)
    res = runner.invoke(app, ["upsample", str(src), "--quiet"])
    assert res.exit_code == 0, res.stderr
    upsampled = tmp_path / "knight_x4.xyz"
    res = run(upsampled, "--depth", "7", "--json", "-q")
    assert res.exit_code == 0, res.stderr
    info = json.loads(res.stdout)
    assert info["input_points"] == 8192 and info["faces"] > 1000
    assert len(read_mesh(tmp_path / "knight_x4_mesh.ply").faces) == info["faces"]


@pytest.mark.parametrize("normals", ["estimate", "keep"])
def test_real_scan_gives_a_mesh(shared_data, tmp_path, normals):
    scan = shared_data / "scans" / "hippo.ply"  # CGAL's scanned point set, 6,104 points with normals
    out = tmp_path / "hippo.obj"
    res = run(scan, "-o", out, "--depth", "7", "--normals", normals, "--json", "-q")
    assert res.exit_code == 0, res.stderr
    info = json.loads(res.stdout)
    assert info["input_points"] == 6104 and info["faces"] > 5000
    assert len(read_mesh(out).faces) == info["faces"]
