"""A few fuzzed MAVLink frames through the decoder, the pipeline and the tlog reader
(tools/fuzz_link.py runs the million; this keeps the harness and the invariants honest)."""
from __future__ import annotations

import importlib.util
import math
import struct
from pathlib import Path

_spec = importlib.util.spec_from_file_location("fuzz_link", Path(__file__).parents[1] / "tools" / "fuzz_link.py")
fuzz_link = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(fuzz_link)


def test_a_thousand_fuzzed_frames_break_nothing():
    c = fuzz_link.fuzz(1000, seed=7, tick_every=50, per_file=500)
    assert c["failures"] == 0, c["failure_examples"]
    # the mutations reach every stage: decoded records, rejected fields, ticks, tlog damage
    assert c["decoded_records"] > 200 and c["decoder_bad"] > 0 and c["ticks"] == 20 and c["parser_bad"] > 0
    assert c["tlog_messages"] > 300 and c["tlog_bad_frames"] > 0


def test_a_hostile_float_with_a_good_crc_reaches_the_parser_and_is_refused_by_the_decoder():
    from sitl_ctl.link.connection import mavlink
    from sitl_ctl.link.decode import Decoder
    from sitl_ctl.link.framing import StreamParser

    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    msg = mavlink.MAVLink_local_position_ned_message(1000, 1.0, 2.0, 3.0, 0.0, 0.0, 0.0)
    frame = bytearray(msg.pack(mav))
    off, code = fuzz_link._float_offsets(msg, True)[0]  # x, the first float on the wire
    frame[off:off + 4] = struct.pack("<" + code, math.nan)
    got = StreamParser().feed(bytes(fuzz_link._fix_crc(frame)))
    assert len(got) == 1 and math.isnan(got[0].x)  # a valid frame carrying NaN
    dec = Decoder()
    assert dec.decode(got[0]) == [] and dec.bad["LOCAL_POSITION_NED"] == 1
