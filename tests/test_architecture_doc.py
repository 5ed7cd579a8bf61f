"""docs/architecture.md names every module of the three packages (issue 20: it once left out
seven), so a new maintainer finds each one there."""

from __future__ import annotations

from tests.processes import REPO


def test_the_architecture_page_names_every_module():
    page = (REPO / "docs" / "architecture.md").read_text(encoding="utf-8")
    modules = sorted(str(path.relative_to(REPO)) for top in ("vehicle_agent", "sitl", "gcs")
                     for path in (REPO / top).rglob("*.py")
                     if path.name != "__init__.py" or path.parent.name == "links")
    missing = [m for m in modules if f"`{m}`" not in page and "/dialect/" not in m]
    assert not missing, f"docs/architecture.md does not name: {missing}"
