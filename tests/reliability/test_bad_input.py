"""Bad files and flags (issue 5, item 2), table-driven, on the real command line (``python -m
gcs``, which is ``swarmtrack``): malformed YAML, wrong types, missing keys, impossible values,
duplicate sysids, ports in use and unresolvable hosts, for ``mission run``, ``sim``, ``agent``,
``relay``, ``sitl vehicle`` (and ``sitl target``, ``logger``).  Each must print one line naming
what is wrong, exit with status 2, print no traceback, and leave no process behind (for
``mission run``: start none, and create no run folder).

A port in use is held by a link of our own (``vehicle_agent.links.open_link``), as another
swarmtrack process would hold it; hosts under ``.invalid`` fail at name resolution, locally.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from gcs.ports import free_udp_ports
from tests.processes import REPO, write_team_mission
from vehicle_agent.links import open_link

UNRESOLVABLE = "no.such.host.invalid"

#: name -> (mission file text, what the error names)
BAD_FILES = {
    "malformed-yaml": ("control: {law: beacon\nvehicles: [\n", "not valid YAML: line"),
    "wrong-type": ("duration_s: long\nvehicles: {initial: {random: {count: 3}}}\ncontrol: {law: beacon}\n",
                   "duration_s: must be a number, got 'long'"),
    "missing-key": ("vehicles: {initial: {random: {count: 3}}}\n", "control: is required"),
    "negative-delay": ("vehicles: {initial: {random: {count: 3}}}\ncontrol: {law: beacon}\ncomms: {delay_s: -0.5}\n",
                       "comms.delay_s: must be >= 0, got -0.5"),
    "period-0-with-delay": ("vehicles: {initial: {random: {count: 3}}}\ncontrol: {law: beacon}\n"
                            "comms: {period_s: 0, delay_s: 0.5}\n", "comms.period_s: is 0 (continuous)"),
    "klein-with-2": ("vehicles: {initial: {random: {count: 2}}}\ncontrol: {law: klein}\n",
                     "klein's spacing law (28) needs exactly 3 vehicles, the mission has 2"),
    "no-such-file": (None, "no such file"),
}


def _command(kind: str, mission: str, out: Path, ports: list[int]) -> list[str]:
    """The command line of ``kind`` flying ``mission``, on free ports."""
    return {
        "mission run": ["mission", "run", mission, "--out", str(out), "-q"],
        "sim": ["sim", mission],
        "agent": ["agent", "--sysid", "1", "--mission", mission, "--autopilot", f"udpin:127.0.0.1:{ports[0]}",
                  "--swarm", "udpout:127.0.0.1:9", "--target", f"udpin:127.0.0.1:{ports[1]}"],
        "relay": ["relay", "--mission", mission, "--listen", f"udpin:127.0.0.1:{ports[0]}"],
        "sitl vehicle": ["sitl", "vehicle", "--mission", mission, "--vehicle", "1", "--out", "udpout:127.0.0.1:9"],
    }[kind]


COMMANDS = ("mission run", "sim", "agent", "relay", "sitl vehicle")
BUSY = "{busy}"  # in a flag: the port held by the test

#: (command, flags replacing or added to its defaults, what the error names); GOOD is a valid
#: three-vehicle mission, MANY one of 200 vehicles.
FLAG_CASES = [
    ("mission run", ["mission", "run", "{many}", "--out", "{out}", "-q"], "at most 199 vehicles"),
    ("mission run", ["mission", "run", "{good}", "--out", "{good}", "-q"], "exists and is not a folder"),
    ("mission run", ["mission", "run", "{good}", "--speedup", "0", "-q"], "--speedup: expected a positive number"),
    ("mission run", ["mission", "run", "{good}", "--restart-after-s", "-1", "-q"], "expected a number >= 0"),
    ("agent", ["--sysid", "4"], "has 3 vehicles, got sysid 4"),
    ("agent", ["--autopilot", f"udpin:127.0.0.1:{BUSY}"], "Address already in use"),
    ("agent", ["--target", f"udpin:127.0.0.1:{BUSY}"], "Address already in use"),
    ("agent", ["--swarm", f"udpout:{UNRESOLVABLE}:14600"], f"cannot resolve host '{UNRESOLVABLE}'"),
    ("agent", ["--autopilot", f"tcp:{UNRESOLVABLE}:5760"], f"cannot resolve '{UNRESOLVABLE}'"),
    ("agent", ["--silence-timeout-s", "0"], "--silence-timeout-s: expected a positive number"),
    ("agent", ["--autopilot-timeout-s", "-3"], "--autopilot-timeout-s: expected a positive number"),
    ("relay", ["--listen", f"udpin:127.0.0.1:{BUSY}"], "Address already in use"),
    ("relay", ["--tap", f"udpout:{UNRESOLVABLE}:14700"], f"cannot resolve host '{UNRESOLVABLE}'"),
    ("relay", ["--delay-s", "-1"], "--delay-s: expected a number >= 0"),
    ("relay", ["--loss", "1"], "--loss: expected a probability in [0, 1)"),
    ("sitl vehicle", ["--vehicle", "2", "--sysid", "1"], "vehicle 2 of"),
    ("sitl vehicle", ["--out", f"udpin:127.0.0.1:{BUSY}"], "Address already in use"),
    ("sitl vehicle", ["--out", f"udpout:{UNRESOLVABLE}:14550"], f"cannot resolve host '{UNRESOLVABLE}'"),
    ("sitl vehicle", ["--setpoint-timeout-s", "0"], "--setpoint-timeout-s: expected a positive number"),
    ("sitl target", ["sitl", "target", "--mission", "{good}", "--sysid", "2", "--out", "udpout:127.0.0.1:9"],
     "2 is a vehicle's sysid"),
    ("logger", ["logger", "--mission", "{good}", "--listen", f"udpin:127.0.0.1:{BUSY}", "--out", "{out}"],
     "Address already in use"),
]


def _with_flags(argv: list[str], flags: list[str]) -> list[str]:
    """``argv`` with each ``--flag value`` pair of ``flags`` replacing its own (or added)."""
    argv = list(argv)
    for flag, value in zip(flags[::2], flags[1::2]):
        if flag in argv:
            argv[argv.index(flag) + 1] = value
        else:
            argv += [flag, value]
    return argv


def _processes_mentioning(text: str) -> list[int]:
    """Pids of live processes whose command line mentions ``text``."""
    pids = []
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                if text in (proc / "cmdline").read_bytes().decode(errors="replace"):
                    pids.append(int(proc.name))
            except OSError:
                pass
    return pids


def _run_and_check(argv: list[str], expected: str, tmp_path: Path) -> str:
    """Run ``python -m gcs ARGV``; assert one stderr line naming ``expected``, status 2, no
    traceback, nothing on stdout and no process left mentioning the test's folder."""
    done = subprocess.run([sys.executable, "-m", "gcs", *argv], cwd=REPO, capture_output=True, text=True, timeout=60)
    err = done.stderr
    assert done.returncode == 2, (argv, done.returncode, err)
    assert len(err.splitlines()) == 1 and err.endswith("\n"), err
    assert "error: " in err and expected in err and "Traceback" not in err, err
    assert done.stdout == ""
    assert not _processes_mentioning(str(tmp_path)), "a process was left running"
    return err.strip()


@pytest.mark.parametrize("command", COMMANDS)
@pytest.mark.parametrize("bad", list(BAD_FILES))
def test_a_bad_mission_file_is_one_line_status_2_and_starts_nothing(bad, command, tmp_path):
    text, expected = BAD_FILES[bad]
    mission = tmp_path / f"{bad}.yaml"
    if text is not None:
        mission.write_text(text)
    out = tmp_path / "run"
    line = _run_and_check(_command(command, str(mission), out, free_udp_ports(2)), expected, tmp_path)
    assert str(mission) in line  # it names the file
    assert not out.exists()  # mission run: not even a run folder


@pytest.mark.parametrize("command, flags, expected", FLAG_CASES,
                         ids=[f"{c}:{' '.join(f)[:40]}" for c, f, _ in FLAG_CASES])
def test_a_bad_flag_is_one_line_status_2_and_starts_nothing(command, flags, expected, tmp_path):
    good = write_team_mission(tmp_path / "good.yaml", 10.0)
    many = tmp_path / "many.yaml"
    many.write_text("vehicles: {initial: {random: {count: 200}}}\ncontrol: {law: beacon}\nduration_s: 5\n")
    out = tmp_path / "run"
    (busy_port,) = free_udp_ports(1)
    holder = open_link(f"udpin:127.0.0.1:{busy_port}")  # another process's link on that port
    try:
        names = {"good": str(good), "many": str(many), "out": str(out), "busy": str(busy_port)}
        flags = [flag.format(**names) for flag in flags]
        if command in COMMANDS and flags[0].startswith("--"):
            argv = _with_flags(_command(command, str(good), out, free_udp_ports(2)), flags)
        else:
            argv = flags
        _run_and_check(argv, expected, tmp_path)
    finally:
        holder.close()
    if command == "mission run":
        assert not out.exists()
