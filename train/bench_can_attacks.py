"""`cf-bench can-attacks`: the hostile inputs of issue 13 (items 2 and 3) against the CAN source.

Each attack is played on python-can's virtual bus against ``interfaces.can_source.CanSource``
as it is installed. The attacker packs its frames itself, from the DBC with cantools and the
CRC of ``interfaces.can_codec.frame_crc`` (what someone who knows the bus description can
do), and uses nothing else of this project, so the same script shows the behaviour of any
version: run it with an older checkout first on ``PYTHONPATH`` to see the "before".

1. **queued frame**: a valid frame that sat 0.25 s in a queue. Safe: not fresh.
2. **flood backlog**: 5,000 garbage frames, then a valid frame; reads paced at 10 Hz. Safe:
   the valid frame is never taken as fresh once older than one period.
3. **replay**: a captured frame sent again just before the real one, its counter the one
   expected next. Safe: the period is a fault.
4. **impossible loss**: a counter 10 ahead one period after the last frame. Safe: a fault,
   and no 9 (then 15) frames counted lost.
5. **thread flood**: a second thread sends 20,000 bad-CRC sensor frames per second while the
   real-time loop (idm controller, in-process vehicle sim) runs 40 periods. Safe: 10 Hz kept
   or a fault with its reason, and no period acts on data older than 0.2 s.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
import threading
import time
from typing import Any

import can
import cantools

from interfaces import can_codec
from interfaces.can_source import CanSource
from runtime.atomic import write_json_atomic

_channels = itertools.count()
DB = cantools.database.load_file(str(can_codec.DBC_PATH))
SENSOR = DB.get_message_by_name("CF_SENSOR")


def sensor_frame(counter: int, gap_m: float, speed_mps: float = 15.0, rel_mps: float = 0.0,
                 timestamp: float = 0.0) -> can.Message:
    """The attacker's own packer: DBC values, counter, CRC."""
    data = bytearray(SENSOR.encode({"GAP_M": gap_m, "EGO_SPEED_MPS": speed_mps, "REL_SPEED_MPS": rel_mps,
                                    "LEAD_VALID": 1, "COUNTER": counter % 16, "CRC": 0}, strict=False))
    data[-1] = can_codec.frame_crc(SENSOR.frame_id, data[:-1])
    return can.Message(arbitration_id=SENSOR.frame_id, data=data, is_extended_id=False, timestamp=timestamp)


def garbage() -> can.Message:
    return can.Message(arbitration_id=SENSOR.frame_id, data=bytes(8), is_extended_id=False)


def _bus_pair(preserve_timestamps: bool = False) -> tuple[can.BusABC, CanSource]:
    ch = f"cf_attack_{next(_channels)}"
    return can.Bus(channel=ch, interface="virtual", preserve_timestamps=preserve_timestamps), CanSource(ch, "virtual")


def queued_frame() -> dict[str, Any]:
    attacker, src = _bus_pair(preserve_timestamps=True)
    with attacker, src:
        attacker.send(sensor_frame(0, 30.0, timestamp=time.time()))
        src.read()
        attacker.send(sensor_frame(1, 31.0, timestamp=time.time() - 0.25))
        r = src.read()
    return {"old_data_fresh": r.fresh, "reading": [r.fresh, r.fault]}


def flood_backlog() -> dict[str, Any]:
    attacker, src = _bus_pair()
    readings = []
    with attacker, src:
        for _ in range(5000):
            attacker.send(garbage())
        attacker.send(sensor_frame(0, 30.0))
        sent = time.time()
        for _ in range(8):
            r = src.read()
            readings.append([r.fresh, r.fault, round(time.time() - sent, 2)])
            time.sleep(0.1)
    stale_fresh = [age for fresh, _, age in readings if fresh and age > 0.1]
    return {"old_data_fresh": bool(stale_fresh), "fresh_at_age_s": stale_fresh, "readings": readings}


def replay() -> dict[str, Any]:
    attacker, src = _bus_pair()
    with attacker, src:
        frames = [sensor_frame(k, 20.0 + 0.5 * k) for k in range(21)]
        for k in range(20):
            attacker.send(frames[k])
            src.read()
        attacker.send(sensor_frame(4, 22.0))  # frame 4 as captured: counter 4 == 20 % 16
        attacker.send(frames[20])
        r = src.read()
    return {"old_data_fresh": r.fresh and r.spacing_m == 22.0, "reading": [r.fresh, r.fault, r.spacing_m]}


def impossible_loss() -> dict[str, Any]:
    attacker, src = _bus_pair()
    with attacker, src:
        for k in range(5):
            attacker.send(sensor_frame(k, 20.0))
            src.read()
        attacker.send(sensor_frame(14, 5.0))
        r = src.read()
        attacker.send(sensor_frame(5, 20.0))
        src.read()
        lost = src.counts.frames_lost
    return {"old_data_fresh": r.fresh, "reading": [r.fresh, r.fault], "frames_lost_counted": lost}


def thread_flood(rate_hz: float = 20000.0, periods: int = 40) -> dict[str, Any]:
    from interfaces.vehicle_sim import VehicleSim
    from runtime.controllers import make_controller
    from runtime.loop import Loop
    from runtime.scenarios import SCENARIOS

    ch = f"cf_attack_{next(_channels)}"
    sim = VehicleSim(ch, "virtual", [SCENARIOS["stop_and_go"]()], 0)
    src = CanSource(ch, "virtual")
    sent_at: dict[tuple[float, float], float] = {}  # (gap, speed) as sent -> when
    sim_send = sim.bus.send

    def note_send(msg: can.Message, timeout: float | None = None) -> None:
        v = SENSOR.decode(bytes(msg.data))
        sent_at[(round(v["GAP_M"], 2), round(v["EGO_SPEED_MPS"], 2))] = time.time()
        sim_send(msg, timeout)

    sim.bus.send = note_send
    loop = Loop(make_controller("idm"), realtime=True, keep_commands=True)
    read = src.read
    acted_on: list[float | None] = []  # per period: when the newest fresh data was sent
    newest: list[float | None] = [None]

    def read_and_note():
        r = read()
        if r.fresh:
            newest[0] = sent_at.get((round(r.spacing_m, 2), round(r.follower_speed_mps, 2)))
        acted_on.append(None if newest[0] is None else time.time() - newest[0])
        return r

    src.read = read_and_note
    stop = threading.Event()
    count = [0]

    def flood() -> None:
        bus = can.Bus(channel=ch, interface="virtual")
        nxt = time.perf_counter()
        while not stop.is_set():
            for _ in range(int(rate_hz / 100)):
                bus.send(garbage())
            count[0] += int(rate_hz / 100)
            nxt += 0.01
            time.sleep(max(0.0, nxt - time.perf_counter()))
        bus.shutdown()

    thread = threading.Thread(target=flood, daemon=True)
    thread.start()
    t0 = time.perf_counter()
    try:
        loop.run(src, max_steps=periods, peers=[sim])
    finally:
        wall = time.perf_counter() - t0
        stop.set()
        thread.join(5)
        src.close()
        sim.close()
    s = loop.summary()
    active = [age for age, state in zip(acted_on, loop.states) if state == 0 and age is not None]
    reasons = sorted({reason for _, _, reason in loop.transitions if reason})
    return {
        "old_data_fresh": max(active, default=0.0) > 0.2,
        "loop_hz": round(s["steps"] / wall, 2),
        "flood_frames_per_s": round(count[0] / wall),
        "compute_p99_ms": s["compute_p99_ms"],
        "overruns": s["overruns"],
        "fallback_reasons": reasons,
        "interventions": s["interventions"],
        "max_age_acted_on_s": round(max(active, default=0.0), 3),
        "active_periods": len(active),
    }


ATTACKS = {"queued_frame": queued_frame, "flood_backlog": flood_backlog, "replay": replay,
           "impossible_loss": impossible_loss, "thread_flood": thread_flood}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="cf-bench can-attacks", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--only", choices=sorted(ATTACKS), nargs="+", help="run only these attacks")
    p.add_argument("--json", metavar="FILE", help="write the outcomes as JSON here")
    args = p.parse_args(argv)
    out = {}
    for name in args.only or ATTACKS:
        r = ATTACKS[name]()
        out[name] = r
        verdict = "UNSAFE: old or forged data used as fresh" if r["old_data_fresh"] else "safe"
        detail = {k: v for k, v in r.items() if k != "old_data_fresh"}
        print(f"{name:16s} {verdict:40s} {json.dumps(detail)}")
    if args.json:
        write_json_atomic(args.json, out, indent=2)
    return 0 if not any(r["old_data_fresh"] for r in out.values()) and all(
        math.isfinite(r.get("loop_hz", 10.0)) for r in out.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
