"""Render every record of one preset into figures/<preset>/, all or nothing: drawn into a staging folder beside
the output first, moved into place only when every file was drawn (a failure leaves the old files untouched).
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

from ulee_core import cli, io, results
from ulee_core.figures import draw
from ulee_core.figures.records import FIGURES
from ulee_core.protocols import PROTOCOLS


class NoResultsError(FileNotFoundError):
    """The results root holds no results of the preset to draw: nothing is rendered, nothing overwritten."""


def outputs(name: str) -> list[str]:
    """The files a record writes."""
    return [f"{name}.md", f"{name}.tex"] if FIGURES[name].table else [f"{name}.png"]


def render_all(root="results", out=None, preset: str = "cpu", log=print) -> list[Path]:
    """Render every figure and the table of one preset from <root>/<preset> alone into `out` (default
    figures/<preset>); returns the written paths. A missing results root, or one without any results file
    of the preset, raises NoResultsError before anything is written."""
    source = results.preset_root(root, preset)
    if not Path(root).is_dir():
        raise NoResultsError(f"--results {root}: no such directory; nothing was rendered")
    if not any(f.parent.name in PROTOCOLS for f in source.glob("*/*.parquet")):
        raise NoResultsError(f"--results {root}: no results of preset {preset!r} under {source}; nothing was rendered")
    draw.style()
    out = Path(out) if out else Path("figures") / preset
    out.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".rendering", dir=out.parent))

    def staged(name: str, write) -> None:  # a failed write names the file it was for, not the staging copy
        try:
            write(staging / name)
        except OSError as e:
            raise OSError(e.errno, e.strerror, str(out / name)) from e

    try:
        names = []
        for name, rec in FIGURES.items():
            t0 = time.perf_counter()
            drawn = rec.render(source)
            if rec.table:
                md, tex = drawn
                for ext, text in (("md", md), ("tex", tex)):
                    staged(f"{name}.{ext}", lambda p, text=text: io.write_text(p, text))
                    names.append((f"{name}.{ext}", ""))
            else:
                staged(f"{name}.png", lambda p, fig=drawn: draw.save(fig, p))
                names.append((f"{name}.png", f" ({time.perf_counter() - t0:.1f}s)"))
        written = []
        for name, took in names:
            os.replace(staging / name, out / name)
            written.append(out / name)
            log(f"{out / name}{took}")
        return written
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def main(argv=None):
    ap = cli.ArgumentParser(prog="python -m ulee_core.figures", description=__doc__.split("\n")[0])
    ap.add_argument("--results", default="results", help="results root (the preset's files are in <root>/<preset>)")
    ap.add_argument("--preset", default="cpu", choices=list(results.PRESETS), help="whose results to draw")
    ap.add_argument("--out", default=None, help="output folder (default: figures/<preset>)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    render_all(args.results, args.out, args.preset)  # NoResultsError: one line, exit 2 (ulee_core.cli)
    print(f"rendered in {time.perf_counter() - t0:.1f}s")


if __name__ == "__main__":
    sys.exit(cli.run(main))
