"""``heliform-gcs fly``: a whole SITL formation flight, end to end.

It validates the scenario and its formation, starts the simulator and one
companion per helicopter as child processes, assigns every role (retrying
until each is acknowledged), shows simulated time and the live formation
error while the flight runs, records every MAVLink message it sees or sends
in ``flight.tlog``, and at the end (or on Ctrl-C) stops every process it
started, then writes ``summary.json`` and the plots.

``flight.json`` in the run folder holds the addresses of the running
flight; ``heliform-gcs status / assign / reconfigure`` read it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from companion.config.scenario import Scenario
from companion.mav.codec import Codec, mav, split_frames
from companion.mav.protocol import COMPANION_COMPID, GCS_SYSID, ROLE_COMMAND, Role, role_to_command
from companion.mav.signing import Signing, load_signing_key
from groundstation.formation import Formation

GCS_COMPID = mav.MAV_COMP_ID_MISSIONPLANNER  # 190
COMPANION_PORT_OFFSET = 140  # companion N listens on base + 140 + N
REJOIN_S = 10.0  # a restarted companion's way back to its slot
RUNS = Path("runs")


class TlogWriter:
    """MAVLink telemetry log: per frame, a big-endian uint64 of Unix µs and
    the frame's bytes (what MAVProxy writes and mavlogdump.py reads).
    Flushed every write: a killed flight keeps every complete message."""

    def __init__(self, path: Path) -> None:
        self._f = path.open("ab", buffering=0)

    def write(self, data: bytes, when: float | None = None) -> None:
        stamp = int((time.time() if when is None else when) * 1e6).to_bytes(8, "big")
        frames = split_frames(data)
        if frames is None:  # not whole frames: keep the log readable, drop it
            return
        self._f.write(b"".join(stamp + data[a:b] for a, b in frames))

    def close(self) -> None:
        self._f.close()


@dataclass
class GroundLink:
    """The ground station's socket: receives telemetry and status, sends commands."""

    tlog: TlogWriter | None
    port: int = 0
    signing: Signing | None = None
    # 127.0.0.1 for a flight on this machine; "0.0.0.0" to reach other hosts
    # (a socket bound to loopback cannot send off the machine).
    bind_host: str = "127.0.0.1"
    sock: socket.socket = field(init=False)
    codec: Codec = field(init=False)

    def __post_init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind((self.bind_host, self.port))
        except OSError:
            self.sock.bind((self.bind_host, 0))
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        self.codec = Codec(GCS_SYSID, GCS_COMPID, self.signing)

    def send(self, msg, addr: tuple[str, int]) -> None:
        data = self.codec.encode(msg)
        if self.tlog is not None:
            self.tlog.write(data)
        with contextlib.suppress(OSError):
            self.sock.sendto(data, addr)

    def drain(self, timeout: float = 0.0) -> list:
        import select

        out = []
        end = time.monotonic() + timeout
        while True:
            remaining = max(end - time.monotonic(), 0.0)
            ready, _, _ = select.select([self.sock], [], [], remaining)
            if not ready:
                return out
            for _ in range(1000):
                try:
                    data, _ = self.sock.recvfrom(65535)
                except (BlockingIOError, InterruptedError):
                    break
                msgs = self.codec.decode(data)
                if self.tlog is not None and msgs:
                    # The frames that decoded, not the datagram: garbage in
                    # the log would end every reader at the first bad record.
                    self.tlog.write(b"".join(bytes(m.get_msgbuf()) for m in msgs))
                out.extend(msgs)
            if time.monotonic() >= end:
                return out

    def close(self) -> None:
        self.sock.close()


def assign_roles(
    link: GroundLink,
    roles: dict[int, Role],
    addrs: dict[int, tuple[str, int]],
    timeout: float = 15.0,
    retry_s: float = 0.5,
    stop: Callable[[], bool] = lambda: False,
) -> dict[int, tuple[int, int]]:
    """Send every role until acknowledged (or ``stop()``); returns sysid ->
    (result, reason), result -1 for no answer."""
    pending = dict(roles)
    results: dict[int, tuple[int, int]] = {}
    end = time.monotonic() + timeout
    last = -math.inf
    while pending and time.monotonic() < end and not stop():
        if time.monotonic() - last >= retry_s:
            last = time.monotonic()
            for s, r in pending.items():
                link.send(role_to_command(r, s), addrs[s])
        for m in link.drain(0.1):
            # Only the companion's answer: a router (MAVProxy) forwards the
            # command to every component of the system, and others may answer.
            if (
                m.get_type() == "COMMAND_ACK"
                and m.command == ROLE_COMMAND
                and m.get_srcSystem() in pending
                and m.get_srcComponent() == COMPANION_COMPID
            ):
                results[m.get_srcSystem()] = (m.result, m.result_param2)
                del pending[m.get_srcSystem()]
    for s in pending:
        results[s] = (-1, 0)
    return results


def free_base_port(sysids: tuple[int, ...], preferred: int = 14560) -> int:
    """A base port whose vehicle (base + id) and companion (base + 140 + id)
    ports are all free: the standard 14560 when it is."""
    import random

    for base in [preferred] + [random.randrange(20000, 60000, 10) for _ in range(60)]:
        socks = []
        try:
            for p in [base + s for s in sysids] + [base + COMPANION_PORT_OFFSET + s for s in sysids]:
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                s.bind(("127.0.0.1", p))
                socks.append(s)
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise FlightError("no free block of UDP ports on 127.0.0.1 for the vehicles and companions")


class Progress:
    def __init__(self, duration: float, stream=sys.stderr) -> None:
        self.duration = duration
        self.stream = stream
        self.tty = stream.isatty()
        self.last = -math.inf
        self.last_line_t = -math.inf

    def show(self, t: float, err: float, final: bool = False) -> None:
        now = time.monotonic()
        if not final and now - self.last < (0.25 if self.tty else 10.0):
            return
        self.last = now
        frac = min(max(t / self.duration, 0.0), 1.0) if self.duration > 0 else 1.0
        bar = "#" * int(30 * frac) + "." * (30 - int(30 * frac))
        err_txt = f"{err:6.3f} m" if math.isfinite(err) else "   --  "
        line = f"[{bar}] t = {t:6.1f} / {self.duration:g} s   max formation error {err_txt}"
        if self.tty:
            self.stream.write("\r" + line + ("\n" if final else ""))
        else:
            self.stream.write(line + "\n")
        self.stream.flush()


def run_folder(out: str | None) -> Path:
    if out:
        path = Path(out)
        path.mkdir(parents=True, exist_ok=True)
        return path
    RUNS.mkdir(exist_ok=True)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    path = RUNS / stamp
    k = 1
    while path.exists():
        k += 1
        path = RUNS / f"{stamp}-{k}"
    path.mkdir()
    latest = RUNS / "latest"
    try:
        if latest.is_symlink() or latest.exists():
            latest.unlink()
        latest.symlink_to(path.name)
    except OSError:
        pass
    return path


def fly(
    scenario: Scenario,
    formation: Formation,
    out_dir: Path,
    realtime: bool = False,
    duration: float | None = None,
    seed: int | None = None,
    progress: bool = True,
    signing_key: str | None = None,
    allow_unsigned_readonly: bool = False,
    peer_route: Callable[[dict[int, tuple[str, int]]], dict[int, tuple[str, int]]] | None = None,
) -> dict:
    """Fly and analyse; returns the summary (also written to out_dir).
    With ``signing_key`` (a key file) every process signs and checks.
    ``peer_route``, given each companion's listening address, returns the
    address its peers send to instead (a lossy relay: tests/test_lossy.py);
    the ground station still talks to every companion directly."""
    duration = float(duration if duration is not None else scenario.duration_s)
    seed = scenario.seed if seed is None else seed
    base = free_base_port(scenario.sysids)
    tlog = TlogWriter(out_dir / "flight.tlog")
    signing = None
    child_signing: list[str] = []
    if signing_key is not None:
        signing = Signing(load_signing_key(signing_key), allow_unsigned_readonly=allow_unsigned_readonly)
        child_signing = ["--signing-key", str(Path(signing_key).resolve())]
        if allow_unsigned_readonly:
            child_signing.append("--allow-unsigned-readonly")
    link = GroundLink(tlog, 14550, signing)
    py = sys.executable
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    procs: dict[str, subprocess.Popen] = {}
    logs = []
    comp_addr = {s: ("127.0.0.1", base + COMPANION_PORT_OFFSET + s) for s in scenario.sysids}
    flight_info = {
        "scenario": scenario.file,
        "formation": formation.file,
        "seed": seed,
        "duration_s": duration,
        "clock": "realtime" if realtime else "lockstep",
        "gcs": f"127.0.0.1:{link.port}",
        "vehicles": {str(s): f"127.0.0.1:{base + s}" for s in scenario.sysids},
        "companions": {str(s): f"{a[0]}:{a[1]}" for s, a in comp_addr.items()},
        "min_separation_m": formation.min_separation_m,
        "pid": os.getpid(),
        "signed": signing is not None,
    }
    (out_dir / "flight.json").write_text(json.dumps(flight_info, indent=1))
    started = time.monotonic()

    def spawn(name: str, args: list[str]) -> None:
        log = (out_dir / f"{name}.log").open("w")
        logs.append(log)
        procs[name] = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True)

    interrupted = False
    events: list[dict] = []

    def _interrupt(signum, frame):
        nonlocal interrupted
        interrupted = True

    old_int = signal.signal(signal.SIGINT, _interrupt)
    old_term = signal.signal(signal.SIGTERM, _interrupt)
    try:
        sitl = [
            py,
            "-m",
            "sim_backend.cli",
            scenario.file,
            "--base-port",
            str(base),
            "--out",
            f"udpout:127.0.0.1:{link.port}",
            "--duration",
            str(duration),
            "--seed",
            str(seed),
            "--state-log",
            str(out_dir / "states.bin"),
            "--summary",
            str(out_dir / "sitl.json"),
            *child_signing,
        ]
        sitl += ["--clock", "realtime"] if realtime else ["--clock", "lockstep", "--start-gate"]
        spawn("sitl", sitl)
        peer_addr = comp_addr if peer_route is None else peer_route(dict(comp_addr))
        for s in scenario.sysids:
            args = [
                py,
                "-m",
                "companion.cli",
                "--sysid",
                str(s),
                "--config",
                scenario.file,
                "--vehicle",
                f"udpout:127.0.0.1:{base + s}",
                "--listen",
                f"udpin:127.0.0.1:{comp_addr[s][1]}",
                "--network",
                f"udpout:127.0.0.1:{link.port}",
                "--duration",
                str(duration),
                "--summary",
                str(out_dir / f"companion{s}.json"),
                *child_signing,
            ]
            for o in scenario.sysids:
                if o != s:
                    args += ["--network", f"udpout:{peer_addr[o][0]}:{peer_addr[o][1]}"]
            if not realtime:
                args.append("--lockstep")
            spawn(f"companion{s}", args)
        # Roles: every companion must acknowledge before the flight can start.
        # Every companion loads (or, on a cold cache, compiles) its kernels before
        # it answers: on two cores a big group needs more than a minute.
        timeout = max(60.0, 30.0 + 3.0 * len(scenario.sysids))
        results = assign_roles(link, formation.roles, comp_addr, timeout=timeout, stop=lambda: interrupted)
        refused = {s: r for s, r in results.items() if r[0] != mav.MAV_RESULT_ACCEPTED}
        if refused and not interrupted:
            raise FlightError(
                "roles not accepted: "
                + ", ".join(
                    f"{s}: {'no answer' if r[0] < 0 else f'denied (reason {r[1]})'}" for s, r in refused.items()
                )
            )
        bar = Progress(duration) if progress else None
        t_sim, errs = 0.0, {}
        watch = GroupWatch(formation.roles, comp_addr, link, events, out_dir)
        watch.tty = bar is not None and bar.tty
        while procs["sitl"].poll() is None and not interrupted:
            for m in link.drain(0.2):
                kind = m.get_type()
                if kind == "LOCAL_POSITION_NED":
                    t_sim = max(t_sim, m.time_boot_ms / 1000.0)
                elif kind == "NAMED_VALUE_FLOAT" and m.name == "ferr_m" and m.get_srcSystem() != formation.leader:
                    errs[m.get_srcSystem()] = m.value
                elif kind == "NAMED_VALUE_INT" and m.get_srcComponent() == COMPANION_COMPID:
                    watch.status(m, t_sim)
                elif kind == "STATUSTEXT":
                    watch.text(m, t_sim)
            # A companion that dies does not end the flight: its vehicle falls
            # back to its own hover-hold, its followers hold, and a restarted
            # one gets its role again (GroupWatch).
            watch.check(procs, t_sim)
            if bar is not None:
                finite = [v for v in errs.values() if math.isfinite(v)]
                bar.show(t_sim, max(finite) if finite else math.nan)
        code = procs["sitl"].poll()
        if code not in (None, 0) and not interrupted:
            watch.event(t_sim, f"the simulator exited with code {code}; see {out_dir}/sitl.log")
        # Let the companions finish their last step and write their summaries,
        # still listening (after a simulator's death they report the lost link).
        deadline = time.monotonic() + 10
        companions = [p for name, p in procs.items() if name != "sitl"]
        while not interrupted and time.monotonic() < deadline and any(p.poll() is None for p in companions):
            for m in link.drain(0.2):
                if m.get_type() == "STATUSTEXT":
                    watch.text(m, t_sim)
        link.drain(0.1)
        if bar is not None:
            bar.show(t_sim, max([v for v in errs.values() if math.isfinite(v)], default=math.nan), final=True)
    finally:
        stop_all(procs)
        for log in logs:
            log.close()
        link.close()
        tlog.close()
        signal.signal(signal.SIGINT, old_int)
        signal.signal(signal.SIGTERM, old_term)
    wall = time.monotonic() - started
    from groundstation.analysis import summarize

    summary = summarize(out_dir, scenario, formation, seed, wall, interrupted=interrupted)
    summary["ground_station_codec"] = dict(link.codec.counters)  # what it received and rejected
    summary["events"] = events  # companions that died, went silent, came back; the simulator's end
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary


class GroupWatch:
    """What the ground station notices of the group while it flies: a
    companion process that exits, a companion whose status stops (one on
    another host), one that comes back -- and a restarted companion, which
    reports no role, gets its role from the formation again."""

    SILENT_S = 1.0  # status comes at 5 Hz

    def __init__(self, roles: dict[int, Role], addrs: dict[int, tuple[str, int]], link: GroundLink, events, out_dir):
        self.roles, self.addrs, self.link, self.events, self.out_dir = roles, addrs, link, events, out_dir
        self.heard: dict[int, float] = {}
        self.silent: set[int] = set()
        self.exited: set[str] = set()
        self.resend_at: dict[int, float] = {}
        self.resending: set[int] = set()
        self.tty = False

    def event(self, t_sim: float, text: str, sysid: int | None = None) -> None:
        self.events.append({"t_s": round(t_sim, 2), "wall": time.time(), "sysid": sysid, "what": text})
        self.say(f"t = {t_sim:.1f} s: {text}")

    def say(self, text: str) -> None:
        # On a terminal the progress bar holds the line: start a new one.
        print(("\n" if self.tty else "") + f"heliform-gcs: {text}", file=sys.stderr, flush=True)

    def text(self, m, t_sim: float) -> None:
        """Warnings and errors of the group, as they come (holds, failsafes, a lost link)."""
        if m.severity <= mav.MAV_SEVERITY_WARNING:
            who = "vehicle" if m.get_srcComponent() != COMPANION_COMPID else "companion"
            self.say(f"t = {t_sim:.1f} s: {who} {m.get_srcSystem()}: {m.text}")

    def status(self, m, t_sim: float) -> None:
        s, now = m.get_srcSystem(), time.monotonic()
        self.heard[s] = now
        if s in self.silent:
            self.silent.discard(s)
            self.event(t_sim, f"companion {s} is back", s)
        if m.name != "role" or s not in self.roles:
            return
        if m.value >= 0:
            self.resending.discard(s)
        elif now >= self.resend_at.get(s, 0.0):
            if s not in self.resending:
                self.resending.add(s)
                self.event(t_sim, f"companion {s} has no role (restarted?): sending its role again", s)
            self.resend_at[s] = now + 1.0
            # From where it hovers to its slot smoothly: the formation has
            # flown on, and a jump would pull its followers along in a surge.
            role = dataclasses.replace(self.roles[s], transition_s=max(self.roles[s].transition_s, REJOIN_S))
            self.link.send(role_to_command(role, s), self.addrs[s])

    def check(self, procs: dict[str, subprocess.Popen], t_sim: float) -> None:
        now = time.monotonic()
        for name, p in procs.items():
            code = p.poll()
            if name != "sitl" and code not in (None, 0) and name not in self.exited:
                self.exited.add(name)
                how = f"signal {-code}" if code < 0 else f"code {code}"
                self.event(
                    t_sim,
                    f"{name} exited ({how}); its vehicle falls back to hover-hold; see {self.out_dir}/{name}.log",
                    int(name.removeprefix("companion")) if name.startswith("companion") else None,
                )
        for s, heard in self.heard.items():
            if now - heard > self.SILENT_S and s not in self.silent:
                self.silent.add(s)
                self.event(t_sim, f"companion {s} silent for {self.SILENT_S:g} s", s)


class FlightError(RuntimeError):
    """The flight could not go on; the message says why."""


def stop_all(procs: dict[str, subprocess.Popen]) -> None:
    """SIGTERM every child (its own process group), then SIGKILL what stays."""
    for p in procs.values():
        if p.poll() is None:
            try:
                os.killpg(p.pid, signal.SIGTERM)
            except (ProcessLookupError, PermissionError):
                p.terminate()
    end = time.monotonic() + 10
    for p in procs.values():
        try:
            p.wait(timeout=max(end - time.monotonic(), 0.1))
        except subprocess.TimeoutExpired:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                p.kill()
            p.wait(timeout=5)


def role_table(roles: dict[int, Role]) -> dict[str, dict]:
    out = {}
    for s, r in roles.items():
        out[str(s)] = {"scheme": r.scheme, "leaders": list(r.leaders), "desired": [float(v) for v in r.desired]}
    return out


__all__ = ["FlightError", "GroundLink", "TlogWriter", "assign_roles", "fly", "np", "role_table", "run_folder"]
