"""Commands against a running flight: status, assign, reconfigure.

A flight is found through its ``flight.json`` (written by ``heliform-gcs
fly`` into its run folder; ``runs/latest`` by default) or, for helicopters
flying outside a ``fly``, by explicit ``--companion N=HOST:PORT`` and
``--vehicle N=HOST:PORT`` addresses. Nothing here is needed for the flight
to go on: the companions fly without a ground station.
"""

from __future__ import annotations

import contextlib
import ipaddress
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from companion.config.loader import ConfigError
from companion.mav.autopilots import profile_of
from companion.mav.codec import mav
from companion.mav.link import AddressError, parse_address
from companion.mav.protocol import COMPANION_COMPID, REASONS, STATE_NAMES, Role
from companion.mav.signing import Signing
from groundstation.flight import COMMANDS_FILE, GroundLink, assign_roles, plan_record, role_table, strict_json
from groundstation.formation import Formation, load_formation, relabel
from groundstation.planning import Plan, plan

SCHEMES = {0: "track", 1: "l-alpha", 2: "l-l"}


def _mode_name(hb) -> str:
    """A vehicle HEARTBEAT's mode as its firmware names it (PX4's, ArduPilot's)."""
    profile = profile_of(hb.autopilot)
    return profile.mode_name(hb.custom_mode) if profile is not None else str(hb.custom_mode)


@dataclass
class FlightRef:
    companions: dict[int, tuple[str, int]]
    vehicles: dict[int, tuple[str, int]] = field(default_factory=dict)
    info: dict = field(default_factory=dict)
    path: Path | None = None
    signing: Signing | None = None  # --signing-key: sign what is sent, accept only signed


def find_flight(flight: str | None, companions: list[str], vehicles: list[str]) -> FlightRef:
    """The addresses to talk to; ConfigError/AddressError with a clear message."""
    if companions:
        return FlightRef(_pairs(companions, "--companion"), _pairs(vehicles, "--vehicle"))
    folder = Path(flight) if flight else Path("runs") / "latest"
    path = folder / "flight.json" if folder.is_dir() or not folder.suffix else folder
    if not path.exists():
        raise ConfigError(
            f"{path}: no running flight found here (start one with 'heliform-gcs fly', or pass "
            "--flight DIR or --companion N=HOST:PORT)"
        )
    try:
        info = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ConfigError(f"{path}: not a flight file: {exc}") from None
    if not isinstance(info, dict) or not isinstance(info.get("companions"), dict):
        raise ConfigError(f"{path}: not a flight file: no 'companions' addresses")
    over = flight_over(path, info)
    if over:
        raise ConfigError(
            f"{path}: no running flight: the flight recorded there is over ({over}); start one with "
            "'heliform-gcs fly', or pass --flight DIR or --companion N=HOST:PORT"
        )

    def conv(d) -> dict[int, tuple[str, int]]:
        if not isinstance(d, dict):
            raise ConfigError(f"{path}: not a flight file: addresses must be a mapping")
        out = {}
        for k, v in d.items():
            if not str(k).isdigit() or not isinstance(v, str):
                raise ConfigError(f"{path}: not a flight file: {k!r}: {v!r} is not SYSID: HOST:PORT")
            out[int(k)] = parse_address(v).sockaddr
        return out

    return FlightRef(conv(info["companions"]), conv(info.get("vehicles", {})), info, path)


def _alive(pid) -> bool:
    try:
        pid = int(pid)
        if pid <= 0:  # 0 and below name process groups, not a process
            return False
        os.kill(pid, 0)
    except (ProcessLookupError, ValueError, TypeError, OverflowError):
        return False
    except PermissionError:  # someone else's process: alive
        return True
    # A zombie has exited: it only waits for its parent to reap it.
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return True


def flight_over(path: Path, info: dict) -> str:
    """Why the flight recorded in ``path`` (a flight.json) is over, or ""
    while it may still be flying: its ground station wrote "over" at its
    end, or the summary exists, or none of its processes is alive (a
    ground station that was killed leaves the others flying)."""
    if info.get("state") == "over":
        return "its ground station ended it"
    if (path.parent / "summary.json").exists():
        return f"its summary is written: {path.parent / 'summary.json'}"
    pids = info.get("pids", {"gcs": info["pid"]} if "pid" in info else None)  # "pid": an older fly's
    if isinstance(pids, dict) and pids and not any(_alive(p) for p in pids.values()):
        return "none of its processes is running"
    return ""


def _pairs(items: list[str], flag: str) -> dict[int, tuple[str, int]]:
    out = {}
    for item in items:
        sysid, sep, addr = item.partition("=")
        if not sep or not sysid.strip().isdigit():
            raise AddressError(f"{flag} {item!r}: expected SYSID=HOST:PORT")
        out[int(sysid)] = parse_address(addr).sockaddr
    return out


def _ground_link(ref: FlightRef) -> GroundLink:
    """The live commands' socket, on an ephemeral port (companions and
    vehicles answer whoever sent): on loopback for a flight on this machine,
    on every interface when a helicopter is elsewhere (the route then picks
    the source address)."""
    hosts = [h for h, _ in list(ref.companions.values()) + list(ref.vehicles.values())]
    local = all(ipaddress.ip_address(h).is_loopback for h in hosts)
    return GroundLink(None, 0, ref.signing, bind_host="127.0.0.1" if local else "0.0.0.0")


def poll_status(ref: FlightRef, seconds: float = 3.0) -> dict[int, dict]:
    """One look at every helicopter: its vehicle's heartbeat and its
    companion's state and status values.

    Each is asked (MAV_CMD_REQUEST_MESSAGE for its HEARTBEAT, again every
    ``REQUEST_EVERY_S`` until it answers; a companion also sends a status
    report at once to a ground station it hears for the first time), so a
    running process answers within a round trip however slowly the flight's
    clock goes: a lockstep flight paced slow, or one whose clock stands
    still (the start gate), sends its own heartbeat and reports seconds of
    wall time apart. The look ends once everyone answered, or after
    ``seconds``: who is silent then is gone (or unreachable)."""
    link = _ground_link(ref)
    try:
        hb = mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE, 3)
        asked = [(s, addr, COMPANION_COMPID) for s, addr in ref.companions.items()]
        asked += [(s, addr, mav.MAV_COMP_ID_AUTOPILOT1) for s, addr in ref.vehicles.items()]
        # A vehicle known only by its companion's address (a router such as
        # MAVProxy there forwards the request; a companion drops it): asked,
        # but not waited for beyond MIN_LOOK_S.
        routed = [(s, addr, mav.MAV_COMP_ID_AUTOPILOT1) for s, addr in ref.companions.items() if s not in ref.vehicles]
        for _, addr, _ in asked:
            link.send(hb, addr)
        rows: dict[int, dict] = {s: {} for s in sorted(set(ref.companions) | set(ref.vehicles))}
        start = time.monotonic()
        end = start + seconds
        next_ask = 0.0
        while time.monotonic() < end:
            now = time.monotonic()
            waiting = [(s, addr, comp) for s, addr, comp in asked if not _answered(rows.get(s, {}), comp)]
            unrouted = [(s, addr, comp) for s, addr, comp in routed if not _answered(rows.get(s, {}), comp)]
            if not waiting and (not unrouted or now - start >= MIN_LOOK_S):
                break
            if now >= next_ask:
                next_ask = now + REQUEST_EVERY_S
                for s, addr, comp in waiting + unrouted:
                    link.send(_heartbeat_request(s, comp), addr)
            for m in link.drain(0.05):
                s = m.get_srcSystem()
                row = rows.setdefault(s, {})
                kind = m.get_type()
                comp = m.get_srcComponent()
                if comp == mav.MAV_COMP_ID_AUTOPILOT1:
                    row["vehicle_seen"] = time.monotonic()
                    if kind == "HEARTBEAT":
                        row["mode"] = _mode_name(m)
                        row["armed"] = bool(m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
                    elif kind == "LOCAL_POSITION_NED":
                        row["vehicle_t_s"] = m.time_boot_ms / 1000.0
                elif comp == COMPANION_COMPID and kind == "HEARTBEAT":
                    row["companion_state"] = (
                        "loading" if m.system_status == mav.MAV_STATE_BOOT else STATE_NAMES.get(m.custom_mode, "?")
                    )
                    row.setdefault("companion_seen", time.monotonic())
                elif kind in ("NAMED_VALUE_FLOAT", "NAMED_VALUE_INT"):
                    row.setdefault("companion", {})[m.name] = m.value
                    row["companion_seen"] = time.monotonic()
                    row["companion_t_s"] = m.time_boot_ms / 1000.0
        now = time.monotonic()
        for row in rows.values():
            # The flight's time is the companion's: it stamps its status on
            # the group clock. A real autopilot's time_boot_ms is its own
            # board's time since boot, minutes off another's; it is the
            # time only where no companion reports.
            vehicle_t, companion_t = row.pop("vehicle_t_s", None), row.pop("companion_t_s", None)
            if companion_t is not None or vehicle_t is not None:
                row["t_s"] = companion_t if companion_t is not None else vehicle_t
            for key in ("vehicle_seen", "companion_seen"):
                if key in row:
                    row[key.replace("_seen", "_age_s")] = round(now - row.pop(key), 2)
        return rows
    finally:
        link.close()


REQUEST_EVERY_S = 0.5  # a request (or its answer) lost on a busy machine is asked again
MIN_LOOK_S = 1.5  # how long a vehicle known by no address of its own is listened for


def _heartbeat_request(sysid: int, compid: int):
    return mav.MAVLink_command_long_message(
        sysid, compid, mav.MAV_CMD_REQUEST_MESSAGE, 0, mav.MAVLINK_MSG_ID_HEARTBEAT, 0, 0, 0, 0, 0, 0
    )


def _answered(row: dict, compid: int) -> bool:
    """Whether a helicopter's companion (its state and a status report) or
    its vehicle (its mode and a position) has answered in full."""
    if compid == COMPANION_COMPID:
        # One loading its kernels has no report to send yet: its heartbeat is the answer.
        state = row.get("companion_state")
        return state == "loading" or (state is not None and "cstate" in row.get("companion", {}))
    return "mode" in row and "vehicle_t_s" in row


def format_status(rows: dict[int, dict]) -> str:
    lines = [
        f"{'heli':>4} {'mode':10} {'armed':5} {'link s':>6} {'companion':18} {'role':18} {'error m':>7} {'solve us':>8}"
    ]
    for s, r in sorted(rows.items()):
        c = r.get("companion", {})
        role = "-"
        if "role" in c and c["role"] >= 0:
            leaders = [int(v) for v in (c.get("lead1", 0), c.get("lead2", 0)) if v]
            role = SCHEMES.get(int(c["role"]), "?") + (f" of {','.join(map(str, leaders))}" if leaders else "")
        # The state its heartbeat answered (also while it loads its kernels), else its report's.
        state = r.get("companion_state") or (STATE_NAMES.get(int(c["cstate"]), "?") if "cstate" in c else "no answer")
        err = c.get("ferr_m", math.nan)
        sol = c.get("solve_us", math.nan)
        link = r.get("vehicle_age_s")
        lines.append(
            f"{s:>4} {r.get('mode', 'no answer'):10} {'yes' if r.get('armed') else 'no':5} "
            f"{(f'{link:.1f}' if link is not None else '-'):>6} {state:18} {role:18} "
            f"{(f'{err:.3f}' if math.isfinite(err) else '-'):>7} "
            f"{(f'{sol:.0f}' if math.isfinite(sol) else '-'):>8}"
        )
    return "\n".join(lines)


def send_roles(ref: FlightRef, roles: dict[int, Role], silence_s: float = 5.0) -> dict[int, str]:
    """Each role until acknowledged; sysid -> 'accepted' or the reason. A
    companion is given up after ``silence_s`` without a word from it (one
    still loading its kernels keeps answering, and gets its role once loaded)."""
    missing = [s for s in roles if s not in ref.companions]
    if missing:
        raise AddressError(f"no companion address for helicopter(s) {missing}")
    link = _ground_link(ref)
    try:
        res = assign_roles(link, roles, ref.companions, silence_s=silence_s)
    finally:
        link.close()
    out = {}
    for s, (result, code) in res.items():
        if result == mav.MAV_RESULT_ACCEPTED:
            out[s] = "accepted"
        elif result < 0:
            out[s] = "no answer"
        else:
            out[s] = f"refused: {REASONS.get(code, f'reason {code}')}"
    return out


def record_command(ref: FlightRef, entry: dict) -> None:
    """A command and its answers into the flight's record (``commands.jsonl``
    in its run folder), where the running ``fly`` reads it for the summary.
    Helicopters given by address only have no run folder: nothing is kept."""
    if ref.path is None:
        return
    line = strict_json({"wall": time.time(), **entry}).replace("\n", "")
    with contextlib.suppress(OSError), (ref.path.parent / COMMANDS_FILE).open("a") as f:
        f.write(line + "\n")


def flown_formation(ref: FlightRef, sysids: tuple[int, ...]) -> Formation | None:
    """The formation the flight flies now: its file, taken by the helicopters
    an earlier plan gave its slots to (``owner`` in the flight file)."""
    path = ref.info.get("formation")
    if not path:
        return None
    f = load_formation(path, sysids)
    owner = ref.info.get("owner")
    if isinstance(owner, dict) and owner:
        try:
            f = relabel(f, {int(k): int(v) for k, v in owner.items()})
        except (KeyError, TypeError, ValueError):
            raise ConfigError(f"{ref.path}: not a flight file: 'owner' is not a mapping of system ids") from None
    return f


def sim_time(ref: FlightRef) -> float | None:
    """The flight's simulated time now (its vehicles' clock), None if no vehicle answers."""
    if not ref.vehicles:
        return None
    times = [r["t_s"] for r in poll_status(ref, 0.3).values() if "t_s" in r]
    return max(times) if times else None


def reconfigure(
    ref: FlightRef,
    formation_path: str,
    transition_s: float,
    sysids: tuple[int, ...],
    keep_order: bool = False,
    dry_run: bool = False,
    say=None,
) -> tuple[Plan, dict[int, str]]:
    """Validate, plan and send a new formation: every stage of the plan at its
    time (the flight's simulated time; wall time for helicopters given by
    address). Returns (plan, each helicopter's answer, the worst over the
    stages). PlanError when no plan keeps the helicopters apart; ``dry_run``
    plans without sending (results then empty)."""
    new = load_formation(formation_path, sysids)
    old = flown_formation(ref, sysids)
    if old is None:
        old = new  # nothing known of the flight: the file's roles as they are, at once
    p = plan(old, new, transition_s, keep_order=keep_order)
    if dry_run:
        return p, {}
    results: dict[int, str] = {}
    t0 = sim_time(ref) if len(p.stages) > 1 else None  # the clock only matters to stages after the first
    wall0 = time.monotonic()
    for k, stage in enumerate(p.stages, start=1):
        if k > 1:
            _wait_until(ref, t0, wall0, stage.start_s)
        got = send_roles(ref, stage.roles)
        record_command(
            ref,
            {
                "command": "reconfigure",
                "formation": str(Path(formation_path).resolve()),
                "name": new.name,
                "transition_s": transition_s,
                "stage": k,
                "plan": plan_record(p) | {"stages": len(p.stages)},
                "roles": role_table(stage.roles),
                "answers": {str(s): v for s, v in sorted(got.items())},
            },
        )
        if say is not None and len(p.stages) > 1:
            say(f"stage {k} of {len(p.stages)} sent at {stage.start_s:g} s into the change")
        for s, v in got.items():
            if results.get(s, "accepted") == "accepted":
                results[s] = v
        if not all(v == "accepted" for v in got.values()):
            break  # the rest of a staged plan would start from somewhere else
    if ref.path is not None and all(v == "accepted" for v in results.values()):
        info = dict(ref.info)
        info["formation"] = str(Path(formation_path).resolve())
        info["owner"] = {str(k): h for k, h in sorted(p.owner.items())}
        ref.path.write_text(strict_json(info))
    return p, results


def _wait_until(ref: FlightRef, t0: float | None, wall0: float, offset_s: float) -> None:
    """Until ``offset_s`` after the change began: on the flight's clock when
    its vehicles answer (a lockstep flight runs faster than the wall), else
    on the wall clock."""
    while True:
        now = sim_time(ref) if t0 is not None else None
        if now is not None:
            if now - t0 >= offset_s:
                return
        elif time.monotonic() - wall0 >= offset_s:
            return
        time.sleep(0.1)
