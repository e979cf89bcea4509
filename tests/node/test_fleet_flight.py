"""Two helicopters of a real fleet in lockstep: boards booted minutes apart, EKF
origins 30 m apart (against the same fleet with a shared origin), then a
leader's reboot and a follower's GPS glitch."""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from support.flight import Flight, write_scenario

from companion.config.scenario import load_scenario
from companion.config.statelog import read_state_log
from companion.core.formation import L_ALPHA, error_into, formation_output

BEHIND = ["--scheme", "l-alpha", "--leader", "1", "--params", "4,180,0,0"]
VEHICLES = [
    {"sysid": 1, "north_m": 0.0, "east_m": 0.0, "down_m": -10.0},
    {"sysid": 2, "north_m": -3.0, "east_m": 0.8, "down_m": -10.4, "yaw_deg": 20.0},
]
REBOOT_S, GLITCH_S, END_S = 2.5, 4.5, 7.0
# Perfect sensors and no link delay: the clocks, the origins and the faults
# are what the companions meet.
REAL = {
    "nav": "perfect",
    "attitude_noise_deg": 0,
    "yaw_noise_deg": 0,
    "rate_noise_dps": 0,
    "estimator_latency_ms": 0,
    "link_delay_ms": 0,
    "link_jitter_ms": 0,
    "unix_error_ms": 0,
    "vehicles": {
        # 6 min 10 s apart; the follower's clock 50 ppm fast.
        1: {"boot_age_s": 35.2004, "drift_ppm": 0, "origin_offset_m": [0.0, 0.0, 0.0]},
        2: {"boot_age_s": 405.7, "drift_ppm": 50, "origin_offset_m": [0.0, 30.0, 0.0]},
    },
    "faults": [
        {"kind": "reboot", "sysid": 1, "at_s": REBOOT_S, "duration_s": 0.5},
        {"kind": "glitch", "sysid": 2, "at_s": GLITCH_S, "duration_s": 1.0, "jump_m": [3.0, 0.0, 0.0], "tau_s": 0.2},
    ],
}


def _fly(tmp_path, name: str, fleet, duration: float):
    out = tmp_path / name
    out.mkdir()
    scenario = write_scenario(out / "s.yaml", VEHICLES, waypoints=((0, 0, -10), (40, 0, -10)), fleet=fleet)
    f = Flight(scenario, out)
    try:
        f.start_sitl(state_log=out / "states.bin", duration=duration)
        f.start_companion(1, [1, 2], "--role", "leader")
        f.start_companion(2, [1, 2], *BEHIND)
        ages = []
        while f.procs["sitl"].poll() is None:
            for m in f.receive(0.2):
                if m.get_type() == "NAMED_VALUE_FLOAT" and m.name == "age1_ms" and m.get_srcSystem() == 2:
                    ages.append((m.time_boot_ms * 1e-3, m.value))
        assert f.wait("sitl", timeout=600) == 0, f.log("sitl")
    finally:
        f.close()
    _, rec = read_state_log(out / "states.bin")
    sc = load_scenario(scenario)
    e = np.empty((len(rec), 4))
    for k in range(len(rec)):
        y, _ = formation_output(L_ALPHA, rec[k, 17:29], rec[k, 1:13][None], sc.params, sc.controller.yaw_relative)
        error_into(L_ALPHA, y, np.array([4.0, math.pi, 0.0, 0.0]), e[k])
    return rec, e, ages


@pytest.mark.slow
def test_real_fleet_clocks_origins_reboot_and_glitch(tmp_path):
    shared = {**REAL, "vehicles": {s: {**v, "origin_offset_m": [0.0, 0.0, 0.0]} for s, v in REAL["vehicles"].items()}}
    with ThreadPoolExecutor(2) as pool:  # two flights side by side, each on its own ports
        a = pool.submit(_fly, tmp_path, "real", REAL, END_S)
        b = pool.submit(_fly, tmp_path, "shared", shared, REBOOT_S)
        (real, e_real, ages), (_, e_shared, _) = a.result(), b.result()
    before = real[:, 0] < REBOOT_S - 0.05
    n = int(before.sum())
    # Origins 30 m apart fly the formation of a shared origin: equal within
    # 1 mm (the states' float32 positions on the wire differ, ~2 µm at 30 m,
    # and the difference grows through the closed loop no further than that).
    assert np.max(np.abs(e_real[:n] - e_shared[:n])) < 0.001
    # The leader's age as the follower computes it is the true one (a step at
    # most), not the 370 s between the boards' clocks.
    flying = [a for t, a in ages if t < REBOOT_S]
    assert flying and max(flying) <= 10.5
    # The reboot and the glitch: bounded transients, no lost leader for good,
    # no separation breach.
    t = real[:, 0]
    # The glitch is held off by the state filter, not flown: a follower that
    # flew its navigation's 3 m jump would be 3 m off its slot; measured
    # 0.84 m at most from the glitch on, the tail of the leader's return
    # after its reboot, which the glitch's start overlaps.
    assert np.max(np.abs(e_real[t >= GLITCH_S, 0])) < 1.0
    sep = np.linalg.norm(real[:, 1:4] - real[:, 17:20], axis=1)
    assert sep.min() > 2.0
    late = [a for ts, a in ages if ts > GLITCH_S + 1.0]
    assert late and max(late) <= 10.5  # the leader is back, on the group clock
    # Back at its slot in the last second: within 0.2 m (measured 0.12 m).
    assert np.max(np.abs(e_real[t >= END_S - 1.0, 0])) < 0.2


def test_a_leader_without_gps_time_joins_the_group_clock_by_timesync(tmp_path):
    """The leader's autopilot has no GPS time (SYSTEM_TIME's Unix time 0):
    its companion asks the follower's companion, which has it, by TIMESYNC.
    Reference: the SITL's own clock of that board (booted 35.2004 s before
    t = 0, no drift), so Unix minus board time is the epoch minus 35.2004 s."""
    import json

    from companion.config.fleet import FleetSpec

    fleet = {**REAL, "faults": [], "vehicles": {**REAL["vehicles"], 1: {**REAL["vehicles"][1], "gps_time": False}}}
    _, e, ages = _fly(tmp_path, "nogps", fleet, 3.0)
    leader = json.loads((tmp_path / "nogps" / "companion1.json").read_text())
    follower = json.loads((tmp_path / "nogps" / "companion2.json").read_text())
    assert leader["clock"]["source"] == "timesync" and follower["clock"]["source"] == "gps"
    truth_us = round(FleetSpec().epoch_unix_s * 1e6) - 35_200_400
    # Within one telemetry period (10 ms): the companion knows its board's
    # time only from its telemetry's stamps. In lockstep the exchange meets
    # both boards at the same step: measured 0.3 ms.
    assert abs(leader["clock"]["offset_us"] - truth_us) < 10_000
    assert leader["counters"]["timesync_samples"] >= 1 and follower["counters"]["timesync_answered"] >= 1
    # The follower computes the leader's age on the group clock: a step at
    # most, not the minutes between the boards; and the formation converges.
    assert ages and max(a for t, a in ages if t > 0.5) <= 10.5
    assert follower["counters"].get("holds", 0) == 0
    # Converging: from the start's 0.89 m short of its 4 m lever to within
    # 5 cm of it after 3 s (measured 0.7 cm, 0.08 m of height still to go).
    assert abs(e[0, 0]) > 0.5 and abs(e[-1, 0]) < 0.05, (e[0], e[-1])
