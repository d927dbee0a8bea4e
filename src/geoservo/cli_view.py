"""The ``geoservo view`` sub-command: open Rerun recordings in the Rerun viewer.

``geoservo view FILE.rrd|DIR`` opens one recording, or every ``.rrd`` in a folder
(sorted by name), in the viewer that the ``rerun-sdk`` package ships (extra
``[viewer]``). Where it is not installed, one line ``geoservo: error: ...`` names the
extra.

Exit codes: the viewer's; 2 bad input or no viewer.
"""

# ruff: noqa: T201 - a command-line front end: print is its output
from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

VIEWER_EXTRA = "pip install 'geoservo[viewer]'"


class ViewError(Exception):
    """Bad input to ``geoservo view`` (one line, printed as the error)."""


def recordings_in(path: Path) -> list[Path]:
    """``path`` itself (a ``.rrd`` file) or the ``.rrd`` files of the folder, sorted.

    Raises:
        ViewError: no such file or folder, not a ``.rrd`` file, or a folder without one.
    """
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix == ".rrd" and p.is_file())
        if not files:
            raise ViewError(f"{path}: no .rrd recording in this folder (record one with --rerun FILE.rrd)")
        return files
    if not path.exists():
        raise ViewError(f"{path}: no such file or folder")
    if path.suffix != ".rrd":
        raise ViewError(f"{path}: not a Rerun recording (expected a .rrd file or a folder of them)")
    return [path]


def viewer_executable() -> str:
    """The ``rerun`` viewer shipped with ``rerun-sdk``.

    Raises:
        ViewError: rerun-sdk is not installed (the message names the extra).
    """
    try:
        import rerun  # noqa: F401
    except ImportError as exc:
        raise ViewError(f"geoservo view needs the Rerun viewer: {VIEWER_EXTRA}") from exc
    beside = Path(sys.executable).parent / "rerun"
    exe = str(beside) if beside.is_file() else shutil.which("rerun")
    if exe is None:
        raise ViewError(f"rerun-sdk is installed without its 'rerun' viewer; reinstall: {VIEWER_EXTRA}")
    return exe


def _cmd_view(args: argparse.Namespace) -> int:
    try:
        files = recordings_in(Path(args.path))
        exe = viewer_executable()
    except ViewError as exc:
        print(f"geoservo: error: {exc}", file=sys.stderr)
        return 2
    return subprocess.call([exe, *map(str, files)])


def register(subparsers: Any) -> None:
    """Add the ``view`` sub-command to ``subparsers`` (``add_subparsers()``)."""
    p = subparsers.add_parser(
        "view",
        help="open Rerun recordings (.rrd) in the Rerun viewer (extra [viewer])",
        description=__doc__.split("\n\n")[1] if __doc__ else None,
    )
    p.add_argument("path", help="a .rrd recording, or a folder of them")
    p.set_defaults(func=_cmd_view)
