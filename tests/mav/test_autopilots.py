"""The firmware tables against pymavlink's own mode maps (what MAVProxy,
and through the same numbers QGroundControl and MAVSDK, show)."""

from __future__ import annotations

import pytest
from pymavlink import mavutil

from companion.mav.autopilots import ARDUPILOT, HOLD, LAND, OFFBOARD, PROFILES, PX4, STANDBY, profile_of
from companion.mav.codec import mav


def shown_by_mavproxy(profile, custom_mode: int) -> str:
    hb = mav.MAVLink_heartbeat_message(
        mav.MAV_TYPE_HELICOPTER, profile.autopilot, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom_mode, 4, 3
    )
    return mavutil.mode_string_v10(hb)


@pytest.mark.parametrize(
    ("profile", "meaning", "name"),
    [
        (PX4, OFFBOARD, "OFFBOARD"),
        (PX4, HOLD, "LOITER"),
        (PX4, LAND, "LAND"),
        (ARDUPILOT, OFFBOARD, "GUIDED"),
        (ARDUPILOT, HOLD, "LOITER"),
        (ARDUPILOT, LAND, "LAND"),
    ],
)
def test_modes_are_the_firmware_s_own(profile, meaning, name):
    mode = profile.mode(meaning)
    assert shown_by_mavproxy(profile, mode) == name
    assert profile.mode_name(mode) == name
    assert profile.meaning(mode) in (meaning, STANDBY)


def test_every_named_mode_agrees_with_pymavlink():
    for mode, name in PX4.names.items():
        assert shown_by_mavproxy(PX4, mode) == name
    for mode, name in ARDUPILOT.names.items():
        assert mavutil.mode_mapping_acm[mode] == name


def test_no_fault_mode_is_manual_or_acro():
    """A hold must be a position hold: never a mode where the sticks fly."""
    for p in PROFILES.values():
        for meaning in (HOLD, LAND, STANDBY):
            assert p.mode_name(p.mode(meaning)) not in (
                "MANUAL",
                "ACRO",
                "STABILIZE",
                "STABILIZED",
                "ALTCTL",
                "ALT_HOLD",
            )


def test_profiles_by_heartbeat():
    assert profile_of(mav.MAV_AUTOPILOT_PX4) is PX4
    assert profile_of(mav.MAV_AUTOPILOT_ARDUPILOTMEGA) is ARDUPILOT
    assert profile_of(mav.MAV_AUTOPILOT_GENERIC) is None
