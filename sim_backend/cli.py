"""``heliform-sitl [SCENARIO]``: the simulated helicopters, as MAVLink vehicles.

    heliform-sitl                                   # the paper's six, real time
    heliform-sitl --out udpout:127.0.0.1:14550      # ... and telemetry to a ground station
    heliform-sitl my_scenario.yaml --clock lockstep --state-log states.bin
    heliform-sitl --autopilot ardupilot             # ... behaving as ArduPilot (default: PX4)
    heliform-sitl --clock lockstep --speedup 1       # lockstep, paced to real time for a person watching
    heliform-sitl --bench                           # sim-seconds per wall-second for 1..48 vehicles

Vehicle N listens on 127.0.0.1:(14560 + N) for its companion and anyone else.
"""

from __future__ import annotations

import argparse
import errno
import json
import math
import os
import signal
import sys

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="heliform-sitl",
        description="Software-in-the-loop Ikarus ECO helicopters over MAVLink/UDP.",
        epilog="Vehicle N listens on BIND:(BASE_PORT + N).",
    )
    ap.add_argument("scenario", nargs="?", help="scenario YAML (default: configs/paper_triangle6.yaml)")
    ap.add_argument(
        "--out",
        action="append",
        default=[],
        metavar="ADDR",
        help="also stream every vehicle's telemetry to ADDR (repeatable), e.g. udpout:127.0.0.1:14550",
    )
    ap.add_argument(
        "--clock",
        choices=("realtime", "lockstep"),
        default="realtime",
        help="realtime (default) or lockstep with the companions",
    )
    ap.add_argument("--bind", default="127.0.0.1", metavar="HOST", help="address the vehicles listen on")
    ap.add_argument("--base-port", type=int, default=14560, metavar="P", help="vehicle N listens on P + N")
    ap.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="stop after S simulated seconds (default: run until interrupted)",
    )
    ap.add_argument("--seed", type=int, default=None, help="override the scenario's seed")
    ap.add_argument("--state-log", metavar="FILE", help="write every step's states and inputs (float64)")
    ap.add_argument(
        "--lockstep-timeout",
        type=float,
        default=0.5,
        metavar="S",
        help="lockstep: wall seconds to wait for the command of a vehicle whose companion is silent "
        "(a live companion is waited for) before counting a miss",
    )
    ap.add_argument(
        "--start-gate",
        action="store_true",
        help="lockstep: hold simulated time at 0 until every vehicle is in OFFBOARD",
    )
    ap.add_argument(
        "--autopilot",
        choices=("px4", "ardupilot"),
        help="the autopilot profile every vehicle behaves as (default: the scenario's autopilot key, else px4)",
    )
    ap.add_argument(
        "--speedup",
        type=float,
        default=None,
        metavar="X",
        help="lockstep: pace the simulation at X times real time, as ArduPilot's SIM_SPEEDUP (default: unpaced)",
    )
    ap.add_argument(
        "--failsafe-timeout",
        type=float,
        default=None,
        metavar="S",
        help="offboard loss after S simulated seconds without set-points (default: the profile's "
        "COM_OF_LOSS_T 1 s or GUID_TIMEOUT 3 s)",
    )
    ap.add_argument("--summary", metavar="FILE", help="write the end-of-run counters as JSON")
    ap.add_argument("--bench", action="store_true", help="run the lockstep benchmark instead of a flight")
    ap.add_argument("--bench-json", action="store_true", help="with --bench: print JSON")
    from companion.mav.signing import add_signing_arguments

    add_signing_arguments(ap)
    return ap


def main(argv: list[str] | None = None) -> int:
    try:
        return _main(argv)
    except KeyboardInterrupt:  # Ctrl-C before the process's own handlers are in place
        print("heliform-sitl: interrupted", file=sys.stderr)
        return 130


def _main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from companion.config.loader import ConfigError
    from companion.mav.link import AddressError, parse_address
    from companion.mav.signing import signing_from_args

    if args.bench:
        from sim_backend.bench import main as bench_main

        return bench_main(json_out=args.bench_json)
    try:
        outs = tuple(parse_address(a) for a in args.out)
        for a in outs:
            if a.mode != "out":
                raise AddressError(f"--out {a}: an output must be udpout:HOST:PORT (or HOST:PORT)")
        from companion.config.scenario import load_scenario
        from sim_backend.simulator import SimOptions, Simulator

        if args.speedup is not None and args.clock != "lockstep":
            raise ValueError("--speedup paces a lockstep flight: add --clock lockstep")
        if args.speedup is not None and not (math.isfinite(args.speedup) and args.speedup > 0):
            raise ValueError(f"--speedup must be a number > 0 (got {args.speedup:g})")

        scenario = load_scenario(args.scenario)
        if args.autopilot is not None:
            scenario = scenario.with_changes(autopilot=args.autopilot)
        from sim_backend.autopilot import firmware_named

        firmware = firmware_named(scenario.autopilot)
        timeout = firmware.profile.offboard_loss_default_s if args.failsafe_timeout is None else args.failsafe_timeout
        if not (timeout > 0 and timeout < 1e6):
            raise ValueError(f"--failsafe-timeout {args.failsafe_timeout}: must be a number of seconds > 0")
        options = SimOptions(
            clock=args.clock,
            bind_host=args.bind,
            base_port=args.base_port,
            outs=outs,
            lockstep_timeout_s=args.lockstep_timeout,
            start_gate=args.start_gate,
            failsafe_timeout_s=timeout,
            seed=args.seed,
            state_log=args.state_log,
            signing=signing_from_args(args),
            speedup=args.speedup,
        )
    except (ConfigError, AddressError, ValueError) as exc:
        print(f"heliform-sitl: {exc}", file=sys.stderr)
        return 2
    try:
        sim = Simulator(scenario, options)  # closes what it opened if it fails
    except AddressError as exc:
        first, last = (args.base_port + s for s in (min(scenario.sysids), max(scenario.sysids)))
        cause = getattr(exc.__context__, "errno", None)  # the bind's OSError
        if cause == errno.EADDRINUSE:
            hint = f"is another SITL using {first}..{last}? --base-port chooses another block"
        else:
            hint = f"is {args.bind} an address of this host? --bind chooses another"
        print(f"heliform-sitl: {exc} ({hint})", file=sys.stderr)
        return 2
    except OSError as exc:  # the state log's file
        print(f"heliform-sitl: cannot write the state log {args.state_log}: {exc.strerror or exc}", file=sys.stderr)
        return 2

    def _stop(signum, frame):
        sim.stop()

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    ports = ", ".join(f"{s}: {args.bind}:{p}" for s, p in sim.ports().items())
    print(
        f"heliform-sitl: {scenario.name}; {len(sim.vehicles)} vehicles ({ports}); clock {args.clock}"
        + (f" at {args.speedup:g}x real time" if args.speedup is not None else "")
        + f"; autopilot {scenario.autopilot}"
        + (f"; telemetry to {', '.join(map(str, outs))}" if outs else ""),
        flush=True,
    )
    try:
        from companion.core.jit import warm_up_apart
        from sim_backend.world import warm_up_world

        # The world's kernels before the clock starts (a forked child of the
        # ground station has them already: fifty throwaway steps), so that
        # the flight compiles nothing (the summary's numba counts from here);
        # compiled in a child and loaded here, so that it flies the cache's
        # code on a cold cache as on a warm one (jit.warm_up_apart).
        warm_up_apart(lambda: warm_up_world(scenario))
        sim.compiles.mark()
        summary = sim.run(args.duration)
    finally:
        sim.close()
    print(
        f"heliform-sitl: stopped at t = {summary['sim_time_s']:.2f} s, simulated/wall = {summary['sim_to_wall']:.2f}",
        flush=True,
    )
    if args.summary:
        with open(args.summary, "w") as f:
            json.dump(summary, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
