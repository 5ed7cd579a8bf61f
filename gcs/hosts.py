"""Where a mission's processes run and how they reach each other: the host layout and the swarm
link of ``swarmtrack mission run`` (``--hosts``, ``--swarm-link``).

Host layouts (``HOST_LAYOUTS``):

    one     every process on this machine, every address 127.0.0.1 (the default)
    netns   a host per vehicle, as companion computers on one network (``sitl.netns``, root only):
            host vK runs vehicle K's autopilot (our SITL vehicle, or a real autopilot's SITL and
            its tap) and agent K, which talk over the host's own loopback; host ``ground`` runs
            the logger and the target emulator (its sensor feed reaches each agent over the
            network); with the relay, host ``radio`` runs it.  Vehicles and agents send their
            telemetry and logs to the ground host's address.

Swarm links (``SWARM_LINKS``):

    relay      every agent sends to the relay (``udpout``), which delays, drops and delivers as
               the mission's ``comms`` say (``sitl.relay``; the default)
    broadcast  no relay: every agent sends to the network's broadcast address and hears every
               other (``udpbcast:``, ``vehicle_agent.links.group``); on one host, 127.255.255.255
    multicast  no relay: a multicast group (``mcast:``); netns only, so that the group never goes
               out on this machine's own network
    serial-radio  no relay: a multipoint serial radio (``sitl.serial_radio``, its air shared at
               64 kbit/s), each agent on a serial port of its own (``OUT/radio/memberK``); the
               logger does not hear it (it hears the agents' own logs)

Without the relay, nothing adds the mission's delay, jitter or loss: a mission that asks for any
is refused (one line), since the run could not be what its file says.  The logger joins the group
too, so the recording has the agents' broadcasts as the relay's tap gives them otherwise.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Sequence

from vehicle_agent.mission import Mission, MissionError

HOST_LAYOUTS = ("one", "netns")
SWARM_LINKS = ("relay", "broadcast", "multicast", "serial-radio")
#: ``--swarm-link serial-radio``: each agent's port's baud (a pty takes any; what a SiK radio's serial side runs).
SERIAL_RADIO_BAUD = 57600
LOOPBACK = "127.0.0.1"
LOOPBACK_BROADCAST = "127.255.255.255"
#: The group of ``--swarm-link multicast`` (in the organisation-local scope 239.0.0.0/8).
SWARM_MULTICAST_GROUP = "239.255.77.1"
GROUND, RADIO = "ground", "radio"


def vehicle_host(k: int) -> str:
    return f"v{k}"


@dataclass
class HostLayout:
    """The hosts of one mission and their addresses; ``network`` is the ``sitl.netns``
    network of a ``netns`` layout (made by :meth:`create`, removed by :meth:`remove`)."""

    swarm_link: str
    network: object | None = None  # sitl.netns.VirtualNetwork

    @property
    def kind(self) -> str:
        """``one`` or ``netns`` (``HOST_LAYOUTS``): whether there is a network of hosts."""
        return "one" if self.network is None else "netns"

    def address(self, host: str) -> str:
        """Where the other hosts reach ``host``."""
        return LOOPBACK if self.network is None else self.network.address(host)

    def command(self, host: str, argv: Sequence[str]) -> list[str]:
        """``argv`` run on ``host``."""
        return list(argv) if self.network is None else self.network.command(host, argv)

    def swarm(self, port: int) -> str | None:
        """The agents' (and the logger's) group link, or None for the relay or a serial radio."""
        if self.swarm_link == "broadcast":
            return f"udpbcast:{LOOPBACK_BROADCAST if self.network is None else self.network.broadcast}:{port}"
        if self.swarm_link == "multicast":
            return f"mcast:{SWARM_MULTICAST_GROUP}:{port}"
        return None

    def create(self) -> None:
        if self.network is not None:
            self.network.create()

    def remove(self) -> None:
        if self.network is not None:
            self.network.remove()

    def to_dict(self) -> dict:
        hosts = None if self.network is None else {h: self.network.address(h) for h in self.network.hosts}
        return {"layout": self.kind, "swarm_link": self.swarm_link, "hosts": hosts,
                "namespaces": None if self.network is None else [self.network.namespace(h) for h in self.network.hosts]}


def host_layout(mission: Mission, hosts: str = "one", swarm_link: str = "relay", sitl: str = "processes",
                tag: str | None = None) -> HostLayout:
    """The layout ``hosts`` with ``swarm_link`` for ``mission`` (not yet created), or a one-line
    :class:`MissionError` if they cannot fly it."""
    if hosts not in HOST_LAYOUTS:
        raise MissionError("--hosts", "", f"expected one of {', '.join(HOST_LAYOUTS)}, got {hosts!r}")
    if swarm_link not in SWARM_LINKS:
        raise MissionError("--swarm-link", "", f"expected one of {', '.join(SWARM_LINKS)}, got {swarm_link!r}")
    if swarm_link != "relay":
        comms = mission.comms
        asked = {name: value for name, value in (("delay_s", comms.delay_s), ("jitter_s", comms.jitter_s),
                                                 ("loss", comms.loss)) if value}
        if comms.radio is not None:
            asked["radio"] = "a channel"
        if asked:
            said = ", ".join(f"{name} {value}" for name, value in asked.items())
            raise MissionError(mission.source, "comms", f"--swarm-link {swarm_link} has no relay to add the mission's "
                               f"{said}; set them to 0 (null for radio) or fly with --swarm-link relay")
    if hosts == "one":
        if swarm_link == "multicast":
            raise MissionError("--swarm-link", "", "multicast on one host would go out on this machine's own "
                               "network; use --hosts netns, or --swarm-link broadcast")
        return HostLayout(swarm_link)
    if os.geteuid() != 0:
        raise MissionError("--hosts", "", "netns makes network namespaces: it needs root")
    if sitl != "processes":
        raise MissionError("--sitl", "", "--hosts netns gives each vehicle a host of its own: not with --sitl fleet")
    from sitl.netns import VirtualNetwork

    names = [GROUND, *([RADIO] if swarm_link == "relay" else []),
             *(vehicle_host(k) for k in range(1, mission.vehicle_count + 1))]
    return HostLayout(swarm_link, VirtualNetwork(tag or runner_tag(os.getpid()), names))


def runner_tag(pid: int) -> str:
    """The network tag of the mission runner with ``pid`` (its namespaces: ``st-TAG-HOST``)."""
    return f"{pid % 10**8}"
