"""The World's contract, checked: ``check_world(world)`` (like Gymnasium's env_checker).

Anything with the World's shape -- ``n`` helicopters, ``reset(seed)`` and
``step(commands, dt)`` returning the ``(n, 12)`` float64 truth states --
can be checked, so a changed or a new world (another plant, another wind)
keeps what the simulator, the in-process loop and the benchmarks rely on:

* ``reset`` returns the states in their shape and dtype, and a second
  ``reset`` with the seed returns them again (it really resets);
* the same seed gives the same trajectory, step by step, bit for bit;
* every step's states have the shape and dtype, are finite, and stay
  within what a helicopter can do (the formation protocol's plausibility
  bounds on position, speed and body rates);
* a step with commands of the wrong shape, or a dt that is not a positive
  number, raises ``ValueError`` and leaves the world as it was.

A violation raises ``ContractError`` naming the rule and the step.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np

from companion.core.state import NX
from companion.mav.protocol import MAX_POSITION_M, MAX_RATE_RPS, MAX_SPEED_MPS
from sim_backend.world import NU


class ContractError(AssertionError):
    """A world broke its contract (the message says which rule, where)."""


class WorldLike(Protocol):
    n: int

    def reset(self, seed: int | None = None) -> np.ndarray: ...

    def step(self, commands: np.ndarray | None, dt: float) -> np.ndarray: ...


def check_world(
    world: WorldLike, seed: int = 0, steps: int = 200, dt: float = 0.01, commands: np.ndarray | None = None
) -> None:
    """Check ``world`` against the contract; ``ContractError`` if it breaks it.

    ``commands``: ``(steps, n, 4)`` inputs to apply (default: each
    airframe's nominal hover input, with a small deterministic wobble so
    the trajectory is not a fixed point).
    """
    n = int(world.n)
    if commands is None:
        commands = _default_commands(world, n, steps, dt)
    commands = np.asarray(commands, dtype=float)
    if commands.shape != (steps, n, NU):
        raise ValueError(f"commands must have shape ({steps}, {n}, {NU}), got {commands.shape}")

    first = world.reset(seed)
    _check_states(first, n, "reset")
    again = world.reset(seed)
    _check_states(again, n, "the second reset")
    if not np.array_equal(first, again):
        raise ContractError(f"reset({seed}) twice gives different states: reset does not restore the world")

    a = _trajectory(world, seed, commands, dt, n)
    b = _trajectory(world, seed, commands, dt, n)
    for k in range(steps):
        if not np.array_equal(a[k], b[k]):
            worst = np.unravel_index(np.argmax(np.abs(a[k] - b[k])), a[k].shape)
            raise ContractError(
                f"seed {seed}: the trajectory differs at step {k} (helicopter {worst[0]}, state {worst[1]}: "
                f"{a[k][worst]!r} vs {b[k][worst]!r}): not deterministic for a seed, or reset leaves state behind"
            )

    _check_rejects(world, seed, n, commands[0], dt)


def _default_commands(world: WorldLike, n: int, steps: int, dt: float) -> np.ndarray:
    airframes = getattr(world, "airframes", None)
    hover = np.array([a.nominal.hover_input for a in airframes]) if airframes is not None else np.zeros((n, NU))
    t = np.arange(steps) * dt
    wobble = 0.01 * np.sin(2 * math.pi * 0.5 * t)[:, None, None] * np.array([1.0, 1.0, 0.0, 1.0])
    return hover[None, :, :] + wobble


def _trajectory(world: WorldLike, seed: int, commands: np.ndarray, dt: float, n: int) -> list[np.ndarray]:
    world.reset(seed)
    out = []
    for k in range(commands.shape[0]):
        x = world.step(commands[k], dt)
        _check_states(x, n, f"step {k}")
        out.append(np.array(x, copy=True))
    return out


def _check_states(x: object, n: int, where: str) -> None:
    if not isinstance(x, np.ndarray):
        raise ContractError(f"{where}: states must be a numpy array, got {type(x).__name__}")
    if x.shape != (n, NX):
        raise ContractError(f"{where}: states must have shape ({n}, {NX}), got {x.shape}")
    if x.dtype != np.float64:
        raise ContractError(f"{where}: states must be float64, got {x.dtype}")
    if not np.all(np.isfinite(x)):
        bad = np.argwhere(~np.isfinite(x))[0]
        raise ContractError(f"{where}: state {bad[1]} of helicopter {bad[0]} is not finite")
    for name, cols, bound in (
        ("position", slice(0, 3), MAX_POSITION_M),
        ("speed", slice(3, 6), MAX_SPEED_MPS),
        ("body rate", slice(9, 12), MAX_RATE_RPS),
    ):
        worst = float(np.max(np.abs(x[:, cols])))
        if worst > bound:
            raise ContractError(f"{where}: a {name} of {worst:.3g} is beyond a helicopter's {bound:g}")


def _check_rejects(world: WorldLike, seed: int, n: int, good: np.ndarray, dt: float) -> None:
    before = np.array(world.reset(seed), copy=True)
    partial = good.copy()
    partial[-1, 0] = math.inf  # the right shape, but not a command
    bad_commands = (good[:, :3], np.vstack([good, good[:1]]), good.ravel(), good[None], partial)
    for bad in bad_commands:
        try:
            world.step(bad, dt)
        except ValueError:
            pass
        else:
            what = "a non-finite command" if bad.shape == good.shape else f"commands of shape {bad.shape}"
            raise ContractError(f"step accepted {what} for {n} helicopters (expected ({n}, {NU}) finite or NaN rows)")
    for bad_dt in (0.0, -dt, math.nan, math.inf):
        try:
            world.step(good, bad_dt)
        except ValueError:
            pass
        else:
            raise ContractError(f"step accepted dt = {bad_dt!r}")
    after = np.array(world.step(good, dt), copy=True)
    world.reset(seed)
    expected = np.array(world.step(good, dt), copy=True)
    if not np.array_equal(after, expected):
        raise ContractError("a rejected step changed the world (its next step differs from a clean one)")
    if not np.array_equal(world.reset(seed), before):
        raise ContractError("reset after rejected steps does not restore the world")
