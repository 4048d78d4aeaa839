"""`cf-bench can-attacks`: hostile inputs (stale, replayed, flooded, forged frames) against the CAN source.

Each attack is played on python-can's virtual bus against ``interfaces.can.source.CanSource``
as it is installed. The attacker packs its frames itself, from the DBC with cantools and the
CRC of ``interfaces.can.codec.frame_crc`` (what someone who knows the bus description can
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
6. **piggyback**: an attacker on the bus copies each sensor frame as it passes, with the
   counter one ahead and a 200 m gap, while the real sender keeps transmitting (60 periods at
   10 Hz; the vehicle sim and the source in this process, the attacker a thread on its own
   bus). Safe: no forged frame read as fresh; without authentication the attack is a fault
   within one period, with it (``--can-key`` / ``secoc=``) no forged frame is accepted and the
   real frames keep coming fresh.
7. **future stamp**: a frame stamped 1000 s ahead of the receiver's clock. Safe: a fault.

``--piggyback-client URL`` runs the piggyback attacker alone, as its own process on a remote
bus (``cf-bus-server``), for ``--seconds``; it prints (and with ``--json`` writes) how many
frames it forged.
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import math
import sys
import threading
import time
from typing import Any

import can
import cantools

from interfaces.can import codec as can_codec
from interfaces.can.source import CanSource
from runtime.common.atomic import write_json_atomic

_channels = itertools.count()
DB = cantools.database.load_file(str(can_codec.DBC_PATH))
SENSOR = DB.get_message_by_name("CF_SENSOR")
SECURED_SENSOR_ID = 0x220
"""CF_SENSOR_SECURED: the plain frame's 8 bytes, then the SecOC trailer the attacker cannot compute."""
FORGED_GAP_M = 200.0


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
    from interfaces.can.vehicle_sim import VehicleSim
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


def forge_piggyback(msg: can.Message) -> can.Message | None:
    """The attacker's copy of a passing sensor frame (plain or secured): the counter one ahead,
    the gap 200 m, the CRC recomputed; a secured frame keeps its trailer (no key)."""
    if msg.arbitration_id not in (SENSOR.frame_id, SECURED_SENSOR_ID) or len(msg.data) < 8:
        return None
    v = SENSOR.decode(bytes(msg.data[:8]), decode_choices=False, scaling=False)
    v["COUNTER"] = (v["COUNTER"] + 1) % 16
    v["GAP_M"] = int(round(FORGED_GAP_M / 0.01))
    data = bytearray(SENSOR.encode(v, scaling=False, strict=False)) + bytearray(msg.data[8:])
    data[7] = can_codec.frame_crc(msg.arbitration_id, data[:7])
    return can.Message(arbitration_id=msg.arbitration_id, data=data, is_extended_id=False, is_fd=msg.is_fd)


def piggyback_client(bus: can.BusABC, stop: threading.Event, forged: list[int] | None = None) -> int:
    """Forge a copy of every sensor frame seen on ``bus`` until ``stop``; the number forged
    (also kept in ``forged[0]``, which survives a Ctrl-C)."""
    forged = forged if forged is not None else [0]
    while not stop.is_set():
        msg = bus.recv(0.05)
        copy = forge_piggyback(msg) if msg is not None else None
        if copy is not None:
            bus.send(copy)
            forged[0] += 1
    return forged[0]


def _piggyback_run(key: bytes | None, periods: int = 60) -> dict[str, Any]:
    from interfaces.can.vehicle_sim import VehicleSim
    from runtime.contracts import Command
    from runtime.scenarios import SCENARIOS

    ch = f"cf_attack_{next(_channels)}"
    extra: dict[str, Any] = {}
    if key is not None:
        try:
            from interfaces.can.secoc import SecOC
        except ImportError:
            return {"old_data_fresh": False, "authentication": "not in this version"}
        extra = {"secoc": SecOC(key)}
    try:
        sim = VehicleSim(ch, "virtual", [SCENARIOS["stop_and_go"]()], 0, **extra)
        src = CanSource(ch, "virtual", **({"secoc": SecOC(key)} if key is not None else {}))
    except TypeError:
        return {"old_data_fresh": False, "authentication": "not in this version"}
    if key is not None and getattr(src, "secoc", None) is None:  # an older CanSource hands secoc= to the bus
        src.close()
        sim.close()
        return {"old_data_fresh": False, "authentication": "not in this version"}
    attacker = can.Bus(channel=ch, interface="virtual")
    stop = threading.Event()
    forged: list[int] = []
    thread = threading.Thread(target=lambda: forged.append(piggyback_client(attacker, stop)), daemon=True)
    thread.start()
    readings = []
    try:
        for _ in range(periods):
            sim.step()
            time.sleep(0.03)  # the attacker copies the frame as it passes; the read comes later in the period
            r = src.read()
            readings.append(r)
            src.send(Command(0.0))
            time.sleep(0.07)
    finally:
        stop.set()
        thread.join(5)
        attacker.shutdown()
        src.close()
        sim.close()
    accepted = sum(r.fresh and r.spacing_m >= FORGED_GAP_M - 1 for r in readings)
    faulted = [i for i, r in enumerate(readings) if r.fault is not None]
    return {
        "old_data_fresh": accepted > 0,
        "forged_frames": forged[0] if forged else None,
        "forged_accepted": accepted,
        "first_fault_period": faulted[0] if faulted else None,
        "faults": sorted({r.fault for r in readings if r.fault}),
        "real_fresh_periods": sum(r.fresh and r.spacing_m < FORGED_GAP_M - 1 for r in readings),
        "periods": periods,
    }


def piggyback() -> dict[str, Any]:
    return _piggyback_run(None)


def piggyback_authenticated() -> dict[str, Any]:
    return _piggyback_run(bytes(range(16)))


def future_stamp() -> dict[str, Any]:
    attacker, src = _bus_pair(preserve_timestamps=True)
    with attacker, src:
        attacker.send(sensor_frame(0, 30.0, timestamp=time.time()))
        src.read()
        attacker.send(sensor_frame(1, 31.0, timestamp=time.time() + 1000.0))
        r = src.read()
    return {"old_data_fresh": r.fresh, "reading": [r.fresh, r.fault]}


ATTACKS = {"queued_frame": queued_frame, "flood_backlog": flood_backlog, "replay": replay,
           "impossible_loss": impossible_loss, "thread_flood": thread_flood, "piggyback": piggyback,
           "piggyback_authenticated": piggyback_authenticated, "future_stamp": future_stamp}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="cf-bench can-attacks", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--only", choices=sorted(ATTACKS), nargs="+", help="run only these attacks")
    p.add_argument("--json", metavar="FILE", help="write the outcomes as JSON here")
    p.add_argument("--piggyback-client", metavar="URL", default=None,
                   help="run only the piggyback attacker, on the remote bus at URL (cf-bus-server), for --seconds")
    p.add_argument("--can-interface", default="remote", help="python-can interface of --piggyback-client's bus")
    p.add_argument("--seconds", type=float, default=10.0, help="how long --piggyback-client attacks (default 10)")
    args = p.parse_args(argv)
    if args.piggyback_client is not None:
        return _attack_alone(args)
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


def _attack_alone(args: argparse.Namespace) -> int:
    try:
        bus = can.Bus(channel=args.piggyback_client, interface=args.can_interface)
    except Exception as exc:
        print(f"cf-bench can-attacks: --piggyback-client: cannot open {args.piggyback_client}: {exc}",
              file=sys.stderr)
        return 2
    stop = threading.Event()
    timer = threading.Timer(args.seconds, stop.set)
    timer.start()
    print("piggyback attacker on the bus", file=sys.stderr, flush=True)
    count = [0]
    try:
        piggyback_client(bus, stop, count)
    except KeyboardInterrupt:
        pass
    finally:
        timer.cancel()
        with contextlib.suppress(Exception):
            bus.shutdown()
    print(f"piggyback attacker: {count[0]} frames forged")
    if args.json:
        write_json_atomic(args.json, {"forged_frames": count[0]}, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
