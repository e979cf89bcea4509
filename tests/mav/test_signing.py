"""MAVLink 2 signing: key files, the codec's policy
against pymavlink's own signer and verifier, the SITL and a whole flight."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import pytest
from support.mavclient import MavClient
from support.sitl import quiet_scenario, running

from companion.mav.codec import Codec, mav
from companion.mav.signing import KeyFileError, Signing, key_from_passphrase, load_signing_key, signing_timestamp
from sim_backend.vehicle import OFFBOARD

KEY = bytes(range(32))
OTHER = bytes(range(1, 33))


def pymavlink_signer(key: bytes, sysid: int = 255, compid: int = 190, link_id: int = 7, stamp: int | None = None):
    """pymavlink's own MAVLink object, signing as MAVProxy does: the
    reference implementation our codec must agree with."""
    m = mav.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    m.signing.secret_key = key
    m.signing.sign_outgoing = True
    m.signing.link_id = link_id
    m.signing.timestamp = signing_timestamp() if stamp is None else stamp
    return m


def arm(target: int = 1):
    return mav.MAVLink_command_long_message(target, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)


def write_key(path, data: bytes, mode: int = 0o600):
    path.write_bytes(data)
    os.chmod(path, mode)
    return path


# ---------------------------------------------------------------- key files


def test_key_files_raw_hex_and_passphrase(tmp_path):
    assert load_signing_key(write_key(tmp_path / "raw", KEY)) == KEY
    assert load_signing_key(write_key(tmp_path / "hex", KEY.hex().encode() + b"\n")) == KEY
    # MAVProxy's 'signing key PASSPHRASE': SHA-256 of the passphrase (its signing module).
    import hashlib

    assert load_signing_key(write_key(tmp_path / "pw", b"correct horse\n")) == hashlib.sha256(b"correct horse").digest()
    assert key_from_passphrase("correct horse") == hashlib.sha256(b"correct horse").digest()


@pytest.mark.parametrize(
    ("case", "data", "mode", "message"),
    [
        ("others can read", KEY, 0o644, "permissions 0644 let others read the signing key; run chmod 600 {p}"),
        ("group can read", KEY, 0o640, "permissions 0640 let others read the signing key; run chmod 600 {p}"),
        ("empty", b"  \n", 0o600, "the signing key file is empty"),
        ("binary, wrong size", b"\xff" * 31, 0o600, "31 bytes: not a 32-byte key, hex digits or a passphrase"),
    ],
)
def test_bad_key_files_give_one_message(tmp_path, case, data, mode, message):
    p = write_key(tmp_path / "k", data, mode)
    with pytest.raises(KeyFileError) as info:
        load_signing_key(p)
    assert str(info.value) == f"{p}: " + message.format(p=p)


def test_missing_key_file(tmp_path):
    with pytest.raises(KeyFileError, match=r"nope: cannot read the signing key: No such file or directory$"):
        load_signing_key(tmp_path / "nope")


def test_keygen_writes_an_owner_only_key_and_keeps_an_existing_one(tmp_path):
    key = tmp_path / "fleet.key"
    cmd = [sys.executable, "-m", "groundstation.cli", "keygen", str(key)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert os.stat(key).st_mode & 0o777 == 0o600
    first = key.read_bytes()
    assert len(first) == 32 and "key id" in r.stdout
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip() == f"heliform-gcs: {key}: exists; keep it, or overwrite it with --force"
    assert key.read_bytes() == first
    r = subprocess.run([*cmd, "--force", "--passphrase", "pw"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and load_signing_key(key) == key_from_passphrase("pw")


# ---------------------------------------------------------------- the codec


def test_our_signed_frames_verify_with_pymavlink():
    ours = Codec(3, 1, Signing(KEY))
    ref = mav.MAVLink(None)
    ref.signing.secret_key = KEY
    for k in range(20):
        data = ours.encode(mav.MAVLink_local_position_ned_message(k, 1.0, 2.0, -3.0, 0, 0, 0))
        data += ours.encode_values(mav.MAVLink_attitude_message, k, 0.1, 0.2, 0.3, 0, 0, 0)
        msgs = ref.parse_buffer(data)
        assert [m.get_type() for m in msgs] == ["LOCAL_POSITION_NED", "ATTITUDE"]
        assert all(m._signed for m in msgs)  # pymavlink checked the signature and the timestamp
    assert ref.signing.goodsig_count == 40 and ref.signing.badsig_count == 0


def test_pymavlink_signed_frames_accepted_and_everything_else_rejected():
    rx = Codec(1, 1, Signing(KEY))
    good = pymavlink_signer(KEY)
    frame = arm().pack(good)
    assert [m.get_type() for m in rx.decode(frame)] == ["COMMAND_LONG"]
    # The same datagram again: a replay.
    assert rx.decode(frame) == []
    assert rx.counters["replay"] == 1
    # The wrong key, no signature, and a flipped signature byte.
    assert rx.decode(arm().pack(pymavlink_signer(OTHER, link_id=8))) == []
    assert rx.decode(Codec(255, 190).encode(arm())) == []
    forged = bytearray(arm().pack(good))
    forged[-1] ^= 0x40
    assert rx.decode(bytes(forged)) == []
    assert rx.counters["bad_signature"] == 2 and rx.counters["unsigned_rejected"] == 1
    # A stream first heard with a timestamp two minutes old: a recorded frame.
    stale = pymavlink_signer(KEY, link_id=9, stamp=signing_timestamp(time.time() - 120))
    assert rx.decode(arm().pack(stale)) == []
    assert rx.counters["replay"] == 2
    # The hot-path decoder (state and actuator messages) applies the same policy.
    act = mav.MAVLink_set_actuator_control_target_message(0, 0, 1, 1, [0.0] * 8)
    assert len(rx.decode(act.pack(good))) == 1
    assert rx.decode(Codec(255, 190).encode(act)) == []
    assert rx.counters["unsigned_rejected"] == 2 and rx.counters["rx_messages"] == 2


def test_a_forged_future_timestamp_does_not_lock_the_real_sender_out():
    """pymavlink moves a stream's timestamp before it checks the signature;
    ours checks first, so an attacker without the key cannot make every
    later genuine frame look like a replay."""
    rx = Codec(1, 1, Signing(KEY))
    good = pymavlink_signer(KEY)
    assert len(rx.decode(arm().pack(good))) == 1
    future = bytearray(arm().pack(good))
    stamp = signing_timestamp() + 10**9  # ~3 hours ahead
    future[-12:-6] = stamp.to_bytes(6, "little")  # the signature no longer matches
    assert rx.decode(bytes(future)) == [] and rx.counters["bad_signature"] == 1
    assert len(rx.decode(arm().pack(good))) == 1


def test_read_only_policy_lets_unsigned_requests_in_but_not_commands():
    rx = Codec(1, 1, Signing(KEY, allow_unsigned_readonly=True))
    plain = Codec(255, 190)
    hb = mav.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)
    req = mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0)
    missions = mav.MAVLink_mission_request_list_message(1, 1, 0)

    def ftp(opcode: int):
        return mav.MAVLink_file_transfer_protocol_message(0, 1, 1, [0, 0, 1, opcode] + [0] * 247)

    # FTP's OpenFileRO and ReadFile read; its WriteFile and RemoveFile do not.
    reads = (hb, req, mav.MAVLink_param_request_list_message(1, 1), missions, ftp(4), ftp(5))
    for msg in reads:
        assert len(rx.decode(plain.encode(msg))) == 1
    mode = mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 2, 0, 0, 0, 0, 0)
    act = mav.MAVLink_set_actuator_control_target_message(0, 0, 1, 1, [0.0] * 8)
    interval = mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 331, 1e4, 0, 0, 0, 0, 0)
    upload = mav.MAVLink_mission_count_message(1, 1, 3, 0)
    writes = (arm(), mode, act, interval, upload, ftp(7), ftp(8))
    for msg in writes:
        assert rx.decode(plain.encode(msg)) == []
    assert rx.counters["unsigned_accepted"] == len(reads) and rx.counters["unsigned_rejected"] == len(writes)


# ---------------------------------------------------------------- the SITL


def test_signed_sitl_obeys_only_the_key(params):
    with running(quiet_scenario(), start_gate=True, signing=Signing(KEY)) as (sim, _):
        intruder = MavClient(sim.options.base_port + 1)
        intruder.send(mav.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
        for _ in range(3):
            intruder.send(arm())
            intruder.send(
                mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, OFFBOARD, 0, 0, 0, 0, 0)
            )
        intruder.actuate(params.hover_input * 0, 0, params)
        # An unsigned sender is not a peer: it is told nothing, not even an ACK.
        time.sleep(0.5)
        assert intruder.recv(0.5) == []
        intruder.close()
        v = sim.vehicles[0]
        assert v.codec.counters["unsigned_rejected"] == 8 and v.mode != OFFBOARD
        owner = MavClient(sim.options.base_port + 1, signing=Signing(KEY))
        owner.take_over(params.hover_input, params)
        rows = owner.fly(lambda t, m: params.hover_input, params, 0.5)
        owner.close()
    assert len(rows) >= 45 and v.mode == OFFBOARD
    assert v.codec.counters["bad_signature"] == 0 and v.codec.counters["replay"] == 0


def test_readonly_option_lets_a_keyless_viewer_watch(params):
    with running(quiet_scenario(), clock="realtime", signing=Signing(KEY, allow_unsigned_readonly=True)) as (sim, _):
        viewer = MavClient(sim.options.base_port + 1)
        viewer.send(mav.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
        hb = viewer.wait_for(lambda m: m.get_type() == "HEARTBEAT")
        assert hb.get_srcSystem() == 1
        assert viewer.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION).result == 0
        viewer.send(arm())
        time.sleep(0.3)
        viewer.close()
    assert sim.vehicles[0].codec.counters["unsigned_rejected"] >= 1


# ---------------------------------------------------------------- a flight


@pytest.mark.slow
def test_signed_flight_flies_and_an_unsigned_role_is_refused(tmp_path):
    """``heliform-gcs fly --signing-key`` on two helicopters: the follower
    converges; an unsigned role command from outside changes nothing."""
    from support.flight import ROOT

    key = write_key(tmp_path / "k", KEY)
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "groundstation.cli",
            "fly",
            str(ROOT / "configs" / "two_helicopters.yaml"),
            "--duration",
            "15",
            "--out",
            str(out),
            "--no-progress",
            "--signing-key",
            str(key),
        ],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        end = time.monotonic() + 120
        log = out / "companion2.log"
        # Its socket is open once it prints its addresses.
        while not (log.exists() and "heliform-companion 2:" in log.read_text()) and time.monotonic() < end:
            time.sleep(0.1)
        info = json.loads((out / "flight.json").read_text())
        assert info["signed"] is True
        host, port = info["companions"]["2"].rsplit(":", 1)
        intruder = Codec(255, 190)
        import socket

        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        from companion.mav.protocol import Role, role_to_command

        bogus = role_to_command(Role(1, (1,), (30.0, 0.0, 0.0, 0.0)), 2)
        for _ in range(20):
            s.sendto(intruder.encode(bogus), (host, int(port)))
            time.sleep(0.05)
        s.close()
        stdout, _ = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stdout
    comp = json.loads((out / "companion2.json").read_text())
    assert comp["codec"].get("unsigned_rejected", 0) >= 20, comp["codec"]
    # Every genuine frame verified. A frame delivered twice is a replay by
    # definition and is dropped; a stalled process whose subscription lapsed
    # once caused one in a loaded CI run. More would mean broken timestamps.
    assert comp["codec"].get("bad_signature", 0) == 0 and comp["codec"].get("replay", 0) <= 2, comp["codec"]
    # The role stayed the formation file's: 4 m behind, not the intruder's 30 m.
    assert comp["role"]["desired"][0] == pytest.approx(4.0) and comp["counters"]["roles_taken"] == 1
    summary = json.loads((out / "summary.json").read_text())
    assert summary["helicopters"]["2"]["formation_error"]["last_m"] < 0.15
