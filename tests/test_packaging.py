"""A non-editable install (``pip install .``, as on a companion computer) ships every package of
the tree: ``[tool.setuptools] packages`` in pyproject.toml lists them by hand, so a new
sub-package left out of it is missing there (vehicle_agent.links once was) while the editable
install that the suite runs from still finds it."""

from __future__ import annotations

import tomllib

from tests.processes import REPO


def test_pyproject_lists_every_package_of_the_tree():
    listed = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    on_disk = {".".join(init.parent.relative_to(REPO).parts)
               for top in ("vehicle_agent", "sitl", "gcs") for init in (REPO / top).rglob("__init__.py")}
    assert listed == on_disk, f"missing from pyproject.toml: {sorted(on_disk - listed)}; not packages: {sorted(listed - on_disk)}"
