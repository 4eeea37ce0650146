"""Atomic writes: the target is replaced whole or not at all, and gets ordinary permissions."""

from __future__ import annotations

import os
import stat

import pytest

from m3det.io import atomic_open, atomic_write_json, atomic_write_text, read_file_list, write_file_list


def test_write_replaces_and_leaves_no_temp(tmp_path):
    p = tmp_path / "a.txt"
    atomic_write_text(p, "one")
    atomic_write_text(p, "two")
    assert p.read_text() == "two"
    assert [f.name for f in tmp_path.iterdir()] == ["a.txt"]


def test_failure_keeps_the_old_file(tmp_path):
    p = tmp_path / "a.json"
    atomic_write_json(p, {"x": 1})
    with pytest.raises(RuntimeError):
        with atomic_open(p) as fh:
            fh.write('{"x": ')
            raise RuntimeError("killed mid-write")
    assert p.read_text().strip().replace(" ", "").replace("\n", "") == '{"x":1}'
    assert [f.name for f in tmp_path.iterdir()] == ["a.json"]


def test_permissions_follow_umask(tmp_path):
    old = os.umask(0o022)
    try:
        p = tmp_path / "b.txt"
        atomic_write_text(p, "x")
        assert stat.S_IMODE(p.stat().st_mode) == 0o644
    finally:
        os.umask(old)


def test_file_list_round_trip_and_each_refusal(tmp_path):
    p = tmp_path / ".m.json"
    write_file_list(p, "kind/1", ["b.txt", "a.txt"], key="entries")
    assert read_file_list(p, "kind/1", key="entries") == ["a.txt", "b.txt"]  # sorted on write
    with pytest.raises(ValueError, match="format is not 'other/1'"):
        read_file_list(p, "other/1", key="entries")
    with pytest.raises(ValueError, match="'files' is not a list of names"):
        read_file_list(p, "kind/1")
    bad = {"not-json": "{", "a list": "[1]", "names not strings": '{"format": "kind/1", "files": [1]}',
           "names not a list": '{"format": "kind/1", "files": "a.txt"}'}
    for what, text in bad.items():
        p.write_text(text)
        with pytest.raises(ValueError):
            read_file_list(p, "kind/1")
    with pytest.raises(ValueError):
        read_file_list(tmp_path / "missing.json", "kind/1")
