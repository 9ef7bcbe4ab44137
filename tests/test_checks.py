import numpy as np
import pytest

from puup.checks import check_mesh, check_points, check_shape

TRIANGLE_V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
TRIANGLE_F = np.array([[0, 1, 2]])


class Shaped:
    """Anything with a ``shape`` (a torch tensor, say) is checked by its shape alone."""

    def __init__(self, *shape):
        self.shape = shape


@pytest.mark.parametrize(
    ("array", "shape", "match"),
    [
        (np.zeros((4, 2)), ("N", 3), r"x must have shape \(N, 3\), got \(4, 2\)"),
        (np.zeros(3), ("N", 3), r"x must have shape \(N, 3\), got \(3,\)"),
        (Shaped(8, 3), ("B", "M", 3), r"x must have shape \(B, M, 3\), got \(8, 3\)"),
        (Shaped(2, 7, 3), ("B", 8, 3), r"x must have shape \(B, 8, 3\), got \(2, 7, 3\)"),
        ([[0.0, 0, 0]], ("N", 3), r"x must have shape \(N, 3\), got list"),
    ],
)
def test_check_shape_rejects(array, shape, match):
    with pytest.raises(ValueError, match=match):
        check_shape(array, shape, name="x")


def test_check_shape_accepts_any_size_where_a_letter_stands():
    check_shape(np.zeros((0, 3)), ("N", 3), name="x")
    check_shape(Shaped(2, 8, 3), ("B", 8, 3), name="x")


def test_check_points_keeps_or_converts_the_array():
    ints = np.arange(6).reshape(2, 3)
    assert check_points(ints) is ints  # no dtype: as it came
    assert check_points(ints, dtype=np.float64).dtype == np.float64
    floats = np.zeros((2, 3))
    assert check_points(floats, dtype=np.float64, finite=True) is floats  # no copy
    assert check_points(np.zeros((0, 3))).shape == (0, 3)


@pytest.mark.parametrize(
    ("points", "options", "error", "match"),
    [
        ([[0.0, 0, 0]], {}, TypeError, "points must be a numpy array, got list"),
        (np.zeros((4, 2)), {}, ValueError, r"points must have shape \(N, 3\), got \(4, 2\)"),
        (np.zeros((0, 3)), {"min_points": 1}, ValueError, "points is empty: give at least 1 point$"),
        (np.zeros((0, 3)), {"min_points": 4}, ValueError, "points is empty: give at least 4 points"),
        (np.zeros((3, 3)), {"min_points": 4}, ValueError, "points needs at least 4 points, got 3"),
        (np.zeros((2, 3), bool), {"dtype": np.float64}, TypeError, "points must be a float array, got dtype bool"),
        (
            np.array([[0.0, 0, 0], [np.nan, 0, 0], [0, np.inf, 1]]),
            {"dtype": np.float64, "finite": True},
            ValueError,
            "points must be finite, got non-finite coordinates in 2 of 3 points",
        ),
    ],
)
def test_check_points_rejects(points, options, error, match):
    with pytest.raises(error, match=match):
        check_points(points, **options)


def test_check_points_names_the_parameter():
    with pytest.raises(ValueError, match=r"queries must have shape \(N, 3\)"):
        check_points(np.zeros((2, 2)), name="queries")


def test_check_mesh_converts():
    vertices, faces = check_mesh(TRIANGLE_V.astype(np.float32), TRIANGLE_F.astype(np.int32))
    assert vertices.dtype == np.float64 and faces.dtype == np.int64
    vertices, faces = check_mesh(TRIANGLE_V, np.zeros((0, 3)), allow_empty=True)
    assert faces.shape == (0, 3) and faces.dtype == np.int64


@pytest.mark.parametrize(
    ("vertices", "faces", "options", "error", "match"),
    [
        (np.zeros((3, 2)), TRIANGLE_F, {}, ValueError, r"^vertices must have shape \(V, 3\), got \(3, 2\)"),
        (TRIANGLE_V, np.zeros((1, 4), int), {}, ValueError, r"^faces must have shape \(F, 3\), got \(1, 4\)"),
        (TRIANGLE_V.astype(bool), TRIANGLE_F, {}, TypeError, "vertices must be a float array, got dtype bool"),
        (TRIANGLE_V, np.zeros((0, 3), int), {}, ValueError, r"faces is empty \(shape \(0, 3\)\): the mesh has no faces"),
        (TRIANGLE_V, TRIANGLE_F.astype(float), {}, TypeError, "faces must hold integer vertex indices, got dtype float64"),
        (TRIANGLE_V, TRIANGLE_F + 1, {}, ValueError, r"faces index vertices 0\.\.2, got 1\.\.3"),
        (TRIANGLE_V, TRIANGLE_F - 1, {}, ValueError, r"faces index vertices 0\.\.2, got -1\.\.1"),
        (
            TRIANGLE_V + [[0, 0, 0], [np.nan, 0, 0], [0, np.inf, 0]], TRIANGLE_F, {"finite": True}, ValueError,
            "vertices must be finite, got non-finite coordinates in 2 of 3 vertices",
        ),
        (np.zeros((3, 2)), TRIANGLE_F, {"name": "mesh"}, ValueError, r"^mesh vertices must have shape \(V, 3\)"),
    ],
)
def test_check_mesh_rejects(vertices, faces, options, error, match):
    with pytest.raises(error, match=match):
        check_mesh(vertices, faces, **options)
