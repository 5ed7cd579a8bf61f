"""docs/deploy.md keeps its promise: every shell block is run by a test, which runs its text, or
says why it is not run here."""

from __future__ import annotations

import re

from tests.deploy.guide import shell_blocks
from tests.processes import REPO

def test_every_shell_block_is_run_by_a_test_or_says_why_not():
    blocks = shell_blocks()
    assert len(blocks) >= 10
    problems = []
    for block in blocks:
        where = f"docs/deploy.md line {block.line}"
        if block.note.startswith("Not run here: "):
            if block.block_id is not None:
                problems.append(f"{where}: block {block.block_id!r} has an id but is not run")
            continue
        tests = re.findall(r"`(tests/deploy/\w+\.py)`", block.note)
        if not block.note.startswith("Run by `tests/deploy/") or not tests:
            problems.append(f"{where}: neither 'Run by `tests/deploy/...`' nor 'Not run here: ...' after it: "
                            f"{block.note!r}")
        elif block.block_id is None:
            problems.append(f"{where}: a block a test runs needs '<!-- block: ID -->' on the line before it")
        elif not any(f'"{block.block_id}"' in (REPO / test).read_text() for test in tests):
            problems.append(f"{where}: none of {tests} runs block {block.block_id!r}")
    assert not problems, "\n".join(problems)
