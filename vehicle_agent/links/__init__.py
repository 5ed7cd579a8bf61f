"""MAVLink links: connection strings parsed in one place, one small driver per transport, one
codec, one set of counters (cflib's ``crtp`` shape: a module per transport behind one interface,
framing kept apart).

=============  ==================================================================================
``endpoint``   connection strings (pymavlink's spellings: ``udpin:``, ``udp:``, ``udpout:``,
               ``udpbcast:``, ``mcast:``, ``tcp:``, a serial device) -> :class:`Endpoint`; one-line
               :class:`ConnectionStringError`
``link``       the :class:`Link` interface every driver offers; reads are bounded (at most
               ``MAX_DATAGRAMS_PER_READ`` datagrams or ``READ_BUDGET_S`` a ``receive()``, the rest
               left queued, so that a flood cannot starve the caller's loop); :func:`send_frames`
``udp``        :class:`UdpLink`, and :class:`DatagramReader`: the kernel-stamped read of one UDP
               socket that the links, the relay and the logger all use
``group``      :class:`GroupLink`: UDP broadcast and multicast (``udpbcast:``, ``mcast:``), a swarm
               link with no relay; own echoes dropped and counted
``stream``     :class:`TcpLink`, :class:`SerialLink` (byte streams: reconnect, resynchronise)
``memory``     :class:`MemoryLink`: two in-process ends, no socket (the agent's core against the
               socket-free kinematic autopilot, in tests)
``codec``      the framer, :class:`FrameDecoder` and :class:`MavlinkEncoder` (MAVLink 2 and 1;
               bad bytes counted by reason; signing)
``stats``      :class:`LinkStats`: what a link received and what the process did with each
               message (``used``, ``ignored`` or ``rejected``, each by reason)
=============  ==================================================================================

Each link keeps its own counters.  No module-level state, no environment variables.

Signing (``vehicle_agent.signing``): a link opened with a ``SigningKey`` decodes only frames
signed with it and newer than the last of their stream; every other frame is a decoded message
that the decoder itself counts as ``rejected`` (``unsigned``, ``bad_signature``, ``replay``) and
never hands over, so nothing downstream can forget to check.  A :class:`MavlinkEncoder` with a
key signs every frame it packs.
"""

from __future__ import annotations

from vehicle_agent.links.codec import (MAX_PARSED_DATAGRAM_BYTES, Frame, FrameDecoder, MavlinkEncoder,
                                       decode_plain_v2, pack_plain_v2, split_frames)
from vehicle_agent.links.group import GroupLink
from vehicle_agent.links.endpoint import DEFAULT_BAUD, ConnectionStringError, Endpoint, parse_connection
from vehicle_agent.links.link import (MAX_DATAGRAM, MAX_DATAGRAMS_PER_READ, READ_BUDGET_S, Link, pack_frames,
                                      send_frames)
from vehicle_agent.links.memory import MemoryLink
from vehicle_agent.links.stats import (INPUT_COUNTERS, INPUT_REASONS, USED, LinkStats, Verdict, ignored,
                                       input_summary, rejected)
from vehicle_agent.links.stream import RETRY_S, SerialLink, StreamLink, TcpLink
from vehicle_agent.links.udp import (ANCILLARY_BYTES, MAX_STAMP_AGE_S, SO_RXQ_OVFL, SO_TIMESTAMPNS, DatagramReader,
                                     UdpLink, enable_receive_metadata, receive_metadata)
from vehicle_agent.signing import SigningKey

__all__ = [
    "ANCILLARY_BYTES", "DEFAULT_BAUD", "INPUT_COUNTERS", "INPUT_REASONS", "MAX_DATAGRAM", "MAX_DATAGRAMS_PER_READ",
    "MAX_PARSED_DATAGRAM_BYTES", "MAX_STAMP_AGE_S", "READ_BUDGET_S", "RETRY_S", "SO_RXQ_OVFL", "SO_TIMESTAMPNS",
    "USED", "ConnectionStringError", "DatagramReader", "Endpoint", "Frame", "FrameDecoder", "GroupLink", "Link", "LinkStats",
    "MavlinkEncoder", "MemoryLink", "SerialLink", "StreamLink", "TcpLink", "UdpLink", "Verdict", "decode_plain_v2",
    "enable_receive_metadata", "ignored", "input_summary", "open_link", "pack_frames", "pack_plain_v2",
    "parse_connection", "receive_metadata", "rejected", "send_frames", "split_frames",
]


def open_link(text_or_endpoint: str | Endpoint,
              signing: SigningKey | None = None) -> UdpLink | GroupLink | TcpLink | SerialLink:
    """Open a link from a connection string (:func:`parse_connection`); a one-line
    :class:`ConnectionStringError` if it cannot be opened.  With ``signing``, the link decodes
    only frames signed with that key (:class:`FrameDecoder`)."""
    endpoint = text_or_endpoint if isinstance(text_or_endpoint, Endpoint) else parse_connection(text_or_endpoint)
    if endpoint.kind in UdpLink.KINDS:
        return UdpLink(endpoint, signing)
    if endpoint.kind in GroupLink.KINDS:
        return GroupLink(endpoint, signing)
    if endpoint.kind == "tcp":
        return TcpLink(endpoint, signing=signing)
    return SerialLink(endpoint, signing=signing)
