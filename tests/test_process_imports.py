"""The flight-side processes (agent, SITL vehicle, target emulator, relay) load only what they
need: rerun belongs to the logger, matplotlib to the figures, dask to sweeps, tqdm to the
runner's progress bar.  Each would cost every one of the N agents and N vehicles of a mission
start-up time and memory (issue 6, item 1).

Each program really runs, for half a second of mission time on free loopback ports (so lazy
imports on its run path count too), in a fresh interpreter that writes ``sys.modules`` at exit.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest

from tests.processes import REPO, write_team_mission

#: Top-level packages no flight-side process may load.
FORBIDDEN = ("rerun", "rerun_bindings", "matplotlib", "dask", "distributed", "tqdm", "pandas", "pyarrow", "gcs")


#: Writes the loaded top-level module names to argv[1] at exit, then runs ``-m argv[2]`` with the rest.
RUNNER = """
import atexit, json, runpy, sys
out, module = sys.argv[1], sys.argv[2]
atexit.register(lambda: open(out, "w").write(json.dumps(sorted({m.split(".")[0] for m in sys.modules}))))
sys.argv = [module, *sys.argv[3:]]
runpy.run_module(module, run_name="__main__", alter_sys=True)
"""


def _programs(mission: str, port: int) -> dict[str, list[str]]:
    """Each flight-side program's module and flags, on ports from ``port`` up."""
    clock = ["--epoch", repr(time.time()), "--duration-s", "0.5"]
    return {
        "agent": ["vehicle_agent", "--sysid", "1", "--mission", mission, "--autopilot", f"udpin:127.0.0.1:{port}",
                  "--swarm", f"udpout:127.0.0.1:{port + 1}", "--target", f"udpin:127.0.0.1:{port + 2}",
                  "--log", f"udpout:127.0.0.1:{port + 3}", *clock],
        "vehicle": ["sitl", "vehicle", "--mission", mission, "--vehicle", "1", "--out", f"udpout:127.0.0.1:{port}",
                    *clock],
        "target": ["sitl", "target", "--mission", mission, "--out", f"udpout:127.0.0.1:{port + 2}", *clock],
        "relay": ["sitl.relay_cli", "--mission", mission, "--listen", f"udpin:127.0.0.1:{port + 1}", *clock],
    }


def test_flight_processes_do_not_load_the_ground_station_libraries(tmp_path):
    from gcs.ports import free_udp_ports

    mission = write_team_mission(tmp_path / "m.yaml", 10.0)
    port = free_udp_ports(1)[0]
    runs = {}
    for name, argv in _programs(str(mission), port).items():
        out = tmp_path / f"{name}.json"
        runs[name] = (out, subprocess.Popen([sys.executable, "-c", RUNNER, str(out), *argv], cwd=REPO,
                                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    failures = []
    for name, (out, process) in runs.items():
        try:
            _, stderr = process.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            process.kill()
            _, stderr = process.communicate()
        assert process.returncode == 0, f"{name}: exit {process.returncode}: {stderr[-2000:]}"
        loaded = set(json.loads(out.read_text()))
        assert {"numpy", "pymavlink"} <= loaded, (name, sorted(loaded))  # it did load its own stack
        if bad := sorted(loaded & set(FORBIDDEN)):
            failures.append(f"{name} loaded {bad}")
    assert not failures, "; ".join(failures)


@pytest.mark.parametrize("module", ["vehicle_agent.agent", "sitl.vehicle_process", "sitl.target_emulator", "sitl.relay"])
def test_flight_modules_import_alone_without_them(module):
    """Importing a flight-side module in a fresh interpreter pulls in none of them either."""
    code = f"import sys, {module}; print(' '.join(sorted({{m.split('.')[0] for m in sys.modules}})))"
    loaded = set(subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True,
                                check=True, timeout=60).stdout.split())
    assert not loaded & set(FORBIDDEN), sorted(loaded & set(FORBIDDEN))
