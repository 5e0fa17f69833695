"""``mpc-clone study``: its flags and ``--config FILE`` come from :class:`~.settings.StudySettings`
(the budget is the nested ``budget`` field: ``--budget.epochs 2`` or a ``budget:`` mapping in the
file); ``--print_config`` writes a file that ``--config`` reads back unchanged."""

from __future__ import annotations

from dataclasses import replace

from rich.console import Console

from mpc_clone.workflows.study.settings import StudySettings

INTERNAL = ("command",)  # the command line itself, recorded for the report


def main(argv: list[str], console: Console) -> None:
    from mpc_clone.workflows.settings_parser import parse_settings, settings_parser
    from mpc_clone.workflows.study.run import run_study

    parser = settings_parser(
        StudySettings, "mpc-clone study", "the paper's whole study on Ray Tune, beside its numbers", skip=INTERNAL
    )
    settings = parse_settings(parser, StudySettings, argv, skip=INTERNAL)
    run_study(replace(settings, command=" ".join(["mpc-clone", "study", *argv])), console)
