"""Where a run's Rerun stream goes: the ``--rerun`` and ``--log-every`` options (no rerun import).

    --rerun spawn              start a viewer and stream to it
    --rerun connect[=URL]      stream to a running viewer (default rerun+http://127.0.0.1:9876/proxy)
    --rerun save FILE.rrd      write a recording to open later with `rerun FILE.rrd`
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

from warp_tumbler.errors import UserError

MODES = ("spawn", "connect", "save")
URL_SCHEMES = ("rerun://", "rerun+http://", "rerun+https://")
USAGE = "--rerun spawn | --rerun connect[=URL] | --rerun save FILE.rrd"


@dataclass(frozen=True, kw_only=True)
class RerunTarget:
    """One Rerun sink."""

    mode: str
    """'spawn', 'connect' or 'save'."""
    url: str | None = None
    """connect: the viewer's gRPC URL; None means Rerun's default."""
    path: Path | None = None
    """save: the .rrd file to write."""

    def describe(self) -> str:
        if self.mode == "save":
            return f"recording to {self.path}"
        if self.mode == "connect":
            return f"streaming to the viewer at {self.url or 'rerun+http://127.0.0.1:9876/proxy'}"
        return "streaming to a new viewer"


def add_rerun_options(parser: argparse.ArgumentParser, *, default_every: str = "1") -> None:
    parser.add_argument("--rerun", nargs="+", metavar=("MODE", "FILE"), default=None,
                        help="stream to the Rerun viewer: 'spawn' (start one), 'connect[=URL]' (a running one, "
                             "default rerun+http://127.0.0.1:9876/proxy) or 'save FILE.rrd'; needs rerun-sdk "
                             "(pip install -e '.[viz]')")
    parser.add_argument("--log-every", type=int, default=None, metavar="K",
                        help=f"with --rerun: log every K-th snapshot (default {default_every})")


def parse_rerun_target(values: list[str] | None) -> RerunTarget | None:
    """The sink named by ``--rerun`` values (None if the option was not given)."""
    if values is None:
        return None
    head, _, inline = values[0].partition("=")
    rest = values[1:]
    if head not in MODES:
        raise UserError(f"--rerun {values[0]}: unknown mode (use {USAGE})")
    if inline and rest:
        raise UserError(f"--rerun {' '.join(values)}: one value too many (use {USAGE})")
    value = inline or (rest[0] if rest else None)
    if len(rest) > 1 or (head == "spawn" and value is not None):
        raise UserError(f"--rerun {' '.join(values)}: unexpected {' '.join(rest or [value])!r} "
                        f"(use {USAGE}; give the scene or run file before --rerun)")
    if head == "spawn":
        return RerunTarget(mode="spawn")
    if head == "connect":
        if value is not None and not value.startswith(URL_SCHEMES):
            raise UserError(f"--rerun connect={value}: the URL must start with one of {', '.join(URL_SCHEMES)} "
                            "(e.g. rerun+http://127.0.0.1:9876/proxy)")
        return RerunTarget(mode="connect", url=value)
    if value is None:
        raise UserError("--rerun save: name the recording file (--rerun save FILE.rrd)")
    path = Path(value)
    if path.suffix != ".rrd":
        # also catches a scene name swallowed by the option: `--rerun save test_tiny`
        raise UserError(f"--rerun save {value}: the recording file must end in .rrd")
    return RerunTarget(mode="save", path=path)


def log_every_from(args: argparse.Namespace, target: RerunTarget | None) -> int:
    """The validated ``--log-every`` value (1 if not given)."""
    if args.log_every is None:
        return 1
    if target is None:
        raise UserError("--log-every applies to the Rerun stream: add --rerun spawn|connect|save FILE.rrd")
    if args.log_every < 1:
        raise UserError(f"--log-every {args.log_every}: must be >= 1")
    return args.log_every


def check_recording_path(target: RerunTarget | None, *, overwrite: bool) -> None:
    """Refuse to replace an existing .rrd file unless asked to (as for the run file)."""
    if target is not None and target.mode == "save" and target.path.exists() and not overwrite:
        raise UserError(f"{target.path} exists; pass --overwrite to replace it, or choose another .rrd file")
