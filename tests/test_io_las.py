"""Tests for puup.io.las: LAS and LAZ files (through laspy and lazrs)."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from puup import io as pio
from puup.errors import InputError
from puup.io import las, point_format, read_points, write_points

HAS_LASPY = importlib.util.find_spec("laspy") is not None
HAS_LAZRS = importlib.util.find_spec("lazrs") is not None

needs_laspy = pytest.mark.skipif(not HAS_LASPY, reason="laspy is not installed")
LAS = pytest.param(".las", marks=needs_laspy)
LAZ = pytest.param(".laz", marks=pytest.mark.skipif(not (HAS_LASPY and HAS_LAZRS), reason="laspy/lazrs missing"))
SUFFIXES = [LAS, LAZ]


@pytest.fixture
def autzen(shared_data) -> Path:
    """The shared Autzen LAS 1.2 scan (110,000 points, format 3, a CRS)."""
    path = shared_data / "scans" / "autzen_trim.las"
    if not path.is_file():
        pytest.skip(f"{path} is not here")
    return path


def assert_on_grid(actual: np.ndarray, expected: np.ndarray, scale) -> None:
    """Same shape, float64, each coordinate within scale / 2 (plus float64 rounding)."""
    actual, expected = np.asarray(actual), np.asarray(expected)
    assert actual.shape == expected.shape, f"shape {actual.shape} != {expected.shape}"
    assert actual.dtype == np.float64
    tolerance = np.asarray(scale) / 2 + 4 * np.finfo(np.float64).eps * np.abs(expected)
    assert (np.abs(actual - expected) <= tolerance).all(), float(np.abs(actual - expected).max())


def georeferenced_points(n: int, seed: int = 0) -> np.ndarray:
    """(n, 3) float64 UTM-like points: x ~ 5e5, y ~ 4.2e6, a 100 m square."""
    rng = np.random.default_rng(seed)
    return np.array([5e5, 4.2e6, 100.0]) + rng.uniform(0, 100, size=(n, 3))


def las_bytes(tmp_path: Path, n: int, *, rgb: np.ndarray | None = None) -> bytes:
    """A LAS 1.2 file written by laspy itself: n points, format 2 with ``rgb`` (n, 3) uint16, else 0."""
    import laspy

    header = laspy.LasHeader(version="1.2", point_format=0 if rgb is None else 2)
    header.scales = [0.01, 0.01, 0.01]
    las = laspy.LasData(header, points=laspy.ScaleAwarePointRecord.zeros(n, header=header))
    las.X = np.arange(n, dtype=np.int32)
    if rgb is not None:
        las.red, las.green, las.blue = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    path = tmp_path / "made_by_laspy.las"
    las.write(str(path))
    return path.read_bytes()


# ----------------------------------------------------------------------------------------
# Extensions
# ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["x.las", "x.laz", "SCAN.LAS", "scan.Laz"])
def test_point_format_las(name):
    assert point_format(name) == "las"


def test_las_extensions_are_point_suffixes():
    assert pio.POINT_SUFFIXES[".las"] == pio.POINT_SUFFIXES[".laz"] == "las"


# ----------------------------------------------------------------------------------------
# Round trips without a source file
# ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("suffix", SUFFIXES)
@pytest.mark.parametrize("n", [1, 7, 300])
def test_round_trip_georeferenced(tmp_path, suffix, n):
    points = georeferenced_points(n)
    cloud = read_points(write_points(tmp_path / f"geo{suffix}", points))
    assert cloud.format == "las" and cloud.n_dropped == 0
    np.testing.assert_array_equal(cloud.source["las_offset"], np.floor(points.min(axis=0)))
    assert_on_grid(cloud.points, points, cloud.source["las_scale"])
    assert set(cloud.attributes) == {"intensity"}  # every LAS point format has intensity
    assert cloud.source["las_point_format"] == 0 and cloud.source["las_version"] == pio.LAS_DEFAULT_VERSION


@needs_laspy
@pytest.mark.parametrize(
    ("points", "scale"),
    [
        ([[0.5, 0, 0], [2.0, 1, 1]], 1e-9),  # offset 0, span 2.0: 2e9 steps fit int32 (2,147,483,647)
        ([[0.5, 0, 0], [2.5, 1, 1]], 1e-8),  # 2.5e9 steps of 1e-9 do not
        ([[-3.7, 0, 0], [-1.7, 0, 0]], 1e-8),  # offset floor(-3.7) = -4: span 2.3
        ([[5e5, 4.2e6, 0], [5e5 + 1000, 4.2e6 + 1, 1]], 1e-6),  # span 1000: 1e9 steps of 1e-6
        ([[0, 0, 0], [2e6, 0, 0]], 1e-3),  # the coarsest: 2e9 mm
        ([[7, 7, 7]], 1e-9),  # one point on an integer: span 0, the finest
    ],
)
def test_default_grid_hand_computed(tmp_path, points, scale):
    points = np.asarray(points, dtype=np.float64)
    cloud = read_points(write_points(tmp_path / "g.las", points))
    assert cloud.source["las_scale"] == [scale] * 3
    np.testing.assert_array_equal(cloud.source["las_offset"], np.floor(points.min(axis=0)))
    assert_on_grid(cloud.points, points, scale)


@needs_laspy
def test_default_grid_too_large_extent_is_an_error(tmp_path):
    points = np.array([[0.0, 0, 0], [3e6, 0, 0]])
    with pytest.raises(InputError, match=r"g\.las: the points span 3,000,000 units, more than LAS int32.*write \.ply"):
        write_points(tmp_path / "g.las", points)
    assert not list(tmp_path.iterdir())


# ----------------------------------------------------------------------------------------
# Attributes
# ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("suffix", SUFFIXES)
def test_round_trip_attributes(tmp_path, suffix):
    rng = np.random.default_rng(1)
    points = georeferenced_points(50)
    colors = rng.integers(0, 256, size=(50, 3), dtype=np.uint8)
    colors[0] = [0, 128, 255]
    intensity = rng.integers(0, 65536, size=50).astype(np.float32)
    normals = np.tile(np.float32([0, 0, 1]), (50, 1))
    attributes = {"colors": colors, "intensity": intensity, "normals": normals}
    cloud = read_points(write_points(tmp_path / f"a{suffix}", points, attributes=attributes))
    assert set(cloud.attributes) == {"colors", "intensity"}  # LAS has no normals
    np.testing.assert_array_equal(cloud.attributes["colors"], colors)
    assert cloud.attributes["colors"].dtype == np.uint8
    np.testing.assert_array_equal(cloud.attributes["intensity"], intensity)
    assert cloud.attributes["intensity"].dtype == np.float32
    assert cloud.source["las_point_format"] == 2 and cloud.source["las_color_depth"] == 16


@needs_laspy
def test_colors_are_written_as_16_bit(tmp_path):
    import laspy

    colors = np.array([[0, 1, 255], [128, 64, 32]], np.uint8)
    path = write_points(tmp_path / "c.las", np.zeros((2, 3)), attributes={"colors": colors})
    las = laspy.read(str(path))
    np.testing.assert_array_equal(np.stack([las.red, las.green, las.blue], axis=1), colors.astype(np.uint16) * 257)


@needs_laspy
def test_intensity_is_rounded_and_clipped(tmp_path):
    intensity = np.float32([-5, 0.4, 0.6, 2.5, 65535.4, 7e4, np.nan])
    path = write_points(tmp_path / "i.las", np.zeros((7, 3)), attributes={"intensity": intensity})
    np.testing.assert_array_equal(read_points(path).attributes["intensity"], np.float32([0, 0, 1, 2, 65535, 65535, 0]))


@pytest.mark.parametrize(
    ("rgb", "expected", "depth"),
    [
        ([[0, 0, 0]], [[0, 0, 0]], 8),
        ([[0, 128, 255]], [[0, 128, 255]], 8),  # 8-bit values in uint16 (autzen): kept
        ([[0, 128 * 257, 255 * 257]], [[0, 128, 255]], 16),  # the standard c * 257
        ([[256, 128 << 8, 255 << 8]], [[1, 128, 255]], 16),  # c << 8
        ([[65535, 300, 255]], [[255, 1, 0]], 16),  # one value above 255: all high bytes
    ],
)
def test_las_colors_to_uint8(rgb, expected, depth):
    colors, found = las._las_colors_to_uint8(np.array(rgb, dtype=np.uint16))
    assert found == depth
    assert colors.dtype == np.uint8
    np.testing.assert_array_equal(colors, expected)


@needs_laspy
@pytest.mark.parametrize(("scale", "depth"), [(1, 8), (257, 16)])
def test_color_depth_of_the_source_is_kept(tmp_path, scale, depth):
    import laspy

    rgb = np.array([[0, 10, 255], [1, 2, 3]], np.uint16) * scale
    source_path = tmp_path / "src.las"
    source_path.write_bytes(las_bytes(tmp_path, 2, rgb=rgb))
    cloud = read_points(source_path)
    assert cloud.source["las_color_depth"] == depth
    np.testing.assert_array_equal(cloud.attributes["colors"], [[0, 10, 255], [1, 2, 3]])
    out = write_points(tmp_path / "out.las", cloud.points, attributes=cloud.attributes, source=cloud.source)
    las = laspy.read(str(out))
    np.testing.assert_array_equal(np.stack([las.red, las.green, las.blue], axis=1), rgb)


# ----------------------------------------------------------------------------------------
# Round trips through a source file
# ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("suffix", SUFFIXES)
def test_autzen_round_trip_is_exact(tmp_path, autzen, suffix):
    cloud = read_points(autzen)
    assert cloud.points.shape == (110_000, 3) and cloud.format == "las" and cloud.n_dropped == 0
    assert set(cloud.attributes) == {"colors", "intensity"}
    assert cloud.source["las_point_format"] == 3 and cloud.source["las_version"] == "1.2"
    assert cloud.source["las_scale"] == [0.01] * 3 and cloud.source["las_offset"] == [0.0] * 3
    assert [r[:2] for r in cloud.source["las_vlrs"]][:3] == [("LASF_Projection", k) for k in (34735, 34736, 34737)]
    path = write_points(tmp_path / f"autzen{suffix}", cloud.points, attributes=cloud.attributes, source=cloud.source)
    back = read_points(path)
    np.testing.assert_array_equal(back.points, cloud.points)  # the grid is kept: exact
    for key in ("colors", "intensity"):
        np.testing.assert_array_equal(back.attributes[key], cloud.attributes[key])
    assert back.source == cloud.source  # grid, format, version, colour depth and CRS records


@needs_laspy
def test_off_grid_points_are_quantised_to_the_source_grid(tmp_path, autzen):
    cloud = read_points(autzen)
    rng = np.random.default_rng(2)
    points = cloud.points[:1000] + rng.uniform(-0.5, 0.5, size=(1000, 3))  # like upsampled points
    back = read_points(write_points(tmp_path / "up.las", points, source=cloud.source))
    assert back.source["las_scale"] == cloud.source["las_scale"]
    assert back.source["las_offset"] == cloud.source["las_offset"]
    assert back.source["las_point_format"] == 1  # format 3 without colours: GPS time kept, RGB dropped
    assert_on_grid(back.points, points, 0.01)
    np.testing.assert_allclose(back.points * 100, np.rint(back.points * 100), atol=1e-6)


@pytest.mark.parametrize(
    ("source_format", "colors", "expected"),
    [(None, False, 0), (None, True, 2), (0, True, 2), (1, True, 3), (2, False, 0), (3, False, 1),
     (3, True, 3), (4, False, 1), (5, True, 3), (6, True, 7), (7, False, 6), (8, True, 7), (10, False, 6)],
)  # fmt: skip
def test_point_format_follows_source_family(source_format, colors, expected):
    assert las._las_point_format(source_format, colors) == expected


@pytest.mark.parametrize("suffix", SUFFIXES)
def test_las_1_4_source_with_records_round_trips(tmp_path, suffix):
    points = georeferenced_points(20)
    wkt = b'PROJCS["test"]\0'
    source = {
        "las_scale": [0.001, 0.001, 0.0005], "las_offset": [5e5, 4.2e6, 0.0], "las_point_format": 6,
        "las_version": "1.4", "las_global_encoding": 0b10001, "las_color_depth": 16,
        "las_vlrs": [("LASF_Projection", 2112, "WKT", wkt)], "las_evlrs": [("puup_test", 7, "extended", b"\1\2\3")],
    }  # fmt: skip
    colors = np.full((20, 3), 200, np.uint8)
    back = read_points(write_points(tmp_path / f"v14{suffix}", points, attributes={"colors": colors}, source=source))
    assert back.source == {**source, "las_point_format": 7}
    assert_on_grid(back.points, points, [0.001, 0.001, 0.0005])
    np.testing.assert_array_equal(back.attributes["colors"], colors)


@needs_laspy
def test_source_grid_that_cannot_hold_the_points_is_an_error(tmp_path):
    source = {"las_scale": [0.001] * 3, "las_offset": [0.0] * 3}
    with pytest.raises(InputError, match=r"far\.las: x coordinates .* do not fit LAS int32 steps of 0\.001"):
        write_points(tmp_path / "far.las", np.array([[5e6, 0, 0]]), source=source)
    assert not list(tmp_path.iterdir())


@needs_laspy
@pytest.mark.parametrize(
    ("source", "error", "message"),
    [
        ([1, 2], TypeError, r"source must be a dict \(PointCloud\.source\) or None, got list"),
        ({"las_scale": [0.01] * 3}, ValueError, r"both 'las_scale' and 'las_offset' or neither"),
        ({"las_scale": [0.01, 0, 0.01], "las_offset": [0] * 3}, ValueError, r"'las_scale' must be 3 positive"),
        ({"las_scale": [0.01] * 3, "las_offset": [0, np.nan]}, ValueError, r"'las_offset' must be 3 finite"),
        ({"las_point_format": 11}, ValueError, r"'las_point_format' must be an int in 0\.\.10, got 11"),
        ({"las_version": "2.0"}, ValueError, r"'las_version' must be one of 1\.1, .*, got '2\.0'"),
        ({"las_color_depth": 12}, ValueError, r"'las_color_depth' must be 8 or 16, got 12"),
        ({"las_point_format": 6, "las_version": "1.2"}, ValueError, r"'las_version' 1\.2 and 'las_point_format'"),
    ],
)
def test_bad_source_is_an_error(tmp_path, source, error, message):
    with pytest.raises(error, match=message):
        write_points(tmp_path / "s.las", np.zeros((2, 3)), source=source)
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("suffix", [".ply", ".xyz", ".pcd"])
def test_source_is_ignored_by_other_formats(tmp_path, suffix):
    points = np.array([[0.123456789, 1, 2]])
    source = {"las_scale": [0.01] * 3, "las_offset": [0.0] * 3}
    back = read_points(write_points(tmp_path / f"p{suffix}", points, source=source))
    np.testing.assert_allclose(back.points, points, rtol=1e-7)
    assert back.source is None


# ----------------------------------------------------------------------------------------
# Missing packages
# ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_missing_laspy(tmp_path, monkeypatch, suffix):
    path = tmp_path / f"scan{suffix}"
    path.write_bytes(b"LASF" + bytes(400))
    monkeypatch.setitem(sys.modules, "laspy", None)  # makes `import laspy` raise ImportError
    with pytest.raises(InputError, match=rf"^reading \{suffix} needs laspy: pip install 'puup\[las\]'$"):
        read_points(path)
    with pytest.raises(InputError, match=rf"^writing \{suffix} needs laspy: pip install 'puup\[las\]'$"):
        write_points(tmp_path / f"out{suffix}", np.zeros((1, 3)))
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]


@needs_laspy
def test_missing_lazrs(tmp_path, monkeypatch):
    import laspy

    path = tmp_path / "scan.laz"
    path.write_bytes(b"LASF" + bytes(400))
    monkeypatch.setattr(laspy.LazBackend, "detect_available", classmethod(lambda cls: ()))
    with pytest.raises(InputError, match=r"^reading \.laz needs the lazrs package: pip install 'puup\[las\]'$"):
        read_points(path)
    with pytest.raises(InputError, match=r"^writing \.laz needs the lazrs package: pip install 'puup\[las\]'$"):
        write_points(tmp_path / "out.laz", np.zeros((1, 3)))
    assert read_points(write_points(tmp_path / "plain.las", np.zeros((1, 3)))).format == "las"  # .las needs no lazrs


def test_laspy_is_imported_only_for_las_files():
    code = (
        "import sys, tempfile, pathlib; from puup.io import read_points, write_points; "
        "d = pathlib.Path(tempfile.mkdtemp()); read_points(write_points(d / 'a.ply', [[0.0, 1, 2]])); "
        "assert 'laspy' not in sys.modules, 'laspy imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).parents[1])


# ----------------------------------------------------------------------------------------
# Bad files
# ----------------------------------------------------------------------------------------


@needs_laspy
def test_zero_points_is_an_error(tmp_path):
    path = tmp_path / "zero.las"
    path.write_bytes(las_bytes(tmp_path, 0))
    with pytest.raises(InputError, match=r"zero\.las has no points; give a file with points"):
        read_points(path)


@pytest.mark.parametrize("suffix", [".las", ".laz"])
@pytest.mark.parametrize("content", [b"", b"  \n\n"])
def test_empty_file_is_an_error(tmp_path, suffix, content):
    path = tmp_path / f"empty{suffix}"
    path.write_bytes(content)
    with pytest.raises(InputError, match=r"empty\.la[sz] is empty; give a file with points"):
        read_points(path)


@needs_laspy
@pytest.mark.parametrize(
    ("cut", "message"),
    [
        ("junk", r"could not be read \(Invalid file signature .*\); check it is a LAS/LAZ file"),
        ("header", r"could not be read \(File is to small to be a valid LAS\)"),
        ("records", r"is truncated: its header declares 10 points but only 7 follow; re-export"),
        ("mid_record", r"is truncated: its header declares 10 points but only 5 follow"),
    ],
)
def test_corrupt_las_is_an_error(tmp_path, cut, message):
    data = las_bytes(tmp_path, 10)  # point format 0: 20 bytes a point
    data = {
        "junk": b"this is not a LAS file" * 20,
        "header": data[:100],
        "records": data[:-60],
        "mid_record": data[:-90],
    }[cut]
    path = tmp_path / "bad.las"
    path.write_bytes(data)
    with pytest.raises(InputError, match=rf"LAS file .*bad\.las {message}"):
        read_points(path)


@pytest.mark.parametrize("suffix", [LAZ])
def test_truncated_laz_is_an_error(tmp_path, suffix):
    path = write_points(tmp_path / f"t{suffix}", georeferenced_points(5000))
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(InputError, match=r"LAS file .*t\.laz could not be read \(.*\); check it is a LAS/LAZ file"):
        read_points(path)
