"""Where a distributed iteration's time goes, from the marks of ``--trace DIR``.

    phalanx track SEQ --motion-model M.npz --out T.npz --workers 1 --device cuda --trace /tmp/trace
    python -m coordinator.bench.trace_report /tmp/trace [--json steps.json]

(``phalanx bench --end-to-end --workers N --trace DIR`` and ``phalanx
coordinator``/``phalanx worker --trace DIR`` write the same marks; give each
run a fresh DIR: request ids start again in every run.)

Reads every ``*.jsonl`` the coordinator and its workers wrote (``common/trace.py``)
and splits each EVAL's round trip, matched by request id, into its steps:
the coordinator's work before the request leaves, the way to the worker,
the worker's evaluation, its reply's way back, and the coordinator's work
after it.  A FRAME a worker handled between two EVALs is listed apart (the
first EVAL of a frame waits for it).  Milliseconds, median and mean over the
requests that have every mark.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import click
import numpy as np

# (label, from event, to event); per request id.  A call (one evaluate) is
# named by its first request: c_call and c_return carry that id, c_return
# also the call's last request id, and "after the last result" runs from
# the last of its requests' c_done marks.  (The marks come before each send:
# a sender's thread may run again only after the receiver has the message,
# so a mark after its send would not be in order.)
STEPS = (
    ("coordinator: checks, plan", "c_call", "c_send"),
    ("encode, ZeroMQ, worker wakes, its queue", "c_send", "w_recv"),
    ("worker: decode, dispatch", "w_recv", "w_eval_start"),
    ("worker: evaluation (its kernels)", "w_eval_start", "w_eval_end"),
    ("result, encode, ZeroMQ, coordinator wakes", "w_eval_end", "c_recv"),
    ("coordinator: decode, place the result", "c_recv", "c_done"),
    ("coordinator: after the last result", "c_last_done", "c_return"),
    ("the whole evaluate", "c_call", "c_return"),
)


def load_marks(where: Path) -> dict[str, dict]:
    """{event: {request id: time}} over every trace file in ``where`` (a worker's
    FRAME marks keyed by (file, frame)), with each call's last ``c_done``."""
    files = sorted(Path(where).glob("*.jsonl"))
    if not files:
        raise click.ClickException(f"{where}: no *.jsonl trace files (was the run given --trace DIR?)")
    marks: dict[str, dict] = {}
    spans: dict[int, int] = {}  # a call's first request -> its last
    for f in files:
        for n, line in enumerate(f.read_text().splitlines(), 1):
            try:
                t, event, req, *last = json.loads(line)
                event, req = str(event), int(req)
                # a FRAME is named by its frame number, which every worker shares
                key = (f.name, req) if event.startswith("w_frame") else req
                marks.setdefault(event, {})[key] = float(t)
                if last:
                    spans[req] = int(last[0])
            except (ValueError, TypeError) as e:
                raise click.ClickException(f"{f}:{n}: not a trace mark ({e})") from None
    done = marks.get("c_done", {})
    marks["c_last_done"] = {first: max(done[r] for r in range(first, last + 1) if r in done)
                            for first, last in spans.items()
                            if any(r in done for r in range(first, last + 1))}
    return marks


def steps_ms(marks: dict[str, dict]) -> dict[str, dict[str, float]]:
    """Median and mean milliseconds of every step, over the requests that have its marks."""
    out: dict[str, dict[str, float]] = {}
    for label, a, b in STEPS:
        ta, tb = marks.get(a, {}), marks.get(b, {})
        d = np.array([tb[r] - ta[r] for r in ta if r in tb]) * 1e3
        if d.size:
            out[label] = {"median_ms": float(np.median(d)), "mean_ms": float(d.mean()), "requests": int(d.size)}
    fs, fe = marks.get("w_frame_start", {}), marks.get("w_frame_end", {})
    d = np.array([fe[f] - fs[f] for f in fs if f in fe]) * 1e3
    if d.size:
        out["worker: a FRAME (silhouettes in, tables built)"] = {
            "median_ms": float(np.median(d)), "mean_ms": float(d.mean()), "requests": int(d.size)}
    return out


@click.command()
@click.argument("where", type=click.Path(exists=True, file_okay=False))
@click.option("--json", "json_out", type=click.Path(dir_okay=False), default=None, help="Also write the steps here.")
def main(where, json_out):
    """Split the EVAL round trips traced in WHERE into their steps."""
    steps = steps_ms(load_marks(Path(where)))
    if not steps:
        raise click.ClickException(f"{where}: no request has both marks of any step")
    click.echo(f"{'step':<52} {'median ms':>10} {'mean ms':>9} {'requests':>9}")
    for label, v in steps.items():
        click.echo(f"{label:<52} {v['median_ms']:>10.3f} {v['mean_ms']:>9.3f} {v['requests']:>9}")
    if json_out:
        from common.atomic import atomic_write_bytes

        atomic_write_bytes(Path(json_out), (json.dumps(steps, indent=1) + "\n").encode())


if __name__ == "__main__":
    sys.exit(main())
