"""docs/deploy.md keeps its promise: every shell block is run by a test, which runs its text, or
says why it is not run here; and the two sections that other work writes are left to it."""

from __future__ import annotations

import re

from tests.deploy.guide import GUIDE, shell_blocks
from tests.processes import REPO

#: Sections of the guide that are written with other items of issue 23: only their placeholder.
PLACEHOLDERS = {
    "The swarm link between companions": "(Written with issue 23 item 1: broadcast, multicast and serial-radio swarm links.)",
    "Clocks": "(Written with issue 23 item 3.)",
}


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


def test_the_swarm_link_and_clock_sections_are_left_to_their_items():
    text = GUIDE.read_text(encoding="utf-8")
    sections = dict(re.findall(r"^## ([^\n]+)\n(.*?)(?=^## |\Z)", text, re.S | re.M))
    for title, line in PLACEHOLDERS.items():
        assert sections.get(title, "").strip() == line, f"section {title!r}: {sections.get(title)!r}"
