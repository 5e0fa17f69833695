"""MJCF in, one model out: the shipped arms, a file bundled into one text plus the bytes of every
mesh, texture, height field and skin it uses, and the compiler's errors as :class:`RobotModelError`.

A model loaded from a file travels as one MJCF text (``<include>`` merged) plus its asset files
(``meshdir``/``texturedir`` resolved and removed; files keyed by their path relative to the model's
directory).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources
from pathlib import Path, PurePosixPath
from typing import Any

import mujoco

from mpc_clone.core.robot.common import RobotModelError


def paper_arm_path() -> Path:
    """Path of the paper's 3-DOF arm MJCF shipped inside the package."""
    return asset_path("arm3dof.xml")


def asset_path(name: str) -> Path:
    """Path of a model shipped in ``mpc_clone/core/assets`` (``arm7dof_table.xml``, ``servo6dof/arm.xml``)."""
    return Path(str(resources.files("mpc_clone.core") / "assets" / name))


@dataclass(frozen=True)
class _FileRef:
    kind: str  # mesh, texture, hfield, skin
    name: str
    element: Any  # the MjSpec element
    attr: str  # "file" or "cubefiles[i]"
    value: str


def _file_refs(spec: mujoco.MjSpec) -> list[_FileRef]:
    refs: list[_FileRef] = []
    for kind, items in (("mesh", spec.meshes), ("hfield", spec.hfields), ("skin", spec.skins)):
        for el in items:
            if el.file:
                refs.append(_FileRef(kind, el.name, el, "file", el.file))
    for el in spec.textures:
        if el.file:
            refs.append(_FileRef("texture", el.name, el, "file", el.file))
        for i, f in enumerate(list(el.cubefiles)):
            if f:
                refs.append(_FileRef("texture", el.name, el, f"cubefiles[{i}]", f))
    return refs


def _set_ref(ref: _FileRef, value: str) -> None:
    if ref.attr == "file":
        ref.element.file = value
    else:
        i = int(ref.attr[len("cubefiles[") : -1])
        files = list(ref.element.cubefiles)
        files[i] = value
        ref.element.cubefiles = files


def _ref_dir(spec: mujoco.MjSpec, kind: str) -> str:
    return (spec.texturedir if kind == "texture" else spec.meshdir) or ""


def _spec_from(source: str, text: str | None = None, path: Path | None = None) -> mujoco.MjSpec:
    try:
        return mujoco.MjSpec.from_file(str(path)) if path is not None else mujoco.MjSpec.from_string(text)
    except Exception as exc:
        raise RobotModelError(f"cannot parse MJCF {source}: {exc}") from exc


def load_path(path: Path) -> tuple[str, dict[str, bytes]]:
    """(MJCF text, assets) of a model file: verbatim text when it uses no other file."""
    text = path.read_text()
    spec = _spec_from(str(path), path=path)
    refs = _file_refs(spec)
    if not refs and "<include" not in text:
        return text, {}
    base = path.parent.resolve()
    assets: dict[str, bytes] = {}
    by_file: dict[Path, str] = {}
    for ref in refs:
        rel = os.path.basename(ref.value) if spec.strippath else ref.value
        full = Path(rel) if os.path.isabs(rel) else base / _ref_dir(spec, ref.kind) / rel
        full = Path(os.path.normpath(full.resolve()))
        if not full.is_file():
            raise RobotModelError(
                f"MJCF {path}: {ref.kind} {ref.name or '(unnamed)'!r} uses {full}, which does not exist"
            )
        key = by_file.get(full)
        if key is None:
            try:
                key = PurePosixPath(full.relative_to(base)).as_posix()
            except ValueError:
                key = f"assets/{full.name}"
            stem, n = key, 1
            while key in assets:
                key, n = f"{stem}.{n}", n + 1
            assets[key] = full.read_bytes()
            by_file[full] = key
        _set_ref(ref, key)
    spec.meshdir = ""
    spec.texturedir = ""
    try:
        xml = spec.to_xml()
    except Exception as exc:
        raise RobotModelError(f"MJCF {path} cannot be written back as one text: {exc}") from exc
    return xml, assets


def check_text_assets(xml: str, assets: Mapping[str, bytes], source: str) -> str:
    """The text to keep for an (xml, assets) model: verbatim when its file references are asset
    names, else normalised (``meshdir``/``texturedir`` folded into the names)."""
    if "file" not in xml:
        return xml
    spec = _spec_from(source, text=xml)
    refs = _file_refs(spec)
    if not refs:
        return xml
    dirs = bool(spec.meshdir or spec.texturedir)
    for ref in refs:
        key = PurePosixPath(os.path.normpath(os.path.join(_ref_dir(spec, ref.kind), ref.value))).as_posix()
        if key not in assets:
            raise RobotModelError(
                f"MJCF {source}: {ref.kind} {ref.name or '(unnamed)'!r} uses file {key!r}, which is not among the"
                f" model's assets ({sorted(assets) or 'none'})"
            )
        if dirs:
            _set_ref(ref, key)
    if not dirs:
        return xml
    spec.meshdir = ""
    spec.texturedir = ""
    return spec.to_xml()


def compile_model(xml: str, assets: Mapping[str, bytes], source: str) -> mujoco.MjModel:
    try:
        return (
            mujoco.MjModel.from_xml_string(xml, assets=dict(assets)) if assets else mujoco.MjModel.from_xml_string(xml)
        )
    except Exception as exc:  # mujoco raises ValueError with the compiler's message
        raise RobotModelError(f"cannot compile MJCF {source}: {exc}") from exc
