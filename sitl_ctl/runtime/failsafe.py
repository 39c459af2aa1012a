"""Failsafe watchers that read what the vehicle reports back, apart from the session's state
machine: each takes the messages it needs and says, in words, why control must be released.

``ForeignOverrideWatch``: one controller per vehicle. While we override RC channels, the
vehicle's RC_CHANNELS report shows the override it applies; ArduPilot takes the newest
RC_CHANNELS_OVERRIDE from any sender with the GCS system id, so a second companion, a GCS
joystick or a forged message on the same channels shows there as values we never sent.
"""
from __future__ import annotations

from collections import deque
from typing import Iterable, Sequence

# A channel value in an override: 800..2200 us drives it; 0 / 65535 (and 65534 on 9-18)
# release or ignore it.
_DRIVEN = range(800, 2201)


class ForeignOverrideWatch:
    """Watch the channels we override for values we did not send.

    Armed once the vehicle has shown one of our values on every watched channel (the first
    reports after engage still carry the pilot's sticks), or after ``grace_reports`` reports
    in any case (a sender already there before us may never let ours show); then ``strikes`` of the last
    ``reports`` RC_CHANNELS reports with a value that none of our last ``window`` commands
    held (within ``tol_us``) on some channel mean another party is driving it. A window, not
    a run: two senders on one channel take turns in the reports, and a single odd report
    (one that overtook our newest command) is forgiven."""

    def __init__(self, channels: Iterable[int] | None = None, window: int = 25, strikes: int = 3,
                 reports: int = 5, grace_reports: int = 10, tol_us: int = 1) -> None:
        """``channels``: which to watch; None = those our first command drives."""
        self.channels = None if channels is None else tuple(int(c) for c in channels)
        self.tol_us = int(tol_us)
        self.strikes = int(strikes)
        self._sent: deque[tuple[int, ...]] = deque(maxlen=int(window))
        self._armed = False
        self._grace = int(grace_reports)
        self._recent: deque[bool] = deque(maxlen=int(reports))  # True: a report with a foreign value

    def sent(self, chans_us: Sequence[int]) -> None:
        """Our RC_CHANNELS_OVERRIDE values, channel 1 first."""
        values = tuple(int(v) for v in chans_us)
        if self.channels is None:
            self.channels = tuple(i + 1 for i, v in enumerate(values) if v in _DRIVEN)
        self._sent.append(values)

    def _ours(self, ch: int, value: int) -> bool:
        return any(len(s) >= ch and s[ch - 1] in _DRIVEN and abs(s[ch - 1] - value) <= self.tol_us
                   for s in self._sent)

    def seen(self, rc_us: Sequence[int]) -> str | None:
        """One RC_CHANNELS report (channel 1 first); the reason to release, or None."""
        if not self._sent:
            return None
        foreign = [(ch, rc_us[ch - 1]) for ch in self.channels
                   if len(rc_us) >= ch and not self._ours(ch, rc_us[ch - 1])]
        if not self._armed:
            self._grace -= 1
            self._armed = not foreign or self._grace <= 0
            return None
        self._recent.append(bool(foreign))
        if not foreign or sum(self._recent) < self.strikes:
            return None
        ch, v = foreign[0]
        mine = sorted({s[ch - 1] for s in self._sent if len(s) >= ch and s[ch - 1] in _DRIVEN})
        return (f"another party overrides RC{ch}: the vehicle applies {v} us, our last commands held "
                f"{mine[0]}-{mine[-1]} us (a second controller, a GCS joystick or forged messages)")
