"""What `pip install .` (not editable) ships: every package folder, and the bundled models.

An editable install finds every folder through the checkout, so a package missing from
pyproject.toml only breaks a real install (`puup upsample` failed with "No module named
'puup.io'" until puup.io was listed)."""

import fnmatch
import tomllib
from pathlib import Path

from puup import defaults

ROOT = Path(__file__).resolve().parents[1]


def test_every_package_folder_is_listed_in_pyproject():
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(config["packages"])
    found = set()
    for top in ("puup", "training", "export"):
        for folder in [ROOT / top, *sorted(p for p in (ROOT / top).rglob("*") if p.is_dir())]:
            if "__pycache__" in folder.parts:
                continue
            if (folder / "__init__.py").is_file() or any(folder.glob("*.onnx")):
                found.add(".".join(folder.relative_to(ROOT).parts))
    assert "puup.io" in found and "puup.models" in found
    assert found == listed, f"pyproject.toml [tool.setuptools] packages must list {sorted(found)}, has {sorted(listed)}"


def test_the_bundled_models_and_their_card_are_package_data():
    patterns = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["puup.models"]
    names = [defaults.DEFAULT_MODEL_NAME, defaults.NOISY_MODEL_NAME, "punet_x4_int8.onnx", "punet_x4_noisy_int8.onnx",
             "README.md"]
    for name in names:
        assert (ROOT / "puup" / "models" / name).is_file(), name
        assert any(fnmatch.fnmatch(name, p) for p in patterns), f"{name} matches none of {patterns}"
