"""Group swarm links (``vehicle_agent.links.group``): UDP broadcast and multicast, with no relay.
Real sockets: on loopback (broadcast to 127.255.255.255), and across network namespaces made by
the test (``sitl.netns``: three hosts on one bridge), where each host is its own process."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from sitl.netns import VirtualNetwork, namespaces
from tests.processes import REPO, free_udp_port
from vehicle_agent.links import ConnectionStringError, GroupLink, MavlinkEncoder, open_link, parse_connection
from vehicle_agent.signing import SigningKey

TEAM = SigningKey(bytes(range(32)), "team.key")
root_only = pytest.mark.skipif(os.geteuid() != 0, reason="network namespaces need root (CI is root)")


@pytest.mark.parametrize("text, kind, host, port", [
    ("udpbcast:192.168.1.255:14600", "udpbcast", "192.168.1.255", 14600),
    ("udpbcast:255.255.255.255:14600", "udpbcast", "255.255.255.255", 14600),
    ("mcast:239.1.2.3:14601", "mcast", "239.1.2.3", 14601),
    ("mcast:14602", "mcast", "239.255.145.50", 14602),  # pymavlink's short forms
    ("mcast:", "mcast", "239.255.145.50", 14550),
])
def test_group_connection_strings_parse(text, kind, host, port):
    endpoint = parse_connection(text)
    assert (endpoint.kind, endpoint.host, endpoint.port) == (kind, host, port)


@pytest.mark.parametrize("text, says", [
    ("mcast:10.0.0.1:14601", "not a multicast group"),
    ("udpbcast:239.1.2.3:14600", "needs a broadcast address"),
    ("udpbcast::14600", "needs an address"),
    ("udpbcast:0.0.0.0:14600", "0.0.0.0"),
    ("udpbcast:10.0.0.255", "expected udpbcast:HOST:PORT"),
    ("bcast:10.0.0.255:14600", "unknown transport 'bcast'"),
])
def test_bad_group_connection_strings_are_one_line_errors(text, says):
    with pytest.raises(ConnectionStringError) as error:
        parse_connection(text)
    assert says in str(error.value) and "\n" not in str(error.value)


def _heartbeat_frames(encoder: MavlinkEncoder, count: int) -> list[bytes]:
    return [encoder.pack(mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
                                                            mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
            for _ in range(count)]


def _receive_for(link: GroupLink, wait_s: float = 0.3) -> list:
    deadline, messages = time.monotonic() + wait_s, []
    while time.monotonic() < deadline:
        messages += link.receive()
        time.sleep(0.01)
    return messages


def test_a_broadcast_reaches_every_other_member_signed_and_the_sender_counts_its_echoes():
    port = free_udp_port()
    links = [open_link(f"udpbcast:127.255.255.255:{port}", signing=TEAM) for _ in range(3)]
    try:
        assert len({link.own_address for link in links}) == 3  # each its own sending port
        for link in links:
            assert isinstance(link, GroupLink) and link.own_address[0] == "127.0.0.1"
        sender, *others = links
        for frame in _heartbeat_frames(MavlinkEncoder(7, 191, signing=TEAM, link_id=7), 5):
            sender.send_bytes(frame)
        # A stranger on the same port, unsigned: every member decodes it and refuses it.
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as stranger:
            stranger.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
            stranger.sendto(_heartbeat_frames(MavlinkEncoder(9, 191), 1)[0], ("127.255.255.255", port))
            heard = [_receive_for(link) for link in links]
        assert heard[0] == [] and sender.stats.echoes == 5 and sender.stats.datagrams_in == 1
        assert sender.stats.messages_out == 5 and sender.stats.datagrams_out == 5
        for link, messages in zip(others, heard[1:]):
            assert [m.get_srcSystem() for m in messages] == [7] * 5  # the stranger's never handed over
            assert link.stats.echoes == 0 and link.stats.rejected_by_reason == {"unsigned": 1}
    finally:
        for link in links:
            link.close()


def test_a_group_link_sends_before_anyone_has_spoken():
    port = free_udp_port()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as listener:
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind(("0.0.0.0", port))
        listener.settimeout(2.0)
        link = open_link(f"udpbcast:127.255.255.255:{port}")
        try:
            link.send_bytes(b"\xfd" + bytes(11))
            data, sender = listener.recvfrom(100)
        finally:
            link.close()
    assert data[:1] == b"\xfd" and sender == link.own_address


#: One host's part: open the link, send COUNT HEARTBEATs as SYSID (one every 20 ms) while reading,
#: then print what it heard as JSON.
MEMBER = r"""
import json, sys, time
from pymavlink.dialects.v20 import common as mavlink2
from vehicle_agent.links import MavlinkEncoder, open_link
from vehicle_agent.signing import SigningKey
text, sysid, count = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
key = SigningKey(bytes(range(32)))
link, encoder = open_link(text, signing=key), MavlinkEncoder(sysid, 191, signing=key, link_id=sysid)
heard = {}
time.sleep(0.5)  # every member's socket is open before the first send
for k in range(count + 50):
    if k < count:
        link.send_bytes(encoder.pack(mavlink2.MAVLink_heartbeat_message(18, 8, 0, 0, 0, 3)))
    for message in link.receive():
        heard[message.get_srcSystem()] = heard.get(message.get_srcSystem(), 0) + 1
    time.sleep(0.02)
print(json.dumps({"own": link.own_address, "heard": heard, "echoes": link.stats.echoes,
                  "rejected": link.stats.rejected, "bad": link.stats.bad_frames}))
"""


@root_only
@pytest.mark.parametrize("group", ["udpbcast:{broadcast}:14600", "mcast:239.1.2.3:14601"])
def test_across_hosts_every_member_hears_every_other_and_none_itself(group):
    count = 40
    with VirtualNetwork(f"g{os.getpid() % 100000}", ["a", "b", "c"]) as net:
        text = group.format(broadcast=net.broadcast)
        members = [subprocess.Popen(net.command(host, [sys.executable, "-c", MEMBER, text, str(k), str(count)]),
                                    cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                   for k, host in enumerate(net.hosts, 1)]
        try:
            outputs = [member.communicate(timeout=30) for member in members]
        finally:
            for member in members:
                member.kill()
                member.wait()
    assert not [name for name in namespaces() if name.startswith(f"st-g{os.getpid() % 100000}-")]
    for k, (out, err) in enumerate(outputs, 1):
        assert out, err
        report = json.loads(out)
        assert report["own"][0] == net.address(net.hosts[k - 1])  # the host's own address on the bridge
        # A lossless bridge: every frame of the two others, each once; our own only as echoes.
        assert report["heard"] == {str(j): count for j in (1, 2, 3) if j != k}
        assert report["echoes"] == count and report["rejected"] == report["bad"] == 0


@root_only
def test_multicast_without_a_route_is_a_one_line_error_that_says_what_to_add():
    with VirtualNetwork(f"m{os.getpid() % 100000}", []) as net:
        bare = f"{net.switch}"  # a namespace with only lo (down): no route for 224.0.0.0/4
        done = subprocess.run(["ip", "netns", "exec", bare, sys.executable, "-c",
                               "from vehicle_agent.links import open_link; open_link('mcast:239.1.2.3:14601')"],
                              cwd=REPO, capture_output=True, text=True, timeout=30)
    assert done.returncode != 0
    last = done.stderr.strip().splitlines()[-1]
    assert "ConnectionStringError: mcast:239.1.2.3:14601: cannot open" in last
    assert "ip route add 224.0.0.0/4 dev IFACE" in last
