"""A rogue on the radio network, as a process: ``python -m tests.vehicle_agent.rogue_peer``.

It joins the relay (any datagram makes it a peer, so it hears every frame the relay forwards),
keeps the first signed ODOMETRY it hears from the victim sysid, and from ``--from-s`` (or once it
has that frame, if later) until ``--until-s`` of mission time, every ``--every-s``, sends the
relay three lies claiming to be the victim (sysid, compid 191 and link id of the victim), each a
state stamped now at ``--position``:

* ``unsigned``: a plain MAVLink 2 ODOMETRY;
* ``bad_signature``: the same, signed with a key of its own, its timestamp a day ahead (with
  pymavlink's parser alone, one such frame locks the victim's genuine stream out as "replays");
* ``replay``: the captured genuine frame, byte for byte.

It joins with a datagram that is no MAVLink frame (the relay makes it a peer, and forwards
nothing of it), so what the others receive from it is its lies alone.  At the end it prints one
JSON line: how many lies of each kind it sent and whether it had a genuine frame to replay.
"""

from __future__ import annotations

import argparse
import json
import math
import secrets
import select
import socket
import sys
import time

from pymavlink.dialects.v20 import common as mavlink2

from vehicle_agent.signing import signing_timestamp
from vehicle_agent.state_codec import AGENT_COMPONENT_ID, PeerState, encode_odometry

JOIN = b"rogue here"  # not a frame: it only makes the relay deliver to us
FUTURE_S = 86_400.0


def _xy(text: str) -> complex:
    x, y = (float(v) for v in text.split(","))
    return complex(x, y)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--relay-port", type=int, required=True)
    parser.add_argument("--epoch", type=float, required=True)
    parser.add_argument("--speedup", type=float, required=True)
    parser.add_argument("--victim", type=int, default=2)
    parser.add_argument("--position", type=_xy, required=True, metavar="X,Y")
    parser.add_argument("--heading-rad", type=float, default=math.pi / 2)
    parser.add_argument("--from-s", type=float, required=True)
    parser.add_argument("--every-s", type=float, required=True)
    parser.add_argument("--until-s", type=float, required=True)
    args = parser.parse_args(argv)

    relay = ("127.0.0.1", args.relay_port)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    plain = mavlink2.MAVLink(None, srcSystem=args.victim, srcComponent=AGENT_COMPONENT_ID)
    forger = mavlink2.MAVLink(None, srcSystem=args.victim, srcComponent=AGENT_COMPONENT_ID)
    forger.signing.secret_key = secrets.token_bytes(32)  # not the team's
    forger.signing.link_id = args.victim
    forger.signing.timestamp = signing_timestamp(time.time() + FUTURE_S)
    forger.signing.sign_outgoing = True
    listener = mavlink2.MAVLink(None)  # no key: it reads signed frames without checking them
    listener.robust_parsing = True
    sent = {"unsigned": 0, "bad_signature": 0, "replay": 0}
    captured: bytes | None = None
    next_lie_s = args.from_s

    def mission_s() -> float:
        return (time.time() - args.epoch) * args.speedup

    def send(kind: str, data: bytes) -> None:
        sock.sendto(data, relay)
        sent[kind] += 1

    sock.sendto(JOIN, relay)
    while mission_s() < args.until_s:
        readable, _, _ = select.select([sock], [], [], 0.005)
        while readable:
            try:
                data = sock.recv(65535)
            except BlockingIOError:
                break
            for msg in listener.parse_buffer(data) or ():
                if (captured is None and msg.get_type() == "ODOMETRY" and msg.get_srcSystem() == args.victim
                        and msg.get_msgbuf()[2] & mavlink2.MAVLINK_IFLAG_SIGNED):
                    captured = bytes(msg.get_msgbuf())
        now_s = mission_s()
        if now_s >= next_lie_s and captured is not None:  # all three kinds each round
            lie = encode_odometry(PeerState(args.victim, args.position, args.heading_rad, 0.0, 1.0, round(now_s, 3)),
                                  args.epoch, 50.0)
            send("unsigned", lie.pack(plain))
            send("bad_signature", lie.pack(forger))
            send("replay", captured)
            next_lie_s += args.every_s
            if next_lie_s <= now_s:  # a late start does not burst
                next_lie_s = now_s + args.every_s
    sock.close()
    print(json.dumps({"sent": sent, "captured": captured is not None}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
