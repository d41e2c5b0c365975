"""``remmerg sim``: N simulated robots explore a world and map it, offline.

    remmerg sim WORLD.yaml --robots N --duration S [--seed K] [--stages M] --out DIR
                [--sensor range|bump] [--rate HZ] [--resolution M] [--spread M]
                [--no-glyphs] [--json]

WORLD is a ROS map YAML (occupied and unknown cells are walls) or a generated
building ``rooms:SEED`` / ``rooms:SEED:ROWSxCOLS``. Writes the layout of
CLI_CONTRACT.md: ``DIR/final/ROBOT.yaml``, ``DIR/ROBOT/stage_00.yaml ...`` and
``DIR/truth.json`` (each map frame's pose in the world frame; map frames are the
robots' odometry frames under random rigid transforms, so merging is never
trivial). The output feeds ``remmerg merge DIR/robot*`` directly.

Defaults follow the robot node: 50 Hz control and mapping (thesis 4.3), 0.1 m
cells, a short range sensor (3 m, 180 beams, 5 Hz), glyph fixes every 5 s;
``--sensor bump`` maps with the bumper and footprint only, as the thesis's
Roombas did.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

from remmerg.robot_side.sim import RangeSensor

from .common import ArgumentParser, cli_entry
from .dataset import add_fleet_args, run_fleet_command

__all__ = ["SimConfig", "main", "run"]


@dataclass(frozen=True)
class SimConfig:
    """Parsed ``remmerg sim`` options (see :func:`main`)."""

    args: argparse.Namespace


def run(config: SimConfig) -> int:
    """Simulate the fleet and write its maps and truth."""
    # The robot node's sensor (RangeSensor defaults: 3 m), not the dataset's 3.5 m one.
    return run_fleet_command(config.args, label="remmerg sim", range_sensor=RangeSensor())


def _description() -> str:
    """The module's docstring without its usage block and reST markup."""
    parts = (__doc__ or "").split("\n\n")
    title = parts[0].split(": ", 1)[-1].strip()
    return "\n\n".join([title[0].upper() + title[1:], *parts[2:]]).replace("``", "")


def parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="remmerg sim", description=_description(),
                       formatter_class=argparse.RawDescriptionHelpFormatter,
                       epilog="example: remmerg sim world.yaml --robots 4 --duration 300 --out fleet\n"
                              "exit status: 0 ok, 2 bad usage or unreadable world, 1 internal error")
    add_fleet_args(p, sensor="range", duration=None, rate=50.0, resolution=0.1)
    return p


@cli_entry("remmerg sim")
def main(argv: list[str] | None = None) -> int:
    return run(SimConfig(parser().parse_args(argv)))
