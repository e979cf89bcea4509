"""Bad input to heliform-gcs ends in one clear message, never a traceback:
files that are not flight logs, busy ports, bad addresses, a finished or a
signed flight; and every JSON it writes is strict JSON (RFC 8259)."""

from __future__ import annotations

import json
import math
import os
import socket
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from support.flight import free_block

from companion.mav.codec import Codec, mav
from companion.mav.protocol import COMPANION_COMPID
from groundstation.analysis import read_tlog
from groundstation.flight import COMPANION_PORT_OFFSET, TlogWriter, finite_or_none, strict_json

ROOT = Path(__file__).resolve().parents[2]
GCS = [sys.executable, "-m", "groundstation.cli"]


def strict_loads(text: str):
    """json.loads that refuses NaN and Infinity, as RFC 8259 and strict parsers do."""
    return json.loads(text, parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))


def gcs(*args: str, cwd: Path = ROOT, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([*GCS, *args], cwd=cwd, capture_output=True, text=True, timeout=timeout)


def one_message(res: subprocess.CompletedProcess) -> str:
    """The single line of stderr, checked to be a message and not a traceback."""
    assert "Traceback" not in res.stderr, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("heliform-gcs: "), lines[0]
    return lines[0]


def test_strict_json_writes_null_for_what_is_not_finite():
    data = {"a": math.nan, "b": [1.0, math.inf, -math.inf], "c": {"d": 2}, "e": None, "f": "x"}
    text = strict_json(data)
    assert strict_loads(text) == {"a": None, "b": [1.0, None, None], "c": {"d": 2}, "e": None, "f": "x"}
    assert finite_or_none((math.nan, 3)) == [None, 3]
    with pytest.raises(ValueError):
        strict_loads('{"a": NaN}')  # the checker itself refuses what json.dumps writes by default


# ---------------------------------------------------------------- plot


def _synthetic_tlog(path: Path, garbage_after: int | None = None, positions: bool = True) -> int:
    """A tlog of a vehicle's 10 Hz positions and a follower's status; with
    ``garbage_after`` a torn record of junk after that many frames. Returns
    the number of frames written."""
    vehicle, companion = Codec(1, 1), Codec(2, COMPANION_COMPID)
    log = TlogWriter(path)
    n = 0
    for k in range(50):
        if garbage_after is not None and k == garbage_after:
            log._f.write(b"\x00\x00\x01\x90\x12\x34\x56\x78" + b"\xfd\x30junk that is no frame")
        ms = k * 100
        if positions:
            log.write(vehicle.encode(mav.MAVLink_local_position_ned_message(ms, 0.1 * k, 0.0, -10.0, 1.0, 0, 0)))
            n += 1
        log.write(companion.encode(mav.MAVLink_named_value_float_message(ms, b"ferr_m", 0.1)))
        n += 1
    log.close()
    return n


def test_plot_refuses_a_file_that_is_not_a_tlog(tmp_path):
    passwd = tmp_path / "passwd"
    passwd.write_text("root:x:0:0:root:/root:/bin/bash\ndaemon:x:1:1:daemon:/usr/sbin:/usr/sbin/nologin\n")
    res = gcs("plot", str(passwd))
    assert res.returncode == 2
    assert "not a MAVLink telemetry log" in one_message(res)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["passwd"]  # no figures written
    empty = tmp_path / "empty.tlog"
    empty.write_bytes(b"")
    res = gcs("plot", str(empty))
    assert res.returncode == 2 and "no flight data" in one_message(res)
    res = gcs("plot", str(tmp_path))
    assert res.returncode == 2 and "a folder, not a tlog" in one_message(res)


def test_plot_refuses_a_tlog_without_flight_data(tmp_path):
    tlog = tmp_path / "status_only.tlog"
    _synthetic_tlog(tlog, positions=False)
    res = gcs("plot", str(tlog))
    assert res.returncode == 2
    assert "no flight data to plot (50 MAVLink messages, no vehicle position)" in one_message(res)
    assert not list(tmp_path.glob("*.png"))


def test_the_tlog_reader_reads_past_a_damaged_record(tmp_path):
    """pymavlink's reader resynchronises after junk; the hand-written one
    stopped there."""
    tlog = tmp_path / "damaged.tlog"
    n = _synthetic_tlog(tlog, garbage_after=20)
    messages = read_tlog(tlog)
    positions = [m for _, m in messages if m.get_type() == "LOCAL_POSITION_NED"]
    # The junk starts like a frame of 48 bytes: the frame right after it can
    # go with it, every other one is read, before and after.
    assert n - 1 <= len(messages) <= n
    got = {round(m.x, 3) for m in positions}
    assert {round(0.1 * k, 3) for k in range(50) if k != 20} <= got
    stamps = [w for w, _ in messages]
    assert stamps == sorted(stamps) and abs(stamps[0] - __import__("time").time()) < 3600


def test_the_fast_tlog_reader_agrees_with_pymavlinks(tmp_path):
    """Reference: pymavlink's tlog reader, on a log of whole records of
    every kind a flight writes (the fast reader's case), and the same log
    cut short in its last record (a killed flight's)."""
    from groundstation.analysis import _read_resync, _whole_records

    tlog = tmp_path / "flight.tlog"
    _synthetic_tlog(tlog)
    log = TlogWriter(tlog)
    companion = Codec(2, 191)
    log.write(companion.encode(mav.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3)))
    log.write(companion.encode(mav.MAVLink_named_value_int_message(10, b"cstate", 3)))
    log.write(companion.encode(mav.MAVLink_trajectory_representation_bezier_message(5, 5, *([0.5] * 5,) * 5)))
    log.close()
    data = tlog.read_bytes()
    for cut in (data, data[:-3]):
        (tmp_path / "cut.tlog").write_bytes(cut)
        want = _read_resync(str(tmp_path / "cut.tlog"))
        got = _whole_records(cut)
        assert len(got) == len(want) > 50
        for (ta, a), (tb, b) in zip(got, want, strict=True):
            assert ta == tb and a.get_type() == b.get_type() and a.get_srcSystem() == b.get_srcSystem()
            assert str(a.to_dict()) == str(b.to_dict())


def test_plot_out_creates_its_folder(tmp_path):
    pytest.importorskip("matplotlib")
    tlog = tmp_path / "flight.tlog"
    _synthetic_tlog(tlog)
    out = tmp_path / "figures" / "nested"
    res = gcs("plot", str(tlog), "--out", str(out))
    assert res.returncode == 0, res.stderr
    assert "Traceback" not in res.stderr and "Warning" not in res.stderr
    assert (out / "trajectories.png").stat().st_size > 5_000
    assert (out / "errors.png").exists()


# ---------------------------------------------------------------- fly: ports


def test_fly_on_busy_ports_says_which(tmp_path):
    """A real socket on vehicle 2's port of the chosen base: one message
    naming the port, exit 2, nothing started."""
    base = free_block()
    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", base + 2))
    try:
        res = gcs(
            "fly",
            str(ROOT / "configs" / "two_helicopters.yaml"),
            "--out",
            str(tmp_path / "run"),
            "--base-port",
            str(base),
            "--no-progress",
            cwd=tmp_path,
        )
    finally:
        busy.close()
    assert res.returncode == 2
    msg = one_message(res)
    assert f"UDP port {base + 2} (vehicle 2) already in use" in msg
    assert not (tmp_path / "run" / "flight.json").exists()
    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", base + COMPANION_PORT_OFFSET + 1))
    try:
        res = gcs("fly", str(ROOT / "configs" / "two_helicopters.yaml"), "--base-port", str(base), cwd=tmp_path)
    finally:
        busy.close()
    assert res.returncode == 2 and f"{base + COMPANION_PORT_OFFSET + 1} (companion 1)" in one_message(res)
    res = gcs("fly", str(ROOT / "configs" / "two_helicopters.yaml"), "--base-port", "65500", cwd=tmp_path)
    assert res.returncode == 2 and "outside 1..65535" in one_message(res)


# ---------------------------------------------------------------- live commands


@pytest.mark.parametrize(
    ("address", "words"),
    [
        ("2=no-such-host.invalid:14600", "cannot resolve host"),
        ("2=127.0.0.1:99999", "outside 1..65535"),
        ("2=127.0.0.1:port", "is not a number"),
        ("two=127.0.0.1:14600", "expected SYSID=HOST:PORT"),
    ],
)
@pytest.mark.parametrize("command", ["status", "assign", "reconfigure"])
def test_live_commands_with_a_bad_address(command, address, words):
    extra = {
        "status": [],
        "assign": ["2", "--scheme", "l-alpha", "--leader", "1", "--params", "4,180,0,0"],
        "reconfigure": [str(ROOT / "configs" / "formations" / "line6.yaml")],
    }[command]
    res = gcs(command, *extra, "--companion", address)
    assert res.returncode == 2
    assert words in one_message(res)


def test_live_commands_against_a_busy_port_that_is_no_companion():
    """A real socket where the companion should be, that never answers."""
    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", 0))
    addr = f"2=127.0.0.1:{busy.getsockname()[1]}"
    try:
        st = gcs("status", "--companion", addr)
        asg = gcs("assign", "2", "--scheme", "l-alpha", "--leader", "1", "--params", "4,180,0,0", "--companion", addr)
    finally:
        busy.close()
    assert st.returncode == 1 and "no answer" in st.stdout and "Traceback" not in st.stderr
    assert asg.returncode == 1 and "helicopter 2: no answer" in asg.stdout and "Traceback" not in asg.stderr


def _flight_folder(root: Path, **info) -> Path:
    run = root / "runs" / "20260101-000000"
    run.mkdir(parents=True)
    doc = {
        "companions": {"1": "127.0.0.1:45001", "2": "127.0.0.1:45002"},
        "vehicles": {"1": "127.0.0.1:44861", "2": "127.0.0.1:44862"},
        "signed": False,
        **info,
    }
    (run / "flight.json").write_text(json.dumps(doc))
    (root / "runs" / "latest").symlink_to(run.name)
    return run


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


@pytest.mark.parametrize(
    ("info", "summary", "why"),
    [
        ({"state": "over"}, False, "its ground station ended it"),
        ({"state": "flying"}, True, "its summary is written"),
        ({"state": "flying", "pids": {"gcs": 0}}, False, "none of its processes is running"),
    ],
)
def test_status_of_a_stale_flight_says_there_is_none(tmp_path, info, summary, why):
    if "pids" in info:
        info = {**info, "pids": {"gcs": _dead_pid(), "sitl": _dead_pid()}}
    run = _flight_folder(tmp_path, **info)
    if summary:
        (run / "summary.json").write_text("{}")
    for command in (["status"], ["status", "--json"], ["assign", "2", "--scheme", "leader"]):
        res = gcs(*command, cwd=tmp_path)
        assert res.returncode == 2, res
        msg = one_message(res)
        assert "no running flight" in msg and why in msg
        assert res.stdout == ""


def test_status_of_a_signed_flight_asks_for_the_key(tmp_path):
    _flight_folder(tmp_path, state="flying", signed=True, pids={"gcs": os.getpid()})
    res = gcs("status", cwd=tmp_path)
    assert res.returncode == 2
    msg = one_message(res)
    assert "the flight is signed" in msg and "--signing-key" in msg


def test_a_broken_flight_file_is_one_message(tmp_path):
    run = _flight_folder(tmp_path, state="flying")
    for text in ("[1, 2]", '{"companions": 3}', '{"companions": {"1": 5}}', '{"companions": {"x": "a:1"}}', "\xff"):
        (run / "flight.json").write_text(text, encoding="latin-1")
        res = gcs("status", cwd=tmp_path)
        assert res.returncode == 2 and "not a flight file" in one_message(res), text


class StatusCompanion:
    """A companion that answers a ground station's heartbeat with status
    values of which some are not known yet (NaN), as at a flight's start."""

    def __init__(self, sysid: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.codec = Codec(sysid, COMPANION_COMPID)
        self.port = self.sock.getsockname()[1]
        self._stop = False
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self._stop:
            try:
                data, addr = self.sock.recvfrom(65535)
            except TimeoutError:
                continue
            if any(m.get_type() == "HEARTBEAT" for m in self.codec.decode(data)):
                frames = [
                    self.codec.encode(mav.MAVLink_named_value_float_message(0, b"ferr_m", math.nan)),
                    self.codec.encode(mav.MAVLink_named_value_float_message(0, b"solve_us", math.inf)),
                    self.codec.encode(mav.MAVLink_named_value_int_message(0, b"cstate", 0)),
                ]
                self.sock.sendto(b"".join(frames), addr)

    def close(self) -> None:
        self._stop = True
        self.thread.join(timeout=5)
        self.sock.close()


def test_status_json_is_strict_json():
    c = StatusCompanion(3)
    try:
        res = gcs("status", "--json", "--companion", f"3=127.0.0.1:{c.port}")
    finally:
        c.close()
    assert res.returncode == 0, res.stderr
    rows = strict_loads(res.stdout)
    values = rows["3"]["companion"]
    assert values["ferr_m"] is None and values["solve_us"] is None and values["cstate"] == 0


def test_a_signed_flights_tlog_is_read_without_its_key(tmp_path):
    """A signed flight's log holds signed frames; reading it needs no key
    (the signature protects the link, not the file)."""
    from companion.mav.signing import Signing

    tlog = tmp_path / "signed.tlog"
    codec = Codec(1, 1, Signing(bytes(range(32))))
    log = TlogWriter(tlog)
    for k in range(20):
        log.write(codec.encode(mav.MAVLink_local_position_ned_message(k * 100, float(k), 0.0, -10.0, 0.0, 0.0, 0.0)))
    log.close()
    messages = read_tlog(tlog)
    assert [m.x for _, m in messages] == [float(k) for k in range(20)]
