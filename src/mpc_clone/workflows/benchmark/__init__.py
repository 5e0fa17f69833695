"""`mpc-clone benchmark`: latency and throughput ratios, measured side by side in one process.

* :mod:`.expert` MPC solve latency (ours vs the paper's as it ran) and the expert's success;
* :mod:`.generate` labelled samples/s of data generation, 1 and 2 workers;
* :mod:`.latency` decision latency of the MPCs and of a policy in every runtime;
* :mod:`.train` epoch time of Lightning ``fit`` against a bare PyTorch loop.

Each module holds its flags (``add_arguments``) and its run function (``run``); ``benchmark
train``'s flags are here, so that listing the benchmarks never imports Lightning.
"""

from __future__ import annotations

import argparse
from importlib import import_module

from rich.console import Console

from mpc_clone.workflows import options

# name -> help; the module mpc_clone.workflows.benchmark.<name> holds add_arguments and run
BENCHMARKS = {
    "expert": "MPC solve latency (fast vs paper-style) and expert success",
    "generate": "labelled samples/s for 1 and 2 workers, fast vs paper-style MPC",
    "train": "epoch time of Lightning fit vs a bare PyTorch loop, and the ratio",
    "latency": "decision latency: MPCs and the policy in every runtime, side by side",
}


def add_arguments(p: argparse.ArgumentParser, chosen: str | None = None) -> None:
    """The benchmarks as sub-commands; only ``chosen``'s module is imported for its flags."""
    sub = p.add_subparsers(dest="what", required=True, metavar="BENCHMARK")
    for name, text in BENCHMARKS.items():
        bp = sub.add_parser(name, help=text, description=text)
        if name == "train":
            add_train_arguments(bp)
            bp.set_defaults(run=run_train)
        elif name == chosen:
            module = import_module(f"{__name__}.{name}")
            module.add_arguments(bp)
            bp.set_defaults(run=module.run)


def run(args: argparse.Namespace, console: Console) -> None:
    args.run(args, console)


def add_train_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, help="HDF5 dataset (file, list or shard directory)")
    p.add_argument("--epochs", type=int, default=3, help="timed epochs after one warm-up epoch")
    p.add_argument("--batch-size", type=int, default=64)


def run_train(args: argparse.Namespace, console: Console) -> None:
    options.at_least(args.epochs, 1, "--epochs")
    options.at_least(args.batch_size, 1, "--batch-size")
    from mpc_clone.core.dataset import validate

    validate(args.data)  # a missing or broken dataset is named before Lightning starts
    from mpc_clone.workflows.benchmark.train import bench_train

    bench_train(args.data, epochs=args.epochs, batch_size=args.batch_size, console=console)
