"""Atomic writes and results folders' digests, on small hand-made files (no results machinery, no JAX): what is
left after a failed write, the mode, the digest table's contents by hand, and what each check says."""

import errno
import hashlib
import json
import os
from pathlib import Path

import pytest

from ulee_core import io


def test_an_atomic_write_lands_whole_with_the_umask_mode_or_leaves_nothing(tmp_path):
    target = tmp_path / "deep" / "f.txt"
    io.write_text(target, "one")
    assert target.read_text() == "one"
    assert target.stat().st_mode & 0o777 == io.FILE_MODE
    assert io.FILE_MODE == 0o666 & ~io._umask()

    def half_then_fail(tmp):
        Path(tmp).write_text("half")
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(OSError, match="cannot write: No space left on device") as e:
        io.atomic(target, half_then_fail)
    assert e.value.filename == str(target) and e.value.errno == errno.ENOSPC
    assert target.read_text() == "one"  # the old file is untouched
    assert sorted(p.name for p in target.parent.iterdir()) == ["f.txt"]  # no temporary file left

    with pytest.raises(KeyboardInterrupt):  # not an OSError: raised as it is, and still nothing left
        io.atomic(target, lambda tmp: (_ for _ in ()).throw(KeyboardInterrupt()))
    assert sorted(p.name for p in target.parent.iterdir()) == ["f.txt"]


def test_refuse_unwritable_says_permission_denied_on_a_writable_file_system(tmp_path):
    with pytest.raises(OSError) as e:
        io.refuse_unwritable(tmp_path / "x.parquet")
    assert e.value.errno == errno.EACCES and "permission denied" in str(e.value)
    assert e.value.filename == str(tmp_path / "x.parquet")


def test_digests_are_a_sorted_table_of_sha256_per_file_name(tmp_path):
    a, b = tmp_path / "b.parquet", tmp_path / "a.parquet"
    a.write_bytes(b"first")
    b.write_bytes(b"second")
    io.record_digest(a)
    io.record_digest(b)
    text = (tmp_path / io.DIGESTS).read_text()
    table = json.loads(text)
    sha = lambda data: hashlib.sha256(data).hexdigest()
    assert table == {"a.parquet": sha(b"second"), "b.parquet": sha(b"first")}
    assert list(table) == ["a.parquet", "b.parquet"] and text.endswith("\n")
    io.check_digest(a)
    io.check_digest(b)
    a.write_bytes(b"firsT")
    with pytest.raises(io.DigestError, match=rf"{a}: its bytes differ"):
        io.check_digest(a)
    io.record_digest(a)  # written again: its new digest replaces the old
    io.check_digest(a)
    after = json.loads((tmp_path / io.DIGESTS).read_text())
    assert after == {"a.parquet": sha(b"second"), "b.parquet": sha(b"firsT")}  # the other entry unchanged


def test_a_file_without_a_digest_or_a_damaged_table_is_an_error_naming_it(tmp_path):
    f = tmp_path / "copied.parquet"
    f.write_bytes(b"x")
    with pytest.raises(io.DigestError, match=rf"{f}: no digest in {tmp_path / io.DIGESTS}"):
        io.check_digest(f)  # no table at all
    (tmp_path / "other.parquet").write_bytes(b"y")
    io.record_digest(tmp_path / "other.parquet")
    with pytest.raises(io.DigestError, match="no digest"):
        io.check_digest(f)  # a table without its entry
    (tmp_path / io.DIGESTS).write_text('{"copied.parquet": ')
    with pytest.raises(io.DigestError, match=rf"{tmp_path / io.DIGESTS}: not readable JSON"):
        io.check_digest(f)


def test_forget_drops_only_that_entry_and_leaves_a_table_without_it_unwritten(tmp_path):
    for name in ("a", "b"):
        (tmp_path / name).write_bytes(name.encode())
        io.record_digest(tmp_path / name)
    io.forget_digest(tmp_path / "a")
    assert list(json.loads((tmp_path / io.DIGESTS).read_text())) == ["b"]
    before = os.stat(tmp_path / io.DIGESTS).st_mtime_ns
    io.forget_digest(tmp_path / "never-recorded")  # nothing to drop: the table is not rewritten
    assert os.stat(tmp_path / io.DIGESTS).st_mtime_ns == before
    io.check_digest(tmp_path / "b")


def test_the_digests_lock_lives_outside_the_folder(tmp_path):
    (tmp_path / "a").write_bytes(b"a")
    io.record_digest(tmp_path / "a")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", io.DIGESTS]
    with io._folder_lock(tmp_path) as lock:
        assert Path(lock.name).parent == Path(__import__("tempfile").gettempdir())


def test_str_paths_work_as_paths_and_the_temporary_file_is_a_hidden_tmp_beside_the_target(tmp_path):
    target = str(tmp_path / "a" / "b" / "f.json")  # two folders that do not exist yet, as a str
    seen = []

    def write(tmp):
        seen.append(Path(tmp))
        Path(tmp).write_text("{}")

    io.atomic(target, write)
    (tmp,) = seen
    assert tmp.parent == Path(target).parent and tmp.name.startswith(".f.json.") and tmp.name.endswith(".tmp")
    assert Path(target).read_text() == "{}" and not tmp.exists()  # ignored by git (*.tmp) while it exists
    io.record_digest(target)
    io.check_digest(target)
    io.forget_digest(target)
    with pytest.raises(io.DigestError, match="no digest"):
        io.check_digest(target)
