"""Trust only what is authenticated: binding without keys, impostors of every kind,
bad results, and the coordinator's bound on waiting; real ZeroMQ sockets on
127.0.0.1 and real worker processes (Warp CPU)."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from common.camera import load_calibration
from common.errors import ServiceError
from common.hand import HandShape
from common.sequence import Sequence
from coordinator.cli import main as cli
from coordinator.service.remote import RemoteEvaluator, is_loopback
from coordinator.synthesis.synth import SynthSettings, synthesize

pytestmark = pytest.mark.timeout(150)
ROOT = Path(__file__).resolve().parents[1]
TRACK = dict(model="constrained", particles=24, repeat=2, init="truth", seed=3)
TRACK_ARGS = [a for k, v in TRACK.items() for a in (f"--{k.replace('_', '-')}", str(v))]


@pytest.fixture(scope="module")
def seq(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("trust") / "seq"
    synthesize(out, SynthSettings(transitions=6, frames_per_transition=4, num_cameras=2, image_size=48, seed=11),
               progress=False)
    return out


def _rig(seq: Path):
    with Sequence.open(seq) as sq:
        return HandShape.load(seq / "hand.toml"), load_calibration(sq.calibration_path)


# --- 1. no unauthenticated workers on an address others can reach -------------------


@pytest.mark.parametrize("endpoint, local", [
    ("tcp://127.0.0.1:*", True), ("tcp://127.0.0.1:0", True), ("tcp://127.3.4.5:5555", True),
    ("tcp://localhost:5555", True), ("tcp://[::1]:5555", True), ("ipc:///tmp/phalanx.sock", True),
    ("inproc://workers", True), ("ws://127.0.0.1:5555/phalanx", True),
    ("tcp://*:5555", False), ("tcp://0.0.0.0:5555", False), ("tcp://[::]:5555", False),
    ("tcp://eth0:5555", False), ("tcp://node01:5555", False), ("tcp://10.0.0.7:5555", False),
    ("ws://*:5555", False), ("epgm://eth0;239.192.1.1:5555", False), ("127.0.0.1:5555", False),
])
def test_loopback_addresses_are_told_from_reachable_ones(endpoint, local):
    assert is_loopback(endpoint) is local


def test_remote_evaluator_refuses_a_reachable_address_without_keys(seq, tmp_path):
    shape, cams = _rig(seq)
    with pytest.raises(ServiceError, match=r"--listen tcp://\*:0: refusing .* --auth-dir DIR .* --insecure"):
        RemoteEvaluator("tcp://*:0", shape, cams, log=lambda m: None)
    # with keys, or accepted as open on purpose, it binds
    assert CliRunner().invoke(cli, ["keys", str(tmp_path / "keys")]).exit_code == 0
    for kw in ({"auth_dir": tmp_path / "keys"}, {"insecure": True}):
        log = []
        with RemoteEvaluator("tcp://*:0", shape, cams, log=log.append, **kw) as ev:
            assert ev.endpoint.startswith("tcp://0.0.0.0:")
        assert any("--insecure: any peer" in line for line in log) == ("insecure" in kw), log


@pytest.mark.parametrize("argv", [
    ["coordinator", "{seq}", "--listen", "tcp://*:0", "--expect-workers", "1"],
    ["track", "{seq}", "--workers", "1", "--listen", "tcp://0.0.0.0:0"],
    ["track", "{seq}", "--listen", "tcp://[::]:0", "--expect-workers", "1"],
])
def test_cli_refuses_to_listen_without_keys_in_one_line(seq, tmp_path, argv):
    out = tmp_path / "tracks.npz"
    cmd = [a.format(seq=seq) for a in argv] + ["--out", str(out), "--max-frames", "1", *TRACK_ARGS]
    r = subprocess.run([sys.executable, "-m", "coordinator.cli", *cmd], cwd=ROOT, capture_output=True, text=True,
                       timeout=120, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert r.returncode == 1, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: --listen "), r.stderr
    assert "--auth-dir DIR" in lines[0] and "--insecure" in lines[0] and "phalanx keys" in lines[0]
    assert "Traceback" not in r.stderr and "started" not in r.stderr and not out.exists()


def test_cli_listens_with_insecure(seq, tmp_path):
    # --insecure lets the coordinator bind; it then waits for workers (none come: --wait-workers)
    out = tmp_path / "tracks.npz"
    r = CliRunner().invoke(cli, ["coordinator", str(seq), "--listen", "tcp://*:0", "--expect-workers", "1",
                                 "--insecure", "--wait-workers", "0.3", "--out", str(out), *TRACK_ARGS])
    assert r.exit_code == 1
    assert "--insecure: any peer that reaches tcp://0.0.0.0:" in r.output
    assert "Error: 0 of 1 expected workers registered" in r.output
