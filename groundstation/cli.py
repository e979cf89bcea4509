"""``heliform-gcs``: the ground station's command line.

    heliform-gcs fly [SCENARIO] [--out DIR] [--realtime] [--duration S] [--seed N] [--base-port N]
                     [--speedup X] [--gcs-out ADDR]
    heliform-gcs campaign SCENARIO --seeds 1-100 [--jobs N] [--out DIR] [--scheduler tcp://HOST:8786]
    heliform-gcs status [--json] [--watch]
    heliform-gcs assign SYSID --scheme l-alpha --leader 1 --params 4,-150,0,0 [--transition S]
    heliform-gcs reconfigure FORMATION.yaml [--transition S] [--keep-order] [--dry-run]
    heliform-gcs formation new --shape triangle|v|line|grid|circle --n N --spacing S [--out FILE]
    heliform-gcs plot flight.tlog [--out DIR]
    heliform-gcs keygen KEYFILE [--passphrase TEXT]   # a MAVLink 2 signing key

Every command that talks MAVLink takes ``--signing-key KEYFILE``
(docs/security.md).

With no arguments ``fly`` flies configs/paper_triangle6.yaml, the paper's
Section V, in lockstep, and leaves its logs in a new folder under runs/.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


FLY_EXIT_CODES = """exit codes:
  0    the flight flew to its end
  1    the flight could not go on (the simulator exited, a role was refused)
  2    bad input (a scenario, formation, key file or argument), nothing flown
  3    the flight flew, but two helicopters came closer than min_separation_m
  4    simulated time stopped (a process stopped answering); the flight was ended, logs and summary kept
  130  interrupted (Ctrl-C, SIGTERM); every process stopped, logs kept"""


def build_parser() -> argparse.ArgumentParser:
    from companion.mav.signing import add_signing_arguments

    ap = argparse.ArgumentParser(prog="heliform-gcs", description="heliform ground station")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")

    fly = sub.add_parser(
        "fly",
        help="fly a SITL formation flight end to end",
        description="Fly a SITL formation flight end to end (docs/groundstation.md).",
        epilog=FLY_EXIT_CODES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    fly.add_argument("scenario", nargs="?", help="scenario YAML (default: configs/paper_triangle6.yaml)")
    fly.add_argument("--out", metavar="DIR", help="run folder (default: a new folder under runs/)")
    fly.add_argument("--realtime", action="store_true", help="real-time clock instead of lockstep")
    fly.add_argument("--duration", type=float, metavar="S", help="simulated seconds (default: the scenario's)")
    fly.add_argument("--seed", type=int, help="override the scenario's seed")
    fly.add_argument("--no-progress", action="store_true", help="no progress bar")
    fly.add_argument(
        "--no-plots", action="store_true", help="no figures after the flight (heliform-gcs plot draws them later)"
    )
    fly.add_argument(
        "--base-port",
        type=int,
        metavar="N",
        help="vehicle K listens on N+K, companion K on N+140+K (default: 14560, or a free block when that is taken)",
    )
    fly.add_argument(
        "--autopilot",
        choices=("px4", "ardupilot"),
        help="the SITL's autopilot profile (default: the scenario's autopilot key, else px4)",
    )
    fly.add_argument(
        "--output",
        choices=("actuators", "attitude"),
        help="what the companions send: rotor commands or attitude targets (default: the scenario's output key, "
        "else actuators)",
    )
    fly.add_argument(
        "--speedup",
        type=float,
        metavar="X",
        help="lockstep: pace the flight at X times real time (1: watch it live; default: as fast as it goes)",
    )
    fly.add_argument(
        "--gcs-out",
        default=None,
        metavar="ADDR",
        help="your ground station, routed to and from the flight: its telemetry there, the ground station's "
        "requests and commands to the vehicles and companions (default udpout:127.0.0.1:14550, "
        "where MAVProxy's --master=udpin:127.0.0.1:14550 listens; none: no ground station)",
    )
    fly.add_argument(
        "--ideal",
        action="store_true",
        help="an ideal fleet: one clock, one origin, perfect sensors (the scenario with fleet: ideal)",
    )
    add_signing_arguments(fly)

    cp = sub.add_parser("campaign", help="fly many seeded flights of a scenario and tabulate them")
    cp.add_argument("scenario", help="scenario YAML (its campaign: key bounds the start offsets; docs/campaigns.md)")
    cp.add_argument("--seeds", required=True, metavar="A-B", help="the seeds: 1-100, 7, or 1,5,10-12")
    cp.add_argument("--jobs", type=int, default=1, metavar="N", help="flights side by side on this machine (default 1)")
    cp.add_argument(
        "--out", metavar="DIR", help="the campaign's folder (default campaigns/SCENARIO; the same folder resumes)"
    )
    cp.add_argument("--duration", type=float, metavar="S", help="simulated seconds a flight (default: the scenario's)")
    cp.add_argument(
        "--base-port",
        type=int,
        metavar="N",
        help="the first flight's port block (vehicle K on N+K, companion K on N+140+K); the next ones follow it "
        "(default: free blocks)",
    )
    cp.add_argument(
        "--scheduler",
        metavar="tcp://HOST:8786",
        help="run the flights on this dask.distributed scheduler's workers instead (pip install 'heliform[campaign]')",
    )
    cp.add_argument("--retry-failed", action="store_true", help="fly again the seeds whose row says failed")
    cp.add_argument("--no-progress", action="store_true", help="no progress bar")

    def flight_args(p):
        p.add_argument("--flight", metavar="DIR", help="the run folder of the flight (default: runs/latest)")
        p.add_argument(
            "--companion",
            action="append",
            default=[],
            metavar="N=HOST:PORT",
            help="a companion's address instead of a run folder (repeatable)",
        )
        p.add_argument(
            "--vehicle",
            action="append",
            default=[],
            metavar="N=HOST:PORT",
            help="a vehicle's address (status only; repeatable)",
        )
        add_signing_arguments(p)

    st = sub.add_parser("status", help="a table of every helicopter of a running flight")
    flight_args(st)
    st.add_argument("--json", action="store_true", help="print JSON for scripts")
    st.add_argument("--watch", action="store_true", help="refresh every second until Ctrl-C")

    asg = sub.add_parser("assign", help="give one helicopter a role")
    flight_args(asg)
    asg.add_argument("sysid", type=int)
    asg.add_argument("--scheme", required=True, choices=("l-alpha", "l-l", "leader"))
    asg.add_argument("--leader", type=int, action="append", default=[], metavar="SYSID")
    asg.add_argument(
        "--params",
        metavar="A,B,C,D",
        help="l-alpha: l_m,alpha_deg,z_m,yaw_deg; l-l: "
        "l1_m,l2_m,beta_deg,yaw_deg; leader: x_m,y_m,z_m,yaw_deg offsets from the path",
    )
    asg.add_argument("--transition", type=float, default=0.0, metavar="S", help="seconds to move there smoothly")

    rc = sub.add_parser("reconfigure", help="change the whole formation smoothly")
    flight_args(rc)
    rc.add_argument("formation", help="formation YAML")
    rc.add_argument("--transition", type=float, default=10.0, metavar="S", help="seconds for the change (default 10)")
    rc.add_argument(
        "--keep-order",
        action="store_true",
        help="every helicopter to the slot the file gives it (no reassignment; height layers where needed)",
    )
    rc.add_argument("--dry-run", action="store_true", help="show the plan, send nothing")
    rc.add_argument(
        "--from",
        dest="from_formation",
        metavar="FORMATION.yaml",
        help="plan from this formation instead of the flight's, without a flight (implies --dry-run)",
    )

    fm = sub.add_parser("formation", help="write a generated formation file ('formation new')")
    # One action for now; its flags belong to 'formation' so its --help shows them.
    fm.add_argument("action", choices=("new",), help="new: a generated formation and the scenario's vehicles: block")
    new = fm
    new.add_argument("--shape", required=True, choices=("triangle", "v", "line", "grid", "circle"))
    new.add_argument("--n", type=int, required=True, metavar="N", help="helicopters (system ids 1..N, 1 leads)")
    new.add_argument("--spacing", type=float, required=True, metavar="S", help="metres between neighbours")
    new.add_argument(
        "--min-separation", type=float, metavar="M", help="the formation's min_separation_m (default: half the spacing)"
    )
    new.add_argument("--out", metavar="FILE", help="write the formation here (default: standard output)")

    pl = sub.add_parser(
        "plot",
        help="render a flight's figures from its tlog: trajectories.png, errors.png, plan.png, separation.png, "
        "and rows.png for a formation of two rows or more",
    )
    pl.add_argument("tlog")
    pl.add_argument("--out", metavar="DIR", help="where to write the figures (default: next to the tlog)")

    kg = sub.add_parser("keygen", help="write a MAVLink 2 signing key (owner-only permissions)")
    kg.add_argument("keyfile")
    kg.add_argument(
        "--passphrase", metavar="TEXT", help="derive the key from a passphrase as MAVProxy's 'signing key' does"
    )
    kg.add_argument("--force", action="store_true", help="overwrite an existing key file")
    return ap


def _role_from_args(args, parser):
    from companion.core.formation import L_ALPHA, L_L, TRACK
    from companion.mav.protocol import Role

    vals = (0.0, 0.0, 0.0, 0.0)
    if args.params is not None:
        try:
            vals = tuple(float(v) for v in args.params.split(","))
        except ValueError:
            vals = ()
        if len(vals) != 4 or not all(math.isfinite(v) for v in vals):
            parser.error(f"--params {args.params!r}: expected four finite comma-separated numbers")
    elif args.scheme != "leader":
        parser.error("--params is required for l-alpha and l-l")
    if not (math.isfinite(args.transition) and args.transition >= 0):
        parser.error("--transition must be a number >= 0")
    a, b, c, d = vals
    if args.scheme == "leader":
        return Role(TRACK, (), (a, b, c, math.radians(d)), args.transition)
    if args.scheme == "l-alpha":
        return Role(L_ALPHA, tuple(args.leader), (a, math.radians(b), c, math.radians(d)), args.transition)
    return Role(L_L, tuple(args.leader), (a, b, math.radians(c), math.radians(d)), args.transition)


def main(argv: list[str] | None = None) -> int:
    try:
        return _main(argv)
    except KeyboardInterrupt:  # Ctrl-C before the process's own handlers are in place
        print("heliform-gcs: interrupted", file=sys.stderr)
        sys.stdout.flush()
        sys.stderr.flush()
        # At once: an interrupt that landed inside numba's compiler (the
        # start-up compiles the kernels) can surface again during the
        # interpreter's shutdown and end the process by SIGINT instead of
        # with 130. Nothing has started that would need a cleanup.
        os._exit(130)


def _main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser()
    if not argv:
        argv = ["fly"]
    args = parser.parse_args(argv)
    from companion.config.loader import ConfigError
    from companion.mav.link import AddressError
    from companion.mav.protocol import RoleError

    try:
        if args.command == "fly":
            return _fly(args)
        if args.command == "campaign":
            from groundstation.campaign import run_campaign

            return run_campaign(
                args.scenario,
                args.seeds,
                out=args.out,
                jobs=args.jobs,
                duration=args.duration,
                base_port=args.base_port,
                scheduler=args.scheduler,
                retry_failed=args.retry_failed,
                progress=not args.no_progress,
            )
        if args.command == "plot":
            return _plot(args.tlog, args.out)
        if args.command == "keygen":
            return _keygen(args)
        if args.command == "formation":
            return _formation(args, parser)
        if args.command == "reconfigure" and args.from_formation:
            return _plan_only(args)
        from companion.mav.signing import signing_from_args
        from groundstation.live import find_flight

        signing = signing_from_args(args)
        ref = find_flight(args.flight, args.companion, args.vehicle)
        if ref.info.get("signed") and signing is None:
            raise ConfigError(
                f"{ref.path}: the flight is signed (MAVLink 2 signing): pass --signing-key KEYFILE with its key; "
                "unsigned, its helicopters ignore this ground station"
            )
        ref.signing = signing
        if args.command == "status":
            return _status(ref, args)
        if args.command == "assign":
            return _assign(ref, args, parser)
        if args.command == "reconfigure":
            return _reconfigure(ref, args)
    except (ConfigError, AddressError, RoleError, ValueError) as exc:
        print(f"heliform-gcs: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a folder or file that cannot be read or written
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"heliform-gcs: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    parser.print_help()
    return 2


def _keygen(args) -> int:
    from companion.mav.signing import key_fingerprint, key_from_passphrase, write_signing_key

    key = key_from_passphrase(args.passphrase) if args.passphrase is not None else os.urandom(32)
    write_signing_key(args.keyfile, key, force=args.force)
    print(f"heliform-gcs: wrote {args.keyfile} (key id {key_fingerprint(key)}); copy it to every board, mode 600")
    return 0


def _fly(args) -> int:
    from companion.config.scenario import load_scenario
    from companion.mav.signing import signing_from_args

    signing_from_args(args)  # a bad key file fails here, before anything starts
    from groundstation.analysis import print_table
    from groundstation.flight import (
        EXIT_BREACH,
        EXIT_STALLED,
        GCS_OUT_DEFAULT,
        FlightError,
        fly,
        parse_gcs_out,
        run_folder,
    )
    from groundstation.formation import formation_of

    scenario = load_scenario(args.scenario)
    scenario = scenario.with_changes(
        autopilot=args.autopilot or scenario.autopilot, output=args.output or scenario.output
    )
    if scenario.autopilot == "ardupilot" and scenario.output == "actuators":
        raise ValueError("autopilot ardupilot takes no actuator controls: fly it with --output attitude")
    formation = formation_of(scenario)
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise ValueError(f"--duration must be > 0 (got {args.duration})")
    if args.speedup is not None:
        if args.realtime:
            raise ValueError("--speedup paces a lockstep flight; leave out --realtime (a real-time flight runs at 1x)")
        if not (math.isfinite(args.speedup) and args.speedup > 0):
            raise ValueError(f"--speedup must be a number > 0 (got {args.speedup:g})")
    gcs_out = GCS_OUT_DEFAULT if args.gcs_out is None else args.gcs_out
    forward = parse_gcs_out(gcs_out)  # a bad address fails here, before anything starts
    out = run_folder(args.out)
    if args.ideal:
        from companion.config.scenario import scenario_with

        ideal = scenario_with(scenario, {"fleet": "ideal"}, out / "scenario.yaml")
        scenario = ideal.with_changes(autopilot=scenario.autopilot, output=scenario.output)
    clock = "real time" if args.realtime else "lockstep" + (f" at {args.speedup:g}x" if args.speedup else "")
    watch = f"; telemetry also to udpout:{forward[0]}:{forward[1]}" if forward is not None else ""
    print(
        f"heliform-gcs: flying {scenario.name} ({len(scenario.sysids)} helicopters, {clock}; "
        f"autopilot {scenario.autopilot}, output {scenario.output}), logs in {out}{watch}",
        flush=True,
    )
    try:
        summary = fly(
            scenario,
            formation,
            out,
            realtime=args.realtime,
            duration=args.duration,
            seed=args.seed,
            progress=not args.no_progress,
            signing_key=args.signing_key,
            allow_unsigned_readonly=args.allow_unsigned_readonly,
            base_port=args.base_port,
            gcs_out=gcs_out,
            speedup=args.speedup,
            while_flying=None if args.no_plots else _prefetch_plots,
        )
    except FlightError as exc:
        print(f"heliform-gcs: {exc}", file=sys.stderr)
        return 1
    print(print_table(summary))
    status = 0 if args.no_plots else _plot(str(out / "flight.tlog"), str(out), quiet=True)
    if summary["interrupted"]:
        print("heliform-gcs: interrupted; every process stopped, logs kept", file=sys.stderr)
        return 130
    if any(e["what"].startswith("the simulator exited") for e in summary["events"]):
        return 1
    if summary.get("stalled"):
        stall = summary["stalled"]
        print(
            f"heliform-gcs: STALLED: simulated time stopped at t = {stall['t_s']:.2f} s: {stall['why']}; "
            f"see {out / 'summary.json'}",
            file=sys.stderr,
        )
        return EXIT_STALLED
    if summary.get("breach"):
        first = summary["breaches"][0]
        print(
            f"heliform-gcs: SEPARATION BREACH: {len(summary['breaches'])} time(s) two helicopters came closer than "
            f"min_separation_m, first {first['pair'][0]} and {first['pair'][1]} at t = {first['t_s']:.2f} s "
            f"({first['distance_m']:.2f} m); see {out / 'summary.json'}",
            file=sys.stderr,
        )
        return EXIT_BREACH
    return status


def _prefetch_plots() -> None:
    from groundstation.plots import prefetch

    prefetch()


def _plot(tlog: str, out: str | None, quiet: bool = False) -> int:
    from pathlib import Path

    from groundstation.analysis import TlogError

    if not Path(tlog).exists():
        print(f"heliform-gcs: {tlog}: no such file", file=sys.stderr)
        return 2
    if Path(tlog).is_dir():
        print(f"heliform-gcs: {tlog}: a folder, not a tlog (the flight's log is FOLDER/flight.tlog)", file=sys.stderr)
        return 2
    try:
        from groundstation.plots import render

        paths = render(tlog, out)
    except ImportError:
        print("heliform-gcs: plots need matplotlib: pip install 'heliform[plot]'", file=sys.stderr)
        return 0
    except TlogError as exc:
        if quiet:  # after a flight: its summary stands without the figures
            print(f"plots: none ({exc})")
            return 0
        print(f"heliform-gcs: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"heliform-gcs: cannot write the figures: {exc.filename or out}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    if not quiet:
        print("heliform-gcs: wrote " + ", ".join(map(str, paths)))
    else:
        print("plots: " + ", ".join(map(str, paths)))
    return 0


def _status(ref, args) -> int:
    from groundstation.flight import strict_json
    from groundstation.live import format_status, poll_status

    while True:
        rows = poll_status(ref)
        if args.json:
            print(strict_json({str(k): v for k, v in rows.items()}), flush=True)
        else:
            if args.watch:
                print("\033[2J\033[H", end="")
            print(format_status(rows), flush=True)
        if not args.watch:
            answered = any("mode" in r or "companion" in r for r in rows.values())
            return 0 if answered else 1
        try:
            time.sleep(1.0)
        except KeyboardInterrupt:
            return 0


def _assign(ref, args, parser) -> int:
    from companion.mav.protocol import validate_role
    from groundstation.live import send_roles

    # With a flight file every helicopter is known; with explicit addresses the
    # companion judges its leaders itself.
    known = set(ref.companions) if ref.path is not None else None
    role = validate_role(_role_from_args(args, parser), args.sysid, known)
    result = send_roles(ref, {args.sysid: role})[args.sysid]
    from groundstation.flight import role_table
    from groundstation.live import record_command

    record_command(
        ref,
        {
            "command": "assign",
            "sysid": args.sysid,
            **role_table({args.sysid: role})[str(args.sysid)],
            "transition_s": role.transition_s,
            "answers": {str(args.sysid): result},
        },
    )
    print(f"helicopter {args.sysid}: {result}")
    return 0 if result == "accepted" else 1


def _reconfigure(ref, args) -> int:
    from groundstation.live import reconfigure

    if not (math.isfinite(args.transition) and args.transition >= 0):
        raise ValueError("--transition must be a number >= 0")
    sysids = tuple(sorted(ref.companions))

    def say(text: str) -> None:
        print(text, flush=True)

    plan, results = reconfigure(
        ref, args.formation, args.transition, sysids, keep_order=args.keep_order, dry_run=args.dry_run, say=say
    )
    print(plan.describe())
    if len(plan.stages) > 1:
        print(
            f"{len(plan.stages)} stages over {plan.duration_s:g} s: "
            + ", ".join(f"{st.duration_s:g} s from {st.start_s:g} s" for st in plan.stages)
        )
    for s, r in sorted(results.items()):
        print(f"helicopter {s}: {r}")
    if args.dry_run:
        return 0
    return 0 if all(r == "accepted" for r in results.values()) else 1


def _plan_only(args) -> int:
    from groundstation.formation import load_formation
    from groundstation.planning import plan

    if not (math.isfinite(args.transition) and args.transition >= 0):
        raise ValueError("--transition must be a number >= 0")
    old = load_formation(args.from_formation)
    new = load_formation(args.formation, tuple(sorted(old.roles)))
    p = plan(old, new, args.transition, keep_order=args.keep_order)
    print(p.describe())
    print("swept: " + ", ".join(f"{k} {d:.2f} m" for k, d in p.tried))
    if len(p.stages) > 1:
        print(
            f"{len(p.stages)} stages over {p.duration_s:g} s: "
            + ", ".join(f"{st.duration_s:g} s from {st.start_s:g} s" for st in p.stages)
        )
    return 0


def _flow(d: dict) -> str:
    """A flat mapping as a YAML flow mapping ({a: 1, b: [2, 3]}): what the
    shipped formation files look like, written without a YAML library."""

    def value(v) -> str:
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, float):
            return repr(v)
        return str(v)

    return "{" + ", ".join(f"{k}: {value(v)}" for k, v in d.items()) + "}"


def _formation(args, parser) -> int:
    from groundstation.formation import generate_formation, parse_formation, start_positions

    if args.min_separation is not None and not (math.isfinite(args.min_separation) and args.min_separation > 0):
        raise ValueError(f"--min-separation {args.min_separation:g}: must be a distance > 0 in m")
    doc = generate_formation(args.shape, args.n, args.spacing, args.min_separation)
    f = parse_formation(doc, args.out or "generated", tuple(range(1, args.n + 1)))
    lines = [
        f"# {doc['name']}: generated by heliform-gcs formation new --shape {args.shape} --n {args.n} "
        f"--spacing {args.spacing:g}",
        f"schema: {doc['schema']}",
        f"name: {doc['name']}",
        f"min_separation_m: {doc['min_separation_m']!r}",
        "helicopters:",
        *(f"  {s}: {_flow(h)}" for s, h in doc["helicopters"].items()),
    ]
    text = "\n".join(lines) + "\n"
    vehicles = "vehicles:\n" + "".join(f"  - {_flow(v)}\n" for v in start_positions(f))
    if args.out:
        from pathlib import Path

        Path(args.out).write_text(text)
        print(f"heliform-gcs: wrote {args.out} ({args.n} helicopters, min_separation_m {f.min_separation_m:g})")
        print("# the scenario's vehicles, each near its slot (the leader at 0, 0, -10 m heading north):")
    else:
        print(text + "---")
    print(vehicles, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
