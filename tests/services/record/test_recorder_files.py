"""The recorder never opens an existing file: NAME.mcap if absent, else the next free NAME-NNN.mcap."""

from koi.services.record.recorder import next_free


def test_next_free_name(tmp_path):
    out = tmp_path / "session.mcap"
    assert next_free(out) == out
    out.write_bytes(b"x")
    assert next_free(out).name == "session-001.mcap"
    (tmp_path / "session-001.mcap").write_bytes(b"x")
    (tmp_path / "session-007.mcap").write_bytes(b"x")
    (tmp_path / "session-x.mcap").write_bytes(b"x")  # not a number: not ours
    (tmp_path / "sessionA-050.mcap").write_bytes(b"x")  # another name
    assert next_free(out).name == "session-008.mcap"


def test_next_free_after_numbered_files_only(tmp_path):
    """A numbered file left without its first (deleted by hand) still pushes the number on, and the
    bare name is taken first when absent."""
    (tmp_path / "r-004.mcap").write_bytes(b"x")
    assert next_free(tmp_path / "r.mcap").name == "r.mcap"
    (tmp_path / "r.mcap").write_bytes(b"x")
    assert next_free(tmp_path / "r.mcap").name == "r-005.mcap"
