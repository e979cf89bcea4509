"""Real processes for flight tests: the SITL and companions on free ports."""

from __future__ import annotations

import os
import random
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from companion.mav.codec import Codec

ROOT = Path(__file__).resolve().parents[2]
PY = sys.executable


def free_block(size: int = 300) -> int:
    """A base port with ``size`` free UDP ports above it (best effort)."""
    for _ in range(50):
        base = random.randrange(20000, 60000 - size, 10)
        socks = []
        try:
            for p in (base, base + size // 2, base + size - 1):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                s.bind(("127.0.0.1", p))
                socks.append(s)
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError("no free port block")


def fly_quietly(scenario: Path | None, out: Path, *args: str, **env: str) -> subprocess.CompletedProcess:
    """``heliform-gcs fly SCENARIO --out OUT ARGS`` as a user runs it (None:
    the default scenario), without the progress bar, plots or
    ground-station stream, on a free port block; ``env``: variables for it,
    beside the environment's without the CPU phase count (on only where a
    test asks for it)."""
    quiet = ("--no-progress", "--no-plots", "--gcs-out", "none", "--base-port", str(free_block()))
    env = {k: v for k, v in os.environ.items() if k != "HELIFORM_CPU_PHASES"} | env
    where = [] if scenario is None else [str(scenario)]
    return subprocess.run(
        [PY, "-m", "groundstation.cli", "fly", *where, "--out", str(out), *quiet, *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=900,
        env=env,
    )


def write_scenario(path: Path, vehicles: list[dict], waypoints=((0, 0, -10),), duration=30.0, seed=1, **extra) -> Path:
    doc = {
        "schema": "heliform/scenario/1",
        "name": "test",
        "helicopter": str(ROOT / "configs" / "ikarus_eco.yaml"),
        "seed": seed,
        "duration_s": duration,
        "group_leader": vehicles[0]["sysid"],
        "path": {"waypoints_m": [list(w) for w in waypoints], "speed_mps": 1.0},
        "vehicles": vehicles,
        **extra,
    }
    path.write_text(yaml.safe_dump(doc))
    return path


@dataclass
class Flight:
    """SITL + companions as subprocesses; a ground-station socket on the network."""

    scenario: Path
    tmp: Path
    lockstep: bool = True
    base: int = field(default_factory=free_block)
    procs: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.gcs.bind(("127.0.0.1", 0))
        self.gcs.settimeout(0.1)
        self.codec = Codec(255, 190)
        self.messages: list = []

    @property
    def vehicle_base(self) -> int:
        return self.base

    def net_port(self, sysid: int) -> int:
        return self.base + 100 + sysid

    def start_sitl(self, *extra: str, state_log: Path | None = None, duration: float | None = None) -> None:
        args = [
            PY,
            "-m",
            "sim_backend.cli",
            str(self.scenario),
            "--base-port",
            str(self.base),
            "--clock",
            "lockstep" if self.lockstep else "realtime",
            "--summary",
            str(self.tmp / "sitl.json"),
        ]
        if self.lockstep:
            args += ["--start-gate", "--lockstep-timeout", "1.0"]
        if state_log is not None:
            args += ["--state-log", str(state_log)]
        if duration is not None:
            args += ["--duration", str(duration)]
        self.procs["sitl"] = self._popen("sitl", args + list(extra))

    def start_companion(
        self,
        sysid: int,
        group: list[int],
        *role: str,
        duration: float | None = None,
        vehicle: str | None = None,
        take_control: bool = True,
    ) -> None:
        """Companion ``sysid`` on its vehicle (``vehicle``: another link than
        the SITL's UDP port, e.g. a serial device or a TCP server); with
        ``take_control`` it arms and switches its vehicle to offboard, as
        ``heliform-gcs fly`` has it do in SITL."""
        args = [
            PY,
            "-m",
            "companion.cli",
            "--sysid",
            str(sysid),
            "--config",
            str(self.scenario),
            "--vehicle",
            vehicle or f"udpout:127.0.0.1:{self.base + sysid}",
            "--listen",
            f"udpin:127.0.0.1:{self.net_port(sysid)}",
            "--network",
            f"udpout:127.0.0.1:{self.gcs.getsockname()[1]}",
            "--summary",
            str(self.tmp / f"companion{sysid}.json"),
            *role,
        ]
        for other in group:
            if other != sysid:
                args += ["--network", f"udpout:127.0.0.1:{self.net_port(other)}"]
        if self.lockstep:
            args.append("--lockstep")
        if take_control:
            args += ["--arm", "--take-control"]
        if duration is not None:
            args += ["--duration", str(duration)]
        self.procs[f"c{sysid}"] = self._popen(f"companion{sysid}", args)

    def _popen(self, name: str, args: list[str]) -> subprocess.Popen:
        log = open(self.tmp / f"{name}.log", "w")  # noqa: SIM115 - lives as long as the process
        return subprocess.Popen(
            args, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, env={**os.environ, "OPENBLAS_NUM_THREADS": "1"}
        )

    def send(self, msg, sysid: int) -> None:
        self.gcs.sendto(self.codec.encode(msg), ("127.0.0.1", self.net_port(sysid)))

    def receive(self, seconds: float) -> list:
        end = time.monotonic() + seconds
        got = []
        while time.monotonic() < end:
            try:
                data, _ = self.gcs.recvfrom(65535)
            except TimeoutError:
                continue
            got.extend(self.codec.decode(data))
        self.messages.extend(got)
        return got

    def wait_for(self, pred, seconds: float, history: bool = False):
        """The first message from now on matching ``pred`` (``history``: or
        one already received, e.g. in the same datagram as the last match)."""
        if history:
            for m in self.messages:
                if pred(m):
                    return m
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            for m in self.receive(0.2):
                if pred(m):
                    return m
        raise TimeoutError("no matching message; logs in " + str(self.tmp))

    def wait(self, name: str, timeout: float) -> int:
        return self.procs[name].wait(timeout=timeout)

    def stop(self, name: str) -> None:
        p = self.procs.get(name)
        if p is not None and p.poll() is None:
            p.terminate()
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()

    def close(self) -> None:
        for name in list(self.procs):
            self.stop(name)
        self.gcs.close()

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text()
