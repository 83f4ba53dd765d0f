"""`make tensorboard` as a person uses it: TensorBoard serves a training run's event files, lists its scalars
and serves each one's points, equal to the run's metrics.parquet (the record the files are written from), and
a ULEE run's goal-difficulty histograms (one per batch, as many values as the batch has goals).

    python bench/tensorboard_check.py [--run runs/cpu/<run>] [--browser]   # default: a tiny ULEE run first

Starts TensorBoard (the project's venv) on a free local port over the run's parent folder and asks its HTTP API
what its scalars page draws from: the runs, the tags of each, the points of each tag. With --browser (needs
Debian's `chromium`; not in CI) it also opens the page as a person does, in headless Chromium driven as
bench/lab_check.py drives it: the scalars dashboard lists the run's tags and draws their charts, the
histograms dashboard draws the goal difficulty (screenshots to --out). Prints one PASS/FAIL line per check and
exits 1 if any failed.
"""

from __future__ import annotations

import argparse
import json
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.parse
import urllib.request
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

TAGS = ("episodes/return", "ppo/entropy", "host/chunk_seconds")  # checked point by point
HISTOGRAMS = ("curriculum/goal_difficulty", "curriculum/candidate_predicted_difficulty")  # a ULEE run's


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _get(port: int, path: str, **query):
    url = f"http://127.0.0.1:{port}{path}" + (f"?{urllib.parse.urlencode(query)}" if query else "")
    with urllib.request.urlopen(url, timeout=30) as r:
        return json.loads(r.read())


def _tiny_run(where: Path) -> Path:
    from ulee_core import config, driver

    run = where / "ulee-tiny"
    driver.train(config.preset("ulee", "tiny", seed=0), run, progress=False, log=lambda *_: None)
    return run


def _in_browser(port: int, out: Path, tags: set[str]) -> list[tuple[str, bool, str]]:
    """TensorBoard's time-series dashboard as drawn by headless Chromium: a group per tag prefix with a card per
    tag (scalars and histograms), charts drawn, the goal-difficulty histogram's card among the first."""
    from lab_check import Browser  # bench/: the lab check's DevTools driver

    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if not chromium:
        return [("a browser to open TensorBoard in", False, "no chromium on PATH (Debian: apt-get install chromium)")]
    out.mkdir(parents=True, exist_ok=True)
    profile = Path(tempfile.mkdtemp(prefix="tensorboard-check-chromium-"))
    groups: dict[str, int] = {}
    for tag in tags:
        groups[tag.split("/")[0]] = groups.get(tag.split("/")[0], 0) + 1
    # each group's heading reads "<group> <n> cards" (TensorBoard 2.21); compared without white space, which
    # the page's text puts in and between its elements as it likes ("curriculum9 cards", "curriculum\n/...")
    want = sorted(f"{g}{n}cards" for g, n in groups.items())
    found = []
    b = Browser(chromium, profile, width=1400, height=1000)
    try:
        b.goto(f"http://127.0.0.1:{port}/?darkMode=false#timeseries")
        text = "(document.body ? document.body.innerText : '').replace(/\\s+/g, '')"
        listed = b.wait_for(
            f"(() => {{ const t = {text}; return {json.dumps(want)}.every(x => t.includes(x)); }})()", 120
        )
        said = b.js(f"{text}.match(/[a-z_]+\\d+cards/g)") or []
        found.append(("the page lists every tag, a card each, by group", bool(listed), f"want {want}; page {said}"))
        drawn = b.wait_for(
            "(() => { const n = document.querySelectorAll('canvas, svg path.line, line-chart, .line-chart').length;"
            " return n > 0 ? n : null; })()",
            60,
        )
        found.append(("it draws their charts", bool(drawn), f"{drawn or 0} chart elements"))
        hist = b.wait_for(f"(() => {{ const t = {text}; return t.includes('{HISTOGRAMS[1]}'); }})()", 60)
        b.screenshot(out / "tensorboard_timeseries.png")
        found.append(("the goal-difficulty histogram's card is drawn", bool(hist), HISTOGRAMS[1]))
    finally:
        b.close()
        shutil.rmtree(profile, ignore_errors=True)
    return found


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--run", default=None, help="a run directory with tensorboard/ (default: a tiny ULEE run)")
    ap.add_argument("--wait", type=float, default=120.0, help="seconds to wait for TensorBoard to load the run")
    ap.add_argument("--browser", action="store_true", help="also open the dashboards in headless Chromium")
    ap.add_argument(
        "--out",
        default="runs/tensorboard_check",
        help="screenshots (results/bench/tensorboard_check/: the committed ones)",
    )
    args = ap.parse_args(argv)
    scratch = Path(tempfile.mkdtemp(prefix="tensorboard-check-"))
    run = Path(args.run) if args.run else _tiny_run(scratch)
    metrics = pd.read_parquet(run / "metrics.parquet")
    port = _free_port()
    cmd = [str(Path(sys.executable).parent / "tensorboard"), "--logdir", str(run.parent), "--host", "127.0.0.1"]
    server = subprocess.Popen([*cmd, "--port", str(port)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    name = f"{run.name}/tensorboard"  # TensorBoard names a run by its folder under --logdir
    results = []
    try:
        tags, t0 = {}, time.time()
        while time.time() - t0 < args.wait and not set(TAGS) <= set(tags.get(name, {})):
            time.sleep(2)
            try:
                tags = _get(port, "/data/plugin/scalars/tags")
            except OSError:
                continue  # not up yet
        logged = {c for c in metrics.columns if c not in ("batch", "train_steps", "env_steps")}
        results.append(("the run is listed", name in tags, f"runs {sorted(tags)}"))
        results.append(("every metric is a scalar tag", logged <= set(tags.get(name, {})), f"{len(logged)} metrics"))
        for tag in TAGS:
            points = _get(port, "/data/plugin/scalars/scalars", run=name, tag=tag) if name in tags else []
            steps = [int(p[1]) for p in points]
            same = steps == metrics.train_steps.tolist() and np.allclose(
                [p[2] for p in points], metrics[tag].to_numpy(), rtol=1e-6
            )
            results.append((f"{tag}: the points are metrics.parquet's", same, f"{len(points)} points"))
        config = json.loads((run / "config.json").read_text())
        listed_histograms: dict = {}
        if config["method"] == "ulee":
            listed = _get(port, "/data/plugin/histograms/tags").get(name, {}) if name in tags else {}
            listed_histograms = listed
            results.append(
                ("the goal-difficulty histograms are listed", set(HISTOGRAMS) <= set(listed), f"{sorted(listed)}")
            )
            for tag in HISTOGRAMS:
                if tag not in listed:
                    continue
                # [wall_time, step, [[left, right, count], ...]] per batch
                points = _get(port, "/data/plugin/histograms/histograms", run=name, tag=tag)
                steps = [int(p[1]) for p in points]
                counts = {int(round(sum(b[2] for b in p[2]))) for p in points}
                per_batch = config["num_envs"] if tag == HISTOGRAMS[0] else None
                ok = steps == metrics.train_steps.tolist() and (per_batch is None or counts == {per_batch})
                results.append(
                    (f"{tag}: one histogram per batch", ok, f"{len(points)} batches, values {sorted(counts)}")
                )
        if args.browser:
            results += _in_browser(port, Path(args.out), set(tags.get(name, {})) | set(listed_histograms))
    finally:
        server.terminate()
        server.wait()
        shutil.rmtree(scratch, ignore_errors=True)
    for what, ok, detail in results:
        print(f"{'PASS' if ok else 'FAIL'} {what} ({detail})")
    return 0 if all(ok for _, ok, _ in results) else 1


if __name__ == "__main__":
    sys.exit(main())
