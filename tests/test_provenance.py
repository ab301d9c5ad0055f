"""avr.provenance: the commit and dirty flag every summary records, against git itself on a
repository made here (a clean commit, a tracked edit, an untracked file, an ignored one, no git at
all) and the AVR_COMMIT / AVR_DIRTY override of a copy sent to a GPU machine."""
from __future__ import annotations

import subprocess

import pytest

from avr import provenance as P


def _git(repo, *args):
    return subprocess.run(["git", "-C", str(repo), *args], check=True, capture_output=True,
                          text=True).stdout.strip()


@pytest.fixture
def repo(tmp_path, monkeypatch):
    monkeypatch.delenv("AVR_COMMIT", raising=False)
    monkeypatch.delenv("AVR_DIRTY", raising=False)
    r = tmp_path / "repo"
    r.mkdir()
    _git(r, "init", "-q")
    _git(r, "config", "user.email", "t@example.org")
    _git(r, "config", "user.name", "t")
    (r / "a.txt").write_text("one\n")
    (r / ".gitignore").write_text("ignored/\n")
    _git(r, "add", "a.txt", ".gitignore")
    _git(r, "commit", "-q", "-m", "first")
    monkeypatch.setattr(P, "REPO", r)
    return r


def test_clean_commit_is_git_head_and_not_dirty(repo):
    assert P.git_state() == (_git(repo, "rev-parse", "HEAD"), False)


def test_tracked_edit_and_untracked_file_are_dirty_ignored_file_is_not(repo):
    (repo / "ignored").mkdir()
    (repo / "ignored" / "cache.bin").write_bytes(b"x")
    assert P.git_state()[1] is False
    (repo / "new.txt").write_text("untracked\n")
    assert P.git_state()[1] is True
    (repo / "new.txt").unlink()
    (repo / "a.txt").write_text("two\n")
    head = _git(repo, "rev-parse", "HEAD")
    assert P.git_state() == (head, True)
    _git(repo, "commit", "-q", "-am", "second")
    assert P.git_state() == (_git(repo, "rev-parse", "HEAD"), False) and P.git_state()[0] != head


def test_outside_git_unknown(tmp_path, monkeypatch):
    monkeypatch.delenv("AVR_COMMIT", raising=False)
    monkeypatch.delenv("AVR_DIRTY", raising=False)
    monkeypatch.setenv("GIT_CEILING_DIRECTORIES", str(tmp_path))
    plain = tmp_path / "plain"
    plain.mkdir()
    monkeypatch.setattr(P, "REPO", plain)
    assert P.git_state() == ("unknown", None)
    monkeypatch.setenv("AVR_DIRTY", "0")
    assert P.git_state() == ("unknown", False)


@pytest.mark.parametrize("dirty, expect", [("1", True), ("true", True), ("0", False),
                                           ("no", False), ("", None)])
def test_sender_override_wins_over_the_copys_git(repo, monkeypatch, dirty, expect):
    (repo / "a.txt").write_text("edited on the device\n")      # the copy's own state: dirty
    monkeypatch.setenv("AVR_COMMIT", "abc1234")
    monkeypatch.setenv("AVR_DIRTY", dirty)
    assert P.git_state() == ("abc1234", expect)


def test_provenance_block(repo):
    meta = P.provenance(command="python -m x --out y")
    assert meta["commit"] == _git(repo, "rev-parse", "HEAD") and meta["dirty"] is False
    assert meta["command"] == "python -m x --out y" and meta["started"]
    assert meta["device"].startswith("cpu: ")             # JAX_PLATFORMS=cpu in the suite
    assert "device" not in P.provenance(device=False)
