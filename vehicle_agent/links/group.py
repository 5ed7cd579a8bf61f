"""Group links: UDP broadcast (``udpbcast:``) and multicast (``mcast:``), the swarm link of a team
with no relay, where every agent's frames reach every other agent on the same network (a Wi-Fi
mesh, a bridge, a LAN).

Each link has two sockets, in pymavlink's ``mavmcast`` shape:

* a receiving socket bound to the group's port on every address (``SO_REUSEADDR``, so that
  several agents on one host, or a ground station beside them, all hear the group);
* a sending socket on an ephemeral port, aimed at the broadcast address or the multicast group.

Every frame goes to the whole group, always.  (pymavlink's ``udpbcast:`` is a ground station's
discovery link instead: it broadcasts until someone answers, then talks to that one only.  A
swarm never stops broadcasting, so here it means a group link.)

The network hands a sender its own datagrams back (multicast loops back by default; a broadcast
reaches every socket bound to the port, the sender's own host too).  They come from the sending
socket's address, which no other sender has, so the link drops them undecoded and counts them
(``stats.echoes``).
"""

from __future__ import annotations

import os
import socket

from vehicle_agent.links.endpoint import ConnectionStringError, Endpoint
from vehicle_agent.links.udp import UdpLink

#: Multicast TTL: the group reaches one hop (the mesh or LAN the team is on), not beyond a router.
MULTICAST_TTL = 1


class GroupLink(UdpLink):
    """``udpbcast:ADDRESS:PORT`` (send to a broadcast address) or ``mcast:GROUP:PORT`` (send to a
    multicast group, and join it); both hear every member of the group on ``PORT``.

    ``send_bytes`` sends to the group even before anyone has spoken (unlike ``udpin``); reads,
    decoding, signing and counters are :class:`UdpLink`'s.  ``own_address`` is where this
    link's sends come from: (the local address the route to the group picks, the sending
    socket's port)."""

    KINDS = ("udpbcast", "mcast")

    def _open(self, endpoint: Endpoint) -> None:
        self._send_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._send_sock.setblocking(False)
        try:
            self.remote = (socket.gethostbyname(endpoint.host), endpoint.port)
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            if endpoint.kind == "udpbcast":
                self._send_sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
                self._sock.bind(("0.0.0.0", endpoint.port))
            else:
                self._send_sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, MULTICAST_TTL)
                self._sock.bind((self.remote[0], endpoint.port))  # only the group's datagrams
                membership = socket.inet_aton(self.remote[0]) + socket.inet_aton("0.0.0.0")
                self._sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, membership)
            # Connected, the sending socket has the local address the route to the group picks:
            # where our own datagrams come back from.
            self._send_sock.connect(self.remote)
            self.own_address = self._send_sock.getsockname()
        except socket.gaierror as error:
            self.close()
            raise ConnectionStringError(f"{endpoint}: cannot resolve host {endpoint.host!r} ({error.strerror})") from None
        except OSError as error:
            self.close()
            reason = os.strerror(error.errno) if error.errno else str(error)
            hint = ""
            if endpoint.kind == "mcast" and error.errno in (19, 101):  # ENODEV, ENETUNREACH
                hint = " (no route for multicast: add one, e.g. ip route add 224.0.0.0/4 dev IFACE)"
            raise ConnectionStringError(f"{endpoint}: cannot open ({reason}){hint}") from None

    def send_bytes(self, data: bytes, frames: int = 1) -> None:
        self._send(self._send_sock, data, frames)

    def close(self) -> None:
        super().close()
        self._send_sock.close()
