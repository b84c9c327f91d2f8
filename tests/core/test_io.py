import pytest

from hotstick.core.io import atomic_write_bytes, atomic_writer


def test_a_streamed_write_replaces_the_file_whole(tmp_path):
    path = tmp_path / "ck.pt"
    atomic_write_bytes(path, b"old")
    with atomic_writer(path) as f:
        f.write(b"new, ")
        assert path.read_bytes() == b"old"  # nothing visible until the writer closes
        f.write(b"in two parts")
    assert path.read_bytes() == b"new, in two parts"
    assert [p.name for p in tmp_path.iterdir()] == ["ck.pt"]


def test_a_write_that_fails_midway_leaves_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "ck.pt"
    atomic_write_bytes(path, b"old")
    with pytest.raises(RuntimeError, match="disk gone"), atomic_writer(path) as f:
        f.write(b"half of a checkpoint")
        raise RuntimeError("disk gone")
    assert path.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["ck.pt"]
