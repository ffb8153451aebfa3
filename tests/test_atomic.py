"""Atomic writes: the usual permissions, secrets 0600 from the start, no temporaries left behind."""
import os
import stat
import subprocess
import sys
import time

import numpy as np
import pytest
from click.testing import CliRunner

from common.atomic import atomic_path, atomic_write_bytes, clean_stale, npz_bytes, temp_name


@pytest.fixture
def umask():
    def set_to(mask):
        os.umask(mask)

    saved = os.umask(0o022)
    yield set_to
    os.umask(saved)


def mode(p):
    return stat.S_IMODE(os.stat(p).st_mode)


@pytest.mark.parametrize("mask", [0o022, 0o027, 0o002])
def test_files_get_the_usual_permissions(tmp_path, umask, mask):
    import cv2

    umask(mask)
    atomic_write_bytes(tmp_path / "report.json", b"{}")
    atomic_write_bytes(tmp_path / "tracks.npz", npz_bytes({"a": np.arange(3)}))
    with atomic_path(tmp_path / "sheet.png") as tmp:  # a writer that opens the path itself
        assert cv2.imwrite(str(tmp), np.zeros((4, 4), np.uint8))
    for name in ("report.json", "tracks.npz", "sheet.png"):
        assert mode(tmp_path / name) == 0o666 & ~mask, name


def test_a_secret_is_never_readable_by_others(tmp_path, umask, monkeypatch):
    umask(0o002)
    seen = []
    real_open = open

    def spy(file, *args, **kwargs):
        # the mode the temporary has when its content goes in
        seen.append(mode(file))
        return real_open(file, *args, **kwargs)

    monkeypatch.setattr("builtins.open", spy)
    atomic_write_bytes(tmp_path / "w.key_secret", b"secret", mode=0o600)
    monkeypatch.undo()
    assert seen == [0o600] and mode(tmp_path / "w.key_secret") == 0o600


def test_phalanx_keys_secret_0600_public_by_umask(tmp_path, umask):
    from coordinator.cli import main

    umask(0o022)
    r = CliRunner().invoke(main, ["keys", str(tmp_path / "k")])
    assert r.exit_code == 0, r.output
    k = tmp_path / "k"
    assert mode(k / "server.key_secret") == mode(k / "worker.key_secret") == 0o600
    assert mode(k / "server.key") == mode(k / "clients" / "worker.key") == 0o644
    import zmq.auth

    public, secret = zmq.auth.load_certificate(str(k / "worker.key_secret"))
    assert secret is not None and zmq.auth.load_certificate(str(k / "clients" / "worker.key")) == (public, None)
    assert sorted(p.name for p in k.rglob(".*")) == []
    r = CliRunner().invoke(main, ["keys", str(k)])
    assert r.exit_code == 1 and "already exist" in r.output


def test_an_error_leaves_no_temporary_and_the_old_file(tmp_path):
    target = tmp_path / "tracks.npz"
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("writer failed")
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tracks.npz"]


def test_temporaries_are_named_for_their_target_and_writer(tmp_path):
    t = temp_name(tmp_path / "contact_sheet.png")
    assert t.parent == tmp_path and t.name.startswith(f".contact_sheet.png.tmp-{os.getpid()}-")
    assert t.suffix == ".png"


def test_a_crashed_writers_temporary_is_cleaned_by_the_next_write(tmp_path):
    target = tmp_path / "tracks.npz"
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True).stdout.strip()
    stale = tmp_path / f".tracks.npz.tmp-{dead}-0a1b2c3d.npz"
    fresh = tmp_path / f".tracks.npz.tmp-{dead}-ffffffff.npz"
    mine = tmp_path / f".tracks.npz.tmp-{os.getpid()}-00000000.npz"  # a live writer's
    other = tmp_path / f".other.npz.tmp-{dead}-0a1b2c3d.npz"
    old = time.time() - 2 * 3600
    for p in (stale, fresh, mine, other):
        p.write_bytes(b"x")
    for p in (stale, mine, other):
        os.utime(p, (old, old))
    atomic_write_bytes(target, b"new")
    left = sorted(p.name for p in tmp_path.iterdir())
    assert left == sorted([fresh.name, mine.name, other.name, "tracks.npz"])
    assert clean_stale(tmp_path / "other.npz") == [other]


def test_a_dead_writer_of_this_host_is_cleaned_at_once_another_hosts_after_an_hour(tmp_path):
    from common.atomic import HOST_TAG

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True).stdout.strip()
    here = tmp_path / f".tracks.npz.tmp-{dead}-0a1b2c3d-{HOST_TAG}.npz"  # fresh, this host's
    elsewhere = tmp_path / f".tracks.npz.tmp-{dead}-0a1b2c3d-{'0' * 8 if HOST_TAG != '0' * 8 else '1' * 8}.npz"
    alive = tmp_path / f".tracks.npz.tmp-{os.getpid()}-0a1b2c3d-{HOST_TAG}.npz"
    for p in (here, elsewhere, alive):
        p.write_bytes(b"x")
    assert clean_stale(tmp_path / "tracks.npz") == [here]
    old = time.time() - 2 * 3600
    os.utime(elsewhere, (old, old))
    assert clean_stale(tmp_path / "tracks.npz") == [elsewhere] and alive.exists()
    assert temp_name(tmp_path / "x.png").name.endswith(f"-{HOST_TAG}.png")
