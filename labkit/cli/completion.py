"""labkit completion: the shell completion script (shtab), generated from the parser itself,
so it always knows every command and option."""
from __future__ import annotations

from labkit.cli.common import add_command

# Arguments that name a file or a folder (by dest), so the shell offers paths for them.
FILES = {"procedure", "station", "session", "sessions", "raw", "file", "into", "warm_start",
         "calibration", "nav_config", "scenario", "export_model", "log_file", "station_file"}
FOLDERS = {"out"}
FILE_OUTS = {"labkit schema"}       # their -o is a file


def add_completion(sub) -> None:
    c = add_command(sub, "completion", help="print the shell completion script (bash or zsh)",
                    description="Print the completion script for your shell. Load it once per "
                    "shell with `eval \"$(labkit completion bash)\"` (bash; in ~/.bashrc to keep "
                    "it), or write `labkit completion zsh` into a file named _labkit on zsh's "
                    "$fpath.")
    c.add_argument("shell", choices=["bash", "zsh"], help="the shell: bash or zsh")
    c.set_defaults(handler=cmd_completion)


def _mark(parser) -> None:
    import argparse

    import shtab

    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                _mark(sub)
        elif action.dest in FOLDERS and parser.prog not in FILE_OUTS:
            action.complete = shtab.DIRECTORY
        elif action.dest in FILES or action.dest in FOLDERS:
            action.complete = shtab.FILE


def cmd_completion(a) -> int:
    import shtab

    from labkit.cli.app import build_parser

    parser = build_parser()
    _mark(parser)
    print(shtab.complete(parser, shell=a.shell))
    return 0
