"""The fleet's sensors: clocks, origins, noise presets and faults (socket-free)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from companion.config.fleet import NAV_PRESETS, REAL, Fault, VehicleOverrides
from companion.config.scenario import load_scenario
from companion.core.geodesy import GeoPoint, LocalFrame
from sim_backend.sensors import Sensors
from sim_backend.world import World

HOME = (53.5232, -113.5263, 668.0)
DT = 0.01
QUIET = dataclasses.replace(
    REAL,
    nav="perfect",
    attitude_noise_deg=0.0,
    yaw_noise_deg=0.0,
    rate_noise_dps=0.0,
    estimator_latency_ms=0.0,
    link_delay_ms=0.0,
    link_jitter_ms=0.0,
)


def _hover(n: int) -> np.ndarray:
    x = np.zeros((n, 12))
    x[:, 0] = np.arange(n) * 4.0
    x[:, 2] = -10.0
    return x


def _sensors(spec, n: int, seed: int = 3) -> tuple[Sensors, np.ndarray]:
    x = _hover(n)
    return Sensors(spec, list(range(1, n + 1)), HOME, x, np.random.default_rng(seed)), x


@pytest.mark.parametrize(
    ("preset", "cep_m", "vel_sd"),
    [
        # u-blox ZED-F9P data sheet: RTK 0.01 m CEP, velocity 0.05 m/s (the
        # receiver's; the preset's EKF output is 0.03 m/s white).
        ("rtk", 0.01, 0.03),
        # u-blox ZED-F9P data sheet, without corrections: 1.5 m CEP.
        ("gnss", 1.5, 0.05),
    ],
)
def test_noise_presets_give_their_published_figures(preset, cep_m, vel_sd):
    """The median horizontal error of many independent vehicles is the
    preset's stated CEP (tolerance 10 %: 400 vehicles x 50 samples, the
    median of a Rayleigh sample of that size is good to ~4 %), and the
    velocity noise its standard deviation (5 %)."""
    n = 400
    spec = dataclasses.replace(QUIET, nav=preset, origins=False)
    s, x = _sensors(spec, n)
    errs, verr = [], []
    for k in range(1, 51):
        s.sample(k * DT, x)
        m = np.array([r.x for r in s.readings])
        errs.append(np.hypot(m[:, 0] - x[:, 0], m[:, 1] - x[:, 1]))
        verr.append(m[:, 3:5].ravel())
    assert np.median(np.concatenate(errs)) == pytest.approx(cep_m, rel=0.10)
    assert np.std(np.concatenate(verr)) == pytest.approx(vel_sd, rel=0.05)


def test_gnss_error_is_mostly_a_slow_bias():
    """The GNSS preset's error drifts slowly: over one second it changes
    by about its white part (0.1 m), not by its metre of bias."""
    spec = dataclasses.replace(QUIET, nav="gnss", origins=False)
    s, x = _sensors(spec, 200)
    first = np.array([r.x[0] for r in s.readings]) - x[:, 0]
    for k in range(1, 101):
        s.sample(k * DT, x)
    last = np.array([r.x[0] for r in s.readings]) - x[:, 0]
    assert np.std(first) > 1.0  # the bias: 1.25 m per axis
    # White 0.1 m on each end plus a second of the 300 s bias walk (0.1 m): ~0.18 m.
    assert np.std(last - first) < 0.25


def test_perfect_preset_is_exact():
    assert NAV_PRESETS["perfect"].perfect
    s, x = _sensors(dataclasses.replace(QUIET, origins=False), 3)
    for k in range(1, 5):
        s.sample(k * DT, x)
    for i, r in enumerate(s.readings):
        assert np.allclose(r.x, x[i], atol=1e-9)  # the origin is home: only the ECEF round trip's rounding


def test_the_measurement_kernel_is_its_numpy_formulation():
    # Reference: the report written with numpy for random inputs -- the truth
    # interpolated between two states (angles the short way round, across
    # +-pi), into the EKF frame, plus bias, glitch and scaled draws, yaw
    # wrapped; only summation order differs, 1e-12.
    from sim_backend.sensors import _measure_into

    rng = np.random.default_rng(11)
    for _ in range(50):
        a, b = rng.normal(0.0, 5.0, 12), rng.normal(0.0, 5.0, 12)
        a[8], b[8] = 3.1, -3.1
        w = rng.uniform()
        rot = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        shift, bias, glitch, pos_sd, vel_sd, att_sd = (rng.normal(size=3) for _ in range(6))
        z, rate_sd = rng.normal(size=15), 0.3
        truth = a + w * (b - a)
        truth[6:9] = a[6:9] + w * ((b[6:9] - a[6:9] + math.pi) % (2 * math.pi) - math.pi)
        want = np.empty(12)
        want[0:3] = rot @ truth[0:3] + shift + bias + glitch + z[0:3] * pos_sd
        want[3:6] = rot @ truth[3:6] + z[6:9] * vel_sd
        want[6:9] = truth[6:9] + att_sd * z[9:12]
        want[8] = (want[8] + math.pi) % (2 * math.pi) - math.pi
        want[9:12] = truth[9:12] + rate_sd * z[12:15]
        got = np.empty(12)
        _measure_into(a, b, w, rot, shift, bias, glitch, z, pos_sd, vel_sd, att_sd, rate_sd, got)
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def test_clocks_boot_apart_and_system_time_maps_to_true_time():
    """Each board counts from its own boot (uniform in the stated range),
    drifts, and SYSTEM_TIME's Unix time at its boot stamp is the true time
    within the vehicle's Unix-time error (1 ms sd; 5 ms bound) and the
    truncation of the stamp to whole milliseconds."""
    s, x = _sensors(QUIET, 6)
    for k in range(1, 201):
        s.sample(k * DT, x)
    t = s.t
    boots = [s.boot_us(i, t) * 1e-6 for i in range(6)]
    assert all(20.0 <= b - t <= 600.0 * (1 + 1e-4) for b in boots)
    assert max(boots) - min(boots) > 60.0  # minutes apart for this seed
    for i in range(6):
        unix_us, boot_ms = s.system_time(i, t)
        group_s = (unix_us - boot_ms * 1000 + s.boot_us(i, t) - s.epoch_us) * 1e-6
        assert abs(group_s - t) < 0.005 + 1e-3


def test_origins_are_apart_and_each_local_position_is_consistent_with_it():
    """Each EKF origin lies 3-30 m from home; a vehicle's local position
    converted from its own origin is the true position (home frame)."""
    s, x = _sensors(QUIET, 6)
    home = LocalFrame(GeoPoint(*HOME))
    for i, r in enumerate(s.readings):
        d = np.linalg.norm(home.to_ned(r.origin)[0:2])
        assert 3.0 - 1e-6 <= d <= 30.0 + 1e-6
        p = LocalFrame(r.origin).transform_to(home, r.x[0:3])
        assert np.allclose(p, x[i, 0:3], atol=1e-6)


def test_faults_glitch_origin_reset_reboot():
    spec = dataclasses.replace(
        QUIET,
        origins=False,
        faults=(
            Fault("glitch", 1, 0.1, 0.5, (5.0, 0.0, 0.0), 0.0),
            Fault("origin_reset", 2, 0.1),
            Fault("reboot", 3, 0.1, 0.3),
        ),
        vehicles={3: VehicleOverrides(boot_age_s=100.0, drift_ppm=0.0)},
    )
    s, x = _sensors(spec, 3)
    for k in range(1, 11):
        s.sample(k * DT, x)
    g, o, b = s.readings
    assert g.x[0] - x[0, 0] == pytest.approx(5.0, abs=1e-6)  # the jump, at once (tau 0)
    # The new origin is where it was, on the autopilot's 1e-7 deg grid (1.1 cm north, 0.7 cm east).
    assert o.origin_version == 1 and np.all(np.abs(o.x[0:3]) <= [0.006, 0.004, 0.0005])
    assert not b.online  # rebooting
    for k in range(11, 71):
        s.sample(k * DT, x)
    assert s.readings[0].x[0] - x[0, 0] == pytest.approx(0.0, abs=1e-6)  # the glitch ended
    assert b.online and b.boot_version == 1
    assert s.boot_us(2, s.t) == round((s.t - 0.1) * 1e6)  # counting again from the reboot


def test_a_world_with_a_real_fleet_is_the_same_for_a_seed():
    sc = load_scenario("two_helicopters.yaml")
    sc = sc.with_changes(fleet=dataclasses.replace(REAL, nav="gnss"))

    def run(seed):
        w = World.from_scenario(sc, seed=seed)
        out = []
        for _ in range(30):
            w.step(None, DT)
            out.append(np.array([r.x for r in w.sensors.readings]))
        return np.array(out), w.states.copy()

    a, ta = run(5)
    b, tb = run(5)
    c, _ = run(6)
    assert np.array_equal(a, b) and np.array_equal(ta, tb)
    assert not np.array_equal(a, c)
    # The sensors have their own stream: the truth of a seed is the ideal world's.
    ideal = World.from_scenario(sc.with_changes(fleet=dataclasses.replace(REAL, realism=False)), seed=5)
    for _ in range(30):
        ideal.step(None, DT)
    assert ideal.sensors is None and np.array_equal(ideal.states, ta)
    assert math.isfinite(float(a.sum()))


@pytest.mark.parametrize(
    ("fleet", "message"),
    [
        ("realistic", "fleet: must be ideal, real or a mapping"),
        ({"nav": "dgps"}, "fleet.nav: must be one of perfect, rtk, gnss"),
        ({"faults": [{"kind": "reboot", "sysid": 9, "at_s": 1}]}, "fleet.faults[0].sysid: system id 9"),
        ({"faults": [{"kind": "meteor", "sysid": 1, "at_s": 1}]}, "fleet.faults[0].kind: must be one of"),
        ({"boot_age_s": [600, 20]}, "fleet.boot_age_s: must be a number >= 0 or a range"),
        ({"companion": {"filter": {"position_gain": 0}}}, "fleet.companion.filter.position_gain: must be > 0"),
        ({"vehicles": {7: {"nav": "rtk"}}}, "fleet.vehicles: system id 7 is not one of the vehicles"),
        ({"drfit_ppm": 3}, "fleet.drfit_ppm: unknown key"),
    ],
)
def test_a_bad_fleet_section_is_one_message_naming_the_key(tmp_path, fleet, message):
    from support.flight import write_scenario

    from companion.config.loader import ConfigError

    path = write_scenario(tmp_path / "s.yaml", [{"sysid": 1, "north_m": 0, "east_m": 0}], fleet=fleet)
    with pytest.raises(ConfigError) as exc:
        load_scenario(path)
    assert message in str(exc.value)
