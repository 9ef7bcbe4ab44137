"""Seeded mutants of small valid files of every point format (bench/fuzz.py), each read in
a worker process under a memory cap and a time cap: every one ends in a PointCloud of
finite points or one line of InputError. The long run is `python bench/fuzz.py`."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import fuzz  # noqa: E402

# Mutants of each seed file in the suite (11 seed files: ~10 s on 2 cores).
MUTANTS = 200


@pytest.fixture(scope="module")
def results():
    pytest.importorskip("lazrs")
    return fuzz.fuzz_all(mutants=MUTANTS, seed=0, jobs=2, timeout=20.0, memory_mib=256)


def test_every_format_has_a_seed_file():
    names = set(fuzz.seed_files())
    assert {"ply-ascii", "ply-binary", "ply-binary-be", "pcd-ascii", "pcd-binary", "pcd-compressed", "xyz", "pts",
            "las", "laz"} <= names  # fmt: skip


@pytest.mark.parametrize("name", sorted(fuzz.seed_files()))
def test_mutants_end_in_points_or_one_input_error(results, name):
    counts, examples = results[name]
    assert sum(counts.values()) == MUTANTS
    assert {k: counts[k] for k in fuzz.BAD} == dict.fromkeys(fuzz.BAD, 0), examples
    # the mutations reach both outcomes: not all refused, not all read
    assert counts["input_error"] > 0 and counts["ok"] > 0


def test_seed_files_are_valid():
    import tempfile

    from puup.io import read_points

    with tempfile.TemporaryDirectory() as tmp:
        for name, (suffix, data) in fuzz.seed_files().items():
            path = Path(tmp) / f"{name}{suffix}"
            path.write_bytes(data)
            assert len(read_points(path).points) >= 8, name


def test_mutants_are_reproducible():
    _, data = fuzz.seed_files()["ply-ascii"]
    assert fuzz.mutant("ply-ascii", data, 0, 7) == fuzz.mutant("ply-ascii", data, 0, 7)
    assert fuzz.mutant("ply-ascii", data, 0, 7) != fuzz.mutant("ply-ascii", data, 0, 8)
