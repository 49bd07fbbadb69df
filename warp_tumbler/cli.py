"""The `warp-tumbler` command line.

Each sub-command lives in its own module exposing ``add_cli(subparsers)``, which adds its parser and
sets ``func`` (called with the parsed arguments, returning an exit code). User errors raise
``UserError`` (or ConfigError) and are printed without a traceback, exit code 2. Ctrl-C (SIGINT)
and SIGTERM stop a command cleanly (a run closes its file with status "interrupted"), exit codes 130
and 143.
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
import threading

from warp_tumbler import __version__
from warp_tumbler.errors import Terminated, UserError

# one line per sub-command module; each defines add_cli(subparsers)
COMMAND_MODULES = [
    "warp_tumbler.simulate_command",
    "warp_tumbler.gather",
    "warp_tumbler.analysis",
    "warp_tumbler.view",
    "warp_tumbler.bench",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="warp-tumbler", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"warp-tumbler {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).add_cli(sub)
    return parser


def _terminate(signum, frame):
    """SIGTERM: raise Terminated where the program is; later ones are ignored while it cleans up."""
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    raise Terminated


def main(argv: list[str] | None = None) -> int:
    from warp_tumbler.config import ConfigError

    args = build_parser().parse_args(argv)
    handled = threading.current_thread() is threading.main_thread()  # only there can Python handle signals
    if handled:
        previous = signal.signal(signal.SIGTERM, _terminate)
    try:
        return int(args.func(args) or 0)
    except (UserError, ConfigError) as e:
        print(f"warp-tumbler {args.command}: error: {e}", file=sys.stderr)
        return 2
    except Terminated:
        print(f"\nwarp-tumbler {args.command}: terminated (SIGTERM)", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        print(f"\nwarp-tumbler {args.command}: interrupted", file=sys.stderr)
        return 130
    finally:
        if handled:
            signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)


if __name__ == "__main__":
    sys.exit(main())
