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
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from companion.config.scenario import Scenario
from companion.mav.codec import mav, split_frames
from companion.mav.link import AddressError
from companion.mav.protocol import (
    COMPANION_COMPID,
    COMPANION_PORT_OFFSET,
    ROLE_COMMAND,
    Role,
    role_to_command,
)
from companion.mav.signing import Signing, load_signing_key
from groundstation import launch
from groundstation.formation import Formation
from groundstation.router import GroundLink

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


EXIT_BREACH = 3  # fly's exit code for a flight that flew but came closer than min_separation_m
EXIT_STALLED = 4  # fly's exit code for a flight ended because its simulated time stopped (StallWatch)
GCS_OUT_DEFAULT = "udpout:127.0.0.1:14550"  # where a user's ground station (MAVProxy, QGroundControl) listens


def parse_gcs_out(text: str | None) -> tuple[str, int] | None:
    """``--gcs-out``: a ``udpout:HOST:PORT`` (or ``HOST:PORT``) where a
    user's ground station listens (routed to and from the flight), or
    ``none``; AddressError otherwise."""
    from companion.mav.link import parse_address

    if text is None or text.strip().lower() == "none":
        return None
    addr = parse_address(text)
    if addr.mode != "out":
        raise AddressError(
            f"--gcs-out {text}: the flight sends its telemetry there, so it must be udpout:HOST:PORT "
            "(a ground station listening with udpin:HOST:PORT), or none"
        )
    return addr.sockaddr


NO_ANSWER = -1  # assign_roles: the companion never acknowledged (gone, or silent)
SILENCE_S = 15.0  # a companion heard from by nothing at all for this long is given up
LOADING_NOTE_S = 5.0  # one line for a companion still loading after this long
PROBE_S = 1.0  # readiness probes (REQUEST_MESSAGE for a HEARTBEAT) to a companion not yet ready


def readiness_probe(sysid: int):
    """MAV_CMD_REQUEST_MESSAGE(HEARTBEAT): a companion answers with its
    heartbeat, whose system_status says whether it is still loading (BOOT)."""
    return mav.MAVLink_command_long_message(
        sysid, COMPANION_COMPID, mav.MAV_CMD_REQUEST_MESSAGE, 0, mav.MAVLINK_MSG_ID_HEARTBEAT, 0, 0, 0, 0, 0, 0
    )


def assign_roles(
    link: GroundLink,
    roles: dict[int, Role],
    addrs: dict[int, tuple[str, int]],
    silence_s: float = SILENCE_S,
    retry_s: float = 0.5,
    stop: Callable[[], bool] = lambda: False,
    exited: Callable[[int], bool] = lambda s: False,
    working: Callable[[int], bool] = lambda s: False,
    wait_ready: bool = False,
    on_loading: Callable[[int, bool], None] | None = None,
) -> dict[int, tuple[int, int]]:
    """Send every role until acknowledged (or ``stop()``); returns sysid ->
    (result, reason), result ``NO_ANSWER`` for a companion given up.

    No wall-clock budget: a companion is given up only when ``exited(s)``
    says its process ended or nothing at all was heard from it for
    ``silence_s`` (a heartbeat, a probe's answer, any frame), or, once
    ready, has answered no role command for as long. Before the
    first frame, ``working(s)`` (a local process still using its CPU)
    counts as alive too: a companion that loads its kernels before it
    opens its loop says nothing meanwhile. With ``wait_ready`` no role is
    sent before the companion's heartbeat says it is no longer loading
    (system_status other than MAV_STATE_BOOT), and none before every
    companion still waited for is ready; until then each is probed once a
    second, and after ``LOADING_NOTE_S`` ``on_loading(s, heard)`` is called
    once. A role answered MAV_RESULT_TEMPORARILY_REJECTED (still
    loading) is sent again."""
    start = time.monotonic()
    pending = dict(roles)
    results: dict[int, tuple[int, int]] = {}
    heard = dict.fromkeys(roles, start)
    contact: set[int] = set()
    ready = {s: not wait_ready for s in roles}
    next_send = dict.fromkeys(roles, -math.inf)
    answered: dict[int, float] = {}  # since when a companion sent a role has not answered one
    noted: set[int] = set()
    while pending and not stop():
        now = time.monotonic()
        # All roles together once every companion is ready, leaders first (the
        # order of ``roles``): a follower whose role came long before its
        # leader's would take its first steps without the leader's state.
        all_ready = all(ready[s] for s in pending)
        for s in list(pending):
            if s not in contact and working(s):
                heard[s] = now
            # Heard, but its roles unanswered (a companion that ignores them): as silent.
            deaf = s in answered and now - answered[s] > silence_s
            if exited(s) or now - heard[s] > silence_s or deaf:
                results[s] = (NO_ANSWER, 0)
                del pending[s]
                continue
            if now >= next_send[s]:
                if ready[s] and all_ready:
                    next_send[s] = now + retry_s
                    answered.setdefault(s, now)
                    link.send(role_to_command(pending[s], s), addrs[s])
                elif not ready[s]:
                    next_send[s] = now + PROBE_S
                    link.send(readiness_probe(s), addrs[s])
            if not ready[s] and on_loading is not None and s not in noted and now - start > LOADING_NOTE_S:
                noted.add(s)
                on_loading(s, s in contact)
        for m in link.drain(0.1):
            s = m.get_srcSystem()
            # Only the companion's answer: a router (MAVProxy) forwards the
            # command to every component of the system, and others may answer.
            if s not in pending or m.get_srcComponent() != COMPANION_COMPID:
                continue
            heard[s] = time.monotonic()
            contact.add(s)
            kind = m.get_type()
            if kind == "HEARTBEAT":
                was = ready[s]
                ready[s] = m.system_status != mav.MAV_STATE_BOOT
                if ready[s] and not was:
                    next_send[s] = -math.inf  # its role now, not at the next probe
            elif kind == "COMMAND_ACK" and m.command == mav.MAV_CMD_REQUEST_MESSAGE:
                # A companion without readiness probes refuses the probe: it
                # answers commands, so its loop runs and its kernels are loaded.
                if m.result not in (mav.MAV_RESULT_ACCEPTED, mav.MAV_RESULT_TEMPORARILY_REJECTED) and not ready[s]:
                    ready[s] = True
                    next_send[s] = -math.inf
            elif kind == "COMMAND_ACK" and m.command == ROLE_COMMAND:
                answered[s] = heard[s]
                if m.result == mav.MAV_RESULT_TEMPORARILY_REJECTED:
                    next_send[s] = heard[s] + retry_s
                    continue
                results[s] = (m.result, m.result_param2)
                del pending[s]
    for s in pending:
        results[s] = (NO_ANSWER, 0)
    return results


def ports_in_use(base: int, sysids: tuple[int, ...], host: str = "127.0.0.1") -> list[str]:
    """The vehicle and companion ports of base ``base`` that are taken, as
    words ("14562 (vehicle 2)")."""
    busy = []
    for what, offset in (("vehicle", 0), ("companion", COMPANION_PORT_OFFSET)):
        for s in sysids:
            port = base + offset + s
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                sock.bind((host, port))
            except OSError:
                busy.append(f"{port} ({what} {s})")
            finally:
                sock.close()
    return busy


def check_base_port(base: int, sysids: tuple[int, ...]) -> None:
    """AddressError naming the ports of an explicit ``--base-port`` that
    cannot be used."""
    top = base + COMPANION_PORT_OFFSET + max(sysids)
    if base + min(sysids) < 1 or top > 65535:
        raise AddressError(f"--base-port {base}: the ports {base + min(sysids)}..{top} it needs are outside 1..65535")
    busy = ports_in_use(base, sysids)
    if busy:
        raise AddressError(
            f"--base-port {base}: UDP port{'s' if len(busy) > 1 else ''} {', '.join(busy)} already in use on "
            "127.0.0.1; choose another base port, or leave --base-port out to take a free block"
        )


# A cold compile of every kernel: 32 s of CPU on a 2-core x86 machine, 80 s
# of wall time there with its cores shared; boards take minutes.
COMPILE_ESTIMATE_S = 60


def prepare_kernels(scenario: Scenario, say: Callable[[str], None] | None = None) -> float:
    """Get every numba kernel of a flight ready once, in this process,
    before any child starts: the controller's (the companions') and the
    plant's (the simulator's). On a cold cache this compiles them (one
    line says so); on a warm one it only loads them (about a second).
    The children then find the cache filled instead of compiling the same
    kernels side by side. Returns the seconds it took."""
    from companion.core.jit import cache_is_warm, warm_up_apart
    from companion.core.warmup import warm_up
    from sim_backend.world import warm_up_world

    if not cache_is_warm() and say is not None:
        say(f"compiling controller kernels (first run only, about {COMPILE_ESTIMATE_S} s)")
    t0 = time.perf_counter()
    period = 1.0 / scenario.control_rate_hz

    def warm() -> None:
        warm_up(scenario.params, scenario.controller, period)
        warm_up_world(scenario)

    # Compiled in a child, loaded here: the children forked from here fly
    # the cache's code, on a cold cache as on a warm one (jit.warm_up_apart).
    warm_up_apart(warm)
    return time.perf_counter() - t0


def cpu_ticks(pid: int) -> int | None:
    """User + system CPU ticks of a process (Linux), None when unknown."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return int(fields[11]) + int(fields[12])
    except (OSError, IndexError, ValueError):
        return None


class CpuWatch:
    """Whether a child is working: its CPU time grew since the last look."""

    def __init__(self) -> None:
        self.last: dict[int, int] = {}

    def __call__(self, proc: subprocess.Popen | None) -> bool:
        if proc is None or proc.poll() is not None:
            return False
        ticks = cpu_ticks(proc.pid)
        if ticks is None:
            return False
        grew = ticks > self.last.get(proc.pid, -1)
        self.last[proc.pid] = ticks
        return grew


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
    base_port: int | None = None,
    say: Callable[[str], None] | None = None,
    gcs_out: str | None = GCS_OUT_DEFAULT,
    speedup: float | None = None,
    while_flying: Callable[[], None] | None = None,
) -> dict:
    """Fly and analyse; returns the summary (also written to out_dir).
    With ``signing_key`` (a key file) every process signs and checks.
    ``peer_route``, given each companion's listening address, returns the
    address its peers send to instead (a lossy relay: tests/system/test_lossy.py);
    the ground station still talks to every companion directly.
    ``base_port``: vehicle N listens on base + N, companion N on base + 140
    + N (AddressError when one is taken); by default a free block, the
    standard 14560 when it is free. ``say`` gets the one-line notes (the
    compile line, companions still loading); default: standard output.
    ``gcs_out``: a user's ground station, routed to and from the flight
    (groundstation/router.py; "none" or None: none); the ground station
    itself listens on a port the system picks. ``speedup``: a lockstep flight
    paced at that many times real time (None: as fast as it goes).
    ``while_flying`` is called once the roles are assigned and the flight
    flies (every child started)."""
    say = say or (lambda text: print(f"heliform-gcs: {text}", flush=True))
    from groundstation.planning import plan_schedule

    # Planned before anything starts: a schedule without a safe plan is refused here.
    changes = plan_schedule(scenario, formation)
    forward = parse_gcs_out(gcs_out)
    if speedup is not None:
        if realtime:
            raise FlightError("--speedup paces a lockstep flight; a real-time flight runs at 1x")
        if not (math.isfinite(speedup) and speedup > 0):
            raise FlightError(f"--speedup must be a number > 0 (got {speedup:g})")
    duration = float(duration if duration is not None else scenario.duration_s)
    seed = scenario.seed if seed is None else seed
    if base_port is not None:
        check_base_port(base_port, scenario.sysids)
    interrupted = False
    preparing = True

    def _interrupt(signum, frame):
        nonlocal interrupted
        interrupted = True
        if preparing:  # nothing started yet: end here, as Ctrl-C would
            raise KeyboardInterrupt

    old_int = signal.signal(signal.SIGINT, _interrupt)
    old_term = signal.signal(signal.SIGTERM, _interrupt)
    try:
        # Once, here, before any child: six companions compiling the same
        # kernels side by side on two cores take minutes, one process a minute.
        prepare_kernels(scenario, say)
        if launch.can_fork():
            launch.preload()  # the children start from here, with it all imported and loaded
        preparing = False
        if interrupted:
            raise KeyboardInterrupt
        if base_port is not None:  # again: a first compile takes a minute, others may have come
            check_base_port(base_port, scenario.sysids)
        return _fly(
            scenario,
            formation,
            out_dir,
            realtime,
            duration,
            seed,
            progress,
            signing_key,
            allow_unsigned_readonly,
            peer_route,
            base_port if base_port is not None else free_base_port(scenario.sysids),
            say,
            lambda: interrupted,
            changes,
            forward,
            speedup,
            while_flying,
        )
    finally:
        signal.signal(signal.SIGINT, old_int)
        signal.signal(signal.SIGTERM, old_term)


END_MARGIN_S = 0.25  # the ground station's last LOCAL_POSITION_NED (10 Hz) before the simulator's end


def _fly(
    scenario: Scenario,
    formation: Formation,
    out_dir: Path,
    realtime: bool,
    duration: float,
    seed: int,
    progress: bool,
    signing_key: str | None,
    allow_unsigned_readonly: bool,
    peer_route,
    base: int,
    say: Callable[[str], None],
    interrupted: Callable[[], bool],
    changes: list | None = None,
    forward: tuple[str, int] | None = None,
    speedup: float | None = None,
    while_flying: Callable[[], None] | None = None,
) -> dict:
    from groundstation.planning import timed_roles_document

    changes = changes or []
    tlog = TlogWriter(out_dir / "flight.tlog")
    signing = None
    child_signing: list[str] = []
    if signing_key is not None:
        signing = Signing(load_signing_key(signing_key), allow_unsigned_readonly=allow_unsigned_readonly)
        child_signing = ["--signing-key", str(Path(signing_key).resolve())]
        if allow_unsigned_readonly:
            child_signing.append("--allow-unsigned-readonly")
    # On a port the system picks: UDP 14550 stays free for the user's own
    # ground station, which it routes to and from (``forward``); the
    # commands that come from there are events of the flight.
    events: list[dict] = []
    vehicle_clock = not (scenario.fleet.realism and scenario.fleet.clocks)
    link = GroundLink(tlog, 0, signing, forward=forward, events=events, vehicle_clock=vehicle_clock)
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
        "autopilot": scenario.autopilot,
        "output": scenario.output,
        "gcs": f"127.0.0.1:{link.port}",
        "gcs_out": f"{forward[0]}:{forward[1]}" if forward is not None else None,
        "speedup": speedup,
        "vehicles": {str(s): f"127.0.0.1:{base + s}" for s in scenario.sysids},
        "companions": {str(s): f"{a[0]}:{a[1]}" for s, a in comp_addr.items()},
        "min_separation_m": formation.min_separation_m,
        "signed": signing is not None,
        "state": "starting",  # then "flying", then "over" ('heliform-gcs status' tells a stale run folder)
        "pids": {"gcs": os.getpid()},  # the flight is over when none of them is alive
        "command_lines": {},  # each child's command line
        # Where the group frame is and how the vehicles' stamps map to the
        # flight's clock: what the plots need to put every vehicle's reports
        # in one frame on one clock (groundstation/tracks.py).
        "group_frame": group_frame(scenario),
    }
    info_path = out_dir / "flight.json"
    info_path.write_text(strict_json(flight_info))
    started = time.monotonic()

    def spawn(name: str, args: list[str]) -> None:
        log = (out_dir / f"{name}.log").open("w")
        logs.append(log)
        procs[name] = launch.start(name, args, log, env)
        flight_info["pids"][name] = procs[name].pid
        # How to start it again by hand (a forked child's /proc cmdline is the ground station's).
        flight_info["command_lines"][name] = args

    def companion(s: int) -> subprocess.Popen:
        return procs[f"companion{s}"]

    record = FlightRecord(out_dir, events)
    record.formation_flown(0.0, formation, "scenario")
    timed_args: list[str] = []
    if changes:
        # Every role of the schedule goes to the companions before the flight,
        # each taken at its simulated time: a rerun flies the same steps.
        timed = out_dir / "timed_roles.json"
        timed.write_text(strict_json(timed_roles_document(changes)))
        timed_args = ["--timed-roles", str(timed)]
        for ch in changes:
            say(f"scheduled at {ch.at_s:g} s: {Path(ch.file).name}: {ch.plan.describe()}")
    pending_changes = list(changes)
    stalled: dict | None = None  # where simulated time stopped, and why (StallWatch)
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
            "--autopilot",
            scenario.autopilot,
            *child_signing,
        ]
        sitl += ["--clock", "realtime"] if realtime else ["--clock", "lockstep", "--start-gate"]
        if speedup is not None:
            sitl += ["--speedup", repr(float(speedup))]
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
                # A simulated flight: the companions arm and take control themselves.
                "--output",
                scenario.output,
                "--arm",
                "--take-control",
                *child_signing,
                *timed_args,
            ]
            for o in scenario.sysids:
                if o != s:
                    args += ["--network", f"udpout:{peer_addr[o][0]}:{peer_addr[o][1]}"]
            if not realtime:
                args.append("--lockstep")
            spawn(f"companion{s}", args)
        info_path.write_text(strict_json(flight_info))
        # Roles, once each companion says it is ready (its kernels loaded);
        # bounded by liveness, not by a clock: a companion is given up when
        # its process ends or nothing at all comes from it for SILENCE_S.
        cpu = CpuWatch()

        def loading(s: int, heard: bool) -> None:
            say(
                f"companion {s} is still loading its kernels"
                if heard
                else f"companion {s} has not answered yet (still starting; see {out_dir}/companion{s}.log)"
            )

        results = assign_roles(
            link,
            {s: formation.roles[s] for s in formation.order()},
            comp_addr,
            stop=lambda: interrupted() or procs["sitl"].poll() is not None,
            exited=lambda s: companion(s).poll() is not None,
            working=lambda s: cpu(companion(s)),
            wait_ready=True,
            on_loading=loading,
        )
        code = procs["sitl"].poll()
        if code is not None and not interrupted():
            raise FlightError(
                f"the simulator exited (code {code}) before the flight started{_last_line(out_dir, 'sitl')}"
            )
        record.command(0.0, {"command": "assign", "by": "fly", "roles": role_table(formation.roles)}, _answers(results))
        refused = {s: r for s, r in results.items() if r[0] != mav.MAV_RESULT_ACCEPTED}
        if refused and not interrupted():
            raise FlightError(
                "roles not accepted: " + ", ".join(_refusal(s, r, companion(s), out_dir) for s, r in refused.items())
            )
        _mark(info_path, flight_info, "flying")
        if while_flying is not None:
            while_flying()
        bar = Progress(duration) if progress else None
        t_sim, errs = 0.0, {}
        # The flight's time: the companions stamp their status on the group
        # clock. A real board's time_boot_ms is its own time since boot,
        # minutes off the flight's; it is the flight's time only in a fleet
        # whose boards share one clock.
        vehicle_clock = not (scenario.fleet.realism and scenario.fleet.clocks)
        watch = GroupWatch(formation.roles, comp_addr, link, events, out_dir)
        watch.tty = bar is not None and bar.tty
        from companion.mav.autopilots import profile_named

        profile = profile_named(scenario.autopilot)
        # A paced flight reports its position at 10 Hz of simulated time: at
        # a low speedup that is seconds of wall time apart.
        stall = StallWatch(procs, scenario.sysids, 0.0 if speedup is None else 0.2 / speedup)
        next_look = 0.0
        while procs["sitl"].poll() is None and not interrupted():
            while pending_changes and t_sim >= pending_changes[0].at_s:
                ch = pending_changes.pop(0)
                record.scheduled(ch)
                watch.roles = dict(ch.plan.target.roles)
            if time.monotonic() >= next_look:  # live commands of other terminals, as they come
                next_look = time.monotonic() + 0.5
                roles = record.read_commands(t_sim)
                if roles is not None:
                    watch.roles = roles
            for m in link.drain(0.2):
                kind = m.get_type()
                if kind == "LOCAL_POSITION_NED":
                    if vehicle_clock:
                        t_sim = max(t_sim, m.time_boot_ms / 1000.0)
                    continue
                if m.get_srcComponent() != COMPANION_COMPID:
                    if kind == "STATUSTEXT":
                        stall.text(m)
                        watch.text(m, t_sim)
                    elif kind == "HEARTBEAT" and m.type != mav.MAV_TYPE_GCS:
                        stall.modes[m.get_srcSystem()] = profile.meaning(m.custom_mode)
                    continue
                if kind.startswith("NAMED_VALUE"):
                    t_sim = max(t_sim, m.time_boot_ms / 1000.0)
                watch.heard_from(m, t_sim)
                if kind == "NAMED_VALUE_FLOAT" and m.name == "ferr_m" and m.get_srcSystem() != formation.leader:
                    errs[m.get_srcSystem()] = m.value
                elif kind == "NAMED_VALUE_INT":
                    watch.status(m, t_sim)
                elif kind == "STATUSTEXT":
                    stall.text(m)
                    watch.text(m, t_sim)
            # A companion that dies does not end the flight: its vehicle falls
            # back to its own hover-hold, its followers hold, and a restarted
            # one gets its role again (GroupWatch). At the end of the flight
            # the companions stop on their own: no silence is judged then.
            watch.check(procs, t_sim, over=t_sim >= duration - END_MARGIN_S)
            # Simulated time that stops: said within seconds, then the end of
            # the flight (lockstep would otherwise wait for ever).
            stall.advanced(t_sim)
            if stall.check(lambda text, t=t_sim: watch.event(t, text, kind="stalled")):
                stalled = {"t_s": round(stall.t, 3), "why": stall.why, "wall_s": round(stall.bounds()[1], 1)}
                watch.event(
                    t_sim,
                    f"ending the flight: simulated time stopped at t = {stall.t:.2f} s for {stall.bounds()[1]:g} s "
                    f"(exit {EXIT_STALLED})",
                    kind="stalled",
                )
                break
            if bar is not None:
                finite = [v for v in errs.values() if math.isfinite(v)]
                bar.show(t_sim, max(finite) if finite else math.nan)
        code = procs["sitl"].poll()
        if code not in (None, 0) and not interrupted():
            watch.event(t_sim, f"the simulator exited with code {code}; see {out_dir}/sitl.log", kind="simulator")
        # Let the companions finish their last step and write their summaries,
        # still listening (after a simulator's death they report the lost link).
        deadline = time.monotonic() + (0 if stalled else 10)  # a stalled flight's companions finish nothing
        companions = [p for name, p in procs.items() if name != "sitl"]
        while not interrupted() and time.monotonic() < deadline and any(p.poll() is None for p in companions):
            for m in link.drain(0.2):
                if m.get_type() == "STATUSTEXT":
                    watch.text(m, t_sim)
            watch.check(procs, t_sim, over=True)
        link.drain(0.1)
        while pending_changes and t_sim >= pending_changes[0].at_s:  # one the loop's last look missed
            record.scheduled(pending_changes.pop(0))
        record.read_commands(t_sim)
        if bar is not None:
            bar.show(t_sim, max([v for v in errs.values() if math.isfinite(v)], default=math.nan), final=True)
    finally:
        stop_all(procs)
        for log in logs:
            log.close()
        link.close()
        tlog.close()
        _mark(info_path, flight_info, "over")
    wall = time.monotonic() - started
    from groundstation.analysis import summarize

    summary = summarize(
        out_dir, scenario, formation, seed, wall, interrupted=interrupted(), record=record, duration_s=duration
    )
    summary["group_frame"] = flight_info["group_frame"]
    summary["ground_station_codec"] = dict(link.codec.counters)  # what it received and rejected
    # The user's ground station: where, how many datagrams went there, what came from there.
    summary["gcs_out"] = link.record(flight_info["gcs_out"])
    summary["events"] = events  # companions that died, went silent, came back; the simulator's end
    summary["stalled"] = stalled  # None, or where simulated time stopped and why (fly exits EXIT_STALLED)
    summary["numba"] = compiles_after_warmup(out_dir, scenario.sysids)
    (out_dir / "summary.json").write_text(strict_json(summary))
    return summary


def compiles_after_warmup(out_dir: Path, sysids: tuple[int, ...]) -> dict:
    """The numba compilations each process counted after its warm-up (the
    ``numba`` of sitl.json and companionN.json; 0 where every kernel was
    loaded before the flight), by process, and their sum. A process that
    left no summary (killed) is not among them."""
    processes = {}
    for name in ("sitl", *(f"companion{s}" for s in sysids)):
        try:
            processes[name] = int(json.loads((out_dir / f"{name}.json").read_text())["numba"]["compiles_after_warmup"])
        except (OSError, ValueError, KeyError, TypeError):
            continue
    return {"processes": processes, "compiles_after_warmup": sum(processes.values())}


def _answers(results: dict[int, tuple[int, int]]) -> dict[str, str]:
    from companion.mav.protocol import REASONS

    out = {}
    for s, (result, code) in sorted(results.items()):
        if result == mav.MAV_RESULT_ACCEPTED:
            out[str(s)] = "accepted"
        elif result == NO_ANSWER:
            out[str(s)] = "no answer"
        else:
            out[str(s)] = f"refused: {REASONS.get(code, f'reason {code}')}"
    return out


COMMANDS_FILE = "commands.jsonl"  # live commands append here (groundstation.live); the flight reads it


class FlightRecord:
    """Every formation a flight flew, from when, and every command sent to
    its companions with their answers: the ground station's own (the roles
    at the start, a schedule's changes) and those of ``heliform-gcs assign``
    and ``reconfigure`` from other terminals, which append to the run
    folder's ``commands.jsonl``. Commands and changes are events too."""

    def __init__(self, out_dir: Path, events: list[dict]) -> None:
        self.path = Path(out_dir) / COMMANDS_FILE
        self.events = events
        self.formations: list[dict] = []
        self.commands: list[dict] = []
        self._offset = 0
        with contextlib.suppress(OSError):  # a run folder flown again (--out): its old commands are not this flight's
            self.path.unlink()

    def formation_flown(self, t_s: float, f: Formation, source: str, plan=None) -> None:
        entry = {
            "from_s": round(t_s, 2),
            "formation": f.file,
            "name": f.name,
            "source": source,
            "min_separation_m": f.min_separation_m,
            "roles": role_table(f.roles),
            "role_names": {str(s): role_name(r) for s, r in sorted(f.roles.items())},
        }
        if plan is not None:
            entry["plan"] = plan_record(plan)
        self.formations.append(entry)

    def command(self, t_s: float, what: dict, answers: dict[str, str]) -> None:
        self.commands.append({"t_s": round(t_s, 2), **what, "answers": answers})

    def event(self, t_s: float, text: str, kind: str = "command") -> None:
        self.events.append({"t_s": round(t_s, 2), "wall": time.time(), "sysid": None, "what": text, "kind": kind})
        print(f"heliform-gcs: t = {t_s:.1f} s: {text}", file=sys.stderr, flush=True)

    def scheduled(self, ch) -> None:
        name = Path(ch.file).name
        self.formation_flown(ch.at_s, ch.plan.target, "schedule", ch.plan)
        roles = {str(s): "timed role" for s in sorted(ch.plan.target.roles)}
        self.command(ch.at_s, {"command": "schedule", "formation": ch.file, "plan": plan_record(ch.plan)}, roles)
        self.event(ch.at_s, f"scheduled change to {name}: {ch.plan.describe()}", kind="change")

    def read_commands(self, t_sim: float) -> dict[int, Role] | None:
        """New lines of commands.jsonl, stamped with the simulated time now;
        the roles of a reconfiguration every companion accepted (else None)."""
        try:
            with self.path.open("rb") as f:
                f.seek(self._offset)
                data = f.read()
        except OSError:
            return None
        end = data.rfind(b"\n") + 1  # a line still being written waits for the next look
        self._offset += end
        roles = None
        for line in data[:end].splitlines():
            try:
                entry = json.loads(line)
            except ValueError:
                continue
            if not isinstance(entry, dict):
                continue
            answers = entry.pop("answers", {})
            entry.pop("wall", None)
            self.command(t_sim, entry, answers)
            ok = bool(answers) and all(v == "accepted" for v in answers.values())
            kind = entry.get("command")
            verdict = "accepted by all" if ok else "; ".join(f"{s}: {v}" for s, v in answers.items() if v != "accepted")
            if kind == "reconfigure":
                plan = entry.get("plan", {})
                stage = entry.get("stage", 1)
                self.event(
                    t_sim,
                    f"reconfigure to {Path(str(entry.get('formation'))).name} (stage {stage} of "
                    f"{plan.get('stages', 1)}, plan {plan.get('kind')}, closest pass "
                    f"{plan.get('closest_m', math.nan):.2f} m): {verdict}",
                    kind="command",
                )
                if ok and stage == 1:
                    f = _formation_from_table(entry, plan)
                    if f is not None:
                        self.formation_flown(t_sim, f, "reconfigure")
                        self.formations[-1]["plan"] = plan
                        roles = dict(f.roles)
            elif kind == "assign":
                self.event(t_sim, f"assign to helicopter {entry.get('sysid')}: {verdict}", kind="command")
        return roles


def _formation_from_table(entry: dict, plan: dict) -> Formation | None:
    table = plan.get("target_roles")
    if not isinstance(table, dict):
        return None
    try:
        roles = {
            int(s): Role(int(r["scheme"]), tuple(int(v) for v in r["leaders"]), tuple(float(v) for v in r["desired"]))
            for s, r in table.items()
        }
        leader = next(s for s, r in roles.items() if r.scheme == 0)
    except (KeyError, TypeError, ValueError, StopIteration):
        return None
    return Formation(
        str(entry.get("name", "")), str(entry.get("formation")), float(plan.get("min_separation_m", 0.0)), leader, roles
    )


def plan_record(p) -> dict:
    """A plan as the flight record keeps it."""
    return {
        "kind": p.kind,
        "closest_m": p.closest_m,
        "closest_t_s": p.closest_t_s,
        "closest_pair": list(p.closest_pair),
        "stages": len(p.stages),
        "duration_s": p.duration_s,
        "owner": {str(k): h for k, h in sorted(p.owner.items())},
        "layers_m": {str(k): z for k, z in sorted(p.layers_m.items()) if z != 0.0},
        "tried": [{"kind": k, "closest_m": d} for k, d in p.tried],
        "text": p.describe(),
        "min_separation_m": p.target.min_separation_m,
        "target_roles": role_table(p.target.roles),
    }


def role_name(r: Role) -> str:
    if r.scheme == 0:
        return "leader (path)"
    name = "l-alpha" if r.scheme == 1 else "l-l"
    return f"{name} of {', '.join(map(str, r.leaders))}"


def _mark(path: Path, info: dict, state: str) -> None:
    """The flight's state in its flight file, keeping what others wrote
    there meanwhile ('heliform-gcs reconfigure' records the new formation)."""
    try:
        current = json.loads(path.read_text())
    except (OSError, ValueError):
        current = None
    current = current if isinstance(current, dict) else dict(info)
    current["state"] = info["state"] = state
    with contextlib.suppress(OSError):
        path.write_text(strict_json(current))


def strict_json(data) -> str:
    """JSON as RFC 8259 has it: a value that is not finite is null (json
    would write NaN, which strict parsers refuse)."""
    return json.dumps(finite_or_none(data), indent=1, allow_nan=False)


def finite_or_none(data):
    """``data`` with every float that is not finite replaced by None."""
    if isinstance(data, float):
        return data if math.isfinite(data) else None
    if isinstance(data, np.floating):
        return float(data) if np.isfinite(data) else None
    if isinstance(data, np.integer):
        return int(data)
    if isinstance(data, dict):
        return {k: finite_or_none(v) for k, v in data.items()}
    if isinstance(data, list | tuple):
        return [finite_or_none(v) for v in data]
    return data


def _last_line(out_dir: Path, name: str) -> str:
    try:
        lines = [ln.strip() for ln in (out_dir / f"{name}.log").read_text().splitlines() if ln.strip()]
    except OSError:
        lines = []
    return f": {lines[-1]}" if lines else f"; see {out_dir}/{name}.log"


def _refusal(s: int, result: tuple[int, int], proc: subprocess.Popen, out_dir: Path) -> str:
    from companion.mav.protocol import REASONS

    if result[0] != NO_ANSWER:
        return f"{s}: denied ({REASONS.get(result[1], f'reason {result[1]}')})"
    code = proc.poll()
    if code is not None:
        return f"{s}: its companion exited (code {code}){_last_line(out_dir, f'companion{s}')}"
    return f"{s}: no answer for {SILENCE_S:g} s; see {out_dir}/companion{s}.log"


class GroupWatch:
    """What the ground station notices of the group while it flies: a
    companion process that exits, a companion that falls silent (one on
    another host), one that comes back -- and a restarted companion, which
    reports no role, gets its role from the formation again.

    Any frame of a companion counts as heard: its heartbeat comes at 1 Hz
    of wall time whatever the clock, while its status comes at 5 Hz of
    simulated time (nothing while a lockstep simulator holds t = 0 at its
    start gate). A companion whose process ended with code 0 finished its
    flight, and at the end of the flight (``over``) nobody is judged."""

    SILENT_S = 2.5  # two missed heartbeats and some scheduling slack

    def __init__(self, roles: dict[int, Role], addrs: dict[int, tuple[str, int]], link: GroundLink, events, out_dir):
        self.roles, self.addrs, self.link, self.events, self.out_dir = roles, addrs, link, events, out_dir
        self.heard: dict[int, float] = dict.fromkeys(addrs, time.monotonic())
        self.silent: set[int] = set()
        self.exited: set[str] = set()
        self.resend_at: dict[int, float] = {}
        self.resending: set[int] = set()
        self.tty = False

    def event(self, t_sim: float, text: str, sysid: int | None = None, kind: str = "fault") -> None:
        self.events.append({"t_s": round(t_sim, 2), "wall": time.time(), "sysid": sysid, "what": text, "kind": kind})
        self.say(f"t = {t_sim:.1f} s: {text}")

    def say(self, text: str) -> None:
        # On a terminal the progress bar holds the line: start a new one.
        print(("\n" if self.tty else "") + f"heliform-gcs: {text}", file=sys.stderr, flush=True)

    def text(self, m, t_sim: float) -> None:
        """Warnings and errors of the group, as they come (holds, failsafes,
        re-inits, a lost link, a refused command): printed, and kept in the
        summary's events with their kind."""
        if m.severity <= mav.MAV_SEVERITY_WARNING:
            who = "vehicle" if m.get_srcComponent() != COMPANION_COMPID else "companion"
            s = m.get_srcSystem()
            text = f"{who} {s}: {m.text}"
            self.events.append(
                {"t_s": round(t_sim, 2), "wall": time.time(), "sysid": s, "what": text, "kind": text_kind(m.text)}
            )
            self.say(f"t = {t_sim:.1f} s: {text}")

    def heard_from(self, m, t_sim: float) -> None:
        """Any frame of a companion: it is alive."""
        s = m.get_srcSystem()
        self.heard[s] = time.monotonic()
        if s in self.silent:
            self.silent.discard(s)
            self.event(t_sim, f"companion {s} is back", s, kind="back")

    def status(self, m, t_sim: float) -> None:
        s, now = m.get_srcSystem(), time.monotonic()
        if m.name != "role" or s not in self.roles:
            return
        if m.value >= 0:
            self.resending.discard(s)
        elif now >= self.resend_at.get(s, 0.0):
            if s not in self.resending:
                self.resending.add(s)
                self.event(
                    t_sim, f"companion {s} has no role (restarted?): sending its role again", s, kind="role again"
                )
            self.resend_at[s] = now + 1.0
            # From where it hovers to its slot smoothly: the formation has
            # flown on, and a jump would pull its followers along in a surge.
            role = dataclasses.replace(self.roles[s], transition_s=max(self.roles[s].transition_s, REJOIN_S))
            self.link.send(role_to_command(role, s), self.addrs[s])

    def check(self, procs: dict[str, subprocess.Popen], t_sim: float, over: bool = False) -> None:
        now = time.monotonic()
        finished = set()
        for name, p in procs.items():
            code = p.poll()
            if name == "sitl" or code is None:
                continue
            sysid = int(name.removeprefix("companion")) if name.startswith("companion") else None
            if code == 0:
                finished.add(sysid)
            elif name not in self.exited:
                self.exited.add(name)
                how = f"signal {-code}" if code < 0 else f"code {code}"
                self.event(
                    t_sim,
                    f"{name} exited ({how}); its vehicle falls back to hover-hold; see {self.out_dir}/{name}.log",
                    sysid,
                    kind="exited",
                )
        if over:
            return
        for s, heard in self.heard.items():
            if now - heard > self.SILENT_S and s not in self.silent and s not in finished:
                self.silent.add(s)
                self.event(t_sim, f"companion {s} silent for {self.SILENT_S:g} s", s, kind="silent")


# The kinds of a warning's text, first match wins: what the summary's
# events count by (the texts are the companions' and the vehicles' own).
TEXT_KINDS = (
    ("failsafe", ("failsafe", "no target for")),
    ("re-init", ("re-init",)),
    ("refused", ("refused",)),
    ("hold", ("hold",)),  # "hold: leader lost" is a hold; the leader's own link may be fine
    ("link lost", ("link lost",)),
    ("controller error", ("controller error",)),
)


def text_kind(text: str) -> str:
    """The kind of a warning a process sent (``TEXT_KINDS``), else ``warning``."""
    low = text.lower()
    for kind, words in TEXT_KINDS:
        if any(w in low for w in words):
            return kind
    return "warning"


def group_frame(scenario) -> dict:
    """The group's home [lat deg, lon deg, alt m], and its clock: the boards'
    own (``vehicle``: one clock for all, the ideal fleet) or GPS time from
    the fleet's epoch (``gps``: every board its own clock)."""
    clocks = bool(scenario.fleet.realism and scenario.fleet.clocks)
    return {
        "home": [float(v) for v in scenario.home],
        "clock": "gps" if clocks else "vehicle",
        "epoch_unix_s": float(scenario.fleet.epoch_unix_s) if clocks else None,
    }


def process_state(proc: subprocess.Popen | None) -> str:
    """A child's state in words, from /proc (Linux): "stopped" (SIGSTOP),
    "running", "sleeping", "exited (code N)", or "unknown"."""
    if proc is None:
        return "unknown"
    code = proc.poll()
    if code is not None:
        return f"exited (code {code})"
    try:
        state = Path(f"/proc/{proc.pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return "unknown"
    return {"T": "stopped", "t": "stopped", "R": "running", "S": "sleeping", "D": "waiting on I/O", "Z": "exited"}.get(
        state, "unknown"
    )


# The wait texts of the simulator and the companions (they say whose command
# or state a lockstep step waits for once it takes a while).
SIM_WAIT_RE = re.compile(r"lockstep waits for its command of t=(?P<t>[-0-9.]+) s")
SIM_LOAD_RE = re.compile(r"lockstep waits for its companion back at t=(?P<t>[-0-9.]+) s")
LEADER_WAIT_RE = re.compile(r"lockstep waits for (?P<who>[0-9,]+)'s state of t=(?P<t>[-0-9.]+) s")


class StallWatch:
    """The flight's watchdog: simulated time that stops advancing.

    Lockstep waits for a live companion however long its step takes (a
    machine's speed must not change a step's numbers), so a process that
    stops answering while alive -- or a stopped simulator -- would hold the
    flight for ever. After ``NOTE_S`` of wall time without a new simulated
    time the ground station says which process it waits for and why, from
    what the simulator and the companions said about their waits and what
    /proc says of the processes; after ``END_S`` it ends the flight
    (``EXIT_STALLED``). Before the first step (the start gate holds t = 0
    until every vehicle is in offboard) the bounds are ``START_S`` longer."""

    NOTE_S = 5.0  # longer than the simulator's own wait for a silent companion (2.5 s + 0.5 s)
    END_S = 15.0
    START_S = 30.0

    def __init__(self, procs: dict[str, subprocess.Popen], sysids, slow_s: float = 0.0) -> None:
        self.procs = procs
        self.sysids = tuple(sysids)
        self.slow_s = slow_s  # a paced flight's wall seconds between two of its position reports
        self.t = 0.0
        self.since = time.monotonic()
        self.noted = False
        self.sim_waits: dict[int, tuple[float, float]] = {}  # vehicle -> (step t, wall) the simulator waits at
        self.sim_loads: dict[int, tuple[float, float]] = {}  # ... for its companion that came back (restarted)
        self.leader_waits: dict[int, tuple[str, float, float]] = {}  # companion -> (leaders, step t, wall)
        self.modes: dict[int, str | None] = {}  # each vehicle's mode, by meaning (OFFBOARD, HOLD, ...)
        self.why = ""

    def advanced(self, t_sim: float) -> None:
        if t_sim > self.t:
            self.t, self.since, self.noted = t_sim, time.monotonic(), False

    def text(self, m) -> None:
        """A STATUSTEXT of the group: the waits the simulator and the companions report."""
        text, s, now = m.text, m.get_srcSystem(), time.monotonic()
        if m.get_srcComponent() == COMPANION_COMPID:
            hit = LEADER_WAIT_RE.search(text)
            if hit:
                self.leader_waits[s] = (hit["who"], float(hit["t"]), now)
        else:
            hit = SIM_WAIT_RE.search(text)
            if hit:
                self.sim_waits[s] = (float(hit["t"]), now)
            hit = SIM_LOAD_RE.search(text)
            if hit:
                self.sim_loads[s] = (float(hit["t"]), now)

    def _recent(self, waits: dict) -> list[int]:
        """The processes that reported a wait during this stall."""
        return sorted(s for s, v in waits.items() if v[-1] >= self.since - 1.0)

    def bounds(self) -> tuple[float, float]:
        # At the start gate, or while a restarted companion loads its kernels
        # (the simulator holds for it), loading on a busy board takes long.
        loading = self.t <= 0.0 or bool(self._recent(self.sim_loads))
        extra = self.slow_s + (self.START_S if loading else 0.0)
        return self.NOTE_S + extra, self.END_S + extra

    def check(self, say: Callable[[str], None]) -> bool:
        """True when the flight has stalled for ``END_S`` (end it); says why once after ``NOTE_S``."""
        stalled = time.monotonic() - self.since
        note_s, end_s = self.bounds()
        if stalled >= note_s and not self.noted:
            self.noted = True
            self.why = self.diagnose()
            say(f"simulated time has not advanced for {stalled:.0f} s (t = {self.t:.2f} s): {self.why}")
        return stalled >= end_s

    def _companion(self, s: int) -> str:
        p = self.procs.get(f"companion{s}")
        return f"companion {s}" + (f" (pid {p.pid}, {process_state(p)})" if p is not None else "")

    def diagnose(self) -> str:
        """Which process the flight waits for, and why, in words."""
        sitl = self.procs.get("sitl")
        state = process_state(sitl)
        if state == "stopped":
            return f"the simulator (pid {sitl.pid}) is stopped (SIGSTOP?): nothing steps the world"
        recent = self.since - 1.0
        waited = self._recent(self.sim_waits)
        loads = self._recent(self.sim_loads)
        if loads and not waited:
            return "the simulator waits for " + ", ".join(
                f"{self._companion(s)}, which came back (restarted) and loads its kernels or has no role yet"
                for s in loads
            )
        if not waited:
            if self.t <= 0.0:
                pending = [s for s in self.sysids if self.modes.get(s) != "offboard"]
                if pending:
                    return (
                        "the simulator holds t = 0 at its start gate until every vehicle is in offboard; not yet: "
                        + ", ".join(f"vehicle {s} ({self._companion(s)})" for s in pending)
                    )
            where = f"pid {sitl.pid}, {state}" if sitl is not None else state
            return f"the simulator ({where}) says nothing of what it waits for"
        parts = []
        for s in waited:
            line = f"the simulator waits for {self._companion(s)}'s command of t = {self.sim_waits[s][0]:.2f} s"
            chain, seen = s, {s}
            while chain in self.leader_waits and self.leader_waits[chain][2] >= recent:
                who = self.leader_waits[chain][0]
                leaders = [int(w) for w in who.split(",") if w]
                line += ", which waits for the state of " + " and ".join(self._companion(x) for x in leaders)
                nxt = [x for x in leaders if x not in seen]
                if not nxt:
                    break
                chain = nxt[0]
                seen.add(chain)
            parts.append(line)
        return "; ".join(parts)


class FlightError(RuntimeError):
    """The flight could not go on; the message says why."""


def stop_all(procs: dict[str, subprocess.Popen]) -> None:
    """SIGTERM every child (its own process group), then SIGKILL what stays."""
    for p in procs.values():
        if p.poll() is None:
            try:
                os.killpg(p.pid, signal.SIGTERM)
                # A stopped process (SIGSTOP: a stalled flight) handles its
                # SIGTERM, and writes its summary, only once it runs again.
                os.killpg(p.pid, signal.SIGCONT)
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


__all__ = [
    "COMMANDS_FILE",
    "GCS_OUT_DEFAULT",
    "FlightError",
    "FlightRecord",
    "GroundLink",
    "TlogWriter",
    "assign_roles",
    "fly",
    "parse_gcs_out",
    "prepare_kernels",
    "role_table",
    "run_folder",
    "strict_json",
]
