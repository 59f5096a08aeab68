"""A profile given with a link is a claim about the arm: refuse it, before torque goes on, when the device
disagrees.

What the device should report is computed by the same functions the emulator uses to publish a profile
(firmware_proto.control_table.bridge_table / servo_table), so there is one definition of how a profile
maps to the control tables; here only the comparison lives.
"""

from __future__ import annotations

from firmware_proto.control_table import bridge_table, servo_table
from firmware_proto.link import Link
from firmware_proto.profile import DeviceProfile
from runtime import kinematics as K
from runtime.driver import DeviceMismatch

# Bridge fields a profile fixes. Left out: firmware_version (a newer bridge is fine; versions are gated
# apart), profile_name (a label), watchdog_timeout (a setting the user may tune with cal-proto), and the
# live fields (status, e-stop, camera URL, clock).
CHECKED_BRIDGE_FIELDS = (
    "model_number", "protocol_version", "shoulder_id", "elbow_id", "pen_id",
    "upper_link", "fore_link", "elbow_branch",
    "shoulder_min", "shoulder_max", "shoulder_home", "elbow_min", "elbow_max", "elbow_home",
    "pen_min", "pen_max", "pen_home",
    "box_center_x", "box_center_y", "box_size", "marker_size", "marker_dict",
    "marker_id_tl", "marker_id_tr", "marker_id_br", "marker_id_bl",
    "pen_contact_z", "pen_width_at_contact", "pen_width_at_zero", "pen_lift_mm_per_unit",
)
CHECKED_SERVO_FIELDS = ("min_position_limit", "max_position_limit")


def profile_reach(profile: DeviceProfile) -> str | None:
    """Why the profile's own arm cannot reach its own box, or None (needs no device)."""
    why = K.box_fits(K.ArmGeometry.from_profile(profile), profile.box)
    return f"profile {profile.source}: {why}; move or shrink [writing_box] or fix [links]/[joints]" if why else None


def bridge_disagreement(profile: DeviceProfile, bridge: dict[str, int | str]) -> str | None:
    """The first field where the device's decoded bridge table disagrees with the profile, as one line."""
    want = bridge_table(profile)
    for name in CHECKED_BRIDGE_FIELDS:
        exp, got = want[name].default, bridge.get(name)
        if got != exp:
            return (f"profile {profile.source} disagrees with the device: bridge {name} is {got!r}, the profile "
                    f"says {exp!r} ({want[name].unit or 'raw'}); use the arm's own profile, or write the field "
                    "with cal-proto if the profile is right")
    return None


def servo_disagreement(profile: DeviceProfile, servo_fields: dict[int, dict[str, int]]) -> str | None:
    """The first servo (by id) whose stored position limits are not the profile's, as one line."""
    for joint in profile.joints:
        table = servo_table(profile, joint)
        stored = servo_fields.get(joint.id, {})
        for name in CHECKED_SERVO_FIELDS:
            exp, got = table[name].default, stored.get(name)
            if got != exp:
                return (f"profile {profile.source} disagrees with servo {joint.id} ({joint.name}): its stored "
                        f"{name} is {got} ticks, the profile's limits give {exp}; fix the profile's "
                        f"[joints.{joint.name}] or write the servo's limit with cal-proto")
    return None


def read_servo_fields(link: Link, ids: tuple[int, ...]) -> dict[int, dict[str, int]]:
    return {sid: {name: int(link.read_field(sid, name)) for name in CHECKED_SERVO_FIELDS} for sid in ids}


def check_profile(profile: DeviceProfile, link: Link, bridge: dict[str, int | str]) -> None:
    """Raise DeviceMismatch (one line) unless the connected device is the arm the profile describes."""
    why = profile_reach(profile) or bridge_disagreement(profile, bridge)
    if not why:  # the ids agree with the bridge's, so every servo asked below is there
        why = servo_disagreement(profile, read_servo_fields(link, tuple(j.id for j in profile.joints)))
    if why:
        raise DeviceMismatch(why)
