"""The World alone (no sockets): its contract, its autopilot, and that the check can fail."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.config.scenario import load_scenario
from companion.core.dynamics import hover_trim
from sim_backend.checks import ContractError, check_world
from sim_backend.world import HOVER_HOLD, LAND, OFFBOARD, STANDBY, Airframe, World


def _paper_world() -> World:
    """The paper's six: turbulence and the gust on, 20 % uncertainty on the followers."""
    return World.from_scenario(load_scenario())


def _frames(params, start: str = "offboard", n: int = 2) -> list[Airframe]:
    """n helicopters at the hover trim, 10 m up, 5 m apart."""
    trim = hover_trim(params).state
    frames = []
    for i in range(n):
        x = trim.copy()
        x[1], x[2] = 5.0 * i, -10.0
        frames.append(Airframe(params, x, start))
    return frames


def _hover_world(params, start: str = "offboard", n: int = 2) -> World:
    return World(_frames(params, start, n))


def test_the_paper_world_meets_its_contract():
    check_world(_paper_world(), seed=1, steps=150)


@pytest.mark.parametrize("start", ["offboard", "air", "ground"])
def test_every_start_meets_the_contract(params, start):
    check_world(_hover_world(params, start), seed=3, steps=100)


class _NoisyWorld(World):
    """Draws from an unseeded generator: a different trajectory every run."""

    def step(self, commands, dt):
        super().step(commands, dt)
        self._x[:, 0] += np.random.default_rng().normal(0.0, 1e-9, self.n)
        return self._x.copy()


class _StickyWindWorld(World):
    """Keeps its first wind across resets: reset does not reset."""

    def reset(self, seed=None):
        wind = getattr(self, "wind", None)
        x = super().reset(seed)
        if wind is not None:
            self.wind = wind
        return x


class _Float32World(World):
    def step(self, commands, dt):
        return super().step(commands, dt).astype(np.float32)


class _LenientWorld(World):
    """Takes any command it can reshape: the wrong shape passes silently."""

    def step(self, commands, dt):
        if commands is not None:
            commands = np.resize(np.asarray(commands, dtype=float), (self.n, 4))
        return super().step(commands, dt)


def test_the_check_catches_a_world_that_is_not_deterministic():
    with pytest.raises(ContractError, match="differs at step 0"):
        check_world(_NoisyWorld.from_scenario(load_scenario()), steps=20)


def test_the_check_catches_a_reset_that_keeps_state():
    # The turbulence generator carries on from the first run: the second
    # trajectory of the same seed blows differently from its first step on.
    with pytest.raises(ContractError, match="not deterministic for a seed, or reset leaves state behind"):
        check_world(_StickyWindWorld.from_scenario(load_scenario()), steps=20)


def test_the_check_catches_a_wrong_dtype():
    with pytest.raises(ContractError, match="float64, got float32"):
        check_world(_Float32World.from_scenario(load_scenario()), steps=5)


def test_the_check_catches_a_step_that_takes_any_shape(params):
    with pytest.raises(ContractError, match=r"accepted commands of shape \(2, 3\)"):
        check_world(_LenientWorld(_frames(params)), steps=5)


def test_bad_commands_raise_one_clear_error(params):
    world = _hover_world(params)
    with pytest.raises(ValueError, match=r"commands must have shape \(2, 4\).*got \(4,\)"):
        world.step(params.hover_input, 0.01)
    bad = np.array([params.hover_input, [0.0, math.nan, 1.0, 0.0]])
    with pytest.raises(ValueError, match=r"commands\[1\] is not finite"):
        world.step(bad, 0.01)
    with pytest.raises(ValueError, match="dt must be"):
        world.step(None, 0.0)


def test_hover_trim_holds_still_and_time_is_on_the_grid(params):
    """At the trim input the state stays put to rounding (analytic: f(x*, u*) = 0),
    and t after k steps is k dt exactly, not a running sum."""
    world = _hover_world(params)
    x0 = world.reset(0)
    u = np.tile(params.hover_input, (2, 1))
    for _ in range(1000):
        x = world.step(u, 0.01)
    assert world.t == 1000 * 0.01
    np.testing.assert_allclose(x, x0, atol=1e-9)  # 10 s of trim: drift far under a nanometre-per-step budget


def test_silence_gives_the_failsafe_hover_hold_and_commands_give_it_back(params):
    world = _hover_world(params, n=1)
    u = params.hover_input[None]
    world.step(u, 0.01)
    assert world.autopilots[0].mode == OFFBOARD
    # No commands: the last one (at t = 0) holds for the 0.3 s timeout; the
    # step that starts at t = 0.31 s, the 31st silent one, is the first past it.
    modes = []
    for _ in range(40):
        world.step(None, 0.01)
        modes.append(world.autopilots[0].mode)
    assert modes.index(HOVER_HOLD) == 30
    ap = world.autopilots[0]
    assert ap.failsafe and ap.counters["failsafe_entries"] == 1
    assert any("failsafe" in text for _, text in ap.texts)
    world.step(u, 0.01)
    assert ap.mode == OFFBOARD and not ap.failsafe


def test_zero_thrust_falls_to_the_ground_and_stays_there(params):
    world = _hover_world(params, n=1)
    for _ in range(300):  # 3 s: a 10 m fall takes 1.43 s at g
        x = world.step(np.zeros((1, 4)), 0.01)
    assert x[0, 2] == 0.0 and x[0, 5] == 0.0  # on the ground (NED down 0), at rest
    assert world.autopilots[0].on_ground


def test_land_descends_and_disarms(params):
    world = _hover_world(params, start="air", n=1)
    assert world.land(0) is None and world.autopilots[0].mode == LAND
    for _ in range(3000):  # 10 m at 0.5 m/s: 20 s, with margin for the touchdown
        world.step(None, 0.01)
        if world.autopilots[0].mode == STANDBY:
            break
    ap = world.autopilots[0]
    assert ap.mode == STANDBY and not ap.armed
    assert ("info", "landed, disarmed") in ap.texts


def test_mode_requests_say_why_they_are_refused(params):
    world = _hover_world(params, start="ground", n=1)
    assert world.set_mode(0, OFFBOARD) == "offboard refused: not armed"
    assert world.arm(0) is None and world.autopilots[0].mode == HOVER_HOLD
    assert world.set_mode(0, OFFBOARD) == "offboard refused: no actuator commands streaming"
    world.command(0, params.hover_input)
    assert world.set_mode(0, OFFBOARD) is None


def test_a_seed_draws_the_truth_within_the_uncertainty_and_reset_redraws_it():
    world = _paper_world()
    nominal = world.airframes[0].nominal
    first = [p.mass_kg for p in world.truth]
    world.reset(2)
    second = [p.mass_kg for p in world.truth]
    world.reset(1)
    assert [p.mass_kg for p in world.truth] == first
    followers = [k for k, a in enumerate(world.airframes) if a.uncertainty_pct > 0]
    assert followers and first != second
    for k in followers:  # U(0.8, 1.2) of the nominal mass: 20 %
        assert 0.8 * nominal.mass_kg <= first[k] <= 1.2 * nominal.mass_kg


@pytest.mark.parametrize("scale", [0.8, 1.2])
def test_hover_hold_climbs_to_its_point_with_20_percent_mismatch(params, scale):
    """Takeoff to 13 m from a hover at 10 m, the truth's mass and inertia 20 %
    off the autopilot's model. Measured: within 0.6 mm of 13 m over 20-30 s,
    the overshoot at most 1.2 m (the integral learning the weight); asserted
    at 1 cm and 2 m. The hold point, not the model, fixes where it settles."""
    x = hover_trim(params).state
    x[2] = -10.0
    world = World([Airframe(params, x, "air", truth=params.perturbed(scale, scale))])
    assert world.takeoff(0, 13.0) is None
    states = np.array([world.step(None, 0.01)[0] for _ in range(3000)])
    assert np.abs(states[2000:, 2] + 13.0).max() < 0.01
    assert states[:, 2].min() > -15.0
    assert np.hypot(states[:, 0], states[:, 1]).max() < 0.01  # a vertical climb stays over its point
