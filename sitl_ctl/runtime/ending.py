"""How a session ends, and the exit status of `sitl-ctl fly` for each way.

The same event gives the same code on every time base; 2 is click's own for bad
command-line input (nothing started).
"""
from __future__ import annotations

from enum import Enum


class EndReason(str, Enum):
    DURATION = "duration"
    SWITCH = "switch"
    SIGINT = "sigint"
    SIGTERM = "sigterm"
    SIGHUP = "sighup"  # the terminal or SSH session closed
    FOREIGN_CONTROL = "foreign_control"  # another party drives the channels or setpoints we send
    STALLED = "stalled"  # our own loop did not run for longer than the stale limit
    SIGQUIT = "sigquit"
    HEARTBEAT_LOST = "heartbeat_lost"
    STALE_STREAM = "stale_stream"
    NAN = "nan"
    EXCEPTION = "exception"
    TRACKING_ERROR = "tracking_error"
    TILT = "tilt"  # the vehicle tilted beyond the limit: the controller has lost it
    PREFLIGHT_FAILED = "preflight_failed"
    LINK_LOST = "link_lost"
    NOT_ENGAGED = "not_engaged"


EXIT_OK = 0          # ended as asked: the duration flown, or the pilot took over with the switch
EXIT_NOT_STARTED = 3  # preflight refused, no vehicle, never engaged
EXIT_FAILSAFE = 4     # a failsafe released control: link, heartbeat, stale data, tracking, tilt, NaN, exception
EXIT_INTERRUPTED = 5  # a signal: Ctrl-C, SIGTERM, SIGHUP, SIGQUIT
EXIT_CODES: dict[EndReason, int] = {
    EndReason.DURATION: EXIT_OK, EndReason.SWITCH: EXIT_OK,
    EndReason.PREFLIGHT_FAILED: EXIT_NOT_STARTED, EndReason.NOT_ENGAGED: EXIT_NOT_STARTED,
    EndReason.HEARTBEAT_LOST: EXIT_FAILSAFE, EndReason.STALE_STREAM: EXIT_FAILSAFE, EndReason.NAN: EXIT_FAILSAFE,
    EndReason.EXCEPTION: EXIT_FAILSAFE, EndReason.TRACKING_ERROR: EXIT_FAILSAFE, EndReason.TILT: EXIT_FAILSAFE, EndReason.LINK_LOST: EXIT_FAILSAFE,
    EndReason.STALLED: EXIT_FAILSAFE, EndReason.FOREIGN_CONTROL: EXIT_FAILSAFE,
    EndReason.SIGINT: EXIT_INTERRUPTED, EndReason.SIGTERM: EXIT_INTERRUPTED, EndReason.SIGHUP: EXIT_INTERRUPTED,
    EndReason.SIGQUIT: EXIT_INTERRUPTED,
}
