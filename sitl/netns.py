"""A network of hosts on one machine: each host a Linux network namespace with one Ethernet
interface on a bridge, as companion computers on a Wi-Fi mesh or a LAN (root only: ``ip netns``).

    switch namespace  NAME-net   bridge br0, one port per host (p1, p2, ...), IGMP snooping off
                                 (a radio floods every frame: multicast reaches every host)
    host namespace    NAME-HOST  lo up; eth0 = SUBNET.k/24 (k = 1, 2, ... in the order given),
                                 broadcast SUBNET.255; multicast routed to eth0 (224.0.0.0/4)

Nothing is added to the machine's own namespace: its addresses, routes and interfaces stay as
they were, and every namespace is removed by name (:meth:`VirtualNetwork.remove`, also on
``with`` exit and for leftovers of a killed run, :func:`remove_stale`).  Processes run on a host
with :meth:`VirtualNetwork.command` (``ip netns exec NS ...``, which execs: the child's pid is
the program's own, so it is stopped by pid as any other).  The kernel here has no netem: a delay
on the network is the relay's job (``sitl.relay``), run on a host of its own.
"""

from __future__ import annotations

import os
import re
import subprocess
from typing import Sequence

#: Namespaces of one network are named PREFIX + tag + "-" + host; this prefix marks them as ours.
PREFIX = "st-"
SUBNET = "10.201.0"
_HOST_NAME = re.compile(r"^[a-z][a-z0-9]{0,11}$")


class NetnsError(RuntimeError):
    """A namespace, link or address could not be made (one line: the command and its error)."""


def ip(*args: str) -> None:
    """Run ``ip ARGS``; :class:`NetnsError` with ip's own message if it fails."""
    done = subprocess.run(["ip", *args], capture_output=True, text=True)
    if done.returncode != 0:
        raise NetnsError(f"ip {' '.join(args)}: {done.stderr.strip() or f'exit {done.returncode}'}")


def namespaces() -> list[str]:
    """The names of the machine's network namespaces."""
    done = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True)
    return [line.split()[0] for line in done.stdout.splitlines() if line.strip()]


def remove_stale(tag: str = "") -> list[str]:
    """Remove our namespaces (``PREFIX + tag`` ...) left by a run that was killed; their names."""
    gone = [name for name in namespaces() if name.startswith(PREFIX + tag)]
    for name in gone:
        subprocess.run(["ip", "netns", "del", name], capture_output=True)
    return gone


def remove_orphans() -> list[str]:
    """Remove the namespaces of mission runners that are gone (``PREFIX + PID + "-" ...``, the
    runner's pid no longer a process: killed before it could clean up); their names."""
    gone = []
    for name in namespaces():
        tag = name[len(PREFIX):].split("-", 1)[0]
        if name.startswith(PREFIX) and tag.isdigit() and not os.path.exists(f"/proc/{int(tag)}"):
            subprocess.run(["ip", "netns", "del", name], capture_output=True)
            gone.append(name)
    return gone


class VirtualNetwork:
    """``hosts`` (short lower-case names, e.g. ``ground``, ``v1``) as namespaces on one bridge.

    ``tag`` makes the names unique to one run (at most 8 characters).  Use as a context manager
    (created on entry, removed on exit, whatever happened), or :meth:`create` and :meth:`remove`."""

    def __init__(self, tag: str, hosts: Sequence[str], subnet: str = SUBNET) -> None:
        if not re.fullmatch(r"[a-z0-9]{1,8}", tag):
            raise ValueError(f"network tag {tag!r}: 1-8 lower-case letters or digits")
        if len(hosts) > 250 or len(set(hosts)) != len(hosts):
            raise ValueError(f"hosts {list(hosts)}: at most 250, each named once")
        for host in hosts:
            if not _HOST_NAME.match(host):
                raise ValueError(f"host name {host!r}: a lower-case letter, then up to 11 letters or digits")
        self.tag = tag
        self.hosts = list(hosts)
        self.subnet = subnet
        self.switch = f"{PREFIX}{tag}-net"

    def namespace(self, host: str) -> str:
        return f"{PREFIX}{self.tag}-{host}"

    def address(self, host: str) -> str:
        """``host``'s IPv4 address on the bridge."""
        return f"{self.subnet}.{self.hosts.index(host) + 1}"

    @property
    def broadcast(self) -> str:
        """The bridge's broadcast address (every host hears it)."""
        return f"{self.subnet}.255"

    def command(self, host: str, argv: Sequence[str]) -> list[str]:
        """``argv`` run on ``host``."""
        return ["ip", "netns", "exec", self.namespace(host), *argv]

    def create(self) -> VirtualNetwork:
        """Make the switch and every host; on any failure remove what was made and raise
        :class:`NetnsError`."""
        try:
            ip("netns", "add", self.switch)
            ip("-n", self.switch, "link", "add", "br0", "type", "bridge", "mcast_snooping", "0")
            ip("-n", self.switch, "link", "set", "br0", "up")
            for k, host in enumerate(self.hosts, 1):
                ns = self.namespace(host)
                ip("netns", "add", ns)
                ip("-n", self.switch, "link", "add", f"p{k}", "type", "veth", "peer", "name", "eth0", "netns", ns)
                ip("-n", self.switch, "link", "set", f"p{k}", "master", "br0", "up")
                ip("-n", ns, "link", "set", "lo", "up")
                ip("-n", ns, "addr", "add", f"{self.address(host)}/24", "brd", self.broadcast, "dev", "eth0")
                ip("-n", ns, "link", "set", "eth0", "up")
                ip("-n", ns, "route", "add", "224.0.0.0/4", "dev", "eth0")
        except BaseException:
            self.remove()
            raise
        return self

    def remove(self) -> None:
        """Remove every namespace of this network (the veths and the bridge go with them); safe
        to call twice and on a network only partly made."""
        for name in [self.namespace(host) for host in self.hosts] + [self.switch]:
            subprocess.run(["ip", "netns", "del", name], capture_output=True)

    def __enter__(self) -> VirtualNetwork:
        return self.create()

    def __exit__(self, *_exc) -> None:
        self.remove()
