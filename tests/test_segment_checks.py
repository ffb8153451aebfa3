"""Segmenters that know when they are wrong, and background subtraction (issue 24):
scene-shifted synthetic takes, the self-checks in `track`, held-out scores, the
background and combined kinds and their files."""
import numpy as np
import pytest
from click.testing import CliRunner

from common.errors import FormatError
from common.hand import HandShape
from common.segmentation import SegmentationImplausible, SkinSegmenter, read_mask, score, training_frames
from common.sequence import Sequence
from common.tracks import load_tracks
from coordinator.calibration.segmenter import train_segmenter
from coordinator.cli.data import segmenter as segmenter_command
from coordinator.cli.track import track as track_command
from coordinator.synthesis.synth import SynthSettings, synthesize
from coordinator.track import TrackSettings, run_track

FRAMES = 12
CHECK = 3  # --segment-check of the tracking tests
# the background segmenter (trained on the test scene's plate) may agree with the
# true masks of the shifted take by this much less IoU, per camera, than the skin
# segmenter does on a take of its own scene
IOU_MARGIN = 0.05
TRACK = dict(model="constrained", particles=16, repeat=1, init="truth", seed=1)


def _take(root, name, seed, scene, frames=FRAMES, **kw):
    s = SynthSettings(kind="rgb", num_cameras=3, image_size=48, transitions=6, frames_per_transition=3,
                      frames=frames, seed=seed, scene=scene, name=name, **kw)
    synthesize(root / name, s, progress=False)
    return root / name


@pytest.fixture(scope="module")
def takes(tmp_path_factory):
    """Scene 1: a training take and another take; scene 2 (other cloths, warmer
    light): a test take and a background plate."""
    root = tmp_path_factory.mktemp("scenes")
    out = {"train": _take(root, "train", 0, 1), "same": _take(root, "same", 1, 1),
           "shifted": _take(root, "shifted", 1, 2), "plate": _take(root, "plate", 2, 2, frames=4, plate=True)}
    skin = SkinSegmenter()
    train_segmenter([out["train"]], root / "skin.npz", skin, log=lambda m: None)
    background = SkinSegmenter(kind="background")
    train_segmenter([out["plate"]], root / "background.npz", background, log=lambda m: None)
    out["skin"], out["background"] = root / "skin.npz", root / "background.npz"
    return out


def test_scenes_share_backgrounds_across_seeds_and_differ_between_scenes(takes, tmp_path):
    plate, shifted, train = (Sequence.open(takes[k]) for k in ("plate", "shifted", "train"))
    other_plate = Sequence.open(_take(tmp_path, "p", 9, 2, frames=2, plate=True))
    for cam in plate.info.cameras:
        a = plate.read_frame(cam, 0).astype(int)
        assert np.abs(a - other_plate.read_frame(cam, 1)).mean() < 4  # sensor noise only
        m = read_mask(shifted, cam, 0) | read_mask(train, cam, 0)
        assert np.abs(a - train.read_frame(cam, 0))[~m].mean() > 10  # another cloth, another light
        assert not read_mask(plate, cam, 0).any()
    with pytest.raises(ValueError, match="scene: backgrounds and lighting belong to colour takes"):
        SynthSettings(scene=1)
    with pytest.raises(ValueError, match="plate"):
        SynthSettings(plate=True)


def test_default_synthesis_is_unchanged_by_the_scene_setting(tmp_path):
    a = _take(tmp_path, "a", 4, None, frames=2)
    b = _take(tmp_path, "b", 4, 0, frames=2)  # scene 0 is drawn from its own generator
    sa, sb = Sequence.open(a), Sequence.open(b)
    assert not np.array_equal(sa.read_frame("cam_0", 0), sb.read_frame("cam_0", 0))
    # the default draws the backgrounds from the seed, as before the setting existed
    from coordinator.synthesis.synth import camera_looks

    rng1, rng2 = np.random.default_rng((4, 1)), np.random.default_rng((4, 1))
    l1, l2 = camera_looks(3, (48, 48), rng1), camera_looks(3, (48, 48), rng2, None)
    assert all(np.array_equal(x.background, y.background) and np.array_equal(x.cast, y.cast)
               for x, y in zip(l1, l2))


def test_training_reports_held_out_frames_it_did_not_train_on(takes, tmp_path):
    seg = SkinSegmenter()
    reports = train_segmenter([takes["train"]], tmp_path / "s.npz", seg, holdout=4, log=lambda m: None)
    for cam, r in reports.items():
        assert r.held_out_frames == FRAMES // 4
        assert r.training.pixels == (FRAMES - FRAMES // 4) * 48 * 48
        assert r.held_out.pixels == r.held_out_frames * 48 * 48
        assert r.held_out.iou > 0.9 and r.implausible_frames == 0
    # the held-out frames were not counted: the histograms hold the training frames' pixels only
    assert sum(int(seg.skin[c].sum() + seg.other[c].sum()) for c in seg.cameras) == 3 * 9 * 48 * 48
    r = CliRunner().invoke(segmenter_command, [str(takes["train"]), "--out", str(tmp_path / "c.npz")])
    assert r.exit_code == 0, r.output
    lines = [ln for ln in r.output.splitlines() if ln.startswith("cam_")]
    assert len(lines) == 3 and all("held-out pixel accuracy" in ln and "(3 frames not trained on)" in ln
                                   for ln in lines), r.output
    # a skin segmenter trained on one scene tells on frames of another only through a
    # score on them; the self-checks see it at once
    seg = SkinSegmenter.load(takes["skin"])
    shifted = Sequence.open(takes["shifted"])
    checks = [seg.check(c, shifted.read_frame(c, 0), seg.predict(c, shifted.read_frame(c, 0)), 0)
              for c in seg.cameras]
    assert not any(c.plausible for c in checks)


def _track(seq, out, segmenter, log, **kw):
    return run_track(seq, out, TrackSettings(segmenter=str(segmenter), **{**TRACK, **kw}), progress=False,
                     log=log)


def test_shifted_scene_warns_at_once_then_fails_with_the_frames_done_kept(takes, tmp_path):
    logged = []
    out = tmp_path / "t.npz"
    with pytest.raises(SegmentationImplausible) as e:
        _track(takes["shifted"], out, takes["skin"], logged.append, segment_check=CHECK)
    msg = str(e.value)
    assert "\n" not in msg and "skin.npz: camera cam_0: implausible segmentation on 3 of the last 3 frames" in msg
    assert "train one on this scene" in msg
    warnings = [m for m in logged if m.startswith("warning: camera")]
    # every camera warned on the first frame, with its figure
    assert [w.split(",")[0] for w in warnings] == ["warning: camera cam_0", "warning: camera cam_1",
                                                   "warning: camera cam_2"]
    assert all(", frame 0: implausible segmentation" in w and "%" in w for w in warnings)
    t = load_tracks(out)  # valid, with the frames tracked before the run ended
    assert not t.complete and list(t.frames) == list(range(CHECK - 1))
    # the command line: one line, exit status 1
    r = CliRunner().invoke(track_command, [str(takes["shifted"]), "--out", str(tmp_path / "c.npz"),
                                           "--segmenter", str(takes["skin"]), "--model", "constrained",
                                           "--particles", "8", "--repeat", "1", "--init", "truth",
                                           "--backend", "numpy", "--segment-check", "2", "--refine", "0"])
    assert r.exit_code == 1
    err = [ln for ln in r.output.splitlines() if ln.startswith("Error:")]
    assert len(err) == 1 and "implausible segmentation on 2 of the last 2 frames, up to frame 1" in err[0]
    assert list(load_tracks(tmp_path / "c.npz").frames) == [0]


def test_same_scene_tracks_without_a_word_and_checks_can_be_off(takes, tmp_path):
    logged = []
    _track(takes["same"], tmp_path / "a.npz", takes["skin"], logged.append, segment_check=CHECK, max_frames=6)
    assert not [m for m in logged if "warning" in m or "dropped" in m], logged
    assert load_tracks(tmp_path / "a.npz").complete
    logged.clear()
    _track(takes["shifted"], tmp_path / "b.npz", takes["skin"], logged.append, segment_check=0, max_frames=4)
    assert load_tracks(tmp_path / "b.npz").complete and not [m for m in logged if "warning" in m]


def test_one_bad_camera_is_dropped_and_reported(takes, tmp_path):
    seg = SkinSegmenter.load(takes["skin"])
    # cam_2's training masks made it expect a hand five times its size
    seg.hand_fraction["cam_2"] = np.array([0.5, 0.6, 0.7])
    bad = tmp_path / "bad-cam2.npz"
    seg.save(bad)
    logged = []
    summary = _track(takes["same"], tmp_path / "d.npz", bad, logged.append, segment_check=CHECK, max_frames=6)
    t = load_tracks(summary.out)
    assert t.complete and len(t.frames) == 6
    dropped = [m for m in logged if m.startswith("dropped camera")]
    assert len(dropped) == 1 and dropped[0].startswith(f"dropped camera cam_2 from frame {CHECK - 1} on:")
    assert "['cam_0', 'cam_1']" in dropped[0]
    assert t.cameras_used[:CHECK - 1].all()
    assert not t.cameras_used[CHECK - 1:, 2].any() and t.cameras_used[:, :2].all()


def test_background_segmenter_on_the_shifted_scene_agrees_like_same_scene_skin(takes):
    skin, background = SkinSegmenter.load(takes["skin"]), SkinSegmenter.load(takes["background"])
    assert background.kind == "background" and background.hand_fraction == {}
    same = score(skin, Sequence.open(takes["same"]))
    shifted = Sequence.open(takes["shifted"])
    bg = score(background, shifted)
    skin_shifted = score(skin, shifted)
    for cam in skin.cameras:
        assert bg[cam].iou >= same[cam].iou - IOU_MARGIN, (cam, bg[cam].iou, same[cam].iou)
        assert skin_shifted[cam].iou < 0.5  # the skin histograms do not carry over
        for f in shifted.frames:
            image = shifted.read_frame(cam, int(f))
            assert background.check(cam, image, background.predict(cam, image), int(f)).plausible


def test_background_segmenter_tracks_the_shifted_take_silently(takes, tmp_path):
    logged = []
    _track(takes["shifted"], tmp_path / "bg.npz", takes["background"], logged.append, segment_check=CHECK,
           max_frames=4)
    assert load_tracks(tmp_path / "bg.npz").complete
    assert not [m for m in logged if "warning" in m or "dropped" in m], logged


def test_combined_segmenter_is_skin_and_foreground(takes, tmp_path):
    from common.segmentation import _bin_index

    both = SkinSegmenter(kind="both")
    train_segmenter([takes["plate"], takes["train"]], tmp_path / "both.npz", both, log=lambda m: None)
    back = SkinSegmenter.load(tmp_path / "both.npz")
    assert back.kind == "both" and back.cameras == both.cameras
    seq = Sequence.open(takes["train"])
    for cam in both.cameras:
        image = seq.read_frame(cam, 5)
        fg = np.abs(image.astype(int) - both.background[cam].astype(int)).max(axis=2) > both.background_threshold
        skin = (both.probability(cam) > both.threshold).reshape(-1)[_bin_index(image)]
        assert np.array_equal(both.foreground(cam, image), fg) and 0 < fg.sum() and skin.sum() > 0
        np.testing.assert_array_equal(both.predict(cam, image), fg & skin)
        np.testing.assert_array_equal(back.predict(cam, image), both.predict(cam, image))
    # the plate's empty masks say nothing of the hand's size; the take's do
    np.testing.assert_allclose(both.hand_fraction["cam_0"],
                               SkinSegmenter.load(takes["skin"]).hand_fraction["cam_0"])


def test_background_cannot_segment_on_workers(takes):
    from common.rig import default_rig
    from coordinator.service.remote import RemoteEvaluator

    seg = SkinSegmenter.load(takes["background"])
    with pytest.raises(ValueError, match=r"background.npz: a 'background' segmenter cannot segment on the "
                                         r"render workers .* --segment-on coordinator"):
        RemoteEvaluator("tcp://127.0.0.1:*", HandShape.default(), default_rig(3, (48, 48)), segmenter=seg,
                        log=lambda _m: None)


def _arrays_of(path):
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


@pytest.mark.parametrize("field, change, message", [
    ("background", None, "missing"),
    ("background", lambda a: a.astype(np.int32), "uint8"),
    ("background", lambda a: a[..., :2], "expected shape"),
    ("background_threshold", lambda a: np.float64(-1.0), "positive"),
    ("kind", lambda a: np.array("depth"), "expected one of"),
    ("hand_fraction", lambda a: np.array([[0.5, 0.2, 0.1]] * 3), "least <= mean <= most"),
    ("hand_fraction", lambda a: np.array([[0.1, np.nan, 0.2]] * 3), "NaN"),
])
def test_bad_background_files_name_file_and_field(takes, tmp_path, field, change, message):
    good = SkinSegmenter(kind="background")
    train_segmenter([takes["plate"], takes["same"]], tmp_path / "good.npz", good, log=lambda m: None)
    arrays = _arrays_of(tmp_path / "good.npz")
    if change is None:
        del arrays[field]
    else:
        arrays[field] = change(arrays[field])
    bad = tmp_path / "bad.npz"
    np.savez(bad, **arrays)
    with pytest.raises(FormatError, match=message) as e:
        SkinSegmenter.load(bad)
    assert e.value.path == str(bad) and e.value.field == field and str(bad) in str(e.value)


def test_background_of_another_size_is_refused_before_tracking(takes, tmp_path):
    other = _take(tmp_path, "big", 0, 2, frames=2, plate=True)
    from common.sequence import Sequence as S

    SkinSegmenter(kind="background").fit(training_frames(S.open(other))).save(tmp_path / "b.npz")
    # 48-pixel rig either way: resize by hand to stand for another rig
    arrays = _arrays_of(tmp_path / "b.npz")
    arrays["background"] = np.zeros((3, 32, 32, 3), np.uint8)
    np.savez(tmp_path / "small.npz", **arrays)
    with pytest.raises(ValueError, match=r"small.npz: the background model of camera 'cam_0' is 32x32 pixels, "
                                         r"the frames of .* 48x48"):
        _track(takes["shifted"], tmp_path / "x.npz", tmp_path / "small.npz", lambda m: None)
    assert not (tmp_path / "x.npz").exists()


def test_a_mask_too_large_for_the_hand_is_caught_where_the_training_range_is_broad(takes, tmp_path):
    """A background model of scene 2's plate knows no hand size (its range is
    0-50% of a camera); on a take of scene 1 it labels cam_1's other cloth
    partly hand: within that range, but far beyond the hand's projected size."""
    from dataclasses import replace

    from common.camera import load_calibration
    from common.segmentation import projected_fractions

    seg = SkinSegmenter.load(takes["background"])
    seq = Sequence.open(takes["same"])
    cams = load_calibration(seq.calibration_path)
    truth = seq.truth()
    for f in seq.frames:
        image = seq.read_frame("cam_1", int(f))
        mask = seg.predict("cam_1", image)
        true = read_mask(seq, "cam_1", int(f))
        assert mask.mean() > 2.5 * true.mean()  # the reference: the take's own masks
        chk = seg.check("cam_1", image, mask, int(f))
        assert chk.fraction_plausible and chk.plausible  # the training masks' range alone lets it pass
        p = projected_fractions(truth.poses[int(f)], HandShape.load(takes["same"] / "hand.toml"), cams)[1]
        assert abs(p - true.mean()) < 0.01  # the model covers what the hand does
        sized = replace(chk, projected=p)
        assert not sized.size_plausible and not sized.plausible
        assert "the hand model at the last estimate covers" in sized.describe()
    # tracking cam_1 alone: warned on frame 0, stopped once CHECK frames are implausible
    logged = []
    with pytest.raises(SegmentationImplausible, match="implausible segmentation on 3 of the last 3 frames") as e:
        _track(takes["same"], tmp_path / "s.npz", takes["background"], logged.append, segment_check=CHECK,
               cameras=["cam_1"])
    assert "projected size" in str(e.value) and "from the training masks" not in str(e.value)
    assert [m.split(":")[0] for m in logged if m.startswith("warning")] == ["warning"]
    assert list(load_tracks(tmp_path / "s.npz").frames) == list(range(CHECK - 1))


# --- the same checks in `phalanx live`, fed by `phalanx replay` (real processes) -----------

def _replay_into_live(take, segmenter, tmp_path, *extra, fps=6):
    """Replay ``take`` (colour frames) into `phalanx live --segmenter`; its pose and end
    messages, exit status, stdout and stderr, and its tracks file."""
    from service_helpers import free_port
    from test_live import _collect, _finish, _kill_all, _phalanx, _subscriber

    pose0 = tmp_path / "pose0.npy"
    np.save(pose0, Sequence.open(take).truth().poses[0])
    source, poses_at = f"tcp://127.0.0.1:{free_port()}", f"tcp://127.0.0.1:{free_port()}"
    out = tmp_path / "live.npz"
    live = _phalanx("live", "--source", source, "--calibration", take / "calibration.toml", "--hand",
                    take / "hand.toml", "--init", pose0, "--publish", poses_at, "--wait-subscribers", "1",
                    "--segmenter", segmenter, "--model", "constrained", "--particles", "16", "--repeat", "1",
                    "--backend", "numpy", "--seed", "1", "--out", out, "--segment-check", str(CHECK), "--refine", "0",
                    *map(str, extra))
    procs = [live]
    try:
        sub = _subscriber(poses_at)
        # slow enough that live, never behind, tracks every frame
        procs.append(_phalanx("replay", take, "--fps", fps, "--publish", source))
        poses, end = _collect(sub, procs)
        rc, lout, lerr = _finish(live)
    finally:
        _kill_all(procs)
    return poses, end, rc, lout, lerr, load_tracks(out)


def test_live_drops_a_camera_whose_masks_are_implausible(takes, tmp_path):
    seg = SkinSegmenter.load(takes["skin"])
    seg.hand_fraction["cam_2"] = np.array([0.5, 0.6, 0.7])  # expects a hand five times its size
    seg.save(tmp_path / "bad-cam2.npz")
    # adapting too: cam_0 and cam_1, whose masks are plausible, may; cam_2 never
    poses, end, rc, lout, lerr, tracks = _replay_into_live(takes["same"], tmp_path / "bad-cam2.npz", tmp_path,
                                                           "--max-frames", CHECK + 2, "--adapt-segmenter", 0.1,
                                                           "--adapted-out", tmp_path / "adapted.npz")
    assert rc == 0, lerr
    assert len(poses) == len(tracks) == CHECK + 2 and end is not None
    np.testing.assert_array_equal([p["frame"] for p in poses], tracks.frames)
    # the frames live tracked (were it behind, it skipped some): the camera goes at the
    # CHECK-th, its first one warned
    first, gone = int(tracks.frames[0]), int(tracks.frames[CHECK - 1])
    warnings = [ln for ln in lerr.splitlines() if ln.startswith("warning: camera")]
    assert len(warnings) == 1
    assert warnings[0].startswith(f"warning: camera cam_2, frame {first}: implausible segmentation")
    assert f"dropped camera cam_2 from frame {gone} on" in lerr
    seg_end = end["segmentation"]
    assert seg_end["cameras_dropped"] == {"cam_2": gone} and seg_end["warned"] == {"cam_2": first}
    assert seg_end["implausible_frames"] == {"cam_0": 0, "cam_1": 0, "cam_2": CHECK} and seg_end["stopped"] is None
    assert f"dropped camera cam_2 from frame {gone}" in lout  # the summary line
    assert 0 < seg_end["adapted"] <= 2 * (CHECK + 2) and seg_end["adaptable"] == 3 * (CHECK + 2)
    assert f"segmenter adapted on {seg_end['adapted']} of {3 * (CHECK + 2)} camera-frames" in lout
    a, b = _arrays_of(tmp_path / "bad-cam2.npz"), _arrays_of(tmp_path / "adapted.npz")
    assert np.array_equal(a["skin"][2], b["skin"][2]) and not np.array_equal(a["skin"][0], b["skin"][0])
    for p in poses:
        out = p["frame"] >= gone
        assert p["cameras_dropped"] == (["cam_2"] if out else [])
        assert p["cameras_used"] == (["cam_0", "cam_1"] if out else ["cam_0", "cam_1", "cam_2"])
    np.testing.assert_array_equal(tracks.cameras_used[:, 2], tracks.frames < gone)


def test_live_stops_on_a_scene_its_segmenter_was_not_trained_on(takes, tmp_path):
    poses, end, rc, lout, lerr, tracks = _replay_into_live(takes["shifted"], takes["skin"], tmp_path)
    assert rc == 1, lerr
    errors = [ln for ln in lerr.splitlines() if ln.startswith("Error:")]
    assert len(errors) == 1 and f"implausible segmentation on {CHECK} of the last {CHECK} frames" in errors[0]
    warned = [ln.split(",")[0] for ln in lerr.splitlines() if ln.startswith("warning: camera")]
    assert warned == ["warning: camera cam_0", "warning: camera cam_1", "warning: camera cam_2"]
    # the frames before the stop were tracked, published and recorded; the end message says why it ended
    assert len(poses) == len(tracks) == CHECK - 1 and not tracks.complete
    first, last = int(tracks.frames[0]), int(tracks.frames[-1])
    assert end is not None and end["segmentation"]["stopped"]["camera"] == "cam_0"
    stop = end["segmentation"]["stopped"]
    assert stop["frame"] > last and stop["implausible"] == stop["window"] == CHECK
    assert f"cam_0: implausible segmentation on {CHECK} of the last {CHECK} frames, up to frame {stop['frame']}" \
        in errors[0]
    assert end["segmentation"]["warned"] == {"cam_0": first, "cam_1": first, "cam_2": first}


def test_light_shift_warms_the_light_and_leaves_the_rest(tmp_path):
    a = Sequence.open(_take(tmp_path, "a", 3, 1, frames=2))
    b = Sequence.open(_take(tmp_path, "b", 3, 1, frames=2, light_shift=0.1))
    for cam in a.info.cameras:
        np.testing.assert_array_equal(read_mask(a, cam, 1), read_mask(b, cam, 1))
        x, y = a.read_frame(cam, 1).astype(float), b.read_frame(cam, 1).astype(float)
        # BGR means over the frame: red up by 10%, blue down by 10%, green as it was (sensor noise aside)
        ratio = y.reshape(-1, 3).mean(axis=0) / x.reshape(-1, 3).mean(axis=0)
        np.testing.assert_allclose(ratio, [0.9, 1.0, 1.1], atol=0.01)
    with pytest.raises(ValueError, match="light_shift: lighting belongs to colour takes"):
        SynthSettings(light_shift=0.1)


# --- online adaptation of the skin histograms ---------------------------------------

WARM = 0.1  # the light shift of the adaptation test's take: the same scene, a warmer light
ADAPT_FRAMES = 8


def test_adaptation_follows_a_warmer_light_and_waits_while_the_estimate_is_off(takes, tmp_path):
    warm = _take(tmp_path, "warm", 1, 1, frames=ADAPT_FRAMES, light_shift=WARM)
    seq = Sequence.open(warm)
    skin = SkinSegmenter.load(takes["skin"])
    adapted = tmp_path / "adapted.npz"
    summary = _track(warm, tmp_path / "a.npz", takes["skin"], lambda m: None, segment_check=0,
                     adapt_segmenter=0.1, adapted_out=str(adapted))
    assert load_tracks(summary.out).complete and 0 < summary.adapted <= summary.adaptable == 3 * ADAPT_FRAMES
    assert f"segmenter adapted on {summary.adapted} of {3 * ADAPT_FRAMES} camera-frames" in summary.line()
    # the masks against the take's true masks, over its second half: the histograms
    # trained in the old light lose most of the hand, the adapted ones find it again
    later = seq.frames[ADAPT_FRAMES // 2:]
    before, after = score(skin, seq, later), score(SkinSegmenter.load(adapted), seq, later)
    for cam in skin.cameras:
        assert before[cam].iou < 0.75 and after[cam].iou > before[cam].iou + 0.15, (cam, before[cam], after[cam])
    # an estimate 14 cm off the hand fits no mask: nothing adapts, the file is the trained one
    pose = seq.truth().poses[0].copy()
    pose[24:27] += 8.0
    np.save(tmp_path / "off.npy", pose)
    off = tmp_path / "off-adapted.npz"
    r = CliRunner().invoke(track_command, [str(warm), "--out", str(tmp_path / "b.npz"), "--segmenter",
                                           str(takes["skin"]), "--model", "constrained", "--particles", "16",
                                           "--repeat", "1", "--init", str(tmp_path / "off.npy"), "--backend",
                                           "numpy", "--segment-check", "0", "--max-frames", "2", "--refine", "0",
                                           "--adapt-segmenter", "0.3", "--adapted-out", str(off)])
    assert r.exit_code == 0, r.output
    assert "segmenter adapted on 0 of 6 camera-frames" in r.output and "adapted segmenter (0 of 6" in r.output
    a, b = _arrays_of(takes["skin"]), _arrays_of(off)
    assert all(np.array_equal(a[k], b[k]) for k in ("skin", "other"))
    with pytest.raises(ValueError, match="'background' segmenter has no colour histograms to adapt"):
        _track(warm, tmp_path / "c.npz", takes["background"], lambda m: None, adapt_segmenter=0.3)
