"""One builder of a dataset file's root attributes (core/dataset.py: dataset_header) for the three
writers (generation, relabelling, DAgger rounds): the same keys in the same order, the values from
each writer's own inputs."""

from __future__ import annotations

import json
from dataclasses import replace
from datetime import datetime

import pytest

from mpc_clone import __version__
from mpc_clone.core.dagger import CollectConfig
from mpc_clone.core.dataset import SCHEMA_VERSION, validate
from mpc_clone.core.expert import ExpertSpec
from mpc_clone.core.generation import PROFILES, generate, run_expert, run_header
from mpc_clone.core.relabel import RelabelConfig, relabel

# the header of every file, in the order writers put it (docs/dataset.md's root attributes)
KEYS = (
    "schema_version",
    "robot_mjcf",
    "robot_sha256",
    "site",
    "n_joints",
    "robot_assets",
    "robot_joints",
    "robot_non_arm",
    "actuation",
    "control_period",
    "expert_params",
    "seed",
    "origin",
    "round",
    "profile",
    "profile_params",
    "episodes_planned",
    "shard",
    "package_version",
    "created_at",
)


def _common(header: dict, robot, spec: ExpertSpec) -> None:
    assert tuple(header) == KEYS
    assert header["schema_version"] == SCHEMA_VERSION == 1
    assert {k: header[k] for k in robot.header_attrs()} == robot.header_attrs()
    assert (header["actuation"], header["control_period"]) == (spec.actuation, spec.control_period)
    assert header["expert_params"] == spec.to_json()
    assert header["package_version"] == __version__
    assert datetime.fromisoformat(header["created_at"]).tzinfo is not None


def test_generation_header(paper_robot):
    prof = PROFILES["coverage"]
    spec = run_expert(prof, None)
    header = run_header(paper_robot, prof, spec, seed=7, episodes=30, shard=(1, 3))
    _common(header, paper_robot, spec)
    picked = {k: header[k] for k in ("seed", "origin", "round", "profile", "episodes_planned", "shard")}
    assert picked == {"seed": 7, "origin": "expert", "round": 0, "profile": "coverage", "episodes_planned": 30,
                      "shard": "1/3"}  # fmt: skip
    assert header["profile_params"] == prof.to_json()


def test_dagger_round_header(paper_robot):
    spec = ExpertSpec(actuation="bias")
    cfg = CollectConfig(round=2, episodes=3, seed=4, beta=0.5, expert=spec, workers=2)
    header = cfg.header(paper_robot)
    _common(header, paper_robot, spec)
    picked = {k: header[k] for k in ("seed", "origin", "round", "profile", "episodes_planned", "shard")}
    assert picked == {"seed": 4, "origin": "dagger", "round": 2, "profile": "dagger", "episodes_planned": 3,
                      "shard": "0/1"}  # fmt: skip
    params = json.loads(header["profile_params"])
    assert params["beta"] == 0.5 and params["round"] == 2
    assert not {"expert", "workers", "batch"} & set(params)  # what the labels do not depend on


@pytest.fixture(scope="module")
def small_file(tmp_path_factory, paper_robot):
    path = tmp_path_factory.mktemp("header") / "d.h5"
    generate(path, 2, seed=0, robot=paper_robot, profile=replace(PROFILES["coverage"], steps=5))
    return path


def test_relabel_header(small_file, tmp_path, paper_robot):
    relabel(small_file, tmp_path / "r.h5", RelabelConfig(copies=2, seed=3))
    source, out = validate(small_file), validate(tmp_path / "r.h5")
    head = out.header
    spec = ExpertSpec.from_header(source.header)
    # HDF5 keeps attributes, not their order: every key of the schema, with these values
    assert set(KEYS) - {"robot_assets"} <= set(head)  # the assets are a dataset of their own (none here)
    assert head["schema_version"] == SCHEMA_VERSION and head["robot_sha256"] == paper_robot.sha256
    assert (head["actuation"], float(head["control_period"])) == (spec.actuation, spec.control_period)
    assert head["expert_params"] == spec.to_json()
    assert (int(head["seed"]), head["origin"], int(head["round"]), head["profile"]) == (3, "relabel", 0, "relabel")
    assert (int(head["episodes_planned"]), head["shard"]) == (4, "0/1")
    params = json.loads(head["profile_params"])
    assert params["copies"] == 2 and params["source_fingerprint"] == source.fingerprint and "workers" not in params
