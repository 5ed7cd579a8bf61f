"""What the deployment tests read from the repository: the shell blocks of the guide
(docs/deploy.md), the systemd unit and its settings file (deploy/), and how systemd would read
and run them.

Each shell block of the guide is a fenced ``sh`` block followed by a paragraph that says which test
runs it ("Run by `tests/deploy/...`") or why it is not run here ("Not run here: ...").  A block
that a test runs carries an id on the line before it (``<!-- block: ID -->``) and the test runs
its text, as written, through ``bash -eu`` (:func:`run_block`), with only the board's paths
(``/opt/swarmtrack``, ``/etc/swarmtrack`` ...) moved into the test's folders.

The unit is read the way systemd reads it (systemd.syntax(7), systemd.service(5)): sections,
``Key=value`` lines, a backslash at the end of a line continues it; ``ExecStart`` expands the
specifiers ``%i`` (the instance) and ``%t`` (the runtime directory, ``/run`` for a system unit),
then ``${NAME}`` (one word) and ``$NAME`` as a word of its own (split at whitespace into zero or
more words) from the ``EnvironmentFile``.  Only those forms appear in the unit
(:func:`exec_start` refuses any other), so this small reading of systemd's rules is enough.
"""

from __future__ import annotations

import os
import re
import shlex
import signal
import subprocess
from dataclasses import dataclass
from pathlib import Path

from tests.processes import REPO

GUIDE = REPO / "docs" / "deploy.md"
UNIT = REPO / "deploy" / "swarmtrack-agent@.service"
SETTINGS = REPO / "deploy" / "vehicle.env"
#: Where the guide installs things on a board; the tests move each into a folder of their own.
BOARD_VENV = "/opt/swarmtrack"
BOARD_ETC = "/etc/swarmtrack"
#: systemd's default PATH for a service (systemd.exec(5), "Environment variables in spawned processes").
SERVICE_PATH = "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin"

_FENCE = re.compile(r"^```(?P<lang>[\w-]*)\n(?P<body>.*?)^```$", re.S | re.M)
_BLOCK_ID = re.compile(r"<!-- block: (?P<id>[\w-]+) -->\s*$")


@dataclass(frozen=True)
class ShellBlock:
    """One fenced ``sh`` block of the guide: its id (None without one), its text, and the
    paragraph after it, on one line (the note saying who runs it)."""

    block_id: str | None
    body: str
    note: str
    line: int


def shell_blocks(text: str | None = None) -> list[ShellBlock]:
    """Every fenced ``sh`` block of the guide, in order."""
    text = GUIDE.read_text(encoding="utf-8") if text is None else text
    blocks = []
    for fence in _FENCE.finditer(text):
        if fence["lang"] != "sh":
            continue
        before = text[:fence.start()].rstrip("\n").rsplit("\n", 1)[-1]
        found = _BLOCK_ID.search(before)
        paragraph = text[fence.end():].lstrip("\n").split("\n\n", 1)[0]
        blocks.append(ShellBlock(found["id"] if found else None, fence["body"], " ".join(paragraph.split()),
                                 text.count("\n", 0, fence.start()) + 1))
    return blocks


def guide_block(block_id: str) -> str:
    """The text of the guide's block ``block_id``."""
    found = [block.body for block in shell_blocks() if block.block_id == block_id]
    assert len(found) == 1, f"docs/deploy.md has {len(found)} blocks with id {block_id!r}"
    return found[0]


def _script_and_environment(block_id: str, replace: dict[str, str] | None, path_first: str | None):
    script = guide_block(block_id)
    for old, new in (replace or {}).items():
        assert old in script, f"block {block_id!r} no longer says {old!r}"
        script = script.replace(old, new)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
    env["PATH"] = ":".join(p for p in (path_first, "/usr/local/bin", "/usr/bin", "/bin") if p)
    return script, env


def run_block(block_id: str, cwd: Path, replace: dict[str, str] | None = None, path_first: str | None = None,
              timeout_s: float = 300.0) -> subprocess.CompletedProcess:
    """Run the guide's block ``block_id`` as written, through ``bash -eu`` in ``cwd``, with each
    key of ``replace`` (a path on the board) replaced by its value (each must occur in the block,
    so that a stale replacement fails), without PYTHONPATH or a virtualenv in the environment,
    and ``path_first`` (the folder whose ``python3`` the block should run) first on PATH."""
    script, env = _script_and_environment(block_id, replace, path_first)
    done = subprocess.run(["bash", "-euc", script], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=timeout_s)
    assert done.returncode == 0, f"block {block_id!r} exited {done.returncode}:\n{done.stdout}\n{done.stderr}"
    return done


def start_block(block_id: str, cwd: Path, log: Path, replace: dict[str, str] | None = None,
                path_first: str | None = None) -> subprocess.Popen:
    """:func:`run_block` for a block that runs until stopped (a router): started in a session of
    its own, stdout and stderr into ``log``; stop it with :func:`stop_block`."""
    script, env = _script_and_environment(block_id, replace, path_first)
    with open(log, "w", encoding="utf-8") as out:
        return subprocess.Popen(["bash", "-euc", script], cwd=cwd, env=env, stdout=out, stderr=subprocess.STDOUT,
                                start_new_session=True)


def stop_block(process: subprocess.Popen, grace_s: float = 5.0) -> None:
    """SIGTERM to the block's whole process group, then SIGKILL to what is left of it after
    ``grace_s``; safe to call twice."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(process.pid, sig)
        except ProcessLookupError:
            break
        try:
            process.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            pass
    process.wait(timeout=grace_s)


# ------------------------------------------------------------------------------- the unit

@dataclass
class Unit:
    """A unit file as systemd parses it: ``sections[section][key]`` lists the values in order."""

    path: Path
    sections: dict[str, dict[str, list[str]]]

    @classmethod
    def read(cls, path: Path = UNIT) -> "Unit":
        sections: dict[str, dict[str, list[str]]] = {}
        current = None
        logical = ""
        for raw in path.read_text(encoding="utf-8").splitlines():
            line = logical + raw.strip() if logical else raw.strip()
            if line.endswith("\\"):
                logical = line[:-1] + " "
                continue
            logical = ""
            if not line or line[0] in "#;":
                continue
            if line.startswith("["):
                current = sections.setdefault(line.strip("[]"), {})
                continue
            key, _, value = line.partition("=")
            assert current is not None and _, f"{path}: not a Key=value line in a section: {line!r}"
            current.setdefault(key.strip(), []).append(value.strip())
        return cls(path, sections)

    def get(self, section: str, key: str) -> str:
        """The value in force (the last one)."""
        return self.sections[section][key][-1]

    def has(self, section: str, key: str) -> bool:
        return key in self.sections.get(section, {})

    def exec_start(self, environment: dict[str, str], instance: str, runtime_root: str = "/run") -> list[str]:
        """``ExecStart`` as the argv systemd would exec for ``swarmtrack-agent@INSTANCE``, with
        the variables of ``environment`` (the EnvironmentFile's) and ``%t`` = ``runtime_root``."""
        line = self.get("Service", "ExecStart")
        assert not set(line) & set("\"'\\;"), f"ExecStart uses quoting or ';' that exec_start does not read: {line}"
        specifiers = set(re.findall(r"%.", line))
        assert specifiers <= {"%i", "%t"}, f"ExecStart uses specifiers exec_start does not expand: {specifiers}"
        line = line.replace("%i", instance).replace("%t", runtime_root)
        argv: list[str] = []
        for word in shlex.split(line):
            whole = re.fullmatch(r"\$(\w+)", word)
            if whole:
                argv.extend(environment.get(whole[1], "").split())
                continue
            rest = re.sub(r"\$\{\w+\}", "", word)
            assert "$" not in rest, f"ExecStart word {word!r}: only ${{NAME}} or a lone $NAME are expanded"
            argv.append(re.sub(r"\$\{(\w+)\}", lambda m: environment.get(m[1], ""), word))
        return argv

    def variables(self) -> set[str]:
        """The names ExecStart takes from the environment."""
        return set(re.findall(r"\$\{?(\w+)\}?", self.get("Service", "ExecStart")))

    def restarts_after(self, returncode: int) -> bool:
        """Whether systemd would start the service again after its main process ended so
        (``returncode`` as Popen gives it: negative for a signal).  ``Restart=on-failure``
        restarts after a non-zero exit status, and after a signal other than SIGHUP, SIGINT,
        SIGTERM and SIGPIPE (the "clean" ones); ``RestartPreventExitStatus=`` lists statuses
        and signals that never restart (systemd.service(5))."""
        assert self.get("Service", "Restart") == "on-failure", "restarts_after reads Restart=on-failure only"
        prevent = " ".join(self.sections["Service"].get("RestartPreventExitStatus", [])).split()
        if returncode < 0:
            name = signal.Signals(-returncode).name
            if name in prevent or name[3:] in prevent:
                return False
            return name not in ("SIGHUP", "SIGINT", "SIGTERM", "SIGPIPE")
        return returncode != 0 and str(returncode) not in prevent


def read_environment_file(path: Path) -> dict[str, str]:
    """A systemd EnvironmentFile (systemd.exec(5)): ``NAME=value`` lines; ``#`` and ``;`` lines
    are comments; a value in matching quotes loses them."""
    values = {}
    for raw in path.read_text(encoding="utf-8").splitlines():
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        name, sep, value = line.partition("=")
        assert sep and re.fullmatch(r"[A-Za-z_]\w*", name.strip()), f"{path}: not NAME=value: {raw!r}"
        value = value.strip()
        if len(value) >= 2 and value[0] == value[-1] and value[0] in "\"'":
            value = value[1:-1]
        values[name.strip()] = value
    return values


def write_settings(path: Path, values: dict[str, str], template: Path = SETTINGS) -> None:
    """The shipped settings file with the value of each name in ``values`` replaced (each name
    must be in the template)."""
    lines = template.read_text(encoding="utf-8").splitlines()
    missing = set(values)
    for k, line in enumerate(lines):
        name = line.partition("=")[0]
        if not line.startswith("#") and name in values:
            lines[k] = f"{name}={values[name]}"
            missing.discard(name)
    assert not missing, f"{template} has no {sorted(missing)}"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
