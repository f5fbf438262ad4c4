"""Config-keyed stage caching: skip when fresh, redo on a key change or after an interrupted stage."""

import json

import pytest

from sldstar.pipelines.artifacts import fingerprint, is_fresh, meta_path, run_stage


def test_stage_runs_once_per_key_and_again_on_change(tmp_path):
    out = tmp_path / "a.txt"
    calls = []

    def compute():
        calls.append(1)
        out.write_text(str(len(calls)))

    assert run_stage("s", [out], {"k": 1}, compute) is True
    assert run_stage("s", [out], {"k": 1}, compute) is False
    assert calls == [1]
    assert run_stage("s", [out], {"k": 2}, compute) is True
    assert out.read_text() == "2"
    assert json.loads(meta_path(out).read_text())["key"] == {"k": 2}


def test_interrupted_stage_is_redone(tmp_path):
    out = tmp_path / "b.txt"

    def crash():
        out.write_text("partial")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_stage("s", [out], {"k": 1}, crash)
    assert not meta_path(out).exists() and not is_fresh([out], {"k": 1})
    assert run_stage("s", [out], {"k": 1}, lambda: out.write_text("ok")) is True
    assert is_fresh([out], {"k": 1})


def test_stage_must_write_its_outputs(tmp_path):
    with pytest.raises(RuntimeError, match="without writing"):
        run_stage("s", [tmp_path / "never.txt"], {}, lambda: None)


def test_fingerprint_changes_with_content(tmp_path):
    f = tmp_path / "x.bin"
    f.write_bytes(b"1")
    a = fingerprint([f])
    f.write_bytes(b"22")
    assert fingerprint([f]) != a
    assert fingerprint([tmp_path / "missing"]) == []
