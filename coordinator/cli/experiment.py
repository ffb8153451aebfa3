"""``phalanx experiment SPEC --out DIR`` and ``phalanx experiment summarize DIR``: the seed's experiments."""
from __future__ import annotations

import sys
from typing import NoReturn

import click

from coordinator.cli.base import echo_err, friendly


class DefaultRun(click.Group):
    """A group whose first argument, when it names no subcommand, is the spec of ``run``."""

    def parse_args(self, ctx: click.Context, args: list[str]) -> list[str]:
        if args and args[0] not in self.commands and args[0] not in ("--help", "-h"):
            args = ["run", *args]
        return super().parse_args(ctx, args)


def parse_chunk(text: str | None) -> tuple[int, int] | None:
    if text is None:
        return None
    i, sep, n = text.partition("/")
    try:
        i, n = int(i), int(n)
    except ValueError:
        i = n = -1
    if not sep or n < 1 or not 0 <= i < n:
        raise click.BadParameter(f"expected I/N with 0 <= I < N (e.g. 0/8), got {text!r}", param_hint="--chunk")
    return i, n


@click.group(cls=DefaultRun)
def experiment() -> None:
    """Run the seed's experiments from a spec (experiments/*.toml): every cell of a grid over the tracker's
    settings, 31 trials each, then summary.md, summary.csv and box plots.  `phalanx experiment SPEC --out DIR`
    is `phalanx experiment run SPEC --out DIR`."""


@experiment.command("run")
@click.argument("spec", type=click.Path(exists=True, dir_okay=False))
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False),
              help="Folder of the experiment: data/, trials/CELL/NNN.json, summary.md, summary.csv, box plots. "
                   "A rerun skips the trials whose files exist; a run into a folder that holds the run of "
                   "another spec, --quick setting or takes is refused.")
@click.option("--quick", is_flag=True, help="Apply the spec's [quick] reduction (few trials, cells, pixels, frames).")
@click.option("--jobs", type=click.IntRange(1), default=1, show_default=True,
              help="Run this many trials at once, each in its own process (with --device cuda they share the GPU).")
@click.option("--device", type=click.Choice(["cpu", "cuda"]), default="cpu", show_default=True,
              help="Warp device of every trial's rendering and chamfer.")
@click.option("--chunk", default=None, metavar="I/N",
              help="Run only trial i of the list with i mod N = I (a task of a job array; "
                   "deploy/slurm/experiment.sbatch), and leave the summary to `phalanx experiment summarize`.")
@click.option("--prepare-only", is_flag=True,
              help="Synthesise the takes, train the models and write plan.json; run no trial.")
@click.option("--count", is_flag=True,
              help="Print the number of trials of the spec and exit (nothing is written; refused, as a run "
                   "would be, where --out holds another run).")
@click.option("--keep-tracks", is_flag=True, help="Keep every trial's tracks.npz under DIR/tracks/ (large).")
@friendly(warp=True)
def run(spec, out_dir, quick, jobs, device, chunk, prepare_only, count, keep_tracks):
    """Run every trial of SPEC not yet in --out, then summarise (SPEC: an experiment spec, experiments/*.toml)."""
    from pathlib import Path

    from coordinator.experiment.spec import load_spec

    part = parse_chunk(chunk)
    s = load_spec(spec, quick)
    out = Path(out_dir)
    if count:
        from coordinator.experiment.run import check_out

        check_out(s, out)
        click.echo(len(s.trial_list()))
        return
    from coordinator.experiment.run import prepare, run_experiment

    try:
        if prepare_only:
            prepare(s, out, log=echo_err)
            click.echo(f"prepared {out}: {len(s.cells())} cells x {s.trials} trials")
            return
        res = run_experiment(s, out, jobs=jobs, device=device, chunk=part, keep_tracks=keep_tracks, log=echo_err)
        if part is None:
            _summarize(out)
    except KeyboardInterrupt:
        _interrupted(s, out, part)
    if res["failed"]:
        raise click.ClickException(f"{res['failed']} trials failed (rerun to retry them): {res['errors'][0]}")


def _interrupted(spec, out, part) -> NoReturn:
    """Ctrl-C: say what is done and how to go on, and exit 130 (128 + SIGINT), as shells do."""
    from coordinator.experiment.run import trials_done

    done, total = trials_done(spec, out, part)
    where = f" of chunk {part[0]}/{part[1]}" if part else ""
    echo_err(f"interrupted: {done} of {total} trials{where} are done in {out}; "
             "run the same command again to resume")
    sys.exit(130)


def _summarize(out) -> None:
    from coordinator.experiment.summary import summarize

    r = summarize(out)
    n = len(r["plots"])
    click.echo(f"{r['trials']} of {r['expected']} trials -> {r['summary.md']}, {r['summary.csv']}"
               + (f", {n} box plot{'' if n == 1 else 's'}" if n else ""))


@experiment.command("summarize")
@click.argument("out_dir", metavar="DIR", type=click.Path(exists=True, file_okay=False))
@friendly
def summarize(out_dir):
    """Write DIR/summary.md, summary.csv and the box plots from the trials in DIR, running nothing."""
    _summarize(out_dir)
