"""Prepare an experiment's data and run its trials, each into one JSON file.

``DIR/data/``: the synthesised takes, the motion model of every k, the
gesture classifier, the hands of the ``hand`` axis.  ``DIR/trials/CELL/NNN.json``:
one trial, written atomically when it ends; a trial whose file exists is
skipped, so a killed run loses at most the trials it was running and a rerun
duplicates nothing.  ``DIR/plan.json``: the spec as resolved (for
``phalanx experiment summarize``) and what the trials' numbers depend on
beside their cells' settings (``run_inputs``).  A trial's file is named by
its cell's settings alone, so a run into a DIR that holds the run of another
spec, of the other ``--quick`` setting or of other takes is refused
(``check_out``) before it writes anything, rather than taking that run's
data and trials for its own.  Trial ``t`` of every cell runs with seed
``spec.seed + t``: the cells share their random numbers, which makes their
differences less noisy, and a trial gives the same numbers wherever it runs.
"""
from __future__ import annotations

import hashlib
import json
import math
import multiprocessing
import os
import platform
import shutil
import signal
import socket
import subprocess
import tempfile
import time
import uuid
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

from common.atomic import atomic_path, atomic_write_bytes

from coordinator.experiment.spec import HAND_SCALED, Cell, Spec

TRIAL_FORMAT = "phalanx.experiment.trial/1"
ROOT = Path(__file__).resolve().parents[2]


def trial_path(out: Path, cell: Cell, t: int) -> Path:
    return out / "trials" / cell.id / f"{t:03d}.json"


def git_commit() -> str | None:
    """The commit phalanx runs from (with "-dirty" when tracked files differ), else None."""
    try:
        head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=10)
        if head.returncode != 0:
            return None
        dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10)
        return head.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return None


# --- which run a DIR holds ---------------------------------------------------------

class OtherRun(ValueError):
    """The DIR holds the run of another spec, --quick setting, takes, seed or files."""


def _digest(path: Path) -> str:
    return "sha256:" + hashlib.sha256(path.read_bytes()).hexdigest()[:16]


def run_inputs(spec: Spec) -> dict:
    """What a trial's numbers depend on beside its cell's settings (which name its file): the seed,
    the takes it tracks or learns from (synthesis settings, or the recorded take's folder relative
    to the spec) and the contents of the files the spec names."""
    import dataclasses

    from coordinator.synthesis.synth import SynthSettings

    cells = spec.cells()
    takes = {}
    for name in sorted({c.take for c in cells} | ({spec.train} if spec.train else set())):
        t = spec.takes[name]
        if t.path is not None:
            takes[name] = {"path": os.path.relpath(t.path, spec.path.resolve().parent)}
        else:
            takes[name] = dataclasses.asdict(SynthSettings(name=name, **t.synth))
            if t.hand is not None:
                takes[name]["hand"] = _digest(t.hand)
    files = {}
    for c in cells:
        s = c.settings
        named = [s["hand"] if str(s["hand"]).endswith(".toml") else None, s["motion_model"], s["classifier"]]
        for value in filter(None, named):
            files.setdefault(value, _digest(spec.path.parent / value))
    return json.loads(json.dumps({"seed": spec.seed, "train": spec.train, "takes": takes,
                                  **({"files": files} if files else {})}, sort_keys=True))


def run_mark(spec: Spec) -> dict:
    """The run a trial belongs to, in its file: the spec's name, --quick, a digest of ``run_inputs``."""
    inputs = json.dumps(run_inputs(spec), sort_keys=True).encode()
    return {"spec": spec.path.name, "quick": spec.quick, "inputs": hashlib.sha256(inputs).hexdigest()[:16]}


_NONE = object()


def _first_difference(held, now, where: str = ""):
    """The first field (dotted) whose value differs, with both values; None where none does."""
    if isinstance(held, dict) and isinstance(now, dict):
        for k in sorted(set(held) | set(now)):
            d = _first_difference(held.get(k, _NONE), now.get(k, _NONE), f"{where}.{k}" if where else k)
            if d is not None:
                return d
        return None
    return None if held == now else (where, held, now)


def _shown(v) -> str:
    return "none" if v is _NONE or v is None else json.dumps(v)


def check_out(spec: Spec, out: Path) -> None:
    """Refuse (OtherRun, one line) an ``out`` that holds another run than ``spec``'s: another spec,
    the other --quick setting, or other takes, seed or files (``run_inputs``), as its plan.json says,
    or where it has none, its trial files.  Writes nothing."""
    out = Path(out)
    name = spec.path.name
    plan_path = out / "plan.json"
    if plan_path.exists():
        try:
            plan = json.loads(plan_path.read_text())
            held_name, held_quick = Path(plan["spec"]).name, bool(plan["quick"])
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise OtherRun(f"{plan_path}: not an experiment's plan ({e}); use another --out") from None
        if "inputs" in plan:
            held_inputs, now_inputs = plan["inputs"], run_inputs(spec)
        else:  # a plan of before inputs were recorded: what it has of them
            held_inputs = {k: plan.get(k) for k in ("seed", "train")}
            now_inputs = {"seed": spec.seed, "train": spec.train}
    else:
        mark = next((m for m in map(_trial_mark, sorted((out / "trials").glob("*/*.json"))) if m), None)
        if mark is None:
            return
        held_name, held_quick = mark["spec"], mark["quick"]
        held_inputs, now_inputs = {"inputs": mark["inputs"]}, {"inputs": run_mark(spec)["inputs"]}
    held = f"a {'--quick ' if held_quick else ''}run of {held_name}"
    if held_name != name:
        raise OtherRun(f"{out} holds {held}, not of {name}; use another --out")
    if held_quick != spec.quick:
        if held_quick:
            raise OtherRun(f"{out} holds {held}; use another --out, or --quick")
        raise OtherRun(f"{out} holds {held} without --quick; use another --out, or leave out --quick")
    d = _first_difference(held_inputs, now_inputs)
    if d is None:
        return
    field, was, now = d
    if field == "inputs":
        raise OtherRun(f"{out} holds {held} of other takes, seed or files than {name} gives now; "
                       f"use another --out, or the spec it ran")
    if any(isinstance(v, str) and v.startswith("sha256:") for v in (was, now)):
        what = field[len("files."):] if field.startswith("files.") else f"hand of take {field.split('.')[1]!r}"
        raise OtherRun(f"{out} holds {held} made with another {what} (the file differs); "
                       f"use another --out, or the file it ran with")
    raise OtherRun(f"{out} holds {held} whose {field} was {_shown(was)}, not {_shown(now)}; "
                   f"use another --out, or the spec it ran")


def _trial_mark(p: Path) -> dict | None:
    try:
        mark = json.loads(p.read_text()).get("run")
    except (OSError, ValueError, AttributeError):
        return None
    return mark if isinstance(mark, dict) and {"spec", "quick", "inputs"} <= set(mark) else None


# --- the data --------------------------------------------------------------------

def take_dir(spec: Spec, out: Path, name: str) -> Path:
    t = spec.takes[name]
    return t.path if t.path is not None else out / "data" / name


def _synthesise(spec: Spec, out: Path, name: str, log: Callable[[str], None]) -> None:
    from common.hand import HandShape

    from coordinator.synthesis.synth import SynthSettings, synthesize

    t = spec.takes[name]
    d = out / "data" / name
    if t.synth is None or (d / "sequence.toml").exists():
        return
    log(f"synthesising take {name!r} -> {d}")
    shape = HandShape.load(t.hand) if t.hand else None
    try:
        synthesize(d, SynthSettings(name=name, **t.synth), shape=shape, progress=False)
    except FileExistsError:
        if not (d / "sequence.toml").exists():  # another process made it meanwhile: fine
            raise


def motion_path(spec: Spec, out: Path, k: int) -> Path:
    return out / "data" / f"motion-k{k}.npz"


def classifier_path(spec: Spec, out: Path) -> Path | None:
    if spec.fixed.get("classifier"):
        return (spec.path.parent / spec.fixed["classifier"]).resolve()
    return out / "data" / "classifier.npz" if spec.train else None


def hand_path(spec: Spec, out: Path, take: str, value: str) -> Path | None:
    """The hand file of a ``hand`` value for ``take`` (None: the take's own)."""
    if value == "calibrated":
        return None
    if value.endswith(".toml"):
        return (spec.path.parent / value).resolve()
    slug = value.replace("+", "p").replace("-", "m")
    return out / "data" / "hands" / f"{take}-{slug}.toml"


def make_hand(base, value: str):
    """A ``hand`` axis value applied to the calibrated hand ``base`` (seed 4.6)."""
    import dataclasses

    import numpy as np

    from common.hand import BUCHHOLZ_RATIOS, MAX_TIP_INSET, HandShape

    if value == "default":
        return HandShape.default()
    if value == "proportions":
        # Buchholz's proportions (Table 1.1) with the calibrated digits' total length
        lengths = BUCHHOLZ_RATIOS[:, 1:] / BUCHHOLZ_RATIOS[:, 1:].sum() * base.lengths.sum()
        return dataclasses.replace(base, lengths=lengths,
                                   tip_inset=np.minimum(base.tip_inset, MAX_TIP_INSET * lengths[:, 2]))
    if value == "horizontal":
        return dataclasses.replace(base, axes=horizontal_axes(base.axes))
    if value == "nofold":
        return dataclasses.replace(base, fold=False)
    s = 1.0 + float(HAND_SCALED.match(value).group(1)) / 100.0
    return base.scaled(s)


def horizontal_axes(axes):
    """The seed's "joint axes forced to be perfectly horizontal" (4.6), in each digit's frame
    (x across the digit, y along it, z towards the palm): every flexion axis along x, every
    abduction axis along z, perpendicular to them; each keeps the sign of the component it
    keeps, so that a pose angle turns the same way as on the calibrated hand."""
    import numpy as np

    a = np.asarray(axes, dtype=np.float64)
    out = np.zeros_like(a)
    out[:, 0:3, 0] = np.where(a[:, 0:3, 0] < 0, -1.0, 1.0)  # flex0, flex1, flex2
    out[:, 3, 2] = np.where(a[:, 3, 2] < 0, -1.0, 1.0)  # abduction
    return out


def prepare(spec: Spec, out: Path, log: Callable[[str], None] = print) -> None:
    """Everything the trials read: plan.json, takes, motion models, classifier, hands (skipping what
    exists); first of all ``check_out``, so that another run's DIR is refused before anything is written."""
    from common.sequence import Sequence

    from coordinator.filter.dynamics import MotionModel
    from coordinator.evaluation.metrics import GestureClassifier, labelled_poses
    from coordinator.track import load_hand

    check_out(spec, out)
    cells = spec.cells()
    out.mkdir(parents=True, exist_ok=True)
    # the plan first: data a killed preparation leaves are marked as this run's
    plan = {**spec.to_dict(), "inputs": run_inputs(spec),
            "cells": [{"id": c.id, "axes": c.axes, "settings": c.settings,
                       **({"grids": c.grids} if spec.named else {})} for c in cells]}
    text = json.dumps(plan, indent=1, sort_keys=True).encode()
    p = out / "plan.json"
    if not p.exists() or p.read_bytes() != text:
        atomic_write_bytes(p, text)
    (out / "data").mkdir(exist_ok=True)
    for name in sorted({c.take for c in cells} | ({spec.train} if spec.train else set())):
        _synthesise(spec, out, name, log)
    if spec.train:
        truth = None
        ks = sorted({c.settings["k"] for c in cells})
        for k in ks:
            p = motion_path(spec, out, k)
            if spec.fixed.get("motion_model") or p.exists():
                continue
            if truth is None:
                truth = _train_truth(spec, out)
            MotionModel(n_clusters=k, random_state=spec.seed).fit([truth.poses]).save(p)
            log(f"trained the motion model k={k} on {len(truth.poses)} poses of take {spec.train!r}")
        clf = classifier_path(spec, out)
        if clf is not None and not clf.exists():
            if truth is None:
                truth = _train_truth(spec, out)
            with Sequence.open(take_dir(spec, out, spec.train)) as seq:
                X, y = labelled_poses(seq.labels(), truth.frames, truth.poses)
            labelled = [i for i, g in enumerate(y) if g in ("rock", "paper", "scissors")]
            if len(set(y[i] for i in labelled)) >= 2:
                with atomic_path(clf) as tmp:
                    GestureClassifier().fit(X, y).save(tmp)
                log(f"trained the gesture classifier on {len(y)} labelled poses of take {spec.train!r}")
    for c in cells:
        value = c.settings["hand"]
        p = hand_path(spec, out, c.take, value)
        if p is None or value.endswith(".toml") or p.exists():
            continue
        p.parent.mkdir(exist_ok=True)
        make_hand(load_hand(take_dir(spec, out, c.take), None), value).save(p)


def _train_truth(spec: Spec, out: Path):
    from common.sequence import Sequence

    with Sequence.open(take_dir(spec, out, spec.train)) as seq:
        truth = seq.truth()
    if truth is None:
        raise ValueError(f"{spec.path}: field 'train': take {spec.train!r} has no truth.npz to learn from")
    return truth


# --- one trial -------------------------------------------------------------------

_COMMIT: list = []


def track_settings(spec: Spec, out: Path, cell: Cell, t: int, device: str):
    from coordinator.track import TrackSettings

    s = cell.settings
    names = spec.takes[cell.take].cameras
    mm = s["motion_model"]
    if mm:
        mm = str((spec.path.parent / mm).resolve())
    elif spec.train:
        mm = str(motion_path(spec, out, s["k"]))
    hand = hand_path(spec, out, cell.take, s["hand"])
    return TrackSettings(model=s["model"], particles=s["particles"], repeat=s["repeat"], sigma=s["sigma"],
                         gamma=s["gamma"], resampling=s["resampling"], cameras=[names[i] for i in s["cameras"]],
                         stride=s["stride"], seed=spec.seed + t, metric=s["metric"], motion_model=mm,
                         init=s["init"], hand=str(hand) if hand else None, device=device,
                         max_frames=s["max_frames"], wrist_cut=s["wrist_cut"], refine=s["refine"])


_TEMPORARIES: set[Path] = set()


def _trial_temporary() -> Path:
    """A new private folder for a trial's tracks file, known to ``remove_temporaries`` before it
    exists, so that an interrupt at any point leaves none behind."""
    d = Path(tempfile.gettempdir()) / f"phalanx-trial-{uuid.uuid4().hex}"
    _TEMPORARIES.add(d)
    d.mkdir(mode=0o700)
    return d


def _remove_temporary(d: Path) -> None:
    shutil.rmtree(d, ignore_errors=True)
    _TEMPORARIES.discard(d)


def remove_temporaries() -> None:
    """Remove this process's trial folders (an interrupt may have come before a trial's own
    cleanup, or in the middle of it)."""
    for d in list(_TEMPORARIES):
        _remove_temporary(d)


def run_trial(spec: Spec, out: Path, cell: Cell, t: int, device: str = "cpu", keep_tracks: bool = False) -> dict:
    """Track one trial, evaluate it and write its JSON; returns the record."""
    import numpy as np

    from coordinator.evaluation.report import evaluate_files
    from coordinator.track import run_track

    if not _COMMIT:
        _COMMIT.append(git_commit())
    settings = track_settings(spec, out, cell, t, device)
    seq = take_dir(spec, out, cell.take)
    clf = classifier_path(spec, out)
    clf = clf if clf is not None and clf.exists() else None
    if keep_tracks:
        tracks = out / "tracks" / cell.id / f"{t:03d}.npz"
        tracks.parent.mkdir(parents=True, exist_ok=True)
        tmpdir = None
    else:
        tmpdir = _trial_temporary()
        tracks = tmpdir / "tracks.npz"
    try:
        summary = run_track(seq, tracks, settings, progress=False, log=lambda _m: None)
        report = evaluate_files(str(tracks), str(seq), str(clf) if clf else None, spec.threshold)
    finally:
        if tmpdir is not None:
            _remove_temporary(tmpdir)
    cls = report.get("classification") or {}
    tr = report.get("truth") or {}
    dist = np.asarray([np.nan if v is None else v for v in (tr.get("max_keypoint_distance") or [])], dtype=float)

    def stat(f) -> float | None:
        if not dist.size or not np.isfinite(dist).any():
            return None
        return float(f(dist[np.isfinite(dist)]))

    record = {
        "format": TRIAL_FORMAT,
        "run": run_mark(spec),
        "cell": cell.id,
        "trial": t,
        "seed": settings.seed,
        "take": cell.take,
        "axes": cell.axes,
        "settings": {**settings.to_dict(), "gamma_rule": cell.settings["gamma_rule"], "k": cell.settings["k"],
                     "hand_value": cell.settings["hand"], "sequence": str(seq)},
        "accuracy": cls.get("accuracy"),
        "n_labelled": cls.get("n_labelled"),
        "under_threshold": tr.get("share_under_threshold"),
        "threshold": spec.threshold,
        "rms_keypoint": tr.get("rms_keypoint_error"),
        "rms_joint": tr.get("rms_joint_error"),
        "max_keypoint_distance": {"median": stat(np.median), "mean": stat(np.mean),
                                  "p90": stat(lambda d: np.percentile(d, 90)), "max": stat(np.max)},
        "frames": summary.frames,
        "seconds": summary.seconds,
        "frames_per_second": summary.frames / summary.seconds if summary.seconds > 0 else None,
        "comparisons": summary.comparisons,
        "device": device,
        "commit": _COMMIT[0],
        "host": socket.gethostname(),
        "python": platform.python_version(),
        "finished": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }
    p = trial_path(out, cell, t)
    p.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(p, json.dumps(record, indent=1, default=_json_default).encode())
    return record


def _json_default(v):
    if isinstance(v, Path):
        return str(v)
    if hasattr(v, "tolist"):
        return v.tolist()
    raise TypeError(f"not JSON: {type(v).__name__}")


def _pool_process_signals() -> None:
    """A pool process leaves Ctrl-C to the main process, which ends the pool; SIGTERM (``_end_pool``)
    raises ``Terminated``, so that the trial under way unwinds, leaving no temporary."""
    from coordinator.interrupt import raise_terminated

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, raise_terminated)


def _end_pool(pool: ProcessPoolExecutor) -> None:
    """Stop a pool at once: no further trial starts, and the trials under way end unwritten, as in a
    killed run (a trial's file is written only when it ends).

    The pool's manager thread is waited for too: until it has closed its wake-up pipe, the
    interpreter's exit hook for process pools writes to that pipe unlocked, and may find it closed
    under it ("Exception ignored ... Bad file descriptor" after the interrupted line)."""
    processes = list((getattr(pool, "_processes", None) or {}).values())
    manager = getattr(pool, "_executor_manager_thread", None)
    pool.shutdown(wait=False, cancel_futures=True)
    for p in processes:
        p.terminate()
    for p in processes:
        p.join(30)
    if manager is not None:
        manager.join(30)


def trial_done(p: Path) -> bool:
    try:
        return json.loads(p.read_text()).get("format") == TRIAL_FORMAT
    except (OSError, ValueError):
        return False


def _pool_trial(spec_path: str, quick: bool, out: str, cell_id: str, t: int, device: str, keep: bool) -> tuple:
    """One trial in a pool process (spawned: it reads the spec itself)."""
    from common.warp_setup import configure_warp

    from coordinator.experiment.spec import load_spec
    from coordinator.interrupt import Terminated

    try:
        configure_warp(False)
        spec = _SPECS.get((spec_path, quick))
        if spec is None:
            spec = _SPECS[(spec_path, quick)] = load_spec(spec_path, quick)
        cell = next(c for c in spec.cells() if c.id == cell_id)
        r = run_trial(spec, Path(out), cell, t, device, keep)
    except Terminated as e:
        remove_temporaries()
        os._exit(e.code)  # not back to the pool's loop, which would start the next trial
    return cell_id, t, r["seconds"]


_SPECS: dict = {}


def chunk_of(trials: list, chunk: tuple[int, int] | None) -> list:
    """Trial i belongs to chunk i mod n (the cells' costs spread evenly over a job array)."""
    if chunk is None:
        return trials
    i, n = chunk
    return [x for j, x in enumerate(trials) if j % n == i]


def trials_done(spec: Spec, out: Path, chunk: tuple[int, int] | None = None) -> tuple[int, int]:
    """How many trials of ``spec`` (of ``chunk``) have their files in ``out``, and of how many."""
    mine = chunk_of(spec.trial_list(), chunk)
    return sum(trial_done(trial_path(Path(out), c, t)) for c, t in mine), len(mine)


def run_experiment(spec: Spec, out: str | Path, jobs: int = 1, device: str = "cpu",
                   chunk: tuple[int, int] | None = None, keep_tracks: bool = False,
                   log: Callable[[str], None] = print) -> dict:
    """Prepare, then run every trial of ``spec`` (of ``chunk`` = (i, n) only) not yet in ``out``.

    Returns counts: ``run``, ``skipped``, ``failed`` (the failures' messages in ``errors``).
    """
    out = Path(out)
    prepare(spec, out, log)
    mine = chunk_of(spec.trial_list(), chunk)
    todo = [(c, t) for c, t in mine if not trial_done(trial_path(out, c, t))]
    skipped = len(mine) - len(todo)
    where = f" (chunk {chunk[0]} of {chunk[1]})" if chunk else ""
    log(f"{len(mine)} trials{where}: {skipped} finished before, {len(todo)} to run"
        + (f" in {jobs} processes" if jobs > 1 and len(todo) > 1 else ""))
    errors: list[str] = []
    done = 0
    t0 = time.perf_counter()

    def progress(cell_id: str, t: int, seconds: float) -> None:
        nonlocal done
        done += 1
        log(f"[{done}/{len(todo)}] {cell_id} trial {t}: {seconds:.1f} s")

    if jobs <= 1 or len(todo) <= 1:
        try:
            for c, t in todo:
                try:
                    r = run_trial(spec, out, c, t, device, keep_tracks)
                except (ValueError, RuntimeError, OSError) as e:
                    errors.append(f"{c.id} trial {t}: {e}")
                    log(f"{c.id} trial {t} failed: {e}")
                    continue
                progress(c.id, t, r["seconds"])
        finally:
            remove_temporaries()
    else:
        ctx = multiprocessing.get_context("spawn")
        pool = ProcessPoolExecutor(min(jobs, len(todo)), mp_context=ctx, initializer=_pool_process_signals)
        try:
            futures = {pool.submit(_pool_trial, str(spec.path), spec.quick, str(out), c.id, t, device,
                                   keep_tracks): (c.id, t) for c, t in todo}
            pending = set(futures)
            while pending:
                finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                for f in finished:
                    cid, t = futures[f]
                    try:
                        progress(*f.result())
                    except Exception as e:  # noqa: BLE001 - one failed trial must not stop the others
                        errors.append(f"{cid} trial {t}: {e}")
                        log(f"{cid} trial {t} failed: {e}")
        except BaseException:  # Ctrl-C: the pool's processes leave it to this one
            _end_pool(pool)
            raise
        pool.shutdown()
    elapsed = time.perf_counter() - t0
    if todo:
        log(f"ran {len(todo) - len(errors)} trials in {elapsed:.1f} s"
            + (f" ({elapsed / max(1, len(todo)):.1f} s a trial)" if todo else ""))
    return {"run": len(todo) - len(errors), "skipped": skipped, "failed": len(errors), "errors": errors,
            "seconds": elapsed, "cpus": os.cpu_count(), "trials": len(mine),
            "mean_trial_s": elapsed / len(todo) if todo else math.nan}
