"""`phalanx demo`: the whole seed protocol on synthetic data, small enough for a laptop.

Synthesise a training and a test take, train the motion model and the gesture
classifier on the training truth, track the test take from its first-frame
keypoints, evaluate, and draw a contact sheet.
"""
from __future__ import annotations

import multiprocessing
import os
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Callable



# the demo's filter and search: 128 x 2 and one round of the local search keep it within
# 45 s warm on a 2-core machine (38-44 s, 99.6-100% of frames under 2.5); the tracker's
# defaults (3 rounds) took 63-65 s there, the seed's filter alone (128 x 3) 39-42 s at 88.8%
DEMO_PARTICLES, DEMO_REPEAT, DEMO_REFINE = 128, 2, 1


# the settings the demo folder's takes were drawn with (a rerun into the folder reuses them)
TAKES_RECORD = "demo_takes.json"


def _describe(s: dict) -> str:
    return f"seed {s['seed']}, {s['transitions']} transitions, {s['image_size']} px"


def _check_takes(root: Path, wanted: dict, echo: Callable[[str], None]) -> None:
    """Record the takes' settings in ``root``, or check them against a record there:
    a rerun reuses takes drawn with the same settings and refuses others (a
    folder with takes but no record is refused too), so that a demo never tracks
    a take its options did not ask for."""
    import json

    from common.atomic import atomic_write_bytes

    record = root / TAKES_RECORD
    present = [d.name for d in (root / "train", root / "test") if (d / "sequence.toml").exists()]
    try:
        have = json.loads(record.read_text()) if record.exists() else None
    except (OSError, ValueError) as e:
        raise ValueError(f"{record}: unreadable ({e}); remove it with the takes, or use another --out") from None
    if have is not None and have != wanted:
        raise ValueError(f"{root}: its takes are of {_describe(have)}, not {_describe(wanted)}: use another --out "
                         "(or the same --seed, --transitions and size)")
    if have is None and present:
        raise ValueError(f"{root}: holds {' and '.join(present)} takes of unknown settings (no {TAKES_RECORD}): "
                         "use another --out")
    if have is None:
        atomic_write_bytes(record, (json.dumps(wanted) + "\n").encode())
    elif present:
        echo(f"reusing the {' and '.join(present)} take{'s' if len(present) > 1 else ''} in {root} "
             f"({_describe(have)})")


def run_demo(out_dir: str | None = None, seed: int = 0, particles: int = DEMO_PARTICLES,
             repeat: int = DEMO_REPEAT, transitions: int = 12, gamma: float = 6.0, image_size: int = 128,
             echo: Callable[[str], None] = print, refine: int = DEMO_REFINE) -> dict:
    from common.camera import load_calibration
    from common.sequence import Sequence

    from coordinator.filter.dynamics import MotionModel
    from coordinator.evaluation.metrics import GestureClassifier, labelled_poses
    from coordinator.evaluation.overlay import contact_sheet
    from coordinator.evaluation.report import evaluate_files, format_report
    from coordinator.synthesis.synth import SynthSettings, synthesize
    from coordinator.track import TrackSettings, load_hand, run_track

    t0 = time.perf_counter()
    root = Path(out_dir) if out_dir else Path(tempfile.mkdtemp(prefix="phalanx-demo-"))
    root.mkdir(parents=True, exist_ok=True)
    train_dir, test_dir = root / "train", root / "test"
    echo(f"demo folder: {root}")
    _check_takes(root, {"seed": seed, "transitions": transitions, "image_size": image_size}, echo)
    takes = [(d, SynthSettings(transitions=n, image_size=image_size, seed=sd, name=d.name))
             for d, n, sd in ((train_dir, 3 * transitions, seed * 2 + 1), (test_dir, transitions, seed * 2 + 2))
             if not (d / "sequence.toml").exists()]
    if len(takes) == 2 and (os.cpu_count() or 1) > 1:
        # the test take in a second process while this one draws the training
        # take (the takes are independent; each is its own seed's)
        with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
            test_take = pool.submit(synthesize, *takes[1], progress=False)
            synthesize(*takes[0])
            test_take.result()
        echo(f"synthesised the test take ({takes[1][1].transitions} transitions) beside the training take")
    else:
        for d, settings in takes:
            synthesize(d, settings)
    train = Sequence.open(train_dir)
    truth = train.truth()
    mm = MotionModel(n_clusters=3, random_state=seed).fit([truth.poses])
    mm.save(root / "motion.npz")
    X, y = labelled_poses(train.labels(), truth.frames, truth.poses)
    GestureClassifier().fit(X, y).save(root / "classifier.npz")
    echo(f"trained the motion model (k=3, {len(truth.poses)} poses) and the classifier "
         f"({len(y)} labelled poses)")
    settings = TrackSettings(model="motion", motion_model=str(root / "motion.npz"), particles=particles,
                             repeat=repeat, gamma=gamma, seed=seed, init="keypoints", refine=refine)
    summary = run_track(test_dir, root / "tracks.npz", settings, log=echo)
    echo(summary.line())
    report = evaluate_files(str(root / "tracks.npz"), str(test_dir), str(root / "classifier.npz"))
    echo(format_report(report))
    # a few labelled frames, one of each gesture where possible
    test = Sequence.open(test_dir)
    cams = load_calibration(test.calibration_path)
    from common.tracks import load_tracks

    tracks = load_tracks(root / "tracks.npz")
    picks: list[int] = []
    for g in ("rock", "paper", "scissors"):
        fs = [f for f, l in sorted(test.labels().items()) if l == g and f in set(tracks.frames.tolist())]
        if fs:
            picks.append(fs[len(fs) // 2])
    picks.append(int(tracks.frames[-1]))
    sheet_rows = [(f, test.read_silhouettes(f), tracks.poses[tracks.index_of(f)]) for f in picks]
    sheet = contact_sheet(root / "contact_sheet.png", sheet_rows, load_hand(test_dir, None), cams,
                          caption="phalanx demo: tracked hand (colours) over camera silhouettes (grey)")
    echo(f"contact sheet: {sheet}")
    echo(f"demo finished in {time.perf_counter() - t0:.0f} s")
    report["seconds"] = time.perf_counter() - t0
    return report
