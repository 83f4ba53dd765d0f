"""Atomic file writes (nothing half-written is ever left under a results or run directory) and the code
version recorded with every output."""

from __future__ import annotations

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
