"""The clock mapping of a recording: each source's boot clock placed on mission time.

Every SITL vehicle, the target emulator and the agents send ``SYSTEM_TIME`` (``time_unix_usec``
= epoch + mission time on the mission clock, and ``time_boot_ms``) and stamp their telemetry's
``time_boot_ms`` with the time of the state it carries; so for each (sysid, compid) the offset
``time_unix_usec - epoch - time_boot_ms`` maps its messages onto mission time.  A source without
SYSTEM_TIME, or whose mapping is implausible (outside ``SOURCE_LAG_S`` .. ``SOURCE_LEAD_S`` of
the reception), is stamped at reception.  A late logger (busy, messages queued for seconds) thus
records the same truth as a prompt one.
"""

from __future__ import annotations

#: A source's clock (from SYSTEM_TIME) is trusted for a message when the mission time it gives is
#: at most SOURCE_LEAD_S after the message's reception and at most SOURCE_LAG_S before it.
SOURCE_LEAD_S = 1.0
#: The lag covers a logger that fell behind by up to the logger's drain budget (60 wall s) at a
#: speed-up of 10: a starved logger read a 150 s mission's truth up to 108 mission s late (its
#: datagrams queued in its 8 MiB socket buffer), which a 60 s window stamped at reading time.
SOURCE_LAG_S = 600.0


class SourceClocks:
    """Each source's offset from its boot clock to mission time, learned from its SYSTEM_TIME.
    ``epoch_unix_s``: UNIX time of mission time 0 (None: every message stamped at reception)."""

    def __init__(self, epoch_unix_s: float | None) -> None:
        self._epoch_us = epoch_unix_s * 1e6 if epoch_unix_s is not None else None
        self._offsets: dict[tuple[int, int], float] = {}  # (sysid, compid) -> mission time - boot time, s

    def take_system_time(self, msg, sysid: int, compid: int, t: float) -> float | None:
        """Learn (sysid, compid)'s clock from its SYSTEM_TIME received at mission time ``t``: the
        mission time it says it is, if this made its clock known (its first plausible one), else None."""
        if self._epoch_us is None or msg.time_unix_usec <= 0:
            return None  # no mission epoch, or a source without UNIX time
        mission_s = (msg.time_unix_usec - self._epoch_us) / 1e6
        if not t - SOURCE_LAG_S <= mission_s <= t + SOURCE_LEAD_S:
            return None  # not on the mission clock (e.g. a real autopilot's GPS time at another speed-up)
        key = (sysid, compid)
        known = key in self._offsets
        self._offsets[key] = mission_s - msg.time_boot_ms / 1e3
        return None if known else mission_s

    def mission_time_s(self, sysid: int, compid: int, time_boot_ms: int, t: float) -> float:
        """The mission time of a message stamped ``time_boot_ms`` by (sysid, compid), through that
        source's latest SYSTEM_TIME; its reception ``t`` if the source's clock is unknown (or gives
        an implausible time)."""
        offset = self._offsets.get((sysid, compid))
        if offset is None:
            return t
        source_s = time_boot_ms / 1e3 + offset
        return source_s if t - SOURCE_LAG_S <= source_s <= t + SOURCE_LEAD_S else t
