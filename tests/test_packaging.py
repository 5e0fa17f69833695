"""The wheel carries every package and the configs (what an installed `mpc-clone` reads)."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).parent.parent


def _setuptools() -> dict:
    tomllib = pytest.importorskip("tomllib")
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]


def test_every_package_directory_is_listed():
    cfg = _setuptools()
    dirs = {name: ROOT / path for name, path in cfg["package-dir"].items() if name}
    dirs["mpc_clone"] = ROOT / cfg["package-dir"][""] / "mpc_clone"
    found = set()
    for name, root in dirs.items():
        for init in root.rglob("__init__.py"):
            rel = init.parent.relative_to(root).parts
            found.add(".".join((name, *rel)))
    assert found == set(cfg["packages"])


def test_the_configs_are_package_data():
    cfg = _setuptools()
    assert cfg["package-dir"]["mpc_clone.configs"] == "configs"
    assert "*.yaml" in cfg["package-data"]["mpc_clone.configs"]
    assert (ROOT / "configs" / "base.yaml").is_file()
