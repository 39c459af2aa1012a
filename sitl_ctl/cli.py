"""The ``sitl-ctl`` command.

Subcommands live beside the code they drive and are imported only when called, so
``sitl-ctl --help`` stays fast (numba and pymavlink load on demand).
"""
from __future__ import annotations

import importlib

import click

from sitl_ctl import __version__

# name -> ("module:attribute" of a click.Command, its one-line summary). The summary lives
# here so that `sitl-ctl --help` lists the commands without importing them (numba, pymavlink).
COMMANDS: dict[str, tuple[str, str]] = {
    "fly": ("sitl_ctl.runtime.cli:fly", "Fly the semi-automatic mode over MAVLink (SITL, a Pixhawk, or the embedded vehicle)."),
    "simulate": ("sitl_ctl.sim.cli:simulate", "Fly a controller offline on the thesis's quadrotor model."),
    "compare": ("sitl_ctl.compare:compare_cmd", "Every controller on the same flights: a Markdown table."),
    "replay": ("sitl_ctl.replay.cli:replay_cmd", "Replay a tlog through the estimator and controller."),
    "plot": ("sitl_ctl.plot:plot_cmd", "The thesis's figure set from a run log (.npz)."),
    "inertia": ("sitl_ctl.inertia:inertia_cmd", "Moment of inertia from a pendulum oscillation (2.10)."),
    "vehicle": ("sitl_ctl.sim.vehicle_cli:vehicle_cmd", "Run the embedded vehicle alone (an ArduCopter SITL stand-in)."),
    "bench": ("sitl_ctl.bench:bench_cmd", "Measure speed and timing against the goals."),
}


class LazyGroup(click.Group):
    def list_commands(self, ctx):
        return sorted(COMMANDS)

    def get_command(self, ctx, name):
        target = COMMANDS.get(name)
        if target is None:
            return None
        module, attr = target[0].split(":")
        return getattr(importlib.import_module(module), attr)

    def format_commands(self, ctx, formatter):
        with formatter.section("Commands"):
            formatter.write_dl([(name, COMMANDS[name][1]) for name in self.list_commands(ctx)])


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, prog_name="sitl-ctl")
def main() -> None:
    """Adaptive backstepping position control of quadrotors (thesis, Lakehead 2018).

    Flies ArduPilot/PX4 SITL or a Pixhawk over MAVLink in the thesis's semi-automatic mode
    (controller owns horizontal position and attitude, the pilot keeps the throttle), or
    its embedded vehicle when no autopilot is at hand.
    """


if __name__ == "__main__":  # pragma: no cover
    main()
