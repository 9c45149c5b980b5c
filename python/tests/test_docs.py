"""The Python and Dask examples of README.md and docs/ run as written.

Every ```python block (unless preceded by `<!-- docs-test: skip (REASON) -->`) and every
```sh block marked `<!-- docs-test: python (...) -->` runs in a sandbox laid out like the
repository's root (tests/data linked in; the binary at target/release/pointsieve and as
`pointsieve` on PATH; the installed package's scripts on PATH), one sandbox per page, in
order. tests/docs.rs runs the other sh blocks.

The binary: POINTSIEVE_BIN, else target/debug/pointsieve (what `cargo test` builds).
Run: python -m pytest python/tests/test_docs.py
"""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
BIN = os.environ.get("POINTSIEVE_BIN") or str(ROOT / "target" / "debug" / "pointsieve")
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
FENCE = re.compile(r"^\s*```(\S*)\s*$")
MARKER = re.compile(r"^\s*<!-- docs-test:(.*)-->\s*$")


def blocks(text):
    """(lang, marker, body, line) of each fenced block."""
    out, marker, cur = [], None, None
    for i, line in enumerate(text.splitlines(), 1):
        if cur is not None:
            if line.strip().startswith("```"):
                out.append(tuple(cur))
                cur = None
            else:
                cur[2] += line + "\n"
            continue
        m = FENCE.match(line)
        if m:
            cur = [m.group(1), marker, "", i]
            marker = None
        elif MARKER.match(line):
            marker = MARKER.match(line).group(1).strip()
        elif line.strip():
            marker = None
    return out


def examples():
    for page in PAGES:
        for lang, marker, body, line in blocks(page.read_text()):
            if lang == "python" and marker is None:
                yield page, line, "python", body
            elif lang == "sh" and marker is not None and marker.startswith("python"):
                yield page, line, "sh", body


def sandbox(tmp_path):
    for sub in ("tests", "target/release", "bin"):
        (tmp_path / sub).mkdir(parents=True, exist_ok=True)
    (tmp_path / "tests" / "data").symlink_to(ROOT / "tests" / "data")
    (tmp_path / "target" / "release" / "pointsieve").symlink_to(BIN)
    (tmp_path / "bin" / "pointsieve").symlink_to(BIN)
    env = dict(os.environ)
    env["PATH"] = f"{tmp_path / 'bin'}:{Path(sys.executable).parent}:{env.get('PATH', '')}"
    return env


def test_there_are_examples():
    kinds = {kind for _, _, kind, _ in examples()}
    assert kinds == {"python", "sh"}, kinds


@pytest.mark.parametrize("page", sorted({p for p, _, _, _ in examples()}), ids=lambda p: p.name)
def test_page_examples_run(page, tmp_path):
    env = sandbox(tmp_path)
    for p, line, kind, body in examples():
        if p != page:
            continue
        cmd = [sys.executable, "-c", body] if kind == "python" else ["bash", "-euo", "pipefail", "-c", body]
        r = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, f"{page.name}:{line}: {r.stderr}\n{r.stdout}"
