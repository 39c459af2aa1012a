"""Options that several commands share, built from the registry so that every command offers
the same choices for the same option (``--controller``, ``--trajectory``).

Importing this stays light (click and the registry's Enums; no numba): ``--help`` is fast.
"""
from __future__ import annotations

from typing import Any

import click

from sitl_ctl.control.registry import controller_names, trajectory_names

__all__ = ["TrajectoryParam", "controller_option", "trajectory_epilog", "trajectory_help"]


class TrajectoryParam(click.ParamType):
    """``NAME`` or ``NAME:key=value,...`` -> ``TrajectorySpec`` (control.trajectory_spec).

    Bad names, unknown keys and bad values fail as click errors of one line naming the key.
    ``rc=False``: only the kinds an offline simulation can fly (no pilot sticks there).
    """

    name = "trajectory"

    def __init__(self, rc: bool = True) -> None:
        self.rc = rc

    def get_metavar(self, param: click.Parameter, ctx: click.Context | None = None) -> str:
        return "NAME[:KEY=VALUE,...]"

    def convert(self, value: Any, param, ctx):
        from sitl_ctl.control.trajectory_spec import TrajectorySpec, TrajectorySpecError, parse_trajectory

        if isinstance(value, TrajectorySpec):
            return value
        try:
            return parse_trajectory(value, rc=self.rc)
        except TrajectorySpecError as exc:
            self.fail(str(exc), param, ctx)

    def shell_complete(self, ctx, param, incomplete):
        from click.shell_completion import CompletionItem

        return [CompletionItem(n) for n in trajectory_names(self.rc) if n.startswith(incomplete)]


def trajectory_help(rc: bool = True) -> str:
    """The option's one-paragraph help: the names (the keys are in the command's epilog)."""
    return f"{', '.join(trajectory_names(rc))}; keys and units below."


def trajectory_epilog(rc: bool = True) -> str:
    from sitl_ctl.control.trajectory_spec import keys_help

    return keys_help(rc)


def controller_option(default: str | None, help: str = "Position controller.", **kw):
    """``--controller`` with the registry's names."""
    return click.option("--controller", type=click.Choice(controller_names()), default=default,
                        show_default=default is not None, help=help, **kw)
