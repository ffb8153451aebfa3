"""``phalanx experiment``: specs, the grid, trials on disk, kill and resume, the summary, real tracking runs."""
from __future__ import annotations

import json
import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from common.errors import FormatError
from coordinator.cli import main
from coordinator.experiment.run import chunk_of, make_hand, track_settings
from coordinator.experiment.spec import load_spec
from coordinator.experiment.summary import seed_tables, seed_value
from service_helpers import sigint_default

ROOT = Path(__file__).resolve().parents[1]

TINY = """\
title = "tiny"
trials = 2
seed = 5
train = "train"
test = "test"

[synth]
image_size = 32
num_cameras = 2
frames_per_transition = 4

[takes.train]
transitions = 12
seed = 1

[takes.test]
transitions = 6
seed = 2

[fixed]
model = "constrained"
particles = 16
{fixed}
[grid]
{grid}
"""


def write_spec(tmp_path: Path, fixed: str = "", grid: str = "repeat = [1, 2]", name: str = "spec.toml",
               text: str | None = None) -> Path:
    p = tmp_path / name
    p.write_text(text if text is not None else TINY.format(fixed=fixed, grid=grid))
    return p


def run_cli(*args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


# --- the spec ----------------------------------------------------------------------

@pytest.mark.parametrize("fixed, grid, field", [
    ("", "k = [0]", "grid.k[0]"),
    ("", "frobnicate = [1]", "grid.frobnicate"),
    ("", "cameras = [[0, 7]]", "grid.cameras[0]"),
    ("", "cameras = [\"subsets:3\"]", "grid.cameras[0]"),
    ("", "gamma = [\"x/C\"]", "grid.gamma[0]"),
    ("", "hand = [\"bigger\"]", "grid.hand[0]"),
    ("", "metric = [\"l2\"]", "grid.metric[0]"),
    ("", "particles = []", "grid.particles"),
    ("stride = 0", "repeat = [1]", "fixed.stride"),
    ("cameras = \"subsets:1\"", "repeat = [1]", "fixed.cameras"),
    ("", "repeat = [1, 1]", "grid.repeat[1]"),
    ("", "particles = [8]\nrepeat = [1]\nmodel = [\"motion\"]\n[quick]\n[quick.grid]\nmodel = [\"nope\"]",
     "grid.model[0]"),
])
def test_a_bad_spec_names_its_file_and_field(tmp_path, fixed, grid, field):
    spec = write_spec(tmp_path, fixed, grid)
    with pytest.raises(FormatError) as e:
        load_spec(spec, quick="quick" in grid)
    assert e.value.field == field and e.value.path == str(spec), str(e.value)
    # the command line says it in one line, exit status 1
    r = run_cli("experiment", spec, "--out", tmp_path / "out", *(["--quick"] if "quick" in grid else []))
    assert r.exit_code == 1
    last = r.output.strip().splitlines()[-1]
    assert str(spec) in last and f"field '{field}'" in last, r.output
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("text, field", [
    ("trials = 3\n[takes.a]\nvariant = \"rps\"\n", "test"),
    ("test = \"a\"\ntrain = \"b\"\n[takes.a]\n", "train"),
    ("test = \"a\"\n[takes.a]\ntransitions = 7\n", "takes.a"),
    ("test = \"a\"\n[takes.a]\nzoom = 2\n", "takes.a.zoom"),
    ("test = \"a\"\n[takes.a]\npath = \"nowhere\"\n", "takes.a.path"),
    ("test = \"a\"\nseed_table = \"4.4\"\n[takes.a]\n", "seed_table"),
    ("test = \"a\"\nseed_figures = [\"4.2\"]\n[takes.a]\n", "seed_figures"),
    ("test = \"a\"\nseed_figures = 4.9\n[takes.a]\n", "seed_figures"),
    ("test = \"a\"\nmeasure = \"speed\"\n[takes.a]\n", "measure"),
    ("test = \"a\"\n[takes.a]\n", "train"),  # the default model is the motion model: it needs a train take
    ("test = \"a\"\n[takes.a]\n[fixed]\nmodel = \"simple\"\n", "quick"),  # --quick without [quick]
    ("tirals = 3\n", "tirals"),
])
def test_bad_top_level_fields(tmp_path, text, field):
    spec = write_spec(tmp_path, text=text)
    with pytest.raises(FormatError) as e:
        load_spec(spec, quick=field == "quick")
    assert e.value.field == field, str(e.value)


def test_the_grid_expands_camera_subsets_and_per_camera_gamma(tmp_path):
    spec = load_spec(write_spec(tmp_path, grid='cameras = ["subsets:1", "all"]\ngamma = [0.5, "2.5/C"]'))
    cells = spec.cells()
    assert len(cells) == (2 + 1) * 2
    by = {(tuple(c.settings["cameras"]), c.settings["gamma_rule"]): c for c in cells}
    assert by[((0,), "per_camera")].settings["gamma"] == pytest.approx(2.5)
    assert by[((0, 1), "per_camera")].settings["gamma"] == pytest.approx(1.25)
    assert by[((0, 1), "fixed")].settings["gamma"] == 0.5
    assert by[((0, 1), "fixed")].axes["cameras"] == "all" and by[((1,), "fixed")].axes["cameras"] == [1]
    assert len({c.id for c in cells}) == len(cells)
    # ids are stable: the same spec gives the same names; another fixed setting, others
    assert [c.id for c in load_spec(spec.path).cells()] == [c.id for c in cells]
    other = load_spec(write_spec(tmp_path, fixed="sigma = 0.2",
                                 grid='cameras = ["subsets:1", "all"]\ngamma = [0.5, "2.5/C"]', name="b.toml"))
    assert not {c.id for c in other.cells()} & {c.id for c in cells}
    trials = spec.trial_list()
    assert len(trials) == 6 * 2
    chunks = [chunk_of(trials, (i, 5)) for i in range(5)]
    assert sorted((c.id, t) for ch in chunks for c, t in ch) == sorted((c.id, t) for c, t in trials)


def test_refine_is_an_axis_whose_seed_value_leaves_the_cells_names_as_they_were(tmp_path):
    """refine (rounds of the local search) came after the first results: at 0, the
    default (the seed's filter alone), a cell keeps the name it had without it."""
    plain = load_spec(write_spec(tmp_path, grid="repeat = [1, 2]"))
    given = load_spec(write_spec(tmp_path, fixed="refine = 0", name="b.toml"))
    assert [c.id for c in given.cells()] == [c.id for c in plain.cells()]
    assert all(c.settings["refine"] == 0 for c in plain.cells())
    axis = load_spec(write_spec(tmp_path, grid="refine = [0, 3]", name="c.toml"))
    by = {c.settings["refine"]: c for c in axis.cells()}
    assert set(by) == {0, 3} and by[3].id != by[0].id and by[3].axes["refine"] == 3
    out = tmp_path / "out"
    assert track_settings(axis, out, by[3], 0, "cpu").refine == 3
    assert track_settings(axis, out, by[0], 0, "cpu").refine == 0
    with pytest.raises(FormatError, match=r"grid\.refine\[0\]"):
        load_spec(write_spec(tmp_path, grid="refine = [-1]", name="d.toml"))


NAMED = TINY.replace("[grid]\n{grid}\n", """\
[grids.a]
title = "particles x repeat"
particles = [8, 16]
repeat = [1, 2]

[grids.b]
repeat = [1, 2]
sigma = [0.1, 0.3]
""").format(fixed="sigma = 0.1", grid="")


def test_named_grids_share_their_common_cells(tmp_path):
    spec = load_spec(write_spec(tmp_path, text=NAMED))
    cells = spec.cells()
    assert spec.axes == ["particles", "repeat", "sigma"] and [g.name for g in spec.grids] == ["a", "b"]
    # a: 4 cells at sigma 0.1; b: 4 cells at 16 particles (fixed), two of them a's
    got = [(c.settings["particles"], c.settings["repeat"], c.settings["sigma"], c.grids) for c in cells]
    assert got == [(8, 1, 0.1, ["a"]), (8, 2, 0.1, ["a"]), (16, 1, 0.1, ["a", "b"]), (16, 2, 0.1, ["a", "b"]),
                   (16, 1, 0.3, ["b"]), (16, 2, 0.3, ["b"])]
    assert all(set(c.axes) == {"particles", "repeat", "sigma"} for c in cells) and len({c.id for c in cells}) == 6
    assert spec.to_dict()["grids"][0] == {"name": "a", "title": "particles x repeat", "axes": ["particles", "repeat"]}
    # --quick's grids replace the spec's; a spec gives [grid] or [grids.*], not both
    quick = write_spec(tmp_path, text=NAMED + "[quick]\ntrials = 1\n[quick.grid]\nrepeat = [3]\n", name="q.toml")
    q = load_spec(quick, quick=True)
    assert not q.named and [c.settings["repeat"] for c in q.cells()] == [3]
    for text, field in [(NAMED + "[grid]\nrepeat = [1]\n", "grids"), (NAMED.replace("sigma = [", "frob = ["),
                                                                     "grids.b.frob"),
                        (NAMED.replace('title = "particles x repeat"', "title = 3"), "grids.a.title")]:
        with pytest.raises(FormatError) as e:
            load_spec(write_spec(tmp_path, text=text, name="bad.toml"))
        assert e.value.field == field


def test_quick_merges_over_the_spec_and_replaces_the_grid(tmp_path):
    spec = write_spec(tmp_path, grid="repeat = [1, 2]\nparticles = [8, 16]\n[quick]\ntrials = 1\n"
                                     "[quick.synth]\nimage_size = 24\n[quick.grid]\nrepeat = [3]")
    full, quick = load_spec(spec), load_spec(spec, quick=True)
    assert (len(full.cells()), full.trials) == (4, 2)
    assert (len(quick.cells()), quick.trials) == (1, 1)
    assert quick.cells()[0].settings["repeat"] == 3 and quick.cells()[0].settings["particles"] == 16
    assert quick.takes["test"].synth["image_size"] == 24 and quick.takes["test"].synth["num_cameras"] == 2


def test_hand_variants():
    from common.hand import BUCHHOLZ_RATIOS, HandShape

    base = HandShape.default()
    base.lengths[1] *= 1.2  # a hand that is not Buchholz's
    big, small = make_hand(base, "scaled+10"), make_hand(base, "scaled-10")
    assert np.allclose(big.lengths, base.lengths * 1.1) and np.allclose(small.radii, base.radii * 0.9)
    prop = make_hand(base, "proportions")
    assert prop.lengths.sum() == pytest.approx(base.lengths.sum())
    ratio = prop.lengths / BUCHHOLZ_RATIOS[:, 1:]
    assert np.allclose(ratio, ratio[0, 0])
    assert np.allclose(make_hand(base, "default").lengths, HandShape.default().lengths)


def _digit_chain(shape, d: int, abd: float, flex: tuple) -> np.ndarray:
    """Digit d's base and three joint ends in the hand frame, written out from the seed's 2.1:
    R = R_rest Rot(abd axis, abd) Rot(flex axis 0, flex 0), then Rot(flex axis s, flex s) at each
    further joint, each segment along the turned y (scipy's rotations, not common.hand's)."""
    from scipy.spatial.transform import Rotation

    def rot(axis, deg):
        return Rotation.from_rotvec(np.radians(deg) * np.asarray(axis) / np.linalg.norm(axis)).as_matrix()

    R = Rotation.from_rotvec(np.radians(shape.rest_rotation[d])).as_matrix()
    R = R @ rot(shape.axes[d, 3], abd)
    points = [shape.bases[d]]
    for s in range(3):
        R = R @ rot(shape.axes[d, s], flex[s])
        points.append(points[-1] + R @ np.array([0.0, 1.0, 0.0]) * shape.lengths[d, s])
    return np.stack(points)


def test_the_horizontal_and_the_fold_free_hands_of_figure_4_9():
    """Seed 4.6: "forcing all of the joint axes to be perfectly horizontal" and "a hand model that
    lacks the palm-folding joint", each applied to the calibrated hand and changing nothing else."""
    from common.hand import HandShape, forward_kinematics

    base = HandShape.load(ROOT / "experiments" / "hands" / "figure_4_9.toml")
    flat = make_hand(base, "horizontal")
    x, z = np.array([1.0, 0, 0]), np.array([0, 0, 1.0])
    np.testing.assert_array_equal(flat.axes[1:, :3], np.broadcast_to(x, (4, 3, 3)))
    np.testing.assert_array_equal(flat.axes[1:, 3], np.broadcast_to(z, (4, 3)))
    np.testing.assert_array_equal(flat.axes[0], [x, x, x, -z])  # the thumb's abduction keeps its sign
    for name in ("lengths", "bases", "wrist", "rest_rotation", "radii", "fold_axis"):
        np.testing.assert_array_equal(getattr(flat, name), getattr(base, name), err_msg=name)
    assert flat.fold and flat.palm_radius == base.palm_radius
    # the calibrated hand's axes are not horizontal, so the variant changes the skeleton
    assert np.abs(base.axes[:, 1:3, 2]).max() > 0.1
    pose = np.zeros(27)
    for d, (abd, flex) in enumerate([(10.0, (20.0, 30.0, 25.0)), (-8.0, (40.0, 60.0, 30.0)),
                                     (5.0, (30.0, 70.0, 45.0)), (6.0, (50.0, 80.0, 40.0)),
                                     (12.0, (60.0, 90.0, 50.0))]):
        pose[4 * d:4 * d + 4] = [*flex, abd]
    kp = forward_kinematics(pose, flat).keypoints[0]
    kp_base = forward_kinematics(pose, base).keypoints[0]
    for d in range(2):  # the thumb and the index: the palm fold does not turn them
        abd, flex = pose[4 * d + 3], tuple(pose[4 * d:4 * d + 3])
        np.testing.assert_allclose(kp[4 * d:4 * d + 4], _digit_chain(flat, d, abd, flex), atol=1e-9)
        np.testing.assert_allclose(kp_base[4 * d:4 * d + 4], _digit_chain(base, d, abd, flex), atol=1e-9)
        assert np.linalg.norm(kp[4 * d + 3] - kp_base[4 * d + 3]) > 0.1
    # no fold: the same hand whose pose value 20 moves nothing
    rigid = make_hand(base, "nofold")
    assert rigid.fold is False and base.fold is True
    for name in ("lengths", "bases", "wrist", "rest_rotation", "axes", "radii", "fold_axis"):
        np.testing.assert_array_equal(getattr(rigid, name), getattr(base, name), err_msg=name)
    folded = pose.copy()
    folded[20] = 25.0
    np.testing.assert_allclose(forward_kinematics(folded, rigid).keypoints, forward_kinematics(pose, base).keypoints)
    assert not np.allclose(forward_kinematics(folded, base).keypoints, forward_kinematics(pose, base).keypoints)
    # the variants compose with the others' fields, and a size change keeps the missing joint
    assert make_hand(rigid, "scaled-10").fold is False and make_hand(rigid, "proportions").fold is False


def test_a_hand_without_the_fold_is_tracked_with_the_fold_at_0(tmp_path):
    from common.tracks import load_tracks
    from coordinator.experiment.run import run_experiment

    text = TINY.format(fixed="repeat = 2\ninit = \"truth\"", grid='hand = ["calibrated", "nofold"]').replace("trials = 2", "trials = 1")
    spec = load_spec(write_spec(tmp_path, text=text))
    out = tmp_path / "out"
    assert run_experiment(spec, out, keep_tracks=True, log=lambda _m: None)["run"] == 2
    folding, rigid = (load_tracks(out / "tracks" / c.id / "000.npz").poses for c in spec.cells())
    assert len(rigid) == len(folding) > 10
    assert np.all(rigid[:, 20] == 0.0) and np.abs(folding[:, 20]).max() > 0.5
    assert np.isfinite(rigid).all() and np.abs(rigid[:, :20]).max() > 1.0


def test_seed_tables_hold_the_published_numbers():
    t = seed_tables()
    assert len(t["table_4_2"]["rows"]) == 16 and len(t["table_4_3"]["rows"]) == 31
    assert seed_value("4.2", {"model": "motion", "k": 3, "particles": 128, "repeat": 1}) == (93.3, 92.89, 5)
    assert seed_value("4.2", {"model": "motion", "k": 10, "particles": 1024, "repeat": 10}) == (100.0, 99.99, 16)
    assert seed_value("4.2", {"model": "motion", "k": 3, "particles": 64, "repeat": 1}) is None
    assert seed_value("4.2", {"model": "constrained", "k": 3, "particles": 128, "repeat": 1}) is None
    assert seed_value("4.3", {"model": "motion", "gamma_rule": "per_camera", "cameras": [0, 4]}) == (99.6, 98.40, 9)
    assert seed_value("4.3", {"model": "constrained", "gamma_rule": "fixed", "cameras": [0]}) == (42.7, 43.02, 1)


def _rows(cells: list[dict], accuracy) -> list[dict]:
    """Summary rows as summarize builds them, each cell's trials of accuracy ``accuracy(settings, t)``."""
    from coordinator.experiment.summary import stats

    rows = []
    for c in cells:
        trials = [{"trial": t, "accuracy": accuracy(c["settings"], t)} for t in range(3)]
        rows.append({"cell": c, "trials": trials, "accuracy": stats([100 * r["accuracy"] for r in trials])})
    return rows


def test_the_seed_figures_statements_beside_ours():
    from coordinator.experiment.summary import statement_value

    def cell(hand, cams, sigma=0.1, repeat=5):
        return {"axes": {"hand": hand, "cameras": cams}, "settings": {"hand": hand, "cameras": cams, "sigma": sigma,
                                                                       "repeat": repeat, "model": "constrained"}}

    acc = {("calibrated", 1): [0.6, 0.7, 0.8], ("horizontal", 1): [0.9, 0.9, 0.9],
           ("calibrated", 3): [0.9, 0.95, 1.0], ("horizontal", 3): [0.8, 0.85, 0.9],
           ("calibrated", 5): [1.0, 1.0, 1.0], ("horizontal", 5): [0.9, 0.92, 0.94]}
    cells = [cell(h, list(range(n))) for h, n in acc]
    rows = _rows(cells, lambda s, t: acc[(s["hand"], len(s["cameras"]))][t])
    drop = {"kind": "drop", "of": {"hand": "horizontal"}, "against": {"hand": "calibrated"}}
    # medians: calibrated 70, 95, 100; horizontal 90, 85, 92
    value, text = statement_value({**drop, "min_cameras": 2}, rows, "accuracy")
    assert value == pytest.approx(((95 - 85) + (100 - 92)) / 2)
    assert text == "cameras={0,1,2}: +10.0; cameras={0,1,2,3,4}: +8.0 (mean +9.0)"
    assert statement_value({**drop, "max_cameras": 1}, rows, "accuracy")[0] == pytest.approx(70 - 90)
    assert statement_value({**drop, "of": {"hand": "nofold"}}, rows, "accuracy") == (None, "no such pair of cells here")
    assert statement_value({"kind": "max", "where": {"hand": "horizontal"}}, rows, "accuracy")[0] == pytest.approx(92)
    low = statement_value({"kind": "min_trial", "where": {"model": "constrained"}}, rows, "accuracy")
    assert low[0] == pytest.approx(60) and low[1].endswith("trial 0)")
    # argmax: the best sigma per repeat
    sweep = [cell("calibrated", [0], sigma, repeat) for sigma in (0.1, 0.4) for repeat in (1, 20)]
    best = {(0.1, 1): 0.5, (0.4, 1): 0.9, (0.1, 20): 0.95, (0.4, 20): 0.6}
    rows = _rows(sweep, lambda s, t: best[(s["sigma"], s["repeat"])])
    st = {"kind": "argmax", "where": {}, "per": "repeat", "over": "sigma"}
    assert statement_value(st, rows, "accuracy") == (None, "repeat=1: sigma=0.4; repeat=20: sigma=0.1")


@pytest.mark.parametrize("name", ["figure_4_4_4_5.toml", "figure_4_6_to_4_8.toml", "figure_4_9.toml"])
def test_every_statement_of_a_named_figure_has_its_cells_in_the_spec(name):
    from coordinator.experiment.summary import statement_value

    spec = load_spec(ROOT / "experiments" / name)
    assert spec.seed_figures
    t = seed_tables()
    cells = [{"id": c.id, "axes": c.axes, "settings": c.settings} for c in spec.cells()]
    rows = _rows(cells, lambda s, i: 0.5 + 0.1 * i)
    for fig in spec.seed_figures:
        for st in t[f"figure_{fig.replace('.', '_')}"]["statements"]:
            _, text = statement_value(st, rows, "accuracy")
            assert not text.startswith("no "), (fig, st["row"], text)


# --- real runs ---------------------------------------------------------------------

def _trial_files(out: Path) -> list[Path]:
    return sorted(p for p in (out / "trials").glob("*/*.json"))


def _finished_trial_files(out: Path) -> list[Path]:
    """The trials' files, not the hidden temporary a trial's file is written as."""
    return [p for p in _trial_files(out) if not p.name.startswith(".")]


def test_parallel_trials_match_serial_ones_and_a_rerun_runs_nothing(tmp_path):
    spec = write_spec(tmp_path, grid="repeat = [1, 2]")
    serial, parallel = tmp_path / "serial", tmp_path / "parallel"
    r = run_cli("experiment", spec, "--out", serial)
    assert r.exit_code == 0, r.output
    r = run_cli("experiment", spec, "--out", parallel, "--jobs", "2")
    assert r.exit_code == 0, r.output
    a, b = _trial_files(serial), _trial_files(parallel)
    assert [p.relative_to(serial) for p in a] == [p.relative_to(parallel) for p in b] and len(a) == 4
    for pa, pb in zip(a, b):
        ra, rb = json.loads(pa.read_text()), json.loads(pb.read_text())
        for key in ("seed", "accuracy", "under_threshold", "rms_keypoint", "rms_joint", "frames", "comparisons"):
            assert ra[key] == rb[key], (pa, key)
        for key in ("settings", "commit", "device", "frames_per_second", "max_keypoint_distance", "n_labelled"):
            assert key in ra
    seeds = sorted({(json.loads(p.read_text())["trial"], json.loads(p.read_text())["seed"]) for p in a})
    assert seeds == [(0, 5), (1, 5 + 1)]
    before = {p: p.read_bytes() for p in a}
    r = run_cli("experiment", spec, "--out", serial)
    assert r.exit_code == 0 and "4 finished before, 0 to run" in r.output, r.output
    assert {p: p.read_bytes() for p in _trial_files(serial)} == before
    # a chunk of a job array runs its share only, and leaves the summary alone
    chunked = tmp_path / "chunked"
    r = run_cli("experiment", spec, "--out", chunked, "--chunk", "1/3")
    assert r.exit_code == 0, r.output
    assert len(_trial_files(chunked)) == 1 and not (chunked / "summary.md").exists()
    got = json.loads(_trial_files(chunked)[0].read_text())
    same = serial / _trial_files(chunked)[0].relative_to(chunked)
    assert got["accuracy"] == json.loads(same.read_text())["accuracy"]
    r = run_cli("experiment", "summarize", chunked)
    assert r.exit_code == 0 and "1 of 4 trials" in r.output, r.output


QUICK_GRID = "repeat = [1, 2]\n[quick]\ntrials = 1\n[quick.synth]\nimage_size = 24\n[quick.grid]\nrepeat = [1]"


def _snapshot(out: Path) -> dict:
    return {p.relative_to(out): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}


def _refused(r, out: Path, *words: str) -> None:
    assert r.exit_code == 1, r.output
    last = r.output.strip().splitlines()[-1]
    assert last.startswith(f"Error: {out} holds ") and all(w in last for w in words), r.output


def test_a_run_into_the_dir_of_another_run_is_refused_before_it_writes(tmp_path):
    """A --quick run's cells are cells of the full grid too, with the same names: without a check the
    full run would take the quick run's 24-pixel takes and trials for its own."""
    spec = write_spec(tmp_path, grid=QUICK_GRID)
    quick = tmp_path / "quick"
    r = run_cli("experiment", spec, "--out", quick, "--quick")
    assert r.exit_code == 0, r.output
    before = _snapshot(quick)
    for extra in ([], ["--prepare-only"], ["--count"], ["--chunk", "0/2"], ["--jobs", "2"]):
        r = run_cli("experiment", spec, "--out", quick, *extra)
        _refused(r, quick, f"holds a --quick run of {spec.name}; use another --out, or --quick")
        assert _snapshot(quick) == before, extra
    assert json.loads((quick / "plan.json").read_text())["inputs"]["takes"]["test"]["image_size"] == 24
    # the same spec and flags resume: nothing to run
    r = run_cli("experiment", spec, "--out", quick, "--quick")
    assert r.exit_code == 0 and "1 finished before, 0 to run" in r.output, r.output
    # another spec (the same text under another name); the same name with other takes or another seed
    other = write_spec(tmp_path, grid=QUICK_GRID, name="other.toml")
    _refused(run_cli("experiment", other, "--out", quick, "--quick"), quick,
             f"holds a --quick run of {spec.name}, not of other.toml; use another --out")
    (tmp_path / "b").mkdir()
    edited = write_spec(tmp_path / "b", text=spec.read_text().replace("image_size = 24", "image_size = 28"))
    _refused(run_cli("experiment", edited, "--out", quick, "--quick"), quick,
             "whose takes.test.image_size was 24, not 28")
    edited.write_text(spec.read_text().replace("seed = 5", "seed = 6"))
    _refused(run_cli("experiment", edited, "--out", quick, "--quick"), quick, "whose seed was 5, not 6")
    # the spec by another path to the same file is the same spec
    r = run_cli("experiment", Path(os.path.relpath(spec)), "--out", quick, "--quick")
    assert r.exit_code == 0 and "1 finished before, 0 to run" in r.output, r.output
    # the full run's DIR refuses --quick
    full = tmp_path / "full"
    r = run_cli("experiment", spec, "--out", full, "--prepare-only")
    assert r.exit_code == 0, r.output
    before = _snapshot(full)
    _refused(run_cli("experiment", spec, "--out", full, "--quick"), full,
             f"holds a run of {spec.name} without --quick; use another --out, or leave out --quick")
    assert _snapshot(full) == before


def test_a_dir_is_told_by_its_trial_files_or_an_older_plan(tmp_path):
    """Without plan.json the trial files say which run they are of; a plan written before the takes
    were recorded in it still tells --quick, the spec and the seed, and still resumes."""
    spec = write_spec(tmp_path, grid=QUICK_GRID)
    out = tmp_path / "out"
    assert run_cli("experiment", spec, "--out", out, "--quick").exit_code == 0
    trial = json.loads(_trial_files(out)[0].read_text())
    assert trial["run"]["spec"] == "spec.toml" and trial["run"]["quick"] is True
    plan = json.loads((out / "plan.json").read_text())
    (out / "plan.json").unlink()
    _refused(run_cli("experiment", spec, "--out", out), out, "holds a --quick run of spec.toml")
    assert not (out / "plan.json").exists()
    del plan["inputs"]
    (out / "plan.json").write_text(json.dumps(plan))
    _refused(run_cli("experiment", spec, "--out", out), out, "holds a --quick run of spec.toml")
    (tmp_path / "b").mkdir()
    edited = write_spec(tmp_path / "b", text=spec.read_text().replace("seed = 5", "seed = 6"))
    _refused(run_cli("experiment", edited, "--out", out, "--quick"), out, "whose seed was 5, not 6")
    r = run_cli("experiment", spec, "--out", out, "--quick")
    assert r.exit_code == 0 and "1 finished before, 0 to run" in r.output, r.output
    assert "inputs" in json.loads((out / "plan.json").read_text())


def test_a_dir_of_other_contents_of_a_file_the_spec_names_is_refused(tmp_path):
    from common.hand import HandShape

    drawn, tracked = tmp_path / "drawn.toml", tmp_path / "tracked.toml"
    HandShape.default().save(drawn)
    HandShape.default().save(tracked)
    text = TINY.format(fixed="", grid='hand = ["calibrated", "tracked.toml"]').replace(
        "seed = 2\n", "seed = 2\nhand = \"drawn.toml\"\n")
    spec = write_spec(tmp_path, text=text)
    out = tmp_path / "out"
    assert run_cli("experiment", spec, "--out", out, "--prepare-only").exit_code == 0
    before = _snapshot(out)
    HandShape.default().scaled(1.1).save(drawn)
    for extra in ([], ["--prepare-only"]):
        _refused(run_cli("experiment", spec, "--out", out, *extra), out,
                 "holds a run of spec.toml made with another hand of take 'test' (the file differs)")
    HandShape.default().save(drawn)
    HandShape.default().scaled(1.1).save(tracked)
    _refused(run_cli("experiment", spec, "--out", out), out,
             "holds a run of spec.toml made with another tracked.toml (the file differs)")
    assert _snapshot(out) == before
    HandShape.default().save(tracked)
    assert run_cli("experiment", spec, "--out", out, "--prepare-only").exit_code == 0


def test_the_array_tasks_of_a_run_share_its_dir(tmp_path):
    """deploy/slurm/experiment.sbatch's jobs: prepare, then the array's chunks into one DIR; a task or a
    submission of the other --quick setting is refused, the submission before it submits anything."""
    spec = write_spec(tmp_path, grid=QUICK_GRID)
    out = tmp_path / "shared"
    assert run_cli("experiment", spec, "--out", out, "--prepare-only").exit_code == 0
    for i in range(2):
        r = run_cli("experiment", spec, "--out", out, "--chunk", f"{i}/2")
        assert r.exit_code == 0 and "2 trials (chunk" in r.output, r.output
    assert len(_trial_files(out)) == 4
    before = _snapshot(out)
    _refused(run_cli("experiment", spec, "--out", out, "--chunk", "0/2", "--quick"), out,
             "without --quick; use another --out, or leave out --quick")
    assert _snapshot(out) == before
    # the submission asks phalanx for the trial count, which refuses such a DIR
    phalanx = tmp_path / "phalanx"
    phalanx.write_text(f"#!/bin/sh\nPYTHONPATH={shlex.quote(str(ROOT))} exec {shlex.quote(sys.executable)} "
                       f"-m coordinator.cli \"$@\"\n")
    phalanx.chmod(0o755)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("SLURM_", "PHALANX_"))}
    env.update(PHALANX_DRY_RUN="1", PHALANX_BIN=str(phalanx))
    script = ROOT / "deploy" / "slurm" / "experiment.sbatch"
    proc = subprocess.run(["bash", str(script), str(spec), str(out), "--quick"], env=env, cwd=tmp_path,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0, proc.stderr
    assert f"Error: {out} holds a run of spec.toml without --quick" in proc.stderr, proc.stderr
    assert not any(line.startswith("sbatch ") for line in proc.stderr.splitlines())
    assert _snapshot(out) == before and not (out / "slurm").exists()
    proc = subprocess.run(["bash", str(script), str(spec), str(out)], env=env, cwd=tmp_path,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and proc.stdout.split() == ["1000", "1001", "1002"], proc.stderr


def test_the_summary_of_a_quick_run_says_so(tmp_path):
    spec = write_spec(tmp_path, grid=QUICK_GRID)
    quick, full = tmp_path / "quick", tmp_path / "full"
    assert run_cli("experiment", spec, "--out", quick, "--quick").exit_code == 0
    assert (quick / "summary.md").read_text().splitlines()[0] == "# tiny (--quick)"
    assert run_cli("experiment", spec, "--out", full, "--prepare-only").exit_code == 0
    r = run_cli("experiment", "summarize", full)
    assert r.exit_code == 0 and "0 of 4 trials" in r.output, r.output
    assert (full / "summary.md").read_text().splitlines()[0] == "# tiny"


@pytest.mark.parametrize("grid, said", [("repeat = [1]", "summary.csv\n"), ("repeat = [1, 2]", ", 1 box plot\n"),
                                        ("repeat = [1, 2]\nparticles = [8, 16]", ", 2 box plots\n")])
def test_the_summary_counts_its_box_plots(tmp_path, grid, said):
    out = tmp_path / "out"
    assert run_cli("experiment", write_spec(tmp_path, grid=grid), "--out", out, "--prepare-only").exit_code == 0
    r = run_cli("experiment", "summarize", out)
    assert r.exit_code == 0 and r.output.endswith(said) and r.output.count("box plot") == said.count("box plot"), \
        r.output


def test_table_4_2_quick_killed_and_resumed(tmp_path, monkeypatch):
    """The shipped spec end to end: killed mid-run (SIGKILL) and rerun, every trial is there exactly once,
    the finished ones untouched; summary.md and .csv carry the seed's column; the box plot is a PNG.
    The run that is killed is a process of its own; the rerun, the same command line in the same
    folder, runs in this one."""
    out = tmp_path / "t42"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "coordinator.cli", "experiment", "experiments/table_4_2.toml", "--quick",
           "--out", str(out)]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        while not _finished_trial_files(out) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
        assert proc.poll() is None, proc.stderr.read().decode()
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stderr.close()
    # a trial's file killed while it was written is a hidden temporary, not a finished trial
    first = {p: p.read_bytes() for p in _finished_trial_files(out)}
    assert 1 <= len(first) < 6
    monkeypatch.chdir(ROOT)
    r = run_cli(*cmd[3:])
    assert r.exit_code == 0, r.output
    assert f"{len(first)} finished before, {6 - len(first)} to run" in r.output
    files = _trial_files(out)
    assert len(files) == 6
    keys = [(json.loads(p.read_text())["cell"], json.loads(p.read_text())["trial"]) for p in files]
    assert len(set(keys)) == 6 and sorted(t for _, t in keys) == [0, 0, 1, 1, 2, 2]
    assert all(p.read_bytes() == b for p, b in first.items())
    md = (out / "summary.md").read_text()
    assert md.startswith("# Seed Table 4.2: motion-model tracker, k x particles x repeat (--quick)\n")
    assert "seed Table 4.2 median/mean (row)" in md
    assert "| 3 | 128 | 1 | 3/3 |" in md and "93.3/92.89 (5)" in md and "98.8/97.71 (5)" in md
    import csv

    rows = list(csv.DictReader((out / "summary.csv").open()))
    assert [(r["repeat"], r["seed_median"], r["seed_mean"], r["trials"]) for r in rows] == \
        [("1", "93.3", "92.89", "3"), ("2", "98.8", "97.71", "3")]
    for r in rows:
        assert float(r["accuracy_q1"]) <= float(r["accuracy_median"]) <= float(r["accuracy_q3"])
        assert 0 <= float(r["accuracy_min"]) and float(r["accuracy_max"]) <= 100
    png = out / "boxplot-repeat.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "![boxplot-repeat](boxplot-repeat.png)" in md


def _running_in_group(pgid: int) -> list[int]:
    """The processes of process group ``pgid`` that still run (a zombie has ended)."""
    pids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":
            pids.append(int(stat.parent.name))
    return pids


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc")
@pytest.mark.parametrize("jobs", [1, 2])
def test_ctrl_c_says_how_many_trials_are_done_and_exits_130(tmp_path, jobs):
    """Ctrl-C (SIGINT to the command's process group, as a terminal sends it) mid-run: one line with the
    trials done and how to resume, exit status 130, no traceback, no trial process left, no temporary
    left; the same command again runs only the rest."""
    # no training take, so no gesture classifier: the constrained tracker needs no motion model, the
    # headline is the keypoints' share under the threshold, and neither the run nor its trial
    # processes import scikit-learn (1-2 s a process) to train or to load a classifier
    text = TINY.format(fixed="", grid="repeat = [1, 2]").replace("trials = 2", "trials = 4")
    text = text.replace('train = "train"\n', 'measure = "under_threshold"\n').replace(
        "[takes.train]\ntransitions = 12\nseed = 1\n\n", "")
    assert "takes.train" not in text and "\ntrain" not in text
    spec = write_spec(tmp_path, text=text)
    out, tmp = tmp_path / "out", tmp_path / "tmp"
    tmp.mkdir()
    env = {**os.environ, "PYTHONPATH": str(ROOT), "TMPDIR": str(tmp)}
    cmd = [sys.executable, "-m", "coordinator.cli", "experiment", str(spec), "--out", str(out), "--jobs", str(jobs)]
    # SIGINT at its default in the child: a background job of a non-interactive shell starts
    # with it ignored, and so would the run (service_helpers.sigint_default)
    proc = subprocess.Popen(cmd, cwd=tmp_path, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, start_new_session=True, preexec_fn=sigint_default)

    try:
        deadline = time.monotonic() + 120
        while not _finished_trial_files(out) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert proc.poll() is None, proc.stderr.read()
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "Aborted" not in err, err
    done = len(_finished_trial_files(out))
    assert 1 <= done < 8 and len(_trial_files(out)) == done, err
    assert err.strip().splitlines()[-1] == \
        f"interrupted: {done} of 8 trials are done in {out}; run the same command again to resume", err
    deadline = time.monotonic() + 30
    while _running_in_group(proc.pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _running_in_group(proc.pid)
    assert not list(tmp.iterdir())
    r = run_cli(*cmd[3:])
    assert r.exit_code == 0 and f"8 trials: {done} finished before, {8 - done} to run" in r.output, r.output
    assert len(_trial_files(out)) == 8


def test_an_interrupt_in_a_trials_own_cleanup_leaves_no_temporary(tmp_path, monkeypatch):
    """Ctrl-C landing as a trial's tracks folder is being removed (before, in the real run, a
    rare race the test above met): the run still leaves no temporary."""
    import tempfile

    from coordinator.experiment import run as run_module
    from coordinator.experiment.run import run_experiment

    tmp = tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))
    real, calls = run_module._remove_temporary, []

    def interrupted(d):
        calls.append(d)
        if len(calls) == 1:
            raise KeyboardInterrupt
        real(d)

    monkeypatch.setattr(run_module, "_remove_temporary", interrupted)
    with pytest.raises(KeyboardInterrupt):
        run_experiment(load_spec(write_spec(tmp_path)), tmp_path / "out", log=lambda _m: None)
    assert calls and calls[0].parent == tmp and calls[0].name.startswith("phalanx-trial-")
    assert not list(tmp.iterdir())


# spec: cells, seed table, cells of --quick
SHIPPED = {"table_4_2.toml": (64, "4.2", 2), "table_4_3.toml": (124, "4.3", 2),
           "figure_4_4_4_5.toml": (48, None, 3), "figure_4_6_to_4_8.toml": (80, None, 2),
           "figure_4_9.toml": (35, None, 2), "chapter_5.toml": (10, None, 2)}


def test_every_shipped_spec_is_tested():
    assert sorted(p.name for p in (ROOT / "experiments").glob("*.toml")) == sorted([*SHIPPED, "table_4_2_reduced.toml"])


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_shipped_specs_load_and_have_a_small_quick_reduction(name):
    cells, table, quick_cells = SHIPPED[name]
    full = load_spec(ROOT / "experiments" / name)
    assert (len(full.cells()), full.trials, full.seed_table) == (cells, 31, table)
    quick = load_spec(ROOT / "experiments" / name, quick=True)
    assert len(quick.cells()) == quick_cells and quick.trials == 3
    for take in quick.takes.values():
        assert take.synth["image_size"] == 64
        from coordinator.synthesis.synth import SynthSettings

        assert SynthSettings(**take.synth).total_frames() <= 100
    if table:  # the quick cells have the seed's numbers beside them
        assert all(seed_value(table, c.settings) is not None for c in quick.cells())


def test_table_4_3_cells_carry_their_trackers_settings():
    spec = load_spec(ROOT / "experiments" / "table_4_3.toml")
    cells = spec.cells()
    assert len({tuple(c.settings["cameras"]) for c in cells}) == 31
    constrained = [c for c in cells if c.settings["model"] == "constrained"]
    assert {(c.settings["repeat"], c.settings["sigma"]) for c in constrained} == {(20, 0.1)}
    one = next(c for c in cells if c.settings["cameras"] == [3] and c.settings["gamma_rule"] == "per_camera")
    assert one.settings["gamma"] == 30.0
    assert seed_value("4.3", one.settings)[2] == 4


def test_figures_4_4_and_4_5_quick_end_to_end(tmp_path):
    """The shipped spec of the simple tracker's two figures: its quick cells run once each (the one both
    figures share too), and the summary has each figure's table and box plot, its numbers the trials'."""
    import csv

    out = tmp_path / "f445"
    r = run_cli("experiment", ROOT / "experiments" / "figure_4_4_4_5.toml", "--quick", "--out", out)
    assert r.exit_code == 0, r.output
    files = _trial_files(out)
    assert len(files) == 9
    trials = [json.loads(p.read_text()) for p in files]
    assert {t["settings"]["model"] for t in trials} == {"simple"}
    by_cell: dict = {}
    for t in trials:
        by_cell.setdefault((t["settings"]["particles"], t["settings"]["sigma"]), []).append(t)
    assert sorted(by_cell) == [(16, 0.1), (32, 0.1), (32, 0.4)]
    assert all(sorted(t["trial"] for t in ts) == [0, 1, 2] for ts in by_cell.values())
    rows = {(int(r["particles"]), float(r["sigma"])): r for r in csv.DictReader((out / "summary.csv").open())}
    assert {k: r["grids"] for k, r in rows.items()} == {(16, 0.1): "figure_4_4", (32, 0.1): "figure_4_4;figure_4_5",
                                                        (32, 0.4): "figure_4_5"}
    for k, ts in by_cell.items():
        acc = [100 * t["accuracy"] for t in ts]
        assert float(rows[k]["accuracy_median"]) == pytest.approx(np.median(acc), abs=1e-4)
        assert float(rows[k]["accuracy_mean"]) == pytest.approx(np.mean(acc), abs=1e-4)
    md = (out / "summary.md").read_text()
    four, five = md.index("## Figure 4.4 (sigma = 0.1)"), md.index("## Figure 4.5 (state_size = 32 here)")
    assert md.startswith("# Seed Figures 4.4-4.5: the simple tracker")
    assert md[four:five].count("\n| 16 |") + md[four:five].count("\n| 32 |") == 2
    assert md[five:].split("## Every measure")[0].count("\n| 32 | 1 |") == 2
    # the seed's words on Figure 4.4 beside our lowest trial at sigma 0.1
    low = min(100 * t["accuracy"] for t in trials if t["settings"]["sigma"] == 0.1)
    said = md.index("## What the seed's text says of Figure 4.4")
    assert '| 1 | "In general, this tracker performs very poorly' in md[said:]
    assert f"| 33.3 | {low:.1f} (particles=" in md[said:]
    assert "## What the seed's text says of Figure 4.5" in md
    for name in ("boxplot-figure_4_4-particles", "boxplot-figure_4_5-sigma"):
        assert (out / f"{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"![{name}]({name}.png)" in md
