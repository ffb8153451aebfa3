"""What every ``phalanx`` command shares: lazy subcommands, friendly errors, verbosity.

The command modules (``coordinator.cli.data``, ``.track``, ``.calibrate``,
``.bench``) import only click at the top; each command imports its
computation inside its function, so that ``phalanx --help`` and
``phalanx CMD --help`` never load numpy, scipy, scikit-learn, OpenCV or Warp.
"""
from __future__ import annotations

import functools
import importlib
import sys
import traceback
from collections.abc import Callable

import click

from common.errors import FormatError, MissingExtra, ServiceError

# the errors a user can act on: a file's format, a bad value, a file in the
# way or missing, the distributed service giving up (no worker, no answer),
# an optional extra the command needs and does not find
EXPECTED = (FormatError, ValueError, FileExistsError, FileNotFoundError, ServiceError, MissingExtra)


class LazyGroup(click.Group):
    """A group whose subcommands are imported when first asked for.

    ``lazy_subcommands`` maps a command name to ``"module:attribute"``
    (click's documented pattern for lazily loaded subcommands).
    """

    def __init__(self, *args, lazy_subcommands: dict[str, str] | None = None, **kwargs):
        super().__init__(*args, **kwargs)
        self.lazy_subcommands = dict(lazy_subcommands or {})

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(set(super().list_commands(ctx)) | set(self.lazy_subcommands))

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        if cmd_name in self.lazy_subcommands:
            return self._load(cmd_name)
        return super().get_command(ctx, cmd_name)

    def _load(self, cmd_name: str) -> click.Command:
        module_name, attr = self.lazy_subcommands[cmd_name].split(":")
        cmd = getattr(importlib.import_module(module_name), attr)
        if not isinstance(cmd, click.Command):
            raise TypeError(f"{self.lazy_subcommands[cmd_name]} is not a click command")
        return cmd


def is_verbose() -> bool:
    """Whether ``phalanx -v`` was given (False outside a click context)."""
    ctx = click.get_current_context(silent=True)
    root = ctx.find_root() if ctx is not None else None
    return bool(root is not None and isinstance(root.obj, dict) and root.obj.get("verbose"))


def friendly(fn: Callable | None = None, *, warp: bool = False,
             expected: tuple[type[BaseException], ...] = ()) -> Callable:
    """Decorate a command: expected errors end as one line and exit status 1.

    ``warp``: the command may initialise Warp, so set Warp's verbosity first
    (``common.warp_setup``).  ``expected``: more exception types to report as
    one line.  Unexpected exceptions keep their traceback; with ``-v`` the
    expected ones print theirs too, above the line.
    """

    def decorate(f: Callable) -> Callable:
        @functools.wraps(f)
        def wrapper(*args, **kwargs):
            verbose = is_verbose()
            if warp:
                from common.warp_setup import configure_warp

                configure_warp(verbose)
            try:
                return f(*args, **kwargs)
            except EXPECTED + expected as e:
                lines = [line.strip() for line in str(e).splitlines() if line.strip()]
                if not lines:
                    raise  # no message for the user: a bug, whose traceback helps
                if verbose:
                    traceback.print_exc(file=sys.stderr)
                raise click.ClickException("; ".join(lines)) from None

        return wrapper

    return decorate(fn) if fn is not None else decorate


def echo_err(message: str) -> None:
    click.echo(message, err=True)
