"""The tree passes the linter configured in pyproject.toml (``[tool.ruff]``): rules that catch
real defects (undefined names, unused imports, closures over loop variables, blind
``pytest.raises(Exception)``), run as CI runs it, with the locked ruff."""

from __future__ import annotations

import subprocess
import sys

from tests.processes import REPO


def test_the_tree_passes_ruff_with_the_project_rules():
    result = subprocess.run([sys.executable, "-m", "ruff", "check", "--no-cache", "--output-format", "concise", "."],
                            cwd=REPO, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, f"ruff found defects (fix them, do not silence them):\n{result.stdout}{result.stderr}"
