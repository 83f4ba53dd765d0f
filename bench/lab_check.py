"""JupyterLab as a person uses it, checked in a real headless browser (needs Debian's `chromium`; not in CI).

    python bench/lab_check.py [--out results/bench/lab_check] [--record results/records/cpu/<task>.ipynb]

1. starts `jupyter lab` (the project's venv and kernel) on a free local port and Chromium headless with its
   DevTools port, and drives Chromium over the DevTools protocol (websocket-client, already locked);
2. the lab loads: its shell and file browser render (`lab.png`);
3. a run record under results/records/ opens with its stored outputs (`record.png`);
4. notebooks/inspect_run runs at the tiny preset inside the lab (Run All, on a tiny ULEE run trained first)
   and shows its animation: a GIF output in the page, no error output (`inspect_run.png`, `inspect_gif.png`).
Prints one PASS/FAIL line per check and exits 1 if any failed. Screenshots go to --out.
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import secrets
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
SCRATCH = ROOT / "lab-check"  # git-ignored; the lab serves the repository root, so the scratch lives inside it
CHROMIUM_FLAGS = (  # this machine's closed network: no background connections (docs of the environment)
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--hide-scrollbars",
)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_http(url: str, timeout: float) -> None:
    end = time.time() + timeout
    while time.time() < end:
        try:
            urllib.request.urlopen(url, timeout=2)
            return
        except OSError:
            time.sleep(0.5)
    raise TimeoutError(f"{url} did not answer in {timeout:.0f}s")


class Browser:
    """One Chromium page driven over the DevTools protocol."""

    def __init__(self, chromium: str, profile: Path, width: int = 1500, height: int = 1100):
        import websocket

        self.port = free_port()
        self.proc = subprocess.Popen(
            [chromium, *CHROMIUM_FLAGS, f"--remote-debugging-port={self.port}", f"--user-data-dir={profile}",
             f"--window-size={width},{height}", "about:blank"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )  # fmt: skip
        wait_http(f"http://127.0.0.1:{self.port}/json/version", 60)
        pages = json.load(urllib.request.urlopen(f"http://127.0.0.1:{self.port}/json"))
        page = next(p for p in pages if p.get("type") == "page")
        self.ws = websocket.create_connection(page["webSocketDebuggerUrl"], timeout=120, suppress_origin=True)
        self.next_id = 0
        self.call("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1, mobile=False)
        # a headless page never has the focus, and JupyterLab's current tab follows the focus
        self.call("Emulation.setFocusEmulationEnabled", enabled=True)

    def call(self, method: str, **params):
        self.next_id += 1
        self.ws.send(json.dumps(dict(id=self.next_id, method=method, params=params)))
        while True:
            msg = json.loads(self.ws.recv())
            if msg.get("id") == self.next_id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})

    def js(self, expression: str):
        out = self.call("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in out:
            raise RuntimeError(f"{expression[:80]}...: {out['exceptionDetails'].get('text')}")
        return out["result"].get("value")

    def goto(self, url: str) -> None:
        self.call("Page.navigate", url=url)

    def wait_for(self, expression: str, timeout: float, every: float = 1.0):
        end = time.time() + timeout
        while time.time() < end:
            try:
                value = self.js(expression)
            except RuntimeError:
                value = None
            if value:
                return value
            time.sleep(every)
        return None

    def screenshot(self, path: Path) -> Path:
        data = self.call("Page.captureScreenshot", format="png")["data"]
        path.write_bytes(base64.b64decode(data))
        return path

    def close(self) -> None:
        self.ws.close()
        self.proc.terminate()
        self.proc.wait(10)


def prepare_inspect_notebook(log) -> Path:
    """A tiny ULEE run and inspect_run.ipynb with its parameters injected (papermill --prepare-only)."""
    SCRATCH.mkdir(exist_ok=True)
    for paired in [*SCRATCH.glob("*.py"), *SCRATCH.glob("record/*.py")]:
        paired.unlink()  # jupytext pairs a saved notebook with a .py; an older one would block opening it
    run = SCRATCH / "ulee-tiny"
    if not (run / "done.json").exists():
        log("training a tiny ULEE run for the inspection notebook ...")
        subprocess.run([PY, "-m", "ulee_core.train", "--method", "ulee", "--preset", "tiny", "--no-progress",
                        "--out", str(run)], check=True, cwd=ROOT)  # fmt: skip
    from ulee_core import pipeline

    built = pipeline.build_notebook("inspect_run", SCRATCH)
    import papermill as pm

    target = SCRATCH / "inspect_run_tiny.ipynb"
    # absolute paths: the lab starts the notebook's kernel in the notebook's own folder
    params = dict(run_dir=str(run), episodes=2, calibration_rounds=1, curriculum_envs=1,
                  animation=str(SCRATCH / "inspect_lifetime.gif"))  # fmt: skip
    pm.execute_notebook(built, target, parameters=params, prepare_only=True, kernel_name=pipeline.KERNEL)
    return target


GIF_IMG = '.jp-RenderedImage img[src^="data:image/gif"]'
SHELL = "!!window.jupyterapp && !!document.querySelector('#jp-main-dock-panel')"
SHELL += " && !!document.querySelector('.jp-DirListing-content li')"


def open_js(path: str) -> str:
    """Open a notebook by path in a tab of its own, wait for its kernel, make it current; returns its path."""
    return f"""(async () => {{
      const app = window.jupyterapp;
      const w = await app.commands.execute('docmanager:open', {{path: {json.dumps(path)}}});
      window.__labcheck = Object.assign(window.__labcheck || {{}}, {{[{json.dumps(path)}]: w}});
      await w.context.ready;
      await w.sessionContext.ready;
      app.shell.activateById(w.id);
      return app.shell.currentWidget.context.path;
    }})()"""


def state_js(path: str) -> str:
    """The notebook opened from `path` (open_js): outputs, GIF and error outputs, every code cell run, idle."""
    return f"""(() => {{
      const w = (window.__labcheck || {{}})[{json.dumps(path)}];
      if (!w) return null;
      const cells = w.content.widgets.filter(c => c.model.type === 'code');
      const outs = cells.flatMap(c => c.model.outputs.toJSON());
      return {{
        outputs: outs.length,
        gifs: outs.filter(o => o.data && o.data['image/gif']).length,
        pngs: outs.filter(o => o.data && o.data['image/png']).length,
        errors: outs.filter(o => o.output_type === 'error').length,
        ran: cells.every(c => c.model.executionCount !== null),
        idle: w.sessionContext.session?.kernel?.status === 'idle',
        shown_gifs: document.querySelectorAll('{GIF_IMG}').length,
      }};
    }})()"""


def run_all_js(path: str) -> str:
    """Run every cell of the current tab, only if it is `path` (never another notebook); returns at once."""
    return f"""(() => {{
      const app = window.jupyterapp, w = app.shell.currentWidget;
      if (!w || !w.context || w.context.path !== {json.dumps(path)}) return 'not current: ' + (w?.context?.path);
      app.commands.execute('notebook:run-all-cells');
      return 'started';
    }})()"""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--out",
        default="runs/lab_check",
        help="folder for the screenshots (git-ignored by default; results/bench/lab_check renews the committed ones)",
    )
    ap.add_argument("--record", default="results/records/cpu/evaluate-random-seed0.ipynb", help="record to open")
    ap.add_argument("--timeout", type=float, default=900, help="seconds the inspect notebook may run")
    args = ap.parse_args(argv)
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if not chromium:
        print("error: no chromium on PATH (Debian: apt-get install chromium)", file=sys.stderr)
        return 2
    out = (ROOT / args.out).resolve()  # an absolute --out (outside the repository) stays as given
    out.mkdir(parents=True, exist_ok=True)
    log = lambda msg: print(msg, flush=True)
    notebook = prepare_inspect_notebook(log)

    # the record is opened from a copy in the scratch folder: a lab saves what it opens (and jupytext pairs a
    # .py beside it), and nothing here may touch results/
    copy = SCRATCH / "record" / Path(args.record).name
    copy.parent.mkdir(parents=True, exist_ok=True)
    shutil.copy2(ROOT / args.record, copy)

    token, port = secrets.token_hex(16), free_port()
    workspaces = Path(tempfile.mkdtemp(prefix="lab-check-workspaces-"))  # no tabs of an earlier session
    lab = subprocess.Popen(
        [PY, "-m", "jupyter", "lab", "--no-browser", f"--port={port}", f"--IdentityProvider.token={token}",
         f"--ServerApp.root_dir={ROOT}", "--LabApp.expose_app_in_browser=True", "--allow-root",
         f"--LabApp.workspaces_dir={workspaces}", "--LabApp.check_for_updates_class="
         "jupyterlab.NeverCheckForUpdate"],
        cwd=ROOT, stdout=open(SCRATCH / "lab.log", "w"), stderr=subprocess.STDOUT,
    )  # fmt: skip
    profile = Path(tempfile.mkdtemp(prefix="lab-check-chromium-"))
    results = []
    try:
        base = f"http://127.0.0.1:{port}"
        wait_http(f"{base}/api?token={token}", 120)
        browser = Browser(chromium, profile)
        t0 = time.time()

        browser.goto(f"{base}/lab/workspaces/lab-check?reset&token={token}")
        ok = browser.wait_for(SHELL, 120)
        browser.wait_for("document.querySelectorAll('.jp-DirListing-content li').length > 3", 30)
        time.sleep(2)  # let the listing paint
        browser.screenshot(out / "lab.png")
        results.append(("the lab loads (shell and file browser)", bool(ok), f"{time.time() - t0:.0f}s"))

        rec = str(copy.relative_to(ROOT))
        browser.js(open_js(rec))
        st = browser.wait_for(f"(s => s && s.outputs > 0 && s)({state_js(rec)})", 120)
        browser.js("document.querySelector('.jp-OutputArea-output img')?.scrollIntoView({block: 'center'})")
        time.sleep(2)
        browser.screenshot(out / "record.png")
        n = st["outputs"] if st else 0
        results.append((f"the record {args.record} opens with its outputs", n > 0, f"{n} outputs"))

        rel = str(notebook.relative_to(ROOT))
        opened = browser.js(open_js(rel))
        t1 = time.time()
        started = browser.js(run_all_js(rel)) if opened == rel else f"not opened ({opened})"
        st = browser.wait_for(f"(s => s && s.ran && s.idle && s)({state_js(rel)})", args.timeout, every=3)
        st = st or browser.js(state_js(rel)) or {}
        browser.screenshot(out / "inspect_run.png")
        browser.js(f"document.querySelector('{GIF_IMG}')?.scrollIntoView({{block: 'center'}})")
        time.sleep(1)
        browser.screenshot(out / "inspect_gif.png")
        ok = started == "started" and st.get("ran") and st.get("shown_gifs", 0) >= 1 and st.get("errors", 1) == 0
        if st.get("errors"):  # say what failed
            errs = browser.js(
                f"(() => {{ const w = window.__labcheck[{json.dumps(rel)}]; return w.content.widgets.flatMap("
                "c => c.model.type === 'code' ? c.model.outputs.toJSON() : []).filter(o => o.output_type === 'error')"
                ".map(o => o.ename + ': ' + o.evalue); })()"
            )
            print("error outputs:", errs)
        results.append(
            (
                "inspect_run runs at the tiny preset in the lab and shows its animation",
                bool(ok),
                f"{started}; {time.time() - t1:.0f}s; {st}",
            )
        )
        browser.close()
    finally:
        lab.terminate()
        lab.wait(20)
        shutil.rmtree(profile, ignore_errors=True)
        shutil.rmtree(workspaces, ignore_errors=True)
    for what, ok, detail in results:
        print(f"{'PASS' if ok else 'FAIL'}  {what} ({detail})")
    shown = out.resolve().relative_to(ROOT) if out.resolve().is_relative_to(ROOT) else out.resolve()
    print(f"screenshots: {shown}/{{lab,record,inspect_run,inspect_gif}}.png")
    return 0 if all(ok for _, ok, _ in results) else 1


if __name__ == "__main__":
    os.environ.setdefault("PYTHONHASHSEED", "0")
    sys.exit(main())
