"""What a link received and what the process did with it: the counters every process reports.

Each link keeps its own :class:`LinkStats`.  The decoder (``vehicle_agent.links.codec``)
counts datagrams, frames and bad byte runs; the process counts what it did with each decoded
message (``LinkStats.count``): ``used``, ``ignored`` (not for it, or a kind it does not use) or
``rejected`` (a kind it uses, with values it refuses: NaN, out of range, from the future, from an
unknown system), each by reason; so ``used + ignored + rejected == messages_in`` on every link
whose messages a process classifies.  :func:`input_summary` adds a process's links up into the
``input`` entry of its stats.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable


@dataclass(frozen=True)
class Verdict:
    """What a process did with one decoded message: ``kind`` is ``used``, ``ignored`` (not for
    it, or a kind it does not use) or ``rejected`` (a kind it uses, with values it refuses);
    ``reason`` names the counter (``other_target``, ``non_finite``, ``from_the_future``, ...)."""

    kind: str
    reason: str = ""


USED = Verdict("used")


def ignored(reason: str) -> Verdict:
    return Verdict("ignored", reason)


def rejected(reason: str) -> Verdict:
    return Verdict("rejected", reason)


@dataclass
class LinkStats:
    """Counters of one link.

    Datagrams: ``datagrams_in`` = those yielding at least one message + ``datagrams_unusable``
    (only bad bytes or frames refused for their signature, or ``oversized``: too long to parse); ``kernel_drops`` never reached us (the
    receive queue was full).  Frames: ``messages_in`` decoded (``mavlink1_in`` of them MAVLink 1;
    on a signing link those refused for their signature too, counted ``rejected``) and
    ``bad_frames`` undecodable byte runs (``bad_by_reason``: prefix, crc, length, truncated,
    unknown_id, incompat_flags, payload), dropped.  Messages: ``used + ignored +
    rejected`` as the process counted them (``LinkStats.count``), with reasons.  ``other_senders``
    (udpin): datagrams from a sender other than the live remote, which kept its place.  ``echoes``
    (broadcast and multicast links): our own datagrams heard back, dropped undecoded."""

    datagrams_in: int = 0
    bytes_in: int = 0
    datagrams_unusable: int = 0
    oversized: int = 0
    kernel_drops: int = 0
    other_senders: int = 0
    echoes: int = 0
    messages_in: int = 0
    mavlink1_in: int = 0
    bad_frames: int = 0
    used: int = 0
    ignored: int = 0
    rejected: int = 0
    messages_out: int = 0  # frames sent
    datagrams_out: int = 0  # sends (datagrams, or stream writes), each one or more frames (``send_frames``)
    send_errors: int = 0
    connects: int = 0  # stream links: times (re)connected
    disconnects: int = 0  # stream links: times the connection or device went away
    bad_by_reason: dict[str, int] = field(default_factory=dict)
    ignored_by_reason: dict[str, int] = field(default_factory=dict)
    rejected_by_reason: dict[str, int] = field(default_factory=dict)
    by_type_in: dict[str, int] = field(default_factory=dict)

    def count(self, verdict: Verdict) -> None:
        """Count what the process did with one decoded message."""
        if verdict.kind == "used":
            self.used += 1
            return
        table = self.ignored_by_reason if verdict.kind == "ignored" else self.rejected_by_reason
        if verdict.kind == "ignored":
            self.ignored += 1
        else:
            self.rejected += 1
        table[verdict.reason] = table.get(verdict.reason, 0) + 1

    def bad(self, reason: str) -> None:
        """Count one undecodable byte run."""
        self.bad_frames += 1
        self.bad_by_reason[reason] = self.bad_by_reason.get(reason, 0) + 1

    def totals(self) -> dict:
        """The counters without the per-type breakdown (what processes log on exit)."""
        return {k: (dict(v) if isinstance(v, dict) else v) for k, v in vars(self).items() if k != "by_type_in"}


#: The receiving side of ``LinkStats`` (what ``input_summary`` adds up).
INPUT_COUNTERS = ("datagrams_in", "datagrams_unusable", "oversized", "kernel_drops", "other_senders", "echoes", "messages_in",
                  "mavlink1_in", "bad_frames", "used", "ignored", "rejected")
INPUT_REASONS = ("bad_by_reason", "ignored_by_reason", "rejected_by_reason")


def input_summary(all_stats: Iterable[LinkStats]) -> dict:
    """What a process received on all its links and did with it: the ``INPUT_COUNTERS`` summed,
    the reason tables merged (the ``input`` entry of every process's stats)."""
    summary: dict = {name: 0 for name in INPUT_COUNTERS}
    summary.update({name: {} for name in INPUT_REASONS})
    for stats in all_stats:
        for name in INPUT_COUNTERS:
            summary[name] += getattr(stats, name)
        for name in INPUT_REASONS:
            merged = summary[name]
            for reason, n in getattr(stats, name).items():
                merged[reason] = merged.get(reason, 0) + n
    return summary

