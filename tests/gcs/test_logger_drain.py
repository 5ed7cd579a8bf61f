"""A logger that fell behind (short of CPU under the mission's SCHED_FIFO processes) still logs
what was queued for it when it is told to stop: the tlog and the cost cover the whole mission."""

from __future__ import annotations

import os
import signal
import socket
import time

from pymavlink.dialects.v20 import common as mavlink2

from tests.gcs.test_logger_process import MISSION_YAML, free_udp_port, read_stats, start_logger

BACKLOG_FRAMES = 3000


def test_frames_queued_before_the_stop_are_all_logged(processes, tmp_path):
    mission_file = tmp_path / "mission.yaml"
    mission_file.write_text(MISSION_YAML)
    out = tmp_path / "run"
    port = free_udp_port()
    logger = start_logger(processes, mission_file, out, port, time.time())
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        os.kill(logger.pid, signal.SIGSTOP)  # behind: it reads nothing while the frames come
        for k in range(BACKLOG_FRAMES):
            sender.sendto(mavlink2.MAVLink_named_value_float_message(k, b"cmd_rate", 0.1).pack(mav), ("127.0.0.1", port))
        os.kill(logger.pid, signal.SIGTERM)  # delivered once it runs again
        os.kill(logger.pid, signal.SIGCONT)
        logger.wait(60)
    finally:
        sender.close()
        processes.stop(logger)
    stats = read_stats(out / "cost.json")
    assert logger.returncode == 0
    assert stats["running"] is False and stats["kernel_drops"] == 0
    assert stats["by_type"].get("NAMED_VALUE_FLOAT") == BACKLOG_FRAMES
