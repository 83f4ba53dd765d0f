"""The README's quick shell blocks (```bash quick) run as written."""

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def quick_blocks(text: str) -> list[str]:
    return re.findall(r"^```bash quick\n(.*?)^```", text, flags=re.S | re.M)


def test_quick_blocks_are_found_and_only_those():
    text = "```bash quick\necho a\n```\n```bash\nmake reproduce\n```\n```bash quick\necho b\n```\n"
    assert quick_blocks(text) == ["echo a\n", "echo b\n"]


def test_the_readmes_quick_blocks_run_as_written(tmp_path):
    blocks = quick_blocks((ROOT / "README.md").read_text())
    assert blocks, "the README has no ```bash quick block"
    for block in blocks:
        # the same commands, with this interpreter (the project's venv under `make test`) and a scratch folder
        script = block.replace(".venv/bin/python", sys.executable).replace("runs/quick", str(tmp_path))
        done = subprocess.run(["bash", "-eo", "pipefail", "-c", script], cwd=ROOT, capture_output=True, text=True)
        assert done.returncode == 0, f"{block}\n{done.stderr[-3000:]}"
        assert done.stdout.strip()
    # what the tour's block promises to leave behind
    assert (tmp_path / "random.parquet").exists()
    assert (tmp_path / "rl2" / "done.json").exists()
