"""Tests for training/checkpoint.py: checkpoints load as tensors and plain values, never as code."""

from __future__ import annotations

import sys

import pytest

torch = pytest.importorskip("torch")

from puup.errors import InputError  # noqa: E402
from training.checkpoint import load_checkpoint, save_checkpoint  # noqa: E402
from training.config import FAST  # noqa: E402


class RunsCode:
    """Unpickling this object calls exec, which writes ``marker``: what a crafted checkpoint does."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return exec, (f"open({self.marker!r}, 'w').write('ran')",)


def write_hostile_checkpoint(path, marker) -> None:
    """A .pt that looks like a checkpoint but runs code when unpickled."""
    torch.save({"model": {}, "config": {"network": FAST.network.to_dict()}, "provenance": RunsCode(marker)}, path)


def test_a_crafted_checkpoint_is_refused_without_running_it(tmp_path):
    hostile, marker = tmp_path / "hostile.pt", tmp_path / "marker"
    write_hostile_checkpoint(hostile, marker)
    # The file is really hostile: the pickle loader runs its code.
    torch.load(hostile, weights_only=False)
    assert marker.read_text() == "ran"
    marker.unlink()
    with pytest.raises(InputError, match=r"hostile.pt is not a puup training checkpoint: it holds a Python object \(exec\)") as info:
        load_checkpoint(hostile)
    assert "\n" not in str(info.value)
    assert not marker.exists()


def test_export_refuses_a_crafted_checkpoint(tmp_path, monkeypatch, capsys):
    from export.__main__ import main

    hostile, marker, out = tmp_path / "hostile.pt", tmp_path / "marker", tmp_path / "model.onnx"
    write_hostile_checkpoint(hostile, marker)
    monkeypatch.setattr(sys, "argv", ["python -m export", str(hostile), "-o", str(out)])
    with pytest.raises(SystemExit) as info:
        main()
    err = capsys.readouterr().err.strip().splitlines()
    assert info.value.code == 2 and len(err) == 1 and err[0].startswith("Error: ") and str(hostile) in err[0]
    assert not marker.exists() and not out.exists()


def test_checkpoints_round_trip_with_plain_values(tmp_path):
    import numpy as np

    rng = np.random.default_rng(5)
    rng.random(3)
    path = tmp_path / "last.pt"
    save_checkpoint(path, {"model": {"w": torch.ones(2)}, "config": FAST.to_dict(), "rng": rng.bit_generator.state,
                           "provenance": {"torch": str(torch.__version__), "steps": 3}})
    ckpt = load_checkpoint(path)
    again = np.random.default_rng()
    again.bit_generator.state = ckpt["rng"]
    assert again.random() == rng.random()
    assert torch.equal(ckpt["model"]["w"], torch.ones(2)) and ckpt["config"]["loss"]["repulsion_h"] == 0.03
    assert [p.name for p in tmp_path.iterdir()] == ["last.pt"]


def test_checkpoints_written_before_plain_provenance_still_load(tmp_path):
    # Older runs stored torch.__version__ itself (a str subclass): the one class allowed besides plain values.
    path = tmp_path / "old.pt"
    torch.save({"model": {}, "config": {"network": FAST.network.to_dict()}, "provenance": {"torch": torch.__version__}}, path)
    assert load_checkpoint(path)["provenance"]["torch"] == str(torch.__version__)


@pytest.mark.parametrize(
    ("content", "match"),
    [
        (b"not a checkpoint\n", r"bad.pt is not a puup training checkpoint \("),
        (b"", r"bad.pt is not a puup training checkpoint \("),
        ("tensor", "bad.pt is not a puup training checkpoint: no model and config"),
        ("no network", "bad.pt is not a puup training checkpoint: its config has no network"),
    ],
)
def test_other_files_are_one_line_errors_naming_the_file(tmp_path, content, match):
    path = tmp_path / "bad.pt"
    if content == "tensor":
        torch.save(torch.zeros(3), path)
    elif content == "no network":
        torch.save({"model": {}, "config": {}}, path)
    else:
        path.write_bytes(content)
    with pytest.raises(InputError, match=match) as info:
        load_checkpoint(path)
    assert "\n" not in str(info.value)
