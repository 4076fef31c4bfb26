"""labkit command line, one module per command group, each command's arguments beside its
handler. A handler reads its parsed arguments, calls the library, prints and returns an exit
status. User mistakes print one clear line and exit 2; never a traceback."""
from labkit.cli.app import build_parser, entry, main

__all__ = ["build_parser", "entry", "main"]
