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
    def norm(d: dict) -> dict:
        return {k if isinstance(v, dict) else k.replace("-", "_"): norm(v) if isinstance(v, dict) else v
                for k, v in d.items()}

    ctx.default_map = norm({k: v for k, v in data.items() if isinstance(v, dict)})
    return value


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
