"""The wheel carries every package, its data files and the configs (what an installed `mpc-clone` reads),
and setuptools has nothing to warn about in the packaging metadata."""

from __future__ import annotations

import fnmatch
from pathlib import Path

import pytest

ROOT = Path(__file__).parent.parent


def _pyproject() -> dict:
    tomllib = pytest.importorskip("tomllib")
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def _setuptools() -> dict:
    return _pyproject()["tool"]["setuptools"]


def _package_dirs(cfg: dict) -> dict[str, Path]:
    """Every directory that ships something (modules or data files), by dotted package name."""
    roots = {name: ROOT / path for name, path in cfg["package-dir"].items() if name}
    roots["mpc_clone"] = ROOT / cfg["package-dir"][""] / "mpc_clone"
    found: dict[str, Path] = {}
    for name, root in roots.items():
        for d in [root, *(p for p in root.rglob("*") if p.is_dir())]:
            rel = d.relative_to(root).parts
            if "__pycache__" in rel or not any(f.is_file() for f in d.iterdir()):
                continue
            found[".".join((name, *rel))] = d
    return found


def test_every_package_directory_is_listed():
    # a directory of data files (the MJCF assets) is a package too: setuptools warns about (and will
    # stop shipping) data directories that are not in `packages`
    cfg = _setuptools()
    assert set(_package_dirs(cfg)) == set(cfg["packages"])


def test_every_data_file_is_package_data():
    cfg = _setuptools()
    data = cfg["package-data"]
    for name, d in _package_dirs(cfg).items():
        for f in d.iterdir():
            if f.is_file() and f.suffix not in (".py", ".pyc"):
                patterns = data.get(name, [])
                assert any(fnmatch.fnmatch(f.name, p) for p in patterns), f"{f} is not package data of {name}"


def test_the_configs_are_package_data():
    cfg = _setuptools()
    assert cfg["package-dir"]["mpc_clone.configs"] == "configs"
    assert "*.yaml" in cfg["package-data"]["mpc_clone.configs"]
    assert (ROOT / "configs" / "base.yaml").is_file()


def test_license_is_an_spdx_expression():
    # setuptools >= 77 deprecates the `{ text = ... }` table (a page of warnings on every install)
    project = _pyproject()
    assert project["project"]["license"] == "MIT"
    assert project["project"]["requires-python"] == ">=3.10"
    assert any(r.startswith("setuptools>=77") for r in project["build-system"]["requires"])
    for pattern in project["project"].get("license-files", []):  # explicit patterns must match (or it warns)
        assert list(ROOT.glob(pattern)), pattern
