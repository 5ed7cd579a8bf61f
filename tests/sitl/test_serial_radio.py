"""The multipoint serial radio (``sitl.serial_radio``): its shared air without file descriptors,
and the real program on pseudo-terminals, read through the agents' own serial links."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from sitl.serial_radio import SerialRadioCore, member_port
from tests.processes import REPO
from vehicle_agent.links import MavlinkEncoder, open_link
from vehicle_agent.signing import SigningKey


def test_the_air_is_shared_writes_go_whole_in_order_at_the_air_rate():
    core = SerialRadioCore(3, air_rate_bytes_s=8000.0)
    assert core.write(0, b"a" * 800, now_s=0.0) and core.write(1, b"b" * 400, now_s=0.0)
    assert core.due(0.0999) == []
    assert core.due(0.1) == [(0, b"a" * 800)]  # 800 bytes take 0.1 s of air ...
    assert core.next_due_s() == pytest.approx(0.15)  # ... and the next waits for the air: 0.1 + 0.05
    assert core.due(1.0) == [(1, b"b" * 400)]
    core.write(2, b"c" * 80, now_s=2.0)  # an idle air starts at once
    assert core.next_due_s() == pytest.approx(2.01)


def test_a_full_queue_drops_whole_writes_and_counts_them():
    core = SerialRadioCore(2, air_rate_bytes_s=1000.0, queue_limit_bytes=1000)
    assert core.write(0, b"x" * 600, 0.0) and not core.write(1, b"y" * 600, 0.0)
    assert (core.writes_dropped, core.bytes_dropped, core.bytes_in) == (1, 600, [600, 600])


def test_a_radio_network_needs_two_members():
    with pytest.raises(ValueError):
        SerialRadioCore(1)


def test_every_member_hears_the_others_signed_frames_and_never_its_own(tmp_path):
    key = SigningKey(bytes(range(32)))
    radio = subprocess.Popen([sys.executable, "-m", "sitl.serial_radio", "--members", "3", "--links-dir",
                              str(tmp_path / "radio")], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    links = []
    try:
        deadline = time.monotonic() + 20
        while not os.path.lexists(member_port(tmp_path / "radio", 3)):
            assert radio.poll() is None and time.monotonic() < deadline, radio.stderr.read()
            time.sleep(0.02)
        links = [open_link(f"{member_port(tmp_path / 'radio', k)},57600", signing=key) for k in (1, 2, 3)]
        for k, link in enumerate(links, 1):
            encoder = MavlinkEncoder(k, 191, signing=key, link_id=k)
            for _ in range(5):
                link.send_bytes(encoder.pack(mavlink2.MAVLink_heartbeat_message(18, 8, 0, 0, 0, 3)))
        heard = {k: [] for k in (1, 2, 3)}
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and sum(map(len, heard.values())) < 30:
            for k, link in enumerate(links, 1):
                heard[k] += [m.get_srcSystem() for m in link.receive()]
            time.sleep(0.01)
    finally:
        for link in links:
            link.close()
        radio.terminate()
        out, err = radio.communicate(timeout=10)
    for k in (1, 2, 3):
        assert sorted(heard[k]) == sorted([j for j in (1, 2, 3) if j != k] * 5)
    assert radio.returncode == 0
    stats = json.loads(err.strip().splitlines()[-1])
    assert stats["writes_dropped"] == 0 and sum(stats["bytes_out"]) == 2 * sum(stats["bytes_in"])
    assert not os.path.lexists(member_port(tmp_path / "radio", 1))  # the ports' names go with the radio
