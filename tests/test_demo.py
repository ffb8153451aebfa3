"""``run_demo`` end to end at a small size: the takes it draws in two
processes are the takes its settings name, and every product is on disk."""
from __future__ import annotations

import numpy as np
import pytest

from common.sequence import Sequence
from coordinator.demo import DEMO_PARTICLES, DEMO_REFINE, DEMO_REPEAT, run_demo
from coordinator.synthesis.synth import SynthSettings, synthesize


def test_small_demo_makes_every_product(tmp_path):
    lines: list[str] = []
    report = run_demo(str(tmp_path / "demo"), seed=3, particles=32, repeat=1, transitions=6, image_size=48,
                      echo=lines.append)
    root = tmp_path / "demo"
    for name in ("motion.npz", "classifier.npz", "tracks.npz", "contact_sheet.png"):
        assert (root / name).stat().st_size > 0, name
    assert not list(root.glob(".*partial"))
    # the test take from the second process is the one its seed draws here
    synthesize(tmp_path / "again", SynthSettings(transitions=6, image_size=48, seed=3 * 2 + 2, name="test"),
               progress=False)
    mine, again = Sequence.open(root / "test"), Sequence.open(tmp_path / "again")
    np.testing.assert_array_equal(mine.truth().poses, again.truth().poses)
    f = int(mine.info.frames[len(mine.info.frames) // 2])
    np.testing.assert_array_equal(mine.read_silhouettes(f), again.read_silhouettes(f))
    assert len(Sequence.open(root / "train").info.frames) > len(mine.info.frames)
    assert any("beside the training take" in line for line in lines)
    assert report["n_frames"] == len(mine.info.frames) and report["complete"]
    # the demo's tracking runs its own rounds of the local search
    from common.tracks import load_tracks

    assert load_tracks(root / "tracks.npz").settings["refine"] == DEMO_REFINE
    assert 0.0 <= report["classification"]["accuracy"] <= 1.0


def test_the_demo_commands_defaults_are_the_modules():
    import click

    from coordinator.cli import main

    cmd = main.get_command(click.Context(main), "demo")
    defaults = {p.name: p.default for p in cmd.params}
    assert (defaults["particles"], defaults["repeat"], defaults["refine"]) == (DEMO_PARTICLES, DEMO_REPEAT,
                                                                             DEMO_REFINE)


def test_a_rerun_reuses_its_takes_and_refuses_others(tmp_path):
    import coordinator.demo as demo

    drawn: list[str] = []
    root = tmp_path / "demo"
    root.mkdir()
    lines: list[str] = []
    demo._check_takes(root, {"seed": 1, "transitions": 6, "image_size": 64}, lines.append)
    assert (root / demo.TAKES_RECORD).exists() and lines == []  # nothing drawn yet: nothing to reuse
    synthesize(root / "test", SynthSettings(frames=4, num_cameras=2, image_size=48, seed=4, name="test"), progress=False)
    demo._check_takes(root, {"seed": 1, "transitions": 6, "image_size": 64}, lines.append)
    assert lines == [f"reusing the test take in {root} (seed 1, 6 transitions, 64 px)"]
    # other settings: refused before anything is drawn or tracked, naming both
    with pytest.raises(ValueError, match=r"its takes are of seed 1, 6 transitions, 64 px, not seed 2, 6 "
                                         r"transitions, 64 px: use another --out"):
        run_demo(str(root), seed=2, transitions=6, image_size=64, echo=drawn.append)
    assert not (root / "train").exists() and not (root / "tracks.npz").exists()
    # takes whose settings are not recorded: refused as well
    (root / demo.TAKES_RECORD).unlink()
    with pytest.raises(ValueError, match="holds test takes of unknown settings"):
        run_demo(str(root), seed=1, transitions=6, image_size=64, echo=drawn.append)
    assert not (root / demo.TAKES_RECORD).exists()
