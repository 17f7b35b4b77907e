"""atomic_file: the target is written completely or not at all."""

import pytest

from teto_ros.io.atomic import atomic_file


def test_writes_and_replaces(tmp_path):
    p = tmp_path / "sub" / "f.bin"
    with atomic_file(p) as f:
        f.write(b"abc")
    assert p.read_bytes() == b"abc"
    with atomic_file(p, "w") as f:
        f.write("new")
    assert p.read_text() == "new"
    assert [x.name for x in p.parent.iterdir()] == ["f.bin"]


def test_failure_leaves_old_content_and_no_temp(tmp_path):
    p = tmp_path / "f.txt"
    p.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_file(p, "w") as f:
            f.write("half")
            raise RuntimeError("boom")
    assert p.read_text() == "old"
    assert [x.name for x in tmp_path.iterdir()] == ["f.txt"]
