"""The `phalanx` command line: one subcommand per stage.

The commands live in one module per group (``data``: synth, train;
``track``: track, coordinator, worker, keys, evaluate, demo; ``calibrate``:
calibrate, solve-truth, pipeline; ``export``: export, video, view; ``live``: live, replay, watch;
``experiment``; ``bench``),
loaded when a command is asked for; each imports its computation inside
its function, so that ``--help`` is fast.  Errors in users' files and
settings end as one clear line and a non-zero exit
(``coordinator.cli.base.friendly``).
"""
from __future__ import annotations

import sys
import tomllib
from pathlib import Path

import click

from coordinator.cli.base import LazyGroup

COMMANDS = {
    "synth": "coordinator.cli.data:synth",
    "train": "coordinator.cli.data:train",
    "track": "coordinator.cli.track:track",
    "coordinator": "coordinator.cli.track:coordinator",
    "worker": "coordinator.cli.track:worker",
    "keys": "coordinator.cli.track:keys",
    "evaluate": "coordinator.cli.track:evaluate",
    "demo": "coordinator.cli.track:demo",
    "calibrate": "coordinator.cli.calibrate:calibrate",
    "solve-truth": "coordinator.cli.calibrate:solve_truth",
    "pipeline": "coordinator.cli.calibrate:pipeline",
    "bench": "coordinator.cli.bench:bench",
    "export": "coordinator.cli.export:export",
    "video": "coordinator.cli.export:video",
    "view": "coordinator.cli.export:view",
    "experiment": "coordinator.cli.experiment:experiment",
    "live": "coordinator.cli.live:live",
    "replay": "coordinator.cli.live:replay",
    "watch": "coordinator.cli.live:watch",
}


def _load_config(ctx: click.Context, _param, value):
    if value is None:
        return None
    try:
        data = tomllib.loads(Path(value).read_text())
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise click.BadParameter(f"{value}: {e}") from None
    # [track] particles = 512 becomes the default of `phalanx track --particles`;
    # tables are (sub)commands, keys are option names with - or _
    ctx.default_map = _config_defaults(ctx, ctx.command, data, value, [])
    return value


def _config_defaults(ctx: click.Context, command: click.Command, table: dict, path: str, where: list[str]) -> dict:
    """A --config file's table for ``command`` as click's default map (keys its
    parameters' names), every table a (sub)command and every key one of its
    options (by name, ``--out`` as ``out``, or as its parameter's name; a flag's
    ``--no-`` form is not a key, its value being the flag's opposite): a
    misspelt key must not be a default silently left unused."""
    here = f"[{'.'.join(where)}]" if where else "the top level"
    if isinstance(command, click.Group):
        out = {}
        for key, value in table.items():
            if not isinstance(value, dict):
                raise click.BadParameter(f"{path}: {here}: {key!r} is not a table; settings go in a table named for "
                                         "their command, e.g. [track] particles = 512")
            sub = command.get_command(ctx, key)
            if sub is None:
                raise click.BadParameter(f"{path}: [{'.'.join([*where, key])}]: no such command; "
                                         f"{here} has {', '.join(sorted(command.list_commands(ctx)))}")
            out[key] = _config_defaults(ctx, sub, value, path, [*where, key])
        return out
    names = {}  # a key, - as _, -> its parameter's name
    for p in command.params:
        if p.name is not None and p.expose_value is not False:
            names[p.name] = p.name
            names.update((o[2:].replace("-", "_"), p.name) for o in p.opts if o.startswith("--"))
    out = {}
    for key, value in table.items():
        name = names.get(key.replace("-", "_"))
        if name is None:
            import difflib

            options = sorted(o[2:] for p in command.params for o in p.opts if o.startswith("--"))
            close = difflib.get_close_matches(key.replace("_", "-"), options, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise click.BadParameter(f"{path}: {here}: no option {key!r}{hint}; `phalanx {' '.join(where)} --help` "
                                     "lists them")
        out[name] = value
    return out


@click.group(cls=LazyGroup, lazy_subcommands=COMMANDS)
@click.option("--config", type=click.Path(exists=True, dir_okay=False), callback=_load_config,
              is_eager=True, expose_value=False,
              help="TOML file of defaults, one table per subcommand (e.g. [track] particles = 512).")
@click.option("-v", "--verbose", is_flag=True,
              help="Show Warp's banner and module loads, Python's INFO log, and the traceback of every error.")
@click.version_option(package_name="phalanx")
@click.pass_context
def main(ctx: click.Context, verbose: bool) -> None:
    """phalanx: multi-camera model-based hand tracking (Lin 2011) as a distributed service."""
    ctx.obj = {"verbose": verbose}
    if verbose:
        import logging

        logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")


if __name__ == "__main__":
    main(sys.argv[1:])
