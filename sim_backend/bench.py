"""``heliform-sitl --bench``: simulated seconds per wall second in lockstep.

N helicopters (1, 6, 24, 48) hover in lockstep, each driven by a minimal
scripted client in a second process that answers every LOCAL_POSITION_NED
with the hover trim stamped for that step: the simulator does everything
it does in a flight (telemetry, parsing, physics, lockstep wait), the client
as little as a client can. Both processes on one machine, as in CI.
"""

from __future__ import annotations

import json
import os
import platform
import random
import socket
import struct
import subprocess
import sys
import time

from companion.mav.codec import Codec, mav, split_frames
from companion.mav.link import AddressError

SIZES = (1, 6, 24, 48)


def client(base_port: int, n: int, seconds: float) -> None:
    """The scripted side (runs in its own process)."""
    from companion.config.loader import load_heli_params
    from companion.mav.actuators import input_to_controls
    from companion.mav.autopilots import DEFAULT_PROFILE, OFFBOARD

    offboard_mode = DEFAULT_PROFILE.mode(OFFBOARD)
    main, sub = DEFAULT_PROFILE.set_mode_params(offboard_mode)

    params = load_heli_params()
    controls = input_to_controls(params.hover_input, params)
    codec = Codec(255, 190)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(1.0)
    ports = {base_port + i: i for i in range(1, n + 1)}
    offboard: set[int] = set()
    end = time.monotonic() + seconds
    last_setup = 0.0
    while time.monotonic() < end:
        now = time.monotonic()
        if len(offboard) < n and now - last_setup > 0.2:
            last_setup = now
            for port, sysid in ports.items():
                if sysid not in offboard:
                    for msg in (
                        mav.MAVLink_set_actuator_control_target_message(0, 0, sysid, 1, controls),
                        mav.MAVLink_command_long_message(
                            sysid, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0
                        ),
                        mav.MAVLink_command_long_message(
                            sysid, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, main, sub, 0, 0, 0, 0
                        ),
                    ):
                        sock.sendto(codec.encode(msg), ("127.0.0.1", port))
        try:
            data, addr = sock.recvfrom(65535)
        except TimeoutError:
            continue
        sysid = ports.get(addr[1])
        if sysid is None:
            continue
        for a, b in split_frames(data) or ():
            if data[a] != 0xFD or b - a < 12:
                continue
            msgid = data[a + 7] | data[a + 8] << 8 | data[a + 9] << 16
            if msgid == mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
                # Minimal: read the step's time straight from the frame.
                t_ms = struct.unpack_from("<I", data[a + 10 : b - 2] + bytes(4), 0)[0]
                sock.sendto(
                    codec.encode(mav.MAVLink_set_actuator_control_target_message(t_ms * 1000, 0, sysid, 1, controls)),
                    addr,
                )
            elif msgid == mav.MAVLINK_MSG_ID_HEARTBEAT:
                for m in codec.decode(data[a:b]):
                    if m.custom_mode == offboard_mode:
                        offboard.add(sysid)


def run_size(n: int, sim_seconds: float) -> dict:
    from companion.config.scenario import TurbulenceSpec, VehicleSpec, load_scenario
    from sim_backend.simulator import SimOptions, Simulator

    base = load_scenario()
    side = int(n**0.5 + 0.999)
    vehicles = tuple(VehicleSpec(i + 1, 5.0 * (i % side), 5.0 * (i // side), -10.0) for i in range(n))
    scenario = base.with_changes(vehicles=vehicles, gust=None, turbulence=TurbulenceSpec(0.1), group_leader=1)
    for _ in range(20):
        port = random.randrange(20000, 60000, 100)
        try:
            sim = Simulator(scenario, SimOptions(base_port=port, start_gate=True, start_timeout_s=60.0))
            break
        except AddressError:
            continue
    proc = subprocess.Popen(
        [sys.executable, "-m", "sim_backend.bench", "--client", str(port), str(n), "600"],
        env={**os.environ, "OPENBLAS_NUM_THREADS": "1"},
    )
    try:
        t0 = time.perf_counter()
        cpu0 = time.process_time()
        summary = sim.run(sim_seconds)
        cpu = time.process_time() - cpu0
        wall = time.perf_counter() - t0
    finally:
        proc.terminate()
        proc.wait(timeout=10)
        sim.close()
    misses = sum(v.get("lockstep_misses", 0) for v in summary["vehicles"].values())
    ratio = summary["sim_to_wall"]
    return {
        "vehicles": n,
        "sim_s": summary["sim_time_s"],
        "wall_s_total": wall,
        "sim_to_wall": ratio,
        "sim_cpu_ms_per_sim_s_per_vehicle": 1e3 * cpu / summary["sim_time_s"] / n,
        "lockstep_misses": misses,
        "start_gate_timeouts": summary["counters"].get("start_gate_timeouts", 0),
    }


def main(json_out: bool = False, sizes: tuple[int, ...] = SIZES, sim_seconds: float = 10.0) -> int:
    rows = [run_size(n, sim_seconds) for n in sizes]
    result = {
        "machine": f"{platform.machine()} {platform.processor()}".strip(),
        "python": platform.python_version(),
        "sim_seconds": sim_seconds,
        "rows": rows,
    }
    if json_out:
        print(json.dumps(result, indent=1))
        return 0
    print(
        f"heliform-sitl lockstep benchmark ({result['machine']}, Python {result['python']}, "
        f"{sim_seconds:g} simulated s per size, minimal client in a second process)"
    )
    print(f"{'vehicles':>8} {'sim/wall':>9} {'sim CPU ms per sim-s per vehicle':>33} {'misses':>7}")
    for r in rows:
        print(
            f"{r['vehicles']:8d} {r['sim_to_wall']:9.1f} {r['sim_cpu_ms_per_sim_s_per_vehicle']:33.1f} "
            f"{r['lockstep_misses']:7d}"
        )
    return 0


if __name__ == "__main__":
    if len(sys.argv) >= 2 and sys.argv[1] == "--client":
        client(int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4]))
    else:
        sys.exit(main("--json" in sys.argv))
