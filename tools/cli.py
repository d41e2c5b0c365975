"""The ``remmerg`` command: a thin dispatcher.

Each subcommand lives in its own module and is imported only when it runs, so
``remmerg pair`` never loads zenoh. Every module exposes ``main(argv) -> int``.
"""

from __future__ import annotations

import importlib
import os
import sys

#: name -> (module, one-line summary). Modules are imported lazily.
COMMANDS: dict[str, tuple[str, str]] = {
    "eval": ("remmerg.tools.cmd_eval", "EvaLIM score of one given transform between two maps"),
    "pair": ("remmerg.tools.cmd_pair", "local map merging of two maps (Hough spectrum + EvaLIM)"),
    "merge": ("remmerg.tools.cmd_merge", "offline global map merging (ReMMerg) over a fleet's maps"),
    "experiments": ("remmerg.tools.cmd_experiments", "the thesis's parameter sweep and hypothesis-set analysis over fleets"),
    "sim": ("remmerg.tools.sim", "fleet simulator: N robots explore a world and map it"),
    "dataset": ("remmerg.tools.dataset", "make test fleets (maps + ground truth) from a real map"),
    "demo": ("remmerg.tools.demo", "the whole distributed system on loopback, with the viewer"),
    "view": ("remmerg.tools.viewer", "live web viewer of a fleet's global map"),
    "robot": ("remmerg.node.robot", "robot node: map and publish a local map over Zenoh"),
    "merger": ("remmerg.node.merge_service_process", "merger node: run ReMMerg and publish the hypothesis tree"),
    "worker": ("remmerg.node.worker", "merge worker: computes the merger's local merges, farmed out over Zenoh"),
    "ros2": ("remmerg.node.ros2_gateway", "gateway to a ROS 2 fleet: OccupancyGrid maps in, global map + TF out"),
    "router": ("remmerg.node.router", "a Zenoh router for fleets spanning several machines"),
    "emulator": ("remmerg.tools.roomba_emulator", "a fake Roomba on a pseudo-terminal (Open Interface)"),
}


def _usage() -> str:
    width = max(map(len, COMMANDS))
    lines = [
        "usage: remmerg COMMAND [ARGS...]",
        "",
        "ReMMerg: reliable, reversible map merging for robot fleets.",
        "",
        "commands:",
    ]
    lines += [f"  {name.ljust(width)}  {summary}" for name, (_, summary) in COMMANDS.items()]
    lines += ["", "Run 'remmerg COMMAND --help' for a command's options."]
    return "\n".join(lines)


def silence_opencv() -> None:
    """Keep OpenCV's own log lines off stderr, in this process and its children.

    The contract gives an error one line on stderr; OpenCV would add its
    ``[ WARN:...]`` lines (a damaged image, a camera that cannot open).
    """
    os.environ["OPENCV_LOG_LEVEL"] = "SILENT"  # read when cv2 is first imported
    cv2 = sys.modules.get("cv2")
    if cv2 is not None:  # already imported (by the remmerg package, or a caller)
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    silence_opencv()
    if not args or args[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    if args[0] == "--version":
        from remmerg import __version__

        print(f"remmerg {__version__}")
        return 0
    name, rest = args[0], args[1:]
    if name not in COMMANDS:
        print(f"remmerg: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module_name = COMMANDS[name][0]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name == module_name:
            print(f"remmerg: command {name!r} is not available in this build", file=sys.stderr)
            return 1
        raise
    return int(module.main(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
