"""Skin segmentation (seed 3.1): rgb synthesis, histogram segmenter, its file, and tracking rgb sequences."""
import numpy as np
import pytest
from click.testing import CliRunner

from common.camera import load_calibration
from common.errors import FormatError
from common.hand import HandShape
from common.segmentation import (BINS, MaskScore, SkinSegmenter, load_silhouettes, read_mask, score,
                                 training_frames)
from common.sequence import Sequence
from common.tracks import load_tracks
from worker.evaluators import LocalEvaluator
from coordinator.cli.data import segmenter as segmenter_command
from coordinator.synthesis.synth import SynthSettings, synthesize
from coordinator.track import TrackSettings, run_track

QUIET = dict(progress=False, log=lambda m: None)
FRAMES = 16
TRAIN = list(range(0, FRAMES, 4))
HELD_OUT = [f for f in range(FRAMES) if f % 4]


def _settings(kind: str) -> SynthSettings:
    return SynthSettings(kind=kind, num_cameras=2, image_size=64, transitions=6, frames_per_transition=3,
                         frames=FRAMES, seed=13)


@pytest.fixture(scope="module")
def twins(tmp_path_factory):
    """The same synthetic take as colour frames and as silhouettes."""
    root = tmp_path_factory.mktemp("seg")
    synthesize(root / "rgb", _settings("rgb"), progress=False)
    synthesize(root / "sil", _settings("silhouette"), progress=False)
    return root / "rgb", root / "sil"


@pytest.fixture(scope="module")
def trained(twins):
    seq = Sequence.open(twins[0])
    return SkinSegmenter().fit(training_frames(seq, TRAIN))


def test_synth_rgb_writes_colour_frames_and_the_true_masks(twins):
    rgb, sil = Sequence.open(twins[0]), Sequence.open(twins[1])
    assert rgb.info.kind == "rgb" and sil.info.kind == "silhouette"
    np.testing.assert_array_equal(rgb.truth().poses, sil.truth().poses)
    skin_means = []
    for cam in rgb.info.cameras:
        for f in (0, 7, 15):
            image = rgb.read_frame(cam, f)
            assert image.shape == (64, 64, 3) and image.dtype == np.uint8
            mask = read_mask(rgb, cam, f)
            np.testing.assert_array_equal(mask, sil.read_silhouettes(f, [cam])[0])
            assert 50 < mask.sum() < 0.5 * mask.size
            # skin: red above blue; the background is no such colour
            px = image.astype(int)
            assert np.median(px[mask][:, 2] - px[mask][:, 0]) > 40
            assert np.median(px[~mask][:, 2] - px[~mask][:, 0]) < 10
            # shading: the hand is not one flat colour
            assert px[mask].std(axis=0).max() > 8
        skin_means.append(np.concatenate([rgb.read_frame(cam, f)[read_mask(rgb, cam, f)] for f in TRAIN]).mean(0))
    # each camera sees the hand under its own lighting (why the seed keeps histograms per camera)
    assert np.abs(skin_means[0] - skin_means[1]).max() > 5


def test_synth_kind_is_checked():
    with pytest.raises(ValueError, match="kind"):
        SynthSettings(kind="depth")
    with pytest.raises(ValueError, match="faults"):
        SynthSettings(kind="rgb", faults=True)


def test_segmenter_reproduces_masks_on_held_out_frames(twins, trained):
    scores = score(trained, Sequence.open(twins[0]), HELD_OUT)
    assert set(scores) == {"cam_0", "cam_1"}
    for cam, s in scores.items():
        assert s.iou > 0.9, (cam, s)
        assert s.accuracy > 0.98, (cam, s)


def test_threshold_trades_skin_for_background(twins, trained):
    seq = Sequence.open(twins[0])
    image = seq.read_frame("cam_0", HELD_OUT[0])
    strict = SkinSegmenter(threshold=0.999).fit(training_frames(seq, TRAIN))
    loose = SkinSegmenter(threshold=0.001).fit(training_frames(seq, TRAIN))
    n = [s.predict("cam_0", image).sum() for s in (strict, trained, loose)]
    assert n[0] < n[1] < n[2]


def _two_colour_segmenter(**kw) -> SkinSegmenter:
    image = np.zeros((8, 8, 3), np.uint8)
    image[:, :4] = (100, 150, 200)  # BGR skin
    image[:, 4:] = (200, 80, 40)  # BGR blue
    mask = np.zeros((8, 8), bool)
    mask[:, :4] = True
    return SkinSegmenter(**kw).fit({"cam": [(image, mask)]})


def test_unseen_colours_fall_back_to_the_prior():
    seg = _two_colour_segmenter(smoothing=0.0)
    probe = np.array([[[100, 150, 200], [200, 80, 40], [30, 220, 30]]], np.uint8)
    np.testing.assert_array_equal(seg.predict("cam", probe), [[True, False, False]])
    p = seg.probability("cam")
    assert p.shape == (BINS, BINS, BINS)
    # an unseen bin gets the skin fraction of the training pixels
    assert p[30 >> 2, 220 >> 2, 30 >> 2] == pytest.approx(0.5)
    assert p[200 >> 2, 150 >> 2, 100 >> 2] > 0.99


def test_median_clean_up_removes_isolated_pixels():
    image = np.zeros((9, 9, 3), np.uint8)
    image[:] = (200, 80, 40)
    image[4, 4] = (100, 150, 200)
    plain, cleaned = _two_colour_segmenter(median=0), _two_colour_segmenter(median=3)
    assert plain.predict("cam", image)[4, 4] and not cleaned.predict("cam", image).any()
    with pytest.raises(ValueError, match="median"):
        SkinSegmenter(median=2)


def test_fit_needs_both_classes():
    image = np.zeros((4, 4, 3), np.uint8)
    with pytest.raises(ValueError, match="no skin pixels"):
        SkinSegmenter().fit({"cam": [(image, np.zeros((4, 4), bool))]})
    with pytest.raises(ValueError, match="no training frames"):
        SkinSegmenter().fit({"cam": []})


def test_save_load_round_trip(twins, trained, tmp_path):
    path = tmp_path / "seg.npz"
    trained.save(path)
    back = SkinSegmenter.load(path)
    assert back.cameras == trained.cameras and back.source == str(path)
    assert (back.threshold, back.prior_strength, back.smoothing, back.median) == \
        (trained.threshold, trained.prior_strength, trained.smoothing, trained.median)
    seq = Sequence.open(twins[0])
    for cam in seq.info.cameras:
        np.testing.assert_array_equal(back.skin[cam], trained.skin[cam])
        image = seq.read_frame(cam, HELD_OUT[1])
        np.testing.assert_array_equal(back.predict(cam, image), trained.predict(cam, image))
    with pytest.raises(ValueError, match="seg.npz.*no histograms for camera 'cam_9'"):
        back.predict("cam_9", image)


def _arrays_of(path):
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


@pytest.mark.parametrize("field, change, message", [
    ("skin", None, "missing"),
    ("skin", lambda a: a[:, :32], "expected shape"),
    ("other", lambda a: a - a.max() - 1, "non-negative"),
    ("threshold", lambda a: np.float64(1.5), "probability"),
    ("bins", lambda a: np.int64(32), "64 bins"),
    ("format_version", lambda a: np.int64(7), "expected 1"),
    ("cameras", lambda a: np.array([1.0, 2.0]), "str values"),
    ("median", lambda a: np.int64(4), "odd"),
])
def test_bad_segmenter_files_name_file_and_field(trained, tmp_path, field, change, message):
    good = tmp_path / "good.npz"
    trained.save(good)
    arrays = _arrays_of(good)
    if change is None:
        del arrays[field]
    else:
        arrays[field] = change(arrays[field])
    bad = tmp_path / "bad.npz"
    np.savez(bad, **arrays)
    with pytest.raises(FormatError, match=message) as e:
        SkinSegmenter.load(bad)
    assert e.value.path == str(bad) and e.value.field == field


def test_unreadable_segmenter_files(tmp_path):
    with pytest.raises(FormatError, match="missing"):
        SkinSegmenter.load(tmp_path / "nothing.npz")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip")
    with pytest.raises(FormatError, match="not a readable .npz"):
        SkinSegmenter.load(junk)
    pickled = tmp_path / "pickled.npz"
    np.savez(pickled, format_version=np.array([{"a": 1}], dtype=object))
    with pytest.raises(FormatError, match="without pickle") as e:
        SkinSegmenter.load(pickled)
    assert e.value.field == "format_version"


def test_load_silhouettes_for_both_kinds(twins, trained):
    rgb, sil = Sequence.open(twins[0]), Sequence.open(twins[1])
    np.testing.assert_array_equal(load_silhouettes(sil, 3), sil.read_silhouettes(3))
    got = load_silhouettes(rgb, HELD_OUT[2], ["cam_1"], trained)
    assert got.shape == (1, 64, 64) and got.dtype == bool
    assert MaskScore.of(got[0], read_mask(rgb, "cam_1", HELD_OUT[2])).iou > 0.85
    with pytest.raises(ValueError, match=r"kind 'rgb' sequence 'synthetic' needs a skin segmenter: pass --segmenter"):
        load_silhouettes(rgb, 0)
    one_camera = SkinSegmenter().fit({"cam_0": [(rgb.read_frame("cam_0", 0), read_mask(rgb, "cam_0", 0))]})
    with pytest.raises(ValueError, match=r"camera\(s\) \['cam_1'\]"):
        load_silhouettes(rgb, 0, None, one_camera)


def test_segmented_silhouettes_score_the_true_pose_like_the_true_silhouettes(twins, trained):
    rgb, sil = Sequence.open(twins[0]), Sequence.open(twins[1])
    cams = load_calibration(sil.calibration_path)
    ev = LocalEvaluator(HandShape.load(twins[1] / "hand.toml"), cams, backend="numpy")
    truth = sil.truth()
    for f in HELD_OUT[::3]:
        pose = truth.poses[f][None].astype(np.float32)
        ev.set_frame(f, sil.read_silhouettes(f))
        exact = np.asarray(ev.evaluate(pose))[:, 0]
        ev.set_frame(f, load_silhouettes(rgb, f, None, trained))
        segmented = np.asarray(ev.evaluate(pose))[:, 0]
        # an unsmoothed histogram scores the true pose about 0.15 px worse on these frames
        np.testing.assert_allclose(segmented, exact, rtol=0.1, atol=0.05)


def test_tracking_rgb_with_segmenter_tracks_like_silhouettes(twins, trained, tmp_path):
    seg_file = tmp_path / "seg.npz"
    trained.save(seg_file)
    kw = dict(model="constrained", particles=48, repeat=2, init="truth", seed=3)
    run_track(twins[1], tmp_path / "sil.npz", TrackSettings(**kw), **QUIET)
    run_track(twins[0], tmp_path / "rgb.npz", TrackSettings(segmenter=str(seg_file), **kw), **QUIET)
    a, b = load_tracks(tmp_path / "sil.npz"), load_tracks(tmp_path / "rgb.npz")
    truth = Sequence.open(twins[1]).truth()
    assert b.complete and np.array_equal(b.frames, truth.frames) and b.cameras_used.all()
    assert b.settings["segmenter"] == str(seg_file)
    assert np.all(np.isfinite(b.chamfer)) and np.median(b.chamfer) < 1.5 * np.median(a.chamfer) + 0.5
    # two 64-pixel cameras track coarsely either way: the rgb track must do about as well,
    # not follow the same particles (a pixel's difference changes every resampling after it)
    err_sil = np.median(np.linalg.norm(a.keypoints3d - truth.keypoints3d, axis=2).max(axis=1))
    err_rgb = np.median(np.linalg.norm(b.keypoints3d - truth.keypoints3d, axis=2).max(axis=1))
    assert err_rgb < 1.25 * err_sil + 1.0, (err_rgb, err_sil)


def test_tracking_rgb_without_segmenter_fails_before_writing(twins, tmp_path):
    out = tmp_path / "t.npz"
    with pytest.raises(ValueError, match="--segmenter"):
        run_track(twins[0], out, TrackSettings(model="constrained", init="truth", particles=8), **QUIET)
    assert not out.exists()


def test_train_segmenter_command(twins, tmp_path):
    out = tmp_path / "seg.npz"
    r = CliRunner().invoke(segmenter_command, [str(twins[0]), "--out", str(out), "--every", "4"])
    assert r.exit_code == 0, r.output
    lines = [ln for ln in r.output.splitlines() if "IoU" in ln]
    assert [ln.split(":")[0] for ln in lines] == ["cam_0", "cam_1"]
    assert all(float(ln.split("IoU ")[1].split()[0]) > 0.9 for ln in lines)
    assert SkinSegmenter.load(out).cameras == ("cam_0", "cam_1")
    r = CliRunner().invoke(segmenter_command, [str(twins[1]), "--out", str(tmp_path / "x.npz")])
    assert r.exit_code == 1 and "kind is 'silhouette'" in r.output and not (tmp_path / "x.npz").exists()


def test_tables_stand_in_for_the_segmenter_and_name_missing_cameras():
    from common.rig import default_rig
    from common.segmentation import SkinTables
    from coordinator.service.remote import RemoteEvaluator

    tables = SkinTables(("cam_0", "cam_1"), np.random.default_rng(6).random((2, BINS, BINS, BINS)) > 0.9, 3)
    assert tables.decision_tables() is tables
    picked = tables.decision_tables(["cam_1"])
    assert picked.cameras == ("cam_1",) and np.array_equal(picked.tables[0], tables.tables[1])
    # a rig camera the tables lack is refused before any socket is opened
    with pytest.raises(ValueError, match=r"the segmenter: no histograms for camera\(s\) \['cam_2'\]; "
                                         r"it was trained for \['cam_0', 'cam_1'\]"):
        RemoteEvaluator("tcp://127.0.0.1:*", HandShape.default(), default_rig(3, (32, 32)), segmenter=tables,
                        log=lambda _m: None)
