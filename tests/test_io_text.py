"""Tests for puup.io.text: XYZ, TXT and PTS point files."""

from __future__ import annotations

import numpy as np
import pytest

from io_files import assert_same, georeferenced_points
from puup.errors import InputError
from puup.io import read_points, write_points


def test_round_trip_pts_writes_count_line_and_intensity(tmp_path):
    points = georeferenced_points(5)
    intensity = np.array([0.1, 2.5, 1e-3, 7, 65535], dtype=np.float32)
    path = write_points(tmp_path / "a.pts", points, attributes={"intensity": intensity})
    lines = path.read_text().splitlines()
    assert lines[0] == "5"
    assert lines[1].split()[3] == "0.1"
    cloud = read_points(path)
    assert_same(cloud.points, points)
    assert_same(cloud.attributes["intensity"], intensity)


@pytest.mark.parametrize("suffix", [".xyz", ".txt"])
def test_xyz_writes_coordinates_only(tmp_path, suffix):
    points = georeferenced_points(4)
    normals = np.tile(np.float32([0, 0, 1]), (4, 1))
    path = write_points(tmp_path / f"a{suffix}", points, attributes={"normals": normals})
    assert all(len(line.split()) == 3 for line in path.read_text().splitlines())
    assert read_points(path).attributes == {}


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("1 2 3\n4 5 6\n", [[1, 2, 3], [4, 5, 6]]),
        ("1,2,3\n4, 5, 6\n", [[1, 2, 3], [4, 5, 6]]),
        ("1\t2\t3\r\n4\t5\t6\r\n", [[1, 2, 3], [4, 5, 6]]),
        ("# exported\n\n//X,Y,Z\n1 2 3\n\n# gap\n4 5 6", [[1, 2, 3], [4, 5, 6]]),
        ("500000.001 4200000.002 -0.003\n", [[500000.001, 4200000.002, -0.003]]),
        ("1e3 -2.5E-2 +3\n", [[1000, -0.025, 3]]),
    ],
)
def test_xyz_text_variants(tmp_path, text, expected):
    path = tmp_path / "a.xyz"
    path.write_text(text, newline="")
    cloud = read_points(path)
    assert_same(cloud.points, np.array(expected, dtype=np.float64))
    assert cloud.format == "xyz"


def test_xyz_four_columns_are_intensity(tmp_path):
    path = tmp_path / "a.txt"
    path.write_text("1 2 3 10\n4 5 6 20.5\n")
    assert_same(read_points(path).attributes["intensity"], np.float32([10, 20.5]))


def test_xyz_six_columns_unit_vectors_are_normals(tmp_path):
    path = tmp_path / "a.xyz"
    path.write_text("1 2 3 0.6 0 0.8\n4 5 6 0 -0.707107 0.707107\n")
    cloud = read_points(path)
    assert_same(cloud.attributes["normals"], np.float32([[0.6, 0, 0.8], [0, -0.707107, 0.707107]]))
    assert "colors" not in cloud.attributes


def test_xyz_six_columns_integers_are_colors(tmp_path):
    path = tmp_path / "a.xyz"
    path.write_text("1 2 3 255 128 0\n4 5 6 0 0 1\n")
    cloud = read_points(path)
    assert_same(cloud.attributes["colors"], np.array([[255, 128, 0], [0, 0, 1]], np.uint8))
    assert "normals" not in cloud.attributes


def test_xyz_six_ambiguous_columns_are_ignored(tmp_path):
    path = tmp_path / "a.xyz"
    path.write_text("1 2 3 0.5 7.25 300\n4 5 6 1 2 3\n")
    cloud = read_points(path)
    assert cloud.attributes == {}
    assert_same(cloud.points, np.array([[1.0, 2, 3], [4, 5, 6]]))


def test_pts_count_line_and_leica_columns(tmp_path):
    path = tmp_path / "a.pts"
    path.write_text("2\n1 2 3 -100 10 20 30\n4 5 6 250 40 50 60\n")
    cloud = read_points(path)
    assert_same(cloud.points, np.array([[1.0, 2, 3], [4, 5, 6]]))
    assert_same(cloud.attributes["intensity"], np.float32([-100, 250]))
    assert_same(cloud.attributes["colors"], np.array([[10, 20, 30], [40, 50, 60]], np.uint8))


def test_pts_count_must_match_rows(tmp_path):
    path = tmp_path / "a.pts"
    path.write_text("3\n1 2 3\n4 5 6\n")
    with pytest.raises(InputError, match=r"a\.pts declares 3 points on line 1 but has 2 point lines"):
        read_points(path)


def test_xyz_30k_lines_read_exactly(tmp_path):
    path = tmp_path / "big.xyz"
    points = georeferenced_points(30_000)
    path.write_text("".join("%r %r %r\n" % tuple(p) for p in points.tolist()))
    assert_same(read_points(path).points, points)


def test_xyz_nan_rows_dropped_and_counted(tmp_path):
    path = tmp_path / "nan.xyz"
    path.write_text("1 2 3\nnan 0 0\n4 inf 6\n7 8 9\n")
    cloud = read_points(path)
    assert cloud.n_dropped == 2
    assert_same(cloud.points, np.array([[1.0, 2, 3], [7, 8, 9]]))



# ----------------------------------------------------------------------------------------
# Read errors
# ----------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("1 2 3\n4 5 6\n7 8 x9\n", r"bad\.xyz line 3: 'x9' is not a number; fix or remove that line"),
        ("# c\n1 2 3\n\n4 5\n", r"bad\.xyz line 4 has 2 values but earlier lines have 3; give every point"),
        ("1 2\n3 4\n", r"bad\.xyz has 2 column\(s\); give at least x y z"),
        ("30\n1 2 3\n", r"bad\.xyz line 2 has 3 values but earlier lines have 1"),
    ],
)
def test_read_xyz_bad_text(tmp_path, text, match):
    path = tmp_path / "bad.xyz"
    path.write_text(text)
    with pytest.raises(InputError, match=match):
        read_points(path)


def test_read_text_numpy_rejects_what_python_accepts(tmp_path):
    path = tmp_path / "odd.xyz"
    path.write_text("1_0 2 3\n")  # float() takes digit underscores, np.loadtxt does not
    with pytest.raises(InputError, match=r"odd\.xyz could not be parsed \(.*\); check it is a point file"):
        read_points(path)

