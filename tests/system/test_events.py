"""Every warning a flight's processes print is in its summary's events.

A lockstep flight of the paper's six (the real fleet) in which helicopter
2's autopilot reboots for 3 s at t = 6 s (docs/fleet.md, "Faults"): its
companion loses its vehicle's states, its followers 4 and 5 hold on a lost
leader, its vehicle's offboard-loss failsafe takes over. During it, a
ground station of the user's own sends companion 6 a role it refuses (to
follow itself). ``heliform-gcs fly`` prints each warning as it comes; the
test holds every printed line to an event of the summary with the same
time, helicopter and text, and finds each kind."""

from __future__ import annotations

import json
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import yaml
from support.flight import free_block

from companion.mav.codec import Codec
from companion.mav.protocol import Role, role_to_command

ROOT = Path(__file__).resolve().parents[2]
FLY = [sys.executable, "-m", "groundstation.cli", "fly", "--no-progress", "--no-plots", "--gcs-out", "none"]
PRINTED = re.compile(r"^heliform-gcs: t = ([0-9.]+) s: (companion|vehicle) (\d+): (.*)$")


def _scenario(tmp_path: Path) -> Path:
    doc = yaml.safe_load((ROOT / "configs" / "paper_triangle6.yaml").read_text())
    doc["helicopter"] = str(ROOT / "configs" / "ikarus_eco.yaml")
    doc["formation"] = str(ROOT / "configs" / "formations" / "triangle6.yaml")
    doc["fleet"] = {**(doc.get("fleet") or {}), "faults": [{"kind": "reboot", "sysid": 2, "at_s": 6, "duration_s": 3}]}
    path = tmp_path / "reboot.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def _refused_role(out: Path, deadline: float) -> None:
    """Companion 6 is asked to lead itself, as any MAVLink ground station
    could ask it: it must refuse."""
    while time.monotonic() < deadline:
        try:
            info = json.loads((out / "flight.json").read_text())
        except (OSError, ValueError):
            info = {}
        if info.get("state") == "flying":
            break
        time.sleep(0.2)
    else:
        raise AssertionError("the flight never started flying")
    host, port = info["companions"]["6"].split(":")
    gcs = Codec(255, 190)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.settimeout(2.0)
    try:
        bad = Role(1, (6,), (4.0, 3.14159, 0.0, 0.0))
        while time.monotonic() < deadline:  # until it answers (it may still be at its start gate)
            sock.sendto(gcs.encode(role_to_command(bad, 6)), (host, int(port)))
            try:
                data, _ = sock.recvfrom(4096)
            except TimeoutError:
                continue
            if any(m.get_type() == "COMMAND_ACK" for m in gcs.decode(data)):
                return
        raise AssertionError("companion 6 never answered the role")
    finally:
        sock.close()


def test_every_printed_warning_is_an_event_with_its_kind(tmp_path):
    out = tmp_path / "run"
    fly = subprocess.Popen(
        [*FLY, str(_scenario(tmp_path)), "--out", str(out), "--duration", "14", "--base-port", str(free_block())],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        _refused_role(out, time.monotonic() + 600)
        _, err = fly.communicate(timeout=900)
    finally:
        if fly.poll() is None:
            fly.kill()
            fly.wait()
    assert fly.returncode == 0, err[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    events = summary["events"]
    printed = [PRINTED.match(line) for line in err.splitlines()]
    printed = [m for m in printed if m]
    assert printed, err[-3000:]
    for m in printed:  # "companion N: text" / "vehicle N: text": what a process sent
        t, who, s, text = float(m[1]), m[2], int(m[3]), m[4]
        what = f"{who} {s}: {text}"
        assert any(e["sysid"] == s and e["what"] == what and abs(e["t_s"] - t) <= 0.051 for e in events), m[0]
    kinds = {(e.get("kind"), e["sysid"]) for e in events}
    assert ("link lost", 2) in kinds, events  # its vehicle rebooted: no states for 3 s
    assert {("hold", 4), ("hold", 5)} <= kinds, events  # its followers: leader lost
    assert ("failsafe", 2) in kinds, events  # the vehicle's offboard-loss failsafe, with its own text
    assert ("refused", 6) in kinds, events
    refusal = next(e for e in events if e.get("kind") == "refused")
    assert "cannot lead itself" in refusal["what"]
    assert all(e["t_s"] <= 14.05 for e in events)
