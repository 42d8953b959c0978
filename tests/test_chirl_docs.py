"""Every code block of docs/chirl.md runs as written (python blocks in one session, then the CLI lines)."""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

import pytest

from chirl.cli import main

DOC = Path(__file__).resolve().parents[1] / "docs" / "chirl.md"
BLOCK = re.compile(r"^```(python|bash)\n(.*?)^```", re.S | re.M)


def blocks() -> list[tuple[str, str]]:
    return [(m.group(1), m.group(2)) for m in BLOCK.finditer(DOC.read_text())]


def test_the_page_has_code_blocks():
    kinds = [k for k, _ in blocks()]
    assert kinds.count("python") >= 6 and "bash" in kinds


@pytest.mark.slow
def test_every_code_block_runs(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    namespace: dict[str, object] = {"__name__": "__docs__"}
    printed: list[str] = []
    for i, (kind, code) in enumerate(blocks()):
        if kind == "python":
            exec(compile(code, f"docs/chirl.md block {i}", "exec"), namespace)  # the docs' own code
            continue
        for line in code.strip().splitlines():
            argv = shlex.split(line)
            assert argv[0] == "chirl", line
            printed.append(capsys.readouterr().out)
            assert main(argv[1:]) == 0, line  # the console script's entry point, in this process
            if "--json" in argv:
                out = json.loads(capsys.readouterr().out)
                assert {"evd", "evd_random", "success_rate", "seconds_per_epoch", "epochs"} <= set(out)
    text = "".join(printed) + capsys.readouterr().out
    assert "64 6" in text and "EVD" in text
