"""Authenticated CAN frames (AUTOSAR SecOC: AES-128 CMAC, a freshness value, CAN FD), the key
file, and the CRC against cantools' AUTOSAR E2E profile-2 CRC."""

from __future__ import annotations

import itertools
import os
import random
import subprocess
import sys
from pathlib import Path

import can
import pytest
from cantools.autosar.end_to_end import compute_profile2_crc
from cryptography.hazmat.primitives.ciphers.algorithms import AES128
from cryptography.hazmat.primitives.cmac import CMAC

from interfaces.can import codec as cc
from interfaces.can.faults import Fault, FaultyBus
from interfaces.can.secoc import KeyFileError, SecOC, load_key, write_new_key
from interfaces.can.source import CanSource
from interfaces.can.vehicle_sim import VehicleSim
from runtime.contracts import Command
from tests.interfaces.can.test_source import NO_AGE, event

KEY = bytes(range(16))
BIN = Path(sys.executable).parent
_channels = itertools.count()
SECURED_ID = cc.default_codec().frame_id("CF_SENSOR_SECURED")


def channel() -> str:
    return f"cf_secoc_{os.getpid()}_{next(_channels)}"


def sensor_fields(gap: float = 30.0) -> dict:
    return dict(gap_m=gap, ego_speed_mps=15.0, rel_speed_mps=0.0, lead_valid=True)


def secured(counter: int, secoc: SecOC, gap: float = 30.0) -> bytes:
    codec = cc.default_codec()
    data = codec.encode("CF_SENSOR_SECURED", counter, **sensor_fields(gap))
    return secoc.protect(codec.db.get_message_by_frame_id(SECURED_ID), data)


# --- the frame --------------------------------------------------------------------------------
def test_a_secured_frame_is_the_plain_frame_then_freshness_and_a_truncated_cmac():
    codec = cc.default_codec()
    clock = [1_800_000_000.123456]
    secoc = SecOC(KEY, wall_clock=lambda: clock[0])
    data = secured(5, secoc)
    plain = codec.encode("CF_SENSOR", 5, **sensor_fields())
    assert len(data) == 20 and data[:7] == plain[:7]  # the same signals; the CRC covers the secured id
    assert data[7] == cc.frame_crc(SECURED_ID, data[:7])
    fv = int(clock[0] * 1e6)
    assert int.from_bytes(data[8:12], "big") == fv & 0xFFFFFFFF
    # the MAC: AES-128 CMAC over data id (16 bit), the PDU and the full 64-bit freshness value
    mac = CMAC(AES128(KEY))
    mac.update(SECURED_ID.to_bytes(2, "big") + data[:8] + fv.to_bytes(8, "big"))
    assert data[12:] == mac.finalize()[:8]
    # the DBC describes the trailer: cantools decodes it
    raw = codec.db.get_message_by_frame_id(SECURED_ID).decode(data, scaling=False)
    assert raw["FRESHNESS"] == fv & 0xFFFFFFFF and raw["AUTHENTICATOR"] == int.from_bytes(data[12:], "big")


def test_the_freshness_value_is_rebuilt_nearest_the_receivers_clock():
    secoc = SecOC(KEY)
    now = 1_800_000_000.0
    for offset_s in (-2000.0, -1.0, 0.0, 0.5, 2000.0):  # the 32 bits reach +-35.8 min
        fv = int((now + offset_s) * 1e6)
        assert secoc.full_freshness(fv & 0xFFFFFFFF, 32, now) == fv


def checker(secoc: SecOC) -> cc.RxChecker:
    return cc.RxChecker("CF_SENSOR_SECURED", period_s=0.1, secoc=secoc)


def in_a_period(chk: cc.RxChecker, data: bytes) -> cc.RxResult:
    chk.begin_period(None)
    r = chk.check(SECURED_ID, data)
    chk.end_period()
    return r


def test_forged_replayed_and_future_frames_are_refused():
    clock = [1_800_000_000.0]
    sender, receiver = SecOC(KEY, wall_clock=lambda: clock[0]), SecOC(KEY, wall_clock=lambda: clock[0])
    chk = checker(receiver)
    frames = []
    for k in range(3):
        clock[0] += 0.1
        frames.append(secured(k, sender))
        assert in_a_period(chk, frames[-1]).ok
    # a copy with a new gap and the counter one ahead, CRC recomputed: the MAC no longer matches
    forged = bytearray(frames[-1])
    codec = cc.default_codec()
    forged[:8] = codec.encode("CF_SENSOR", 3, **sensor_fields(200.0))[:8]
    forged[7] = cc.frame_crc(SECURED_ID, forged[:7])
    assert in_a_period(chk, bytes(forged)).status == cc.AUTH
    # the genuine frame again: authentic, but not fresh
    assert in_a_period(chk, frames[-1]).status == cc.FRESHNESS
    # a sender whose clock is ahead of the receiver's: future
    ahead = SecOC(KEY, wall_clock=lambda: clock[0] + 1.0)
    assert in_a_period(chk, secured(3, ahead)).status == cc.FUTURE
    # another key: auth
    assert in_a_period(chk, secured(3, SecOC(bytes(16), wall_clock=lambda: clock[0]))).status == cc.AUTH
    assert (chk.counts.auth, chk.counts.freshness, chk.counts.future_stamp, chk.counts.accepted) == (2, 1, 1, 3)


def test_a_frame_refused_for_a_future_freshness_value_was_sent_and_is_no_loss():
    clock = [1_800_000_000.0]
    sender, receiver = SecOC(KEY, wall_clock=lambda: clock[0]), SecOC(KEY, wall_clock=lambda: clock[0])
    chk = checker(receiver)
    assert in_a_period(chk, secured(0, sender)).ok
    clock[0] += 0.1
    assert in_a_period(chk, secured(1, SecOC(KEY, wall_clock=lambda: clock[0] + 1.0))).status == cc.FUTURE
    clock[0] += 0.1
    chk.begin_period(None)  # counter 2 never arrives
    chk.end_period()
    clock[0] += 0.1
    r = in_a_period(chk, secured(3, sender))
    assert r.ok and r.lost == 1 and chk.counts.frames_lost == 1


def test_a_genuine_frame_held_back_is_aged_by_its_authenticated_freshness():
    """An attacker that delays a genuine frame (and restamps it on the bus) cannot hide its age:
    the freshness value says when the sender sent it."""
    clock = [1_800_000_000.0]
    sender, receiver = SecOC(KEY, wall_clock=lambda: clock[0]), SecOC(KEY, wall_clock=lambda: clock[0])
    chk = checker(receiver)
    held = secured(0, sender)
    clock[0] += 0.5
    chk.begin_period(100.0)
    r = chk.check(SECURED_ID, held, rx_time_s=100.0, stamp_age_s=0.0)  # "just arrived", says the bus
    assert r.status == cc.AGED
    assert chk.counts.aged == 1 and chk.counts.rejected == 1
    # sent now (its freshness value says so), received now: taken, within the one-period age limit
    r = chk.check(SECURED_ID, secured(1, sender), rx_time_s=100.0, stamp_age_s=0.0)
    assert r.ok and chk.counts.aged == 1
    chk.end_period()


def test_a_freshness_value_up_to_the_tolerance_ahead_is_taken():
    """The future limit is inclusive: exactly ``FUTURE_TOLERANCE_S`` ahead (a value whose float
    difference is exact: receiver at 0 s, sender at 0.01 s) is taken, one microsecond more is not."""
    receiver = SecOC(KEY, wall_clock=lambda: 0.0)
    at_limit = SecOC(KEY, wall_clock=lambda: cc.FUTURE_TOLERANCE_S)
    assert in_a_period(checker(receiver), secured(0, at_limit)).ok
    beyond = SecOC(KEY, wall_clock=lambda: cc.FUTURE_TOLERANCE_S + 1e-6)
    assert in_a_period(checker(receiver), secured(0, beyond)).status == cc.FUTURE


def _sent_behind(behind_s: float, stamp_age_s: float, deadline_after_rx_s: float) -> str:
    """The verdict on a secured frame whose freshness value is ``behind_s`` older than the
    receiver's clock, received at 1 s with a bus stamp ``stamp_age_s`` old, for a deadline
    ``deadline_after_rx_s`` later; the age limit is 0.125 s (dyadic: every difference is exact)."""
    now = 1_800_000_000.0
    chk = cc.RxChecker("CF_SENSOR_SECURED", period_s=0.125, secoc=SecOC(KEY, wall_clock=lambda: now))
    chk.begin_period(1.0 + deadline_after_rx_s)
    return chk.check(SECURED_ID, secured(0, SecOC(KEY, wall_clock=lambda: now - behind_s)), rx_time_s=1.0,
                     stamp_age_s=stamp_age_s).status


def test_the_age_of_a_secured_frame_is_the_part_its_bus_stamp_does_not_explain():
    """Sent-time estimate: the arrival less the freshness age beyond the stamp's age. Sent 62.5 ms
    ago by its freshness value, stamped 31.25 ms ago: sent 31.25 ms before arrival, so a deadline
    93.75 ms after arrival makes it exactly the 125 ms limit old (taken: the limit is inclusive);
    were the stamp ignored, or its age added, it would be older."""
    assert _sent_behind(0.0625, 0.03125, 0.09375) == cc.OK
    assert _sent_behind(0.0625, 0.0, 0.09375) == cc.AGED  # the same frame without a bus stamp's age
    assert _sent_behind(0.0625, None, 0.09375) == cc.AGED  # no stamp at all
    assert _sent_behind(0.0, 0.0, 0.125) == cc.OK  # exactly at the limit by arrival alone
    assert _sent_behind(0.25, 0.0, 0.0) == cc.AGED  # sent before arrival: older, never younger
    assert _sent_behind(0.0, 0.0625, 0.09375) == cc.OK  # a stamp older than the freshness age adds nothing


def test_a_secured_frame_refused_as_aged_was_sent_and_is_no_loss():
    """Counter 1 comes aged by its freshness value, counter 2 never comes, counter 3 is taken:
    one frame lost (2), since the sender did send 1."""
    base = 1_800_000_000.0
    clock = [base]
    receiver = SecOC(KEY, wall_clock=lambda: clock[0])
    chk = checker(receiver)

    def period(p: int, data: bytes | None) -> cc.RxResult | None:
        clock[0] = base + 0.1 * p
        chk.begin_period(100.0 + 0.1 * p)
        r = None if data is None else chk.check(SECURED_ID, data, rx_time_s=100.0 + 0.1 * p, stamp_age_s=0.0)
        chk.end_period()
        return r

    def sent_at(counter: int, t_s: float) -> bytes:
        return secured(counter, SecOC(KEY, wall_clock=lambda: t_s))

    assert period(0, sent_at(0, base - 0.09)).ok  # 90 ms old: within the limit
    # newer than counter 0 by its freshness value, but 150 ms old at its period's deadline
    assert period(1, sent_at(1, base - 0.05)).status == cc.AGED
    assert period(2, None) is None
    r = period(3, sent_at(3, base + 0.3))
    assert r.ok and r.lost == 1 and chk.counts.frames_lost == 1 and chk.counts.aged == 1


def test_a_receiver_of_secured_frames_needs_the_key():
    with pytest.raises(ValueError, match="needs the key"):
        cc.RxChecker("CF_SENSOR_SECURED")


# --- end to end on a real python-can bus -------------------------------------------------------
def run_secured(faults: list[Fault], steps: int = 200, key_sim: bytes = KEY, key_src: bytes = KEY):
    ch = channel()
    faulty = FaultyBus(can.Bus(channel=ch, interface="virtual"), faults, target_id=SECURED_ID)
    readings = []
    with VehicleSim(ch, "virtual", [event()], bus=faulty, secoc=SecOC(key_sim), max_age_s=NO_AGE) as sim, \
            CanSource(ch, "virtual", secoc=SecOC(key_src), max_age_s=NO_AGE) as src:
        for _ in range(steps):
            sim.step()
            r = src.read()
            readings.append(r)
            src.send(Command(0.0 if r.spacing_m != r.spacing_m else 0.1 * (r.spacing_m - 25.0)))
        return src, sim, faulty, readings


def test_with_authentication_the_piggyback_attack_gets_no_forged_frame_accepted():
    """Forged copies with the counter one ahead and a 200 m gap after every real frame for 150
    periods: every one refused (auth), every real frame taken, no period a fault."""
    src, sim, faulty, readings = run_secured([Fault.piggyback(start=20, frames=150)])
    assert faulty.injected.piggybacked == 150 and src.counts.auth == 150
    assert src.counts.accepted == 200 and src.counts.two_senders == 0
    assert all(r.fresh and r.fault is None and r.spacing_m < 200.0 for r in readings)
    assert sim.counts.accepted == 199  # the commands were authenticated too
    expected = faulty.expected_rx_counts()
    assert (expected["auth"], expected["two_senders"]) == (150, 0)


def test_with_authentication_unauthenticated_frames_are_ignored():
    ch = channel()
    with can.Bus(channel=ch, interface="virtual") as attacker, CanSource(ch, "virtual", secoc=SecOC(KEY)) as src:
        attacker.send(can.Message(arbitration_id=cc.SENSOR_FRAME_ID, is_extended_id=False,
                                  data=cc.default_codec().encode("CF_SENSOR", 0, **sensor_fields(200.0))))
        r = src.read()
    assert not r.fresh and src.counts.accepted == 0 and src.counts.ignored == 1


def test_different_keys_never_talk():
    src, sim, _, readings = run_secured([], steps=20, key_src=bytes(16))
    assert src.counts.accepted == 0 and src.counts.auth == 20 and not any(r.fresh for r in readings)


# --- the key file --------------------------------------------------------------------------------
def test_key_files_are_made_private_and_checked(tmp_path):
    path = write_new_key(tmp_path / "can.key")
    assert (path.stat().st_mode & 0o777) == 0o600 and len(load_key(path)) == 16
    with pytest.raises(FileExistsError):
        write_new_key(path)  # never overwritten
    path.chmod(0o644)
    with pytest.raises(KeyFileError, match="group or others may access it"):
        load_key(path)
    bad = tmp_path / "bad.key"
    bad.write_text("not hex\n")
    bad.chmod(0o600)
    with pytest.raises(KeyFileError, match="32 hex digits"):
        load_key(bad)
    with pytest.raises(KeyFileError):
        load_key(tmp_path / "missing.key")


@pytest.mark.parametrize("command", ["cf-runtime", "cf-vehicle-sim"])
def test_a_key_file_others_can_read_is_one_line_and_exit_2(tmp_path, command):
    key = write_new_key(tmp_path / "can.key")
    key.chmod(0o640)
    argv = (["--source", "cf_key_ch", "--can-interface", "virtual", "--no-rerun"] if command == "cf-runtime"
            else ["--channel", "cf_key_ch", "--can-interface", "virtual", "--seconds", "0.1"])
    r = subprocess.run([str(BIN / command), *argv, "--can-key", str(key)], capture_output=True, text=True,
                       timeout=120, cwd=tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "--can-key" in r.stderr and "group or others may access it" in r.stderr, r.stderr


# --- the CRC ----------------------------------------------------------------------------------------
def test_the_crc_is_bit_identical_to_cantools_profile_2_crc():
    """cantools' E2E profile-2 CRC is CRC8H2F over payload[1:] and the data id: the same CRC. It
    is not used for the frames because it runs ~15 times slower (crccheck, pure Python per byte),
    which a flood's receive budget would feel."""
    rnd = random.Random(0)
    for _ in range(500):
        payload = bytes(rnd.randrange(256) for _ in range(rnd.randrange(2, 16)))
        data_id = rnd.randrange(256)
        assert compute_profile2_crc(payload, data_id) == cc.crc8_h2f(payload[1:] + bytes([data_id]))

