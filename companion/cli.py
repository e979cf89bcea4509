"""``heliform-companion``: the process that flies one helicopter.

    heliform-companion --sysid 1 --role leader --group 1,2 --arm --take-control
    heliform-companion --sysid 1 --role leader --output attitude   # PX4 >= 1.14, ArduPilot
    heliform-companion --sysid 2 --scheme l-alpha --leader 1 --params 4,180,0,0 --group 1,2
    heliform-companion prepare                    # compile the kernels once, time them

Defaults: the vehicle at udpout:127.0.0.1:(14560 + SYSID) (the SITL's
port), the formation network on udpin:127.0.0.1:(14700 + SYSID); ``--group``
publishes to every listed companion at its default port, ``--network`` to
any address (repeatable; a ground station, a remote board). The companion
arms its vehicle only with ``--arm`` and switches it to the autopilot's
offboard mode only with ``--take-control``; otherwise a pilot or ground
station does, and the companion flies once the vehicle is in that mode.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys

# Before numpy loads: OpenBLAS's worker threads busy-wait after each call and
# steal the core a 100 Hz loop runs on (the core uses no BLAS on that path).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="heliform-companion",
        description="Fly one helicopter of a formation with the C/GMRES NMPC over MAVLink.",
        epilog="'heliform-companion prepare' compiles the controller's kernels once and times them.",
    )
    ap.add_argument("--sysid", type=int, required=True, help="this helicopter's MAVLink system id (1..250)")
    ap.add_argument("--vehicle", metavar="ADDR", help="the autopilot (default udpout:127.0.0.1:(14560 + SYSID))")
    ap.add_argument("--listen", metavar="ADDR", help="formation network (default udpin:127.0.0.1:(14700 + SYSID))")
    ap.add_argument(
        "--network", action="append", default=[], metavar="ADDR", help="publish state and status to ADDR (repeatable)"
    )
    ap.add_argument(
        "--group",
        metavar="IDS",
        help="comma-separated system ids of the formation's companions on this "
        "host (publish to each at 127.0.0.1:(14700 + id))",
    )
    ap.add_argument(
        "--config", metavar="FILE", help="scenario: helicopter model, path, controller (default: the paper's)"
    )
    ap.add_argument("--lockstep", action="store_true", help="wait for each leader's state of the same step")
    ap.add_argument("--role", choices=("leader",), help="start as the group leader (tracks the scenario's path)")
    ap.add_argument("--scheme", choices=("l-alpha", "l-l"), help="start with this follower scheme")
    ap.add_argument("--leader", type=int, action="append", default=[], metavar="SYSID", help="leader(s) of --scheme")
    ap.add_argument(
        "--params",
        metavar="A,B,C,D",
        help="desired values: l-alpha l_m,alpha_deg,z_m,yaw_deg; l-l l1_m,l2_m,beta_deg,yaw_deg",
    )
    ap.add_argument(
        "--leader-timeout",
        type=float,
        default=0.5,
        metavar="S",
        help="hold when a leader's data is older (default 0.5 s)",
    )
    ap.add_argument(
        "--output",
        choices=("actuators", "attitude"),
        help="set-points: actuators (SET_ACTUATOR_CONTROL_TARGET, PX4 <= 1.13) or attitude "
        "(SET_ATTITUDE_TARGET, PX4 >= 1.14 and ArduPilot); default: the scenario's output key, else actuators",
    )
    ap.add_argument(
        "--autopilot",
        choices=("px4", "ardupilot"),
        help="the autopilot's firmware, for its mode numbers (default: from its HEARTBEAT)",
    )
    ap.add_argument("--arm", action="store_true", help="arm the vehicle for the takeover (default: never arm it)")
    ap.add_argument(
        "--take-control",
        action="store_true",
        help="switch the vehicle to the autopilot's offboard mode (default: wait until someone else does)",
    )
    ap.add_argument("--duration", type=float, metavar="S", help="stop at this vehicle time")
    ap.add_argument("--summary", metavar="FILE", help="write the loop statistics and counters as JSON at exit")
    ap.add_argument(
        "--timed-roles",
        metavar="FILE",
        help="roles to take at given simulated times (JSON a ground station writes for a scheduled change)",
    )
    from companion.mav.signing import add_signing_arguments

    add_signing_arguments(ap)
    return ap


def _timed_roles(path: str, sysid: int, known: set[int]) -> tuple:
    """This helicopter's entries of a timed-roles file: {"SYSID": [{"t_s",
    "scheme", "leaders", "desired", "transition_s"}, ...]}, in time order."""
    import json
    from pathlib import Path

    from companion.mav.protocol import Role, RoleError, validate_role

    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
        out = []
        for e in doc.get(str(sysid), []):
            role = Role(int(e["scheme"]), tuple(int(v) for v in e["leaders"]), tuple(float(v) for v in e["desired"]))
            role = Role(role.scheme, role.leaders, role.desired, float(e["transition_s"]))
            out.append((float(e["t_s"]), validate_role(role, sysid, known)))
    except OSError as exc:
        raise ValueError(f"--timed-roles {path}: {exc.strerror or exc}") from None
    except (ValueError, KeyError, TypeError, AttributeError, RoleError) as exc:
        raise ValueError(f"--timed-roles {path}: not a timed-roles file for helicopter {sysid}: {exc}") from None
    return tuple(sorted(out, key=lambda tr: tr[0]))


def _initial_role(args, parser):
    from companion.core.formation import L_ALPHA, L_L, TRACK
    from companion.mav.protocol import Role

    if args.role == "leader":
        if args.scheme:
            parser.error("--role leader and --scheme exclude each other")
        return Role(TRACK, (), (0.0, 0.0, 0.0, 0.0))
    if args.scheme is None:
        return None
    if args.params is None:
        parser.error("--scheme needs --params")
    try:
        a, b, c, d = (float(v) for v in args.params.split(","))
    except ValueError:
        parser.error(f"--params {args.params!r}: expected four comma-separated numbers")
    if not all(math.isfinite(v) for v in (a, b, c, d)):
        parser.error("--params must be finite")
    if args.scheme == "l-alpha":
        return Role(L_ALPHA, tuple(args.leader), (a, math.radians(b), c, math.radians(d)))
    return Role(L_L, tuple(args.leader), (a, b, math.radians(c), math.radians(d)))


def main(argv: list[str] | None = None) -> int:
    try:
        return _main(argv)
    except KeyboardInterrupt:  # Ctrl-C before the process's own handlers are in place
        print("heliform-companion: interrupted", file=sys.stderr)
        return 130


def _main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["bench"]:
        print(
            "heliform-companion: 'bench' is gone; the controller bench is 'python benchmarks/controller.py' "
            "in a source checkout ('heliform-companion prepare' times the controller on this machine)",
            file=sys.stderr,
        )
        return 2
    if argv[:1] == ["prepare"]:
        return _prepare(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    from companion.config.loader import ConfigError
    from companion.mav.link import AddressError, parse_address
    from companion.mav.protocol import RoleError, companion_port, validate_role, vehicle_port
    from companion.mav.signing import KeyFileError, signing_from_args

    if not 1 <= args.sysid <= 250:
        parser.error(f"--sysid {args.sysid}: must be 1..250")
    try:
        from companion.config.scenario import load_scenario
        from companion.node.process import Companion, CompanionOptions, open_sockets

        vehicle = parse_address(args.vehicle or f"udpout:127.0.0.1:{vehicle_port(args.sysid)}")
        listen = parse_address(args.listen or f"udpin:127.0.0.1:{companion_port(args.sysid)}")
        if listen.mode != "in":
            raise AddressError(f"--listen {listen}: must be udpin:HOST:PORT")
        network = [parse_address(a) for a in args.network]
        if args.group:
            try:
                ids = [int(v) for v in args.group.split(",") if v.strip()]
            except ValueError:
                raise AddressError(f"--group {args.group!r}: expected comma-separated system ids") from None
            network += [parse_address(f"udpout:127.0.0.1:{companion_port(i)}") for i in ids if i != args.sysid]
        scenario = load_scenario(args.config)
        role = _initial_role(args, parser)
        known = set(scenario.sysids)
        if args.group:
            known |= {int(v) for v in args.group.split(",") if v.strip()}
        if role is not None:
            validate_role(role, args.sysid, known)
        options = CompanionOptions(
            sysid=args.sysid,
            vehicle=vehicle,
            listen=listen,
            network=tuple(network),
            scenario=scenario,
            lockstep=args.lockstep,
            leader_timeout_s=args.leader_timeout,
            initial_role=role,
            known_sysids=tuple(sorted(known)),
            timed_roles=_timed_roles(args.timed_roles, args.sysid, known) if args.timed_roles else (),
            signing=signing_from_args(args),
            arm=args.arm,
            take_control=args.take_control,
            output=args.output or scenario.output,
            autopilot=args.autopilot,
        )
        # The sockets first: a busy port ends here, before a minute of loading.
        companion = Companion(options, *open_sockets(options))
        if role is not None:
            companion.sup.validate(role)  # also: a path to track
    except (ConfigError, AddressError, KeyFileError, RoleError, ValueError) as exc:
        print(f"heliform-companion: {exc}", file=sys.stderr)
        return 2

    loaded = False

    def _stop(signum, frame):
        companion.stop()
        if not loaded:
            # Loading (a cold compile takes minutes): end now, not when it is done.
            raise SystemExit(0)

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    print(
        f"heliform-companion {args.sysid}: vehicle {vehicle}, network {listen}"
        + (f" -> {', '.join(map(str, network))}" if network else "")
        + (" (lockstep)" if args.lockstep else "")
        + f"; output {options.output}"
        + ("; arms" if args.arm else "; never arms")
        + ("; takes control" if args.take_control else "; waits to be given control"),
        flush=True,
    )
    try:
        companion.warmup_s = _load_kernels(companion)
        loaded = True
        if not companion.stopped:
            print(
                f"heliform-companion {args.sysid}: ready ({companion.warmup_s:.1f} s to load the kernels)", flush=True
            )
            companion.run(args.duration)
            if companion.ended != "stopped":
                print(f"heliform-companion {args.sysid}: the flight is over ({companion.ended})", flush=True)
    finally:
        if args.summary:
            companion.write_summary(args.summary)
        companion.close()
    return 0


def _load_kernels(companion) -> float:
    """Load (or compile) the controller's kernels while a background thread
    tells the network that this companion is alive and booting; returns
    the seconds it took."""
    import time

    from companion.core.jit import warm_up_apart
    from companion.core.warmup import warm_up
    from companion.node.control_step import exercise
    from companion.node.readiness import Loading

    t0 = time.perf_counter()
    sc = companion.o.scenario

    def warm() -> None:
        warm_up(sc.params, sc.controller, companion.period)
        exercise(sc.params, sc.controller, companion.period, companion.step.path)

    with Loading(companion.net, companion.vehicle):
        # Compiled in a child, loaded here: this process flies the cache's
        # code, on a cold cache as on a warm one (jit.warm_up_apart).
        warm_up_apart(warm)
    companion.compiles.mark()  # what compiles from here on, compiles in flight
    return time.perf_counter() - t0


def _prepare(argv: list[str]) -> int:
    """``heliform-companion prepare``: compile the kernels into the cache and time them."""
    ap = argparse.ArgumentParser(
        prog="heliform-companion prepare",
        description="Compile the controller's kernels into the numba cache (for boards where the first start "
        "would otherwise take minutes) and time a few hundred updates of each scheme.",
    )
    ap.add_argument("--config", metavar="FILE", help="scenario whose controller settings to compile for")
    ap.add_argument("--updates", type=int, default=300, metavar="N", help="updates to time per scheme (default 300)")
    args = ap.parse_args(argv)
    if args.updates < 1:
        ap.error(f"--updates {args.updates}: must be >= 1")
    import time

    import numpy as np

    from companion.config.loader import ConfigError
    from companion.config.scenario import load_scenario
    from companion.core import jit
    from companion.core.path import VirtualLeader
    from companion.core.warmup import warm_up
    from companion.node.control_step import exercise, sample_steps, time_updates

    try:
        sc = load_scenario(args.config)
    except (ConfigError, ValueError) as exc:
        print(f"heliform-companion: {exc}", file=sys.stderr)
        return 2
    period = 1.0 / sc.control_rate_hz
    path = VirtualLeader(sc.path) if sc.path is not None else None
    where = jit.cache_dir() if jit.HAVE_NUMBA else None
    print(f"heliform-companion: {jit.backend()}; kernel cache {where if where else '(none: plain Python)'}", flush=True)
    if jit.HAVE_NUMBA and not jit.cache_is_warm():
        print("heliform-companion: compiling controller kernels (first run only, about a minute)", flush=True)
    t0 = time.perf_counter()
    warm_up(sc.params, sc.controller, period)
    exercise(sc.params, sc.controller, period, path)
    print(f"heliform-companion: kernels ready in {time.perf_counter() - t0:.1f} s", flush=True)
    print(
        f"update time, {args.updates} updates per scheme (N_t = {sc.controller.horizon_steps}, k_max = "
        f"{sc.controller.k_max}; the control period is {period * 1e6:.0f} us):"
    )
    for name, step, x, inputs in sample_steps(sc.params, sc.controller, period, path):
        us = time_updates(step, x, inputs, args.updates)
        print(f"  {name:8s} median {np.median(us):8.0f} us   p99 {np.percentile(us, 99):8.0f} us")
    return 0


if __name__ == "__main__":
    sys.exit(main())
