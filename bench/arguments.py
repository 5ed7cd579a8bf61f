"""Command-line values shared by the benchmarks (the programs' own, ``vehicle_agent.arguments``)."""

from __future__ import annotations

from vehicle_agent.arguments import comma_separated  # noqa: F401 (the benchmarks import it from here)
