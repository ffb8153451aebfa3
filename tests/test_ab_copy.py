"""deploy/gpu/ab_copy.sh: a revision's worker/ package put beside the working tree for an A/B."""
from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "deploy" / "gpu" / "ab_copy.sh"
pytestmark = pytest.mark.skipif(shutil.which("git") is None, reason="needs git")


def git(repo: Path, *args: str) -> str:
    return subprocess.run(["git", "-C", str(repo), *args], check=True, capture_output=True, text=True).stdout.strip()


def test_copies_the_worker_package_of_a_revision(tmp_path: Path) -> None:
    repo = tmp_path / "repo"
    (repo / "worker" / "sub").mkdir(parents=True)
    git(repo, "init", "-q")
    git(repo, "config", "user.email", "a@b")
    git(repo, "config", "user.name", "a")
    (repo / "worker" / "k.py").write_text("OLD = 1\n")
    (repo / "worker" / "sub" / "m.py").write_text("x = 1\n")
    (repo / "other.py").write_text("not copied\n")
    git(repo, "add", "-A")
    git(repo, "commit", "-qm", "one")
    first = git(repo, "rev-parse", "HEAD")
    (repo / "worker" / "k.py").write_text("NEW = 2\n")
    git(repo, "commit", "-qam", "two")
    done = subprocess.run(["bash", str(SCRIPT), first, "measured"], cwd=repo, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    copy = repo / "ab" / "measured"
    assert (copy / "worker" / "k.py").read_text() == "OLD = 1\n"
    assert (copy / "worker" / "sub" / "m.py").read_text() == "x = 1\n"
    assert not (copy / "other.py").exists()
    assert (repo / "worker" / "k.py").read_text() == "NEW = 2\n"  # the working tree untouched
    bad = subprocess.run(["bash", str(SCRIPT), "nosuchrev", "x"], cwd=repo, capture_output=True, text=True)
    assert bad.returncode == 2 and "no revision nosuchrev" in bad.stderr
