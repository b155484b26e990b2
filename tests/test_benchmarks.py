"""Every script in benchmarks/ runs its whole code path in ``--quick`` mode and prints a table, so a benchmark
that no longer fits the code fails here instead of rotting. Scripts are found by globbing benchmarks/*.py: a
new one is covered without a change here (a new module that is not a script belongs in NOT_SCRIPTS)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# not scripts: the shared harness and env_throughput's baseline env; per_house and failure_modes moved into the
# package (vlndist.eval), with their own tests: left out should a copy of them remain here
NOT_SCRIPTS = {"__init__", "harness", "naive_env", "per_house", "failure_modes"}
SLOW: set[str] = set()  # scripts whose quick run takes over a minute on two cores
# arguments besides --quick: results outside the checkout; the ablations' quick mode trains every variant
# and seed, so one variant here (tests/test_evaluate.py runs its cache and resume)
EXTRA = {"ablations": lambda tmp: ["--results", str(tmp / "ablations"), "--only", "a1_ast_bc", "--seeds", "1"]}
TIMEOUT_S = 300

SCRIPTS = sorted(p.stem for p in (ROOT / "benchmarks").glob("*.py") if p.stem not in NOT_SCRIPTS)
SEPARATOR = re.compile(r"^\|(\s*:?-+:?\s*\|)+\s*$")


def cells(line: str) -> list[str]:
    return [c.strip() for c in line.strip().strip("|").split("|")]


def tables(text: str) -> list[tuple[list[str], list[list[str]]]]:
    """The markdown tables in ``text``: (header cells, rows of cells)."""
    lines = text.splitlines()
    out = []
    for i in range(1, len(lines)):
        if SEPARATOR.match(lines[i].strip()) and lines[i - 1].lstrip().startswith("|"):
            rows = []
            for line in lines[i + 1:]:
                if not line.lstrip().startswith("|"):
                    break
                rows.append(cells(line))
            out.append((cells(lines[i - 1]), rows))
    return out


def test_tables_finds_markdown_tables():
    text = "intro\n| a | b |\n|---|---|\n| 1 | x |\n| 2 | y |\n\nnot | a table\n|---|\n"
    assert tables(text) == [(["a", "b"], [["1", "x"], ["2", "y"]])]
    assert tables("| a |\n| b |\n") == []


def test_every_script_is_covered():
    assert SCRIPTS, "no benchmark scripts found"
    assert set(EXTRA) <= set(SCRIPTS) and SLOW <= set(SCRIPTS)


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n in SLOW else n for n in SCRIPTS])
def test_benchmark_quick(name, tmp_path):
    """``python -m benchmarks.NAME --quick`` exits 0 and prints a table whose rows fit its header, with a number."""
    cmd = [sys.executable, "-m", f"benchmarks.{name}", "--quick", *EXTRA.get(name, lambda tmp: [])(tmp_path)]
    env = {**os.environ, "VLNDIST_RUNS": str(tmp_path / "runs"), "RAY_USAGE_STATS_ENABLED": "0"}
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=TIMEOUT_S)
    assert proc.returncode == 0, f"{' '.join(cmd)}: exit {proc.returncode}\n{proc.stderr[-4000:]}"
    found = [(h, rows) for h, rows in tables(proc.stdout) if rows]
    assert found, f"{name} --quick printed no table:\n{proc.stdout[-3000:]}"
    for header, rows in found:
        for row in rows:
            assert len(row) == len(header), f"{name}: a row of {len(row)} cells under {len(header)} headers: {row}"
    assert any(re.search(r"\d", c) for _, rows in found for row in rows for c in row), \
        f"{name} --quick printed tables without a number:\n{proc.stdout[-3000:]}"
