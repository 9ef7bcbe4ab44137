"""`puup eval` through typer's CliRunner: exit codes 0 and 2, messages, JSON on stdout."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from puup import metrics as M
from puup.cli import app
from puup.io import Mesh

runner = CliRunner()


def cube() -> Mesh:
    """Unit cube, 12 triangles, outward faces."""
    v = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=float)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    faces = [t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))]
    return Mesh(v, np.array(faces, dtype=np.int64))


def write_off(path, mesh: Mesh):
    lines = ["OFF", f"{len(mesh.vertices)} {len(mesh.faces)} 0"]
    lines += [" ".join(f"{x:.9f}" for x in v) for v in mesh.vertices]
    lines += ["3 " + " ".join(str(i) for i in f) for f in mesh.faces]
    path.write_text("\n".join(lines) + "\n")
    return path


def write_xyz(path, pts):
    path.write_text("".join(f"{x:.9f} {y:.9f} {z:.9f}\n" for x, y, z in pts))
    return path


@pytest.fixture
def shape(tmp_path):
    """(prediction, mesh, ground truth) files of a cube."""
    mesh = cube()
    pred = write_xyz(tmp_path / "cube_x4.xyz", M.sample_surface(mesh, 400, seed=1).points)
    gt = write_xyz(tmp_path / "cube_gt.xyz", M.sample_surface(mesh, 400, seed=2).points)
    return pred, write_off(tmp_path / "cube.off", mesh), gt


@pytest.fixture
def folders(tmp_path):
    """pred/, mesh/, gt/ with shapes 'a' (a cube) and 'b' (a box twice as long)."""
    for sub in ("pred", "mesh", "gt"):
        (tmp_path / sub).mkdir()
    for k, (name, stretch) in enumerate((("a", 1.0), ("b", 2.0))):
        mesh = Mesh(cube().vertices * [stretch, 1, 1], cube().faces)
        write_off(tmp_path / "mesh" / f"{name}.off", mesh)
        write_xyz(tmp_path / "pred" / f"{name}.xyz", M.sample_surface(mesh, 300, seed=k).points)
        write_xyz(tmp_path / "gt" / f"{name}.xyz", M.sample_surface(mesh, 300, seed=10 + k).points)
    return tmp_path


def invoke(*args):
    return runner.invoke(app, ["eval", *map(str, args), "--disks", "50"])


def test_single_shape_json(shape):
    pred, mesh, gt = shape
    result = invoke(pred, "--mesh", mesh, "--gt", gt, "--json")
    assert result.exit_code == 0, result.output
    out = json.loads(result.stdout)
    assert out["name"] == "cube_x4" and out["n_points"] == 400 and out["n_disks"] == 50
    assert out["p2f_mean"] < 1e-6  # sampled on the surface
    assert set(out["nuc"]) == {"0.2%", "0.4%", "0.6%", "0.8%", "1%", "1.2%"}
    assert out["cd"] > 0 and out["hd"] > 0 and out["emd_exact"] is True
    assert out["cd_in_1e-3"] == pytest.approx(out["cd"] * 1e3)
    assert "Evaluated 1 shape" in result.stderr


def test_single_shape_table_without_ground_truth(shape):
    pred, mesh, _ = shape
    result = invoke(pred, "--mesh", mesh, "--quiet")
    assert result.exit_code == 0, result.output
    assert "NUC, disks of 0.2%" in result.stdout and "P2F / deviation mean" in result.stdout
    assert "CD" not in result.stdout  # no ground truth, no CD
    assert result.stderr == ""


def test_same_seed_same_numbers(shape):
    pred, mesh, _ = shape
    runs = [json.loads(invoke(pred, "--mesh", mesh, "--json", "-q", "--seed", s).stdout)["nuc"] for s in "334"]
    assert runs[0] == runs[1] != runs[2]


def test_folder_pools_over_shapes(folders):
    t = folders
    result = invoke(t / "pred", "--mesh-dir", t / "mesh", "--gt-dir", t / "gt", "--json", "-q")
    assert result.exit_code == 0, result.output
    out = json.loads(result.stdout)
    assert [s["name"] for s in out["shapes"]] == ["a", "b"]
    assert out["pooled"]["n_shapes"] == 2
    assert out["pooled"]["cd"] == pytest.approx(np.mean([s["cd"] for s in out["shapes"]]))
    table = invoke(t / "pred", "--mesh-dir", t / "mesh")
    assert table.exit_code == 0 and "Pooled over 2 shapes" in table.stdout and "Evaluated 2 shapes" in table.stderr


def test_mismatched_folder_names_exit_2(folders):
    t = folders
    (t / "mesh" / "b.off").rename(t / "mesh" / "bb.off")
    result = invoke(t / "pred", "--mesh-dir", t / "mesh")
    assert result.exit_code == 2
    assert "Error:" in result.stderr and "prediction 'b' has no mesh" in result.stderr
    assert "did you mean 'bb'" in result.stderr and result.stdout == ""


def test_mesh_without_faces_exit_2(shape, tmp_path):
    pred, _, _ = shape
    points_only = tmp_path / "points.off"
    points_only.write_text("OFF\n3 0 0\n0 0 0\n1 0 0\n0 1 0\n")
    result = invoke(pred, "--mesh", points_only)
    assert result.exit_code == 2 and "has no faces" in result.stderr


def test_empty_prediction_exit_2(shape, tmp_path):
    _, mesh, _ = shape
    empty = tmp_path / "empty.xyz"
    empty.write_text("")
    result = invoke(empty, "--mesh", mesh)
    assert result.exit_code == 2 and "empty" in result.stderr


@pytest.mark.parametrize(
    "args,message",
    [
        (("{pred}",), "give the ground-truth surface"),
        (("{pred}", "--mesh-dir", "{dir}"), "is a file: give --mesh"),
        (("{dir}",), "is a folder: give --mesh-dir"),
        (("{dir}", "--mesh", "{mesh}"), "is a folder: give --mesh-dir (and --gt-dir), not --mesh"),
        (("{dir}/nothing.xyz", "--mesh", "{mesh}"), "does not exist"),
        (("{pred}", "--mesh", "{dir}/nothing.off"), "does not exist"),
    ],
)
def test_bad_option_combinations_exit_2(shape, tmp_path, args, message):
    pred, mesh, _ = shape
    fill = {"pred": pred, "mesh": mesh, "dir": tmp_path}
    result = invoke(*(a.format(**fill) for a in args))
    assert result.exit_code == 2, result.output
    assert message in result.stderr


def test_zero_disks_is_a_usage_error(shape):
    pred, mesh, _ = shape
    result = runner.invoke(app, ["eval", str(pred), "--mesh", str(mesh), "--disks", "0"])
    assert result.exit_code == 2
