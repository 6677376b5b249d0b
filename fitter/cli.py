"""What every script in ``scripts/`` shares: how a fatal error reaches the user.

A user's mistake (a missing or corrupt file, a bad option value, a checkpoint of another fit) ends the script
with one line, ``error: <message naming the file>``, and exit status 2; a traceback would bury that line under
frames of code the user did not write. Anything else is a bug in cmfit and keeps its traceback. ``--debug``
shows the traceback of user errors too.

cmfit's own errors are ValueErrors whose message names the file (CollectionError, TemplateError, MeshFileError,
CheckpointError, EvaluationError); OSErrors name theirs. A plain ValueError may also come from a bug deep in
numpy or torch, so its line says how to see where it came from.
"""
from __future__ import annotations

import argparse
import functools
import json
import logging
import sys
from pathlib import Path
from typing import Callable, Iterable, Mapping

__all__ = ["UsageError", "add_common", "entry", "run", "read_json", "config_from_file", "given", "setup_logging"]


class UsageError(ValueError):
    """A bad command line or option file; the message names the option or the file."""


def _named_errors() -> tuple[type, ...]:
    # imported here so that a script's --help does not pay for torch
    from deformable.io import MeshFileError
    from deformable.template import TemplateError
    from fitter.checkpoint import CheckpointError
    from fitter.inputs.collection import CollectionError
    from fitter.results.evaluate import EvaluationError
    return UsageError, CollectionError, TemplateError, MeshFileError, CheckpointError, EvaluationError


def add_common(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Options every script takes (``--debug``)."""
    parser.add_argument("--debug", action="store_true", help="show the Python traceback of an error, and debug logs")
    return parser


def setup_logging(debug: bool = False, quiet: bool = False) -> None:
    """INFO logs (DEBUG with ``debug``); ``quiet``: warnings only (the ranks but 0 of a distributed run)."""
    level = logging.DEBUG if debug else logging.WARNING if quiet else logging.INFO
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")


def message(e: BaseException) -> str:
    """The one line a user sees for an error."""
    if isinstance(e, OSError) and e.filename is not None:
        return f"{e.filename}: {e.strerror or e}"
    text = str(e) or type(e).__name__
    if isinstance(e, _named_errors()):
        return text
    return f"{text} ({type(e).__name__}; --debug shows where it came from)"


def run(main: Callable[[list[str]], int | None], argv: list[str] | None = None) -> int:
    """Call ``main(argv)`` and turn a user error into ``error: ...`` on stderr and exit status 2.

    KeyboardInterrupt gives status 130 (a checkpointed fit resumes with ``--resume``). Other exceptions propagate
    with their traceback: they are bugs.
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    debug = "--debug" in argv
    try:
        rc = main(argv)
    except KeyboardInterrupt:
        if debug:
            raise
        print("error: interrupted", file=sys.stderr)
        return 130
    except (ValueError, OSError) as e:
        if debug:
            raise
        print(f"error: {message(e)}", file=sys.stderr)
        return 2
    return 0 if rc is None else int(rc)


def entry(main: Callable[[list[str]], int | None]) -> Callable[[list[str] | None], int]:
    """Decorate a script's ``main(argv)`` so that calling it (tests do, and ``sys.exit(main())``) goes through
    :func:`run`."""
    @functools.wraps(main)
    def wrapped(argv: list[str] | None = None) -> int:
        return run(main, argv)
    return wrapped


def read_json(path: str | Path, what: str = "options file"):
    """A JSON file given on the command line (``--config``).

    Raises:
        UsageError naming the file when it is missing, unreadable or not JSON.
    """
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise UsageError(f"{path}: no such {what}") from None
    except IsADirectoryError:
        raise UsageError(f"{path}: is a folder, not a JSON {what}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise UsageError(f"{path}: cannot read {what} ({e})") from None
    except json.JSONDecodeError as e:
        raise UsageError(f"{path}: invalid JSON ({e})") from None


def config_from_file(path: str | Path, from_json: Callable[[dict], object]):
    """``from_json`` of a JSON options file, with any complaint about its contents naming the file."""
    d = read_json(path)
    if not isinstance(d, dict):
        raise UsageError(f"{path}: expected a JSON object of settings, got {type(d).__name__}")
    try:
        return from_json(d)
    except (TypeError, ValueError) as e:
        raise UsageError(f"{path}: {e}") from None


def given(args: argparse.Namespace, names: Iterable[str] | Mapping[str, str]) -> dict:
    """The settings among ``names`` that the command line gave, as ``{config field: value}``.

    Every script follows one rule: a ``--config`` file's values replace the dataclass defaults, and options given
    on the command line replace both. An option that maps to a config field is therefore declared with
    ``default=argparse.SUPPRESS``: argparse then leaves it out of ``args`` unless it was typed, so a value equal to
    the default (``--epochs 960``) still overrides a config file's (240).

    Args:
        args: the parsed command line.
        names: argparse destinations that are config fields of the same name, or ``{destination: field}``.

    Returns:
        ``{field: value}`` for the destinations present in ``args``.
    """
    fields = names if isinstance(names, Mapping) else {n: n for n in names}
    present = vars(args)
    return {field: present[dest] for dest, field in fields.items() if dest in present}
