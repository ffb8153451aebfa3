"""The command line, through click's CliRunner, on real files."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from common.tracks import load_tracks
from coordinator.cli import main


def run(*args):
    r = CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)
    return r


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    r = run("synth", d / "train", "--transitions", 12, "--frames-per-transition", 8, "--cameras", 2,
            "--size", 48, "--seed", 31)
    assert r.exit_code == 0, r.output
    r = run("synth", d / "test", "--transitions", 6, "--frames-per-transition", 8, "--cameras", 2,
            "--size", 48, "--seed", 32)
    assert r.exit_code == 0, r.output
    return d


def test_help_lists_the_stages():
    r = run("--help")
    for cmd in ("demo", "synth", "track", "evaluate", "train"):
        assert cmd in r.output
    assert "motion" in run("train", "--help").output


ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("numpy", "scipy", "sklearn", "cv2", "warp", "zmq", "matplotlib", "rerun")


def _python(*args, **kwargs):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, *args], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=120, **kwargs)


@pytest.mark.parametrize("argv", [["--help"], ["track", "--help"], ["train", "motion", "--help"],
                                  ["calibrate", "hand", "--help"], ["bench", "--help"], ["export", "--help"],
                                  ["video", "--help"], ["view", "--help"], ["watch", "--help"],
                                  ["experiment", "--help"], ["experiment", "run", "--help"],
                                  ["--version"]])
def test_help_imports_no_heavy_module(argv):
    # what --help loads, in a fresh interpreter: the modules, not the time, so it holds on a busy machine
    code = ("import sys\nfrom coordinator.cli import main\n"
            "try:\n    main(sys.argv[1:], prog_name='phalanx')\nexcept SystemExit as e:\n    code = e.code\n"
            "print('MODULES', ' '.join(sorted({m.split('.')[0] for m in sys.modules})))\nsys.exit(code)")
    r = _python("-c", code, *argv)
    assert r.returncode == 0, r.stderr
    loaded = set(r.stdout.rsplit("MODULES", 1)[1].split())
    assert not loaded & set(HEAVY), sorted(loaded & set(HEAVY))


def test_a_worker_starts_without_scipy_sklearn_or_matplotlib():
    # a CUDA worker takes its distance transforms on the device: scipy (half a
    # second of start-up) is loaded only where a host transform is taken
    code = "import sys, worker.server\nprint('MODULES', ' '.join(sorted({m.split('.')[0] for m in sys.modules})))"
    r = _python("-c", code)
    assert r.returncode == 0, r.stderr
    loaded = set(r.stdout.rsplit("MODULES", 1)[1].split())
    assert not loaded & {"scipy", "sklearn", "matplotlib"}, sorted(loaded & {"scipy", "sklearn", "matplotlib"})


def test_every_command_loads_and_names_its_module():
    from coordinator.cli import COMMANDS

    ctx = main.make_context("phalanx", ["--help"], resilient_parsing=True)
    assert sorted(main.list_commands(ctx)) == sorted(COMMANDS)
    for name in COMMANDS:
        assert main.get_command(ctx, name).name == name


def _commands(group, ctx, path=("phalanx",)):
    import click

    yield path, group
    if isinstance(group, click.Group):
        for name in group.list_commands(ctx):
            yield from _commands(group.get_command(ctx, name), ctx, path + (name,))


def test_every_option_and_argument_says_what_it_is():
    ctx = main.make_context("phalanx", ["--help"], resilient_parsing=True)
    missing = []
    for path, cmd in _commands(main, ctx):
        assert (cmd.help or "").strip(), " ".join(path)
        for p in cmd.params:
            if p.name == "help":
                continue
            # click has no help for arguments: a command's text names each of its ARGUMENTS
            text = getattr(p, "help", None) if p.param_type_name == "option" else (
                cmd.help if p.human_readable_name in (cmd.help or "") else None)
            if not (text or "").strip():
                missing.append(f"{' '.join(path)} {p.opts[0] if p.opts else p.name}")
    assert not missing, missing


def test_warp_is_quiet_unless_verbose(tmp_path):
    import re

    seq = tmp_path / "tiny"
    r = _python("-m", "coordinator.cli", "synth", str(seq), "--frames", "2", "--cameras", "2", "--size", "32")
    assert r.returncode == 0, r.stderr
    track = ["track", str(seq), "--model", "constrained", "--particles", "4", "--repeat", "1", "--device", "cpu"]
    banner = re.compile(r"^Warp \d+\.\d+\.\d+ initialized", re.M)
    module = re.compile(r"^Module \S+ \S+ load on device", re.M)
    quiet = _python("-m", "coordinator.cli", *track, "--out", str(tmp_path / "a.npz"))
    assert quiet.returncode == 0, quiet.stderr
    out = quiet.stdout + quiet.stderr
    assert not banner.search(out) and not module.search(out) and "CUDA driver" not in out
    assert "tracked 2 frames" in out
    loud = _python("-m", "coordinator.cli", "-v", *track, "--out", str(tmp_path / "b.npz"))
    assert loud.returncode == 0, loud.stderr
    assert banner.search(loud.stdout + loud.stderr) and module.search(loud.stdout + loud.stderr)


def test_local_workers_inherit_verbose():
    from coordinator.service.launch import worker_command

    assert "--verbose" not in worker_command("tcp://127.0.0.1:1", "cpu", "w", verbose=False)
    cmd = worker_command("tcp://127.0.0.1:1", "cpu", "w", verbose=True)
    assert cmd.index("--verbose") < cmd.index("worker")


def test_trace_is_a_flag_passed_on_to_local_workers(workdir, tmp_path, monkeypatch):
    from coordinator.service.launch import worker_command

    cmd = worker_command("tcp://127.0.0.1:1", "cpu", "w", trace_dir=tmp_path / "t")
    assert cmd[cmd.index("--trace") + 1] == str(tmp_path / "t")
    assert "--trace" not in worker_command("tcp://127.0.0.1:1", "cpu", "w")
    # no environment variable turns tracing on
    monkeypatch.setenv("PHALANX_TRACE", str(tmp_path / "env"))
    from common.trace import Trace

    assert not Trace("worker").enabled and Trace("worker", tmp_path / "t").enabled
    r = run("track", workdir / "test", "--model", "constrained", "--trace", tmp_path / "t", "--out", tmp_path / "a.npz")
    assert r.exit_code == 2 and "--workers" in r.output
    r = run("bench", "--trace", tmp_path / "t")
    assert r.exit_code == 2 and "--end-to-end --workers" in r.output


def test_demo_says_where_it_writes(tmp_path, monkeypatch):
    seen = []
    monkeypatch.setenv("TMPDIR", str(tmp_path))
    monkeypatch.setattr("tempfile.tempdir", None)  # TMPDIR is read again
    monkeypatch.setattr("coordinator.demo.run_demo", lambda out, **kw: seen.append(out))
    r = run("demo")
    assert r.exit_code == 0, r.output
    (folder,) = seen
    assert folder.startswith(str(tmp_path / "phalanx-demo-"))
    assert f"writing to a temporary folder: {folder}" in r.output
    assert "temporary folder" in run("demo", "--help").output
    seen.clear()
    r = run("demo", "--out", tmp_path / "mine")
    assert seen == [str(tmp_path / "mine")] and "temporary" not in r.output


def _expected_errors():
    from common.errors import FormatError, ServiceError

    return [FormatError("seq/sequence.toml", "num_frames", "expected a positive integer, got -3"),
            ValueError("--cameras: no camera 'cam_9' in seq/calibration.toml"),
            FileExistsError("keys: client keys 'worker' already exist; choose another name"),
            FileNotFoundError("seq/truth.npz: file not found"),
            ServiceError("frame 12: no camera answered in 3 tries (0 workers registered)")]


@pytest.mark.parametrize("error", _expected_errors(), ids=lambda e: type(e).__name__)
def test_expected_errors_are_one_line_without_traceback(error, tmp_path, monkeypatch):
    def fail(*_args, **_kwargs):
        raise error

    monkeypatch.setattr("common.curve.make_keys", fail)
    r = CliRunner().invoke(main, ["keys", str(tmp_path / "k")])
    assert r.exit_code == 1
    assert r.output == f"Error: {error}\n"
    assert r.exception is None or isinstance(r.exception, SystemExit)
    # -v: the traceback too, above the same line
    r = CliRunner().invoke(main, ["-v", "keys", str(tmp_path / "k")])
    assert r.exit_code == 1 and "Traceback" in r.stderr and r.stderr.endswith(f"Error: {error}\n")


def test_unexpected_errors_keep_their_traceback(tmp_path, monkeypatch):
    def fail(*_args, **_kwargs):
        raise KeyError("a bug")

    monkeypatch.setattr("common.curve.make_keys", fail)
    r = CliRunner().invoke(main, ["keys", str(tmp_path / "k")])
    assert r.exit_code == 1 and isinstance(r.exception, KeyError)
    monkeypatch.setattr("common.curve.make_keys", lambda *a, **k: (_ for _ in ()).throw(ValueError()))
    r = CliRunner().invoke(main, ["keys", str(tmp_path / "k")])
    assert isinstance(r.exception, ValueError)  # no message: nothing a user could act on


def test_a_users_error_in_a_real_process_is_one_line(tmp_path):
    (tmp_path / "k").mkdir()
    (tmp_path / "k" / "clients").write_text("a file where the folder of public keys should go")
    r = _python("-m", "coordinator.cli", "keys", str(tmp_path / "k"))
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and r.stderr.startswith("Error: ")


def test_train_track_evaluate(workdir):
    d = workdir
    r = run("train", "motion", d / "train", "--out", d / "motion.npz", "-k", 2)
    assert r.exit_code == 0, r.output
    r = run("train", "classifier", d / "train", "--out", d / "classifier.npz")
    assert r.exit_code == 0, r.output
    r = run("track", d / "test", "--model", "motion", "--motion-model", d / "motion.npz",
            "--particles", 24, "--repeat", 1, "--max-frames", 6, "--seed", 3, "--out", d / "tracks.npz")
    assert r.exit_code == 0, r.output
    assert "comparisons/s" in r.output
    t = load_tracks(d / "tracks.npz")
    assert len(t) == 6 and t.complete and t.settings["model"] == "motion"
    r = run("evaluate", d / "tracks.npz", d / "test", "--classifier", d / "classifier.npz",
            "--json", d / "report.json", "--plot", d / "errors.png")
    assert r.exit_code == 0, r.output
    assert "gesture accuracy" in r.output and "frames under 2.5" in r.output
    report = json.loads((d / "report.json").read_text())
    assert report["n_frames"] == 6
    assert len(report["truth"]["max_keypoint_distance"]) == 6
    import cv2

    img = cv2.imread(str(d / "errors.png"))
    assert img is not None and img.shape[1] > 500


def test_config_file_sets_defaults(workdir, tmp_path):
    cfg = tmp_path / "defaults.toml"
    cfg.write_text("[track]\nparticles = 8\nrepeat = 1\nmodel = 'constrained'\nmax-frames = 2\n")
    r = run("--config", cfg, "track", workdir / "test", "--out", tmp_path / "t.npz")
    assert r.exit_code == 0, r.output
    t = load_tracks(tmp_path / "t.npz")
    assert t.settings["particles"] == 8 and len(t) == 2


@pytest.mark.parametrize("text, message", [
    ("[track]\nparticle = 8\n", "[track]: no option 'particle' (did you mean 'particles'?)"),
    ("[trak]\nparticles = 8\n", "[trak]: no such command"),
    ("particles = 8\n", "the top level: 'particles' is not a table"),
    ("[train.motoin]\nk = 3\n", "[train.motoin]: no such command; [train] has classifier, motion, segmenter"),
    ("[train]\nk = 3\n", "[train]: 'k' is not a table"),
    # a flag's --no- form would set the flag's opposite: not a key
    ("[pipeline]\nno-fit-shape = true\n", "[pipeline]: no option 'no-fit-shape' (did you mean 'fit-shape'?)"),
])
def test_a_config_key_no_command_reads_is_refused_naming_it(workdir, tmp_path, text, message):
    cfg = tmp_path / "defaults.toml"
    cfg.write_text(text)
    r = run("--config", cfg, "track", workdir / "test", "--out", tmp_path / "t.npz")
    assert r.exit_code == 2 and f"{cfg}: {message}" in r.output, r.output
    assert not (tmp_path / "t.npz").exists()


def test_a_config_key_may_be_an_option_as_written_or_its_parameter(workdir, tmp_path):
    cfg = tmp_path / "defaults.toml"
    # --out of `pipeline` is the parameter out_dir: both spellings are its default
    from coordinator.cli import main

    for key in ("out", "out_dir", "out-dir"):
        cfg.write_text(f'[pipeline]\n{key} = "somewhere"\n[track]\nmotion-model = "m.npz"\n')
        ctx = main.make_context("phalanx", ["--config", str(cfg), "track", "--help"], resilient_parsing=True)
        assert ctx.default_map == {"pipeline": {"out_dir": "somewhere"}, "track": {"motion_model": "m.npz"}}


def test_bad_sequence_file_names_file_and_field(workdir, tmp_path):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(workdir / "test", bad)
    text = (bad / "sequence.toml").read_text().replace("num_frames = ", "num_frames = -")
    (bad / "sequence.toml").write_text(text)
    r = run("track", bad, "--model", "constrained", "--out", tmp_path / "t.npz")
    assert r.exit_code != 0
    assert "sequence.toml" in r.output and "num_frames" in r.output
    assert not (tmp_path / "t.npz").exists()


def test_a_broken_sequence_is_named_before_the_model_options(workdir, tmp_path):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(workdir / "test", bad)
    text = (bad / "sequence.toml").read_text().replace("num_frames = ", "num_frames = -")
    (bad / "sequence.toml").write_text(text)
    # the README's line, no --motion-model: the sequence's fault comes first
    r = run("track", bad, "--out", tmp_path / "t.npz")
    assert r.exit_code == 1
    assert "sequence.toml" in r.output and "num_frames" in r.output and "motion-model" not in r.output


def test_motion_without_model_and_unknown_camera_fail_clearly(workdir, tmp_path):
    r = run("track", workdir / "test", "--out", tmp_path / "t.npz")
    assert r.exit_code == 2
    assert "--model motion (the default) needs --motion-model FILE" in r.output
    assert "phalanx train motion" in r.output and "--model constrained" in r.output
    assert not (tmp_path / "t.npz").exists()
    r = run("track", workdir / "test", "--model", "constrained", "--cameras", "cam_0,cam_9",
            "--out", tmp_path / "t.npz")
    assert r.exit_code != 0 and "cam_9" in r.output
    r = run("evaluate", tmp_path / "missing.npz", workdir / "test")
    assert r.exit_code != 0


def test_synth_refuses_existing_folder(workdir):
    r = run("synth", workdir / "test", "--transitions", 6)
    assert r.exit_code != 0 and "not an empty folder" in r.output


def test_corrupt_tracks_file_is_refused(workdir, tmp_path):
    p = tmp_path / "tracks.npz"
    np.savez(p, frames=np.arange(3))
    r = run("evaluate", p, workdir / "test")
    assert r.exit_code != 0 and "tracks.npz" in r.output


def test_synth_foreign_renderer_writes_a_take_without_a_hand_file(tmp_path):
    out = tmp_path / "foreign"
    r = run("synth", out, "--renderer", "foreign", "--frames", "4", "--cameras", "2", "--size", "48",
            "--object", "ball", "--transitions", "6")
    assert r.exit_code == 0, r.output
    from common.sequence import Sequence

    with Sequence.open(out) as s:
        truth = s.truth()
        assert s.info.num_frames == 4 and len(s.info.cameras) == 2
        assert truth is not None and truth.keypoints3d.shape == (4, 22, 3)
    # a foreign hand has no phalanx shape: the pipeline calibrates one
    assert not (out / "hand.toml").exists()


def test_synth_object_needs_the_foreign_renderer(tmp_path):
    r = CliRunner().invoke(main, ["synth", str(tmp_path / "s"), "--frames", "4", "--object", "pen"])
    assert r.exit_code != 0 and "--renderer foreign" in r.output
    assert not (tmp_path / "s").exists()


TINY_TRACK = ("--model", "constrained", "--particles", 8, "--repeat", 1, "--max-frames", 2, "--init", "truth")


def test_kernel_overrides_reach_the_kernel_and_the_tracks_file(workdir, tmp_path):
    from worker.kernel_config import KernelConfig

    r = run("track", workdir / "test", *TINY_TRACK, "--kernel", "coarse=2", "--kernel", "max_registers=none",
            "--out", tmp_path / "t.npz")
    assert r.exit_code == 0, r.output
    settings = load_tracks(tmp_path / "t.npz").settings
    assert settings["kernel"] == {"coarse": 2, "max_registers": None}
    # the config of the WarpPoseChamfer that ran: the CPU's default at 48 px, coarse changed
    assert settings["kernel_config"] == {**KernelConfig.default("cpu", (48, 48)).to_dict(), "coarse": 2}
    # the coordinator renders nothing: its workers take their own --kernel
    assert "--kernel" not in run("coordinator", "--help").output


def test_kernel_overrides_from_the_config_file(workdir, tmp_path):
    cfg = tmp_path / "defaults.toml"
    cfg.write_text('[track]\nkernel = ["coarse=4"]\n')
    r = run("--config", cfg, "track", workdir / "test", *TINY_TRACK, "--out", tmp_path / "a.npz")
    assert r.exit_code == 0, r.output
    settings = load_tracks(tmp_path / "a.npz").settings
    assert settings["kernel"] == {"coarse": 4} and settings["kernel_config"]["coarse"] == 4
    # one string is one flag (not a list of its characters)
    cfg.write_text('[track]\nkernel = "coarse=2"\n')
    r = run("--config", cfg, "track", workdir / "test", *TINY_TRACK, "--out", tmp_path / "b.npz")
    assert r.exit_code == 0, r.output
    assert load_tracks(tmp_path / "b.npz").settings["kernel"] == {"coarse": 2}
    # the other commands' tables, a subcommand's too: read and checked before any work
    cfg.write_text('[worker]\nkernel = ["coarse=3"]\n[calibrate.shape]\nkernel = ["colour=1"]\n')
    r = run("--config", cfg, "worker", "--connect", "tcp://127.0.0.1:1")
    assert r.exit_code == 1 and r.output == "Error: --kernel coarse: expected a power of two, got 3\n"
    seq = workdir / "test"
    r = run("--config", cfg, "calibrate", "shape", seq, "--truth", seq / "truth.npz", "--out", tmp_path / "h.toml")
    assert r.exit_code == 1 and r.output.startswith("Error: --kernel colour: unknown field")


@pytest.mark.parametrize("command", ["track", "worker", "solve-truth", "calibrate shape", "bench",
                                     "bench --end-to-end"])
def test_a_bad_kernel_field_is_one_line_naming_it(command, workdir, tmp_path):
    seq = workdir / "test"
    args = {"track": [seq, "--model", "constrained", "--out", tmp_path / "t.npz"],
            "worker": ["--connect", "tcp://127.0.0.1:1"],
            "solve-truth": [seq, "--out", tmp_path / "truth.npz"],
            "calibrate shape": [seq, "--truth", seq / "truth.npz", "--out", tmp_path / "hand.toml"]}
    r = run(*command.split(), *args.get(command, []), "--kernel", "coarse=2", "--kernel", "colour=1")
    assert r.exit_code == 1
    assert r.output == ("Error: --kernel colour: unknown field; expected one of layout, block_dim, coarse, "
                        "max_registers, fast_math, lineinfo\n")
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("value, expected", [("off", None), ("OFF", None), ("2", 2.0), ("0", 0.0)])
def test_a_forearm_length_is_centimetres_or_off(workdir, tmp_path, value, expected):
    """track --wrist-cut / --forearm take a length or "off", and the tracks file records what was used."""
    out = tmp_path / "t.npz"
    r = run("track", workdir / "test", "--model", "constrained", "--particles", 8, "--repeat", 1,
            "--max-frames", 2, "--wrist-cut", value, "--forearm", value, "--out", out)
    assert r.exit_code == 0, r.output
    settings = load_tracks(out).settings
    assert settings["wrist_cut"] == expected and settings["forearm"] == expected


@pytest.mark.parametrize("value", ["-1", "abc", "inf", "nan"])
def test_a_bad_forearm_length_is_refused_by_name(workdir, tmp_path, value):
    out = tmp_path / "t.npz"
    r = run("track", workdir / "test", "--model", "constrained", "--wrist-cut", value, "--out", out)
    assert r.exit_code == 2 and "--wrist-cut" in r.output and "or off" in r.output, r.output
    assert not out.exists()


def test_track_names_a_missing_image_before_it_tracks(workdir, tmp_path):
    """Every image the run will read is looked for first (one listing a camera):
    the first missing one and how many, one line, no tracks file; a run that
    reads none of them tracks."""
    import shutil

    seq = tmp_path / "m"
    shutil.copytree(workdir / "test", seq)
    for cam, frame in (("cam_1", 10), ("cam_0", 12), ("cam_1", 30)):
        (seq / cam / f"{frame:06d}.png").unlink()
    out = tmp_path / "t.npz"
    args = ["--model", "constrained", "--particles", 8, "--repeat", 1, "--init", "truth"]
    for extra in ([], ["--workers", 1]):  # in process; before any worker starts
        r = run("track", seq, "--out", out, *args, *extra)
        lines = r.output.strip().splitlines()
        assert r.exit_code == 1 and len(lines) == 1, r.output
        assert lines[0].startswith(f"Error: {seq / 'cam_1' / '000010.png'}: missing image") and "3 missing" in lines[0]
        assert not out.exists() and not [p for p in tmp_path.iterdir() if ".tmp-" in p.name]
    # the frames before the gap need none of them
    r = run("track", seq, "--out", out, *args, "--max-frames", 10)
    assert r.exit_code == 0, r.output
    assert len(load_tracks(out)) == 10
    # resumed, only the frames left are looked for: a file stopped before frame 30 is
    # refused and left as it was, one stopped after it goes on
    whole = tmp_path / "whole.npz"
    assert run("track", workdir / "test", "--out", whole, *args).exit_code == 0
    from export_tools import interrupted_copy

    for done, refused in ((20, True), (31, False)):
        interrupted_copy(whole, out, done)
        before = out.read_bytes()
        r = run("track", seq, "--out", out, *args, "--resume")
        if refused:
            assert r.exit_code == 1 and "cam_1/000030.png: missing image, the first of 1 " in r.output, r.output
            assert out.read_bytes() == before
        else:
            assert r.exit_code == 0 and f"resuming after frame {done - 1}" in r.output, r.output
            assert load_tracks(out).complete and len(load_tracks(out)) == len(load_tracks(whole))
