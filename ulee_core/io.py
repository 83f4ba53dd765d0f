"""Atomic file writes (nothing half-written is ever left under a results or run directory) and the code
version recorded with every output."""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import subprocess
import tempfile
from pathlib import Path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


FILE_MODE = 0o666 & ~_umask()  # what open() would give: a colleague on a shared file system can read results


def atomic(path: Path, write) -> Path:
    """Write through `write(tmp_path)` into a temporary file beside `path`, then rename it into place, with the
    umask's file mode (mkstemp's own is 0600). A failed write (full disk, file-size limit, read-only folder)
    leaves nothing behind and raises one OSError naming `path` and the cause."""
    path = Path(path)
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix="." + path.name + ".", suffix=".tmp", dir=path.parent)
        os.close(fd)
        os.chmod(tmp, FILE_MODE)
        write(tmp)
        os.replace(tmp, path)
    except BaseException as e:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)
        if isinstance(e, OSError):
            raise OSError(e.errno, f"cannot write: {e.strerror or e}", str(path)) from e
        raise
    return path


def refuse_unwritable(path) -> None:
    """Raise the OSError of a folder that cannot be written, naming `path` and the real cause: a read-only file
    system (EROFS) is said as such, not as "permission denied"."""
    import errno

    folder = Path(path).parent
    readonly = bool(os.statvfs(folder).f_flag & os.ST_RDONLY)
    code = errno.EROFS if readonly else errno.EACCES
    raise OSError(code, f"cannot write: {os.strerror(code).lower()}", str(path))


def write_parquet(df, path, metadata: dict | None = None) -> Path:
    """DataFrame -> parquet (temporary file, then rename); `metadata` goes into the schema as JSON."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pandas(df, preserve_index=False)
    if metadata:
        table = table.replace_schema_metadata(
            {**(table.schema.metadata or {}), b"ulee": json.dumps(metadata, default=str).encode()}
        )
    return atomic(path, lambda tmp: pq.write_table(table, tmp))


# ---- digests: a results file's bytes as written ------------------------------------------------------------------
# Results folders keep a sha256 per file in digests.json beside them, written under a lock right after the file.
# A flipped bit then reads as an error instead of as other data (parquet's own checks let about a third through).

DIGESTS = "digests.json"


class DigestError(ValueError):
    """A file's bytes are not those recorded when it was written, or none were recorded."""


def sha256_file(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _digests(folder: Path) -> dict:
    f = folder / DIGESTS
    if not f.exists():
        return {}
    try:
        return json.loads(f.read_text())
    except (ValueError, UnicodeDecodeError) as e:
        raise DigestError(f"{f}: not readable JSON ({e}); restore it from git, or record the folder again") from e


def _folder_lock(folder: Path):
    """The lock file of a results folder's digests.json, kept out of the folder (in the system's temp dir)."""
    name = hashlib.sha1(str(folder.resolve()).encode()).hexdigest()[:16]
    return open(Path(tempfile.gettempdir()) / f"ulee-digests-{name}.lock", "a")


def record_digest(path) -> None:
    """Record path's sha256 in its folder's digests.json (one writer at a time: an exclusive lock on the folder's
    lock file; the JSON replaced atomically)."""
    path = Path(path)
    with _folder_lock(path.parent) as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        table = _digests(path.parent)
        table[path.name] = sha256_file(path)
        write_text(path.parent / DIGESTS, json.dumps(dict(sorted(table.items())), indent=1) + "\n")


def forget_digest(path) -> None:
    """Drop a file's entry (the file was moved or removed)."""
    path = Path(path)
    with _folder_lock(path.parent) as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        table = _digests(path.parent)
        if table.pop(path.name, None) is not None:
            write_text(path.parent / DIGESTS, json.dumps(dict(sorted(table.items())), indent=1) + "\n")


def check_digest(path) -> None:
    """Raise DigestError naming `path` unless its bytes match the digest recorded when it was written."""
    path = Path(path)
    want = _digests(path.parent).get(path.name)
    if want is None:
        raise DigestError(
            f"{path}: no digest in {path.parent / DIGESTS}: it was not written by ulee_core (copied in, or written "
            "before digests existed); write it again"
        )
    if sha256_file(path) != want:
        raise DigestError(
            f"{path}: its bytes differ from the digest recorded when it was written (damaged or edited); "
            "restore it from git or run what wrote it again"
        )


def read_parquet_metadata(path) -> dict:
    import pyarrow.parquet as pq

    meta = pq.read_schema(path).metadata or {}
    return json.loads(meta[b"ulee"]) if b"ulee" in meta else {}


def write_json(obj, path) -> Path:
    return atomic(path, lambda tmp: Path(tmp).write_text(json.dumps(obj, indent=2, default=str)))


def write_text(path, text: str) -> Path:
    return atomic(path, lambda tmp: Path(tmp).write_text(text))


def code_version() -> str:
    """The commit of the code (short hash), with "-dirty" when tracked files other than outputs (results/,
    figures/) differ from it: rewriting a committed result must not mark the code that wrote it as modified."""
    try:
        git = lambda *a: subprocess.run(
            ["git", *a], capture_output=True, text=True, cwd=Path(__file__).parent, timeout=5
        ).stdout.strip()
        head = git("rev-parse", "--short", "HEAD")
        if not head:
            return "unknown"
        changed = git(
            "status",
            "--porcelain",
            "--untracked-files=no",
            "--",
            ":(top)",
            ":(top,exclude)results",
            ":(top,exclude)figures",
        )
        return head + ("-dirty" if changed else "")
    except Exception:  # noqa: BLE001 - provenance only
        return "unknown"
