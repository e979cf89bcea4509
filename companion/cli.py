"""``heliform-companion``: the process that flies one helicopter.

    heliform-companion --sysid 1 --role leader --group 1,2
    heliform-companion --sysid 2 --scheme l-alpha --leader 1 --params 4,180,0,0 --group 1,2
    heliform-companion bench                      # the controller's cost per update

Defaults: the vehicle at udpout:127.0.0.1:(14560 + SYSID) (the SITL's
port), the formation network on udpin:127.0.0.1:(14700 + SYSID); ``--group``
publishes to every listed companion at its default port, ``--network`` to
any address (repeatable; a ground station, a remote board).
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

NETWORK_BASE_PORT = 14700


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="heliform-companion",
        description="Fly one helicopter of a formation with the C/GMRES NMPC over MAVLink.",
        epilog="'heliform-companion bench' measures the controller.",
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
    ap.add_argument("--duration", type=float, metavar="S", help="stop at this vehicle time")
    ap.add_argument("--summary", metavar="FILE", help="write the loop statistics and counters as JSON at exit")
    from companion.mav.signing import add_signing_arguments

    add_signing_arguments(ap)
    return ap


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
        from benchmarks.controller import main as bench_main

        return bench_main(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    from companion.config.loader import ConfigError
    from companion.mav.link import AddressError, parse_address
    from companion.mav.protocol import RoleError, validate_role
    from companion.mav.signing import KeyFileError, signing_from_args

    if not 1 <= args.sysid <= 250:
        parser.error(f"--sysid {args.sysid}: must be 1..250")
    try:
        from companion.config.scenario import load_scenario
        from companion.node.process import Companion, CompanionOptions

        vehicle = parse_address(args.vehicle or f"udpout:127.0.0.1:{14560 + args.sysid}")
        listen = parse_address(args.listen or f"udpin:127.0.0.1:{NETWORK_BASE_PORT + args.sysid}")
        if listen.mode != "in":
            raise AddressError(f"--listen {listen}: must be udpin:HOST:PORT")
        network = [parse_address(a) for a in args.network]
        if args.group:
            try:
                ids = [int(v) for v in args.group.split(",") if v.strip()]
            except ValueError:
                raise AddressError(f"--group {args.group!r}: expected comma-separated system ids") from None
            network += [parse_address(f"udpout:127.0.0.1:{NETWORK_BASE_PORT + i}") for i in ids if i != args.sysid]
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
            signing=signing_from_args(args),
        )
        companion = Companion(options)
    except (ConfigError, AddressError, KeyFileError, RoleError, ValueError) as exc:
        print(f"heliform-companion: {exc}", file=sys.stderr)
        return 2

    def _stop(signum, frame):
        companion.stop()

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    print(
        f"heliform-companion {args.sysid}: vehicle {vehicle}, network {listen}"
        + (f" -> {', '.join(map(str, network))}" if network else "")
        + (" (lockstep)" if args.lockstep else ""),
        flush=True,
    )
    try:
        companion.run(args.duration)
    finally:
        if args.summary:
            companion.write_summary(args.summary)
        companion.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
