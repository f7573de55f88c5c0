"""Every ```python block of README.md runs, in order, in one fresh interpreter (as a reader
pasting them into one interpreter would). A block that needs a GPU is marked by the line
`<!-- no-test -->` just before its fence and skipped; nothing else is.

The blocks run in an empty directory holding `runs/cpu`, the run directory that `make train`
writes and snippets may load: here a copy of the shipped model stands in for it (the snippets
are checked for running, not for a model's accuracy)."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

from vsm_jax.training.checkpoint import PRETRAINED

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
OPEN = re.compile(r"^(\s*)```\s*(python|py|python3)\s*$")
SKIP = "<!-- no-test -->"


def python_blocks(text: str) -> list[tuple[int, str, bool]]:
    """(line number of the first code line, code, skipped) of each fenced python block."""
    lines = text.splitlines()
    out, i = [], 0
    while i < len(lines):
        m = OPEN.match(lines[i])
        if not m:
            i += 1
            continue
        indent, j = m.group(1), i + 1
        while j < len(lines) and lines[j].strip() != "```":
            j += 1
        if j == len(lines):
            raise ValueError(f"README line {i + 1}: a ```python block is never closed")
        prev = next((ln for ln in reversed(lines[:i]) if ln.strip()), "")
        code = "\n".join(
            ln[len(indent) :] if ln.startswith(indent) else ln for ln in lines[i + 1 : j]
        )
        out.append((i + 2, textwrap.dedent(code), SKIP in prev))
        i = j + 1
    return out


def run_blocks(blocks, cwd: Path, name: str = "README.md", timeout: int = 600):
    """Runs the blocks in order in one interpreter; (returncode, stdout, stderr). A failing
    block's traceback names it as `<name>:<line>`."""
    script = ["import sys", "ns = {'__name__': '__main__'}"]
    for line, code, skip in blocks:
        if skip:
            continue
        script.append(f"print('--- block at {name}:{line}', flush=True)")
        script.append(f"exec(compile({code!r}, {f'{name}:{line}'!r}, 'exec'), ns)")
    env = dict(os.environ, JAX_PLATFORMS="cpu", MUJOCO_GL="egl", PYTHONPATH=str(ROOT))
    r = subprocess.run(
        [sys.executable, "-c", "\n".join(script)],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    return r.returncode, r.stdout, r.stderr


def test_extraction_and_runner_can_fail(tmp_path):
    md = textwrap.dedent("""\
        text
        ```python
        x = 1
        ```
        ```bash
        make train
        ```
        <!-- no-test -->

        ```py
        import gpu_only
        ```
          ```python
          y = x + 1
          print("y is", y)
          ```
        ```python
        raise ValueError("boom")
        ```
        """)
    blocks = python_blocks(md)
    assert [(b[0], b[2]) for b in blocks] == [(3, False), (11, True), (14, False), (18, False)]
    assert blocks[2][1] == 'y = x + 1\nprint("y is", y)'
    rc, so, se = run_blocks(blocks[:3], tmp_path, "planted.md")
    assert rc == 0 and "y is 2" in so, se  # state carries over; the skipped block never ran
    rc, so, se = run_blocks(blocks, tmp_path, "planted.md")
    assert rc != 0 and 'File "planted.md:18"' in se and "boom" in se


def test_readme_python_blocks_run(tmp_path):
    blocks = python_blocks(README.read_text())
    assert [b for b in blocks if not b[2]], "README.md has no python block to run"
    shutil.copytree(PRETRAINED / "widowx200", tmp_path / "runs" / "cpu")
    rc, so, se = run_blocks(blocks, tmp_path)
    last = [ln for ln in so.splitlines() if ln.startswith("--- block at")]
    assert rc == 0, f"{last[-1] if last else 'the set-up'} failed:\n{se[-3000:]}"
