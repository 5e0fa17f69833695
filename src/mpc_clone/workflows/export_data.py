"""`mpc-clone export-data DATA [DATA ...] --format lerobot --out DIR`: the demonstrations in another
library's dataset layout.

``lerobot``: LeRobot's v3.0 layout, state-only (:mod:`mpc_clone.lerobot_format`: parquet data
files, ``meta/info.json`` with the features, fps and robot type, the episode index and the
statistics), every step bit-identical to the HDF5 files. The inputs are read as one dataset (files
in the order given, shard directories sorted), as ``check`` and ``fit`` read them.

Before any work: the flags, ``--out`` (it must not exist or be an empty directory, in a place that
can be written) and the inputs (the dataset validator: a file that is not an mpc-clone dataset is
named). The dataset is written into a temporary sibling of ``--out`` and renamed at the end: an
error or Ctrl-C leaves nothing.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from rich.console import Console
from rich.markup import escape

from mpc_clone.core.errors import InputError, Interrupted
from mpc_clone.workflows import options

FORMATS = ("lerobot",)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from mpc_clone.lerobot_format import DEFAULT_DATA_FILE_SIZE_IN_MB, DEFAULT_TASK

    p.add_argument("data", nargs="+", help="HDF5 files or shard directories, read as one dataset")
    p.add_argument("--format", required=True, choices=FORMATS, help="the dataset layout to write")
    p.add_argument("--out", required=True, help="the dataset's root directory (must not exist or be empty)")
    p.add_argument("--task", default=DEFAULT_TASK, help="the natural-language task of every episode")
    p.add_argument(
        "--data-file-size-mb",
        type=int,
        default=DEFAULT_DATA_FILE_SIZE_IN_MB,
        help="a new parquet data file once the current one would pass this size (LeRobot's data_files_size_in_mb)",
    )


def run(args: argparse.Namespace, console: Console) -> None:
    from mpc_clone.lerobot_format import CODEBASE_VERSION, export_lerobot

    options.at_least(args.data_file_size_mb, 1, "--data-file-size-mb")
    if not str(args.task).strip():
        raise InputError("--task must not be empty")
    out = options.writable_dir(args.out, "--out", empty=True)
    if any(options.same_file(out, p) for p in args.data):
        raise InputError(f"--out {out} is one of the inputs")
    try:  # export_lerobot runs the dataset validator before it writes anything (a non-dataset input is named)
        with console.status(f"writing the dataset in LeRobot's {CODEBASE_VERSION} layout"):
            info = export_lerobot(args.data, out, task=args.task, data_file_size_mb=args.data_file_size_mb)
    except KeyboardInterrupt as exc:
        raise Interrupted(f"nothing written to {out}") from exc
    files = sorted(Path(out).glob("data/chunk-*/file-*.parquet"))
    console.print(
        f"wrote {info['total_episodes']} episodes ({info['total_frames']} frames at {info['fps']} fps, robot type"
        f" {escape(str(info['robot_type']))}) in LeRobot's {info['codebase_version']} layout to {escape(str(out))}:"
        f" {len(files)} data file{'s' if len(files) != 1 else ''}, meta/info.json, meta/stats.json,"
        " meta/tasks.parquet, meta/episodes/",
        soft_wrap=True,
        highlight=False,
    )
