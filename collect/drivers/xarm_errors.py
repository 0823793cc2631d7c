"""The xArm controller's error, warning and API return codes, in words an operator can act on.

The titles and UFACTORY's own advice are copied from `xarm-python-sdk` 1.18.4 (`xarm/core/config/x_code.py`,
`xarm/x3/code.py`), so a message reads the same whether or not the SDK is installed. The codes an operator
meets at a teleoperation rig carry this app's own advice instead (what to press, what to change in rig.toml);
a code newer than this copy is looked up in the installed SDK, and failing that named by its number.
"""

from __future__ import annotations

from typing import Any

RELEASE = "then press 'Release emergency stop' in the app"

# code -> (title, UFACTORY's advice) for controller errors (the arm stops: mode 0, state 4)
CONTROLLER_ERRORS: dict[int, tuple[str, str]] = {
    1: (
        "The Emergency Stop Button on the xArm Controller is pushed in to stop",
        "Please release the Emergency Stop Button, and then re-enable the robot",
    ),
    2: (
        "The Emergency IO of the Control Box is triggered",
        "Please ground the 2 EIs of the Control Box, and then re-enable the robot",
    ),
    3: (
        "The Emergency Stop Button of the Three-state Switch is pressed",
        "Please release the Emergency Stop Button of the Three-state Switch, and then re-enable the robot",
    ),
    10: ("Servo motor error", ""),
    11: ("Servo motor 1 error", ""),
    12: ("Servo motor 2 error", ""),
    13: ("Servo motor 3 error", ""),
    14: ("Servo motor 4 error", ""),
    15: ("Servo motor 5 error", ""),
    16: ("Servo motor 6 error", ""),
    17: ("Servo motor 7 error", ""),
    18: (
        "Force Torque Sensor Communication Error",
        "Please check whether the force torque sensor is installed.",
    ),
    19: (
        "End Effector Communication Error",
        "Please check whether end effector is installed and the baud rate setting is correct",
    ),
    21: ("Kinematic Error", "Please re-plan the path."),
    22: (
        "Self-Collision Error",
        "The robot is about to collide with itself. Please re-plan the path. If the robot reports the "
        "self-collision error continually, please turn on the manual mode and drag the robotic back to the "
        "normal area.",
    ),
    23: (
        "Joints Angle Exceed Limit",
        'Please go to the "Live Control" page and press the "INITIAL POSITION" button to let the robot go to the '
        "initial position.",
    ),
    24: (
        "Speed Exceeds Limit",
        "Please check if the xArm is out of working range, or reduce the speed and acceleration values.",
    ),
    25: ("Planning Error", "Please re-plan the path or reduce the speed."),
    26: ("Linux RT Error", "Please contact technical support."),
    27: (
        "Command Reply Error",
        "Please retry, or restart the xArm with the Emergency Stop Button on the xArm Controller. If multiple "
        "reboots are not working, please contact technical support.",
    ),
    28: (
        "End Module Communication Error",
        "Please restart the xArm with the Emergency Stop Button on the Control Box. If multiple reboots are not "
        "working, please contact technical support.",
    ),
    30: ("Feedback Speed Exceeds limit", "Please contact technical support."),
    31: (
        "Collision Caused Abnormal Current",
        "Please check for collisions, check that the payload settings are correct, and that the collision "
        "sensitivity matches the speed.",
    ),
    32: (
        "Three-point drawing circle calculation error",
        "Three-point drawing circle calculation error, please reset the arc command.",
    ),
    33: (
        "Controller GPIO Error",
        "Please check the connection of the controller GPIO module and power on and off again. If the error "
        "occurs repeatedly, please contact technical support.",
    ),
    34: (
        "Recording Timeout",
        "The trajectory recording duration exceeds the maximum duration limit of 5 minutes. It is recommended "
        "to re-record.",
    ),
    35: (
        "Safety Boundary Limit",
        "The xArm reaches the safety boundary. Please move the xArm to the safety boundary after turning on the "
        "Manual mode on the Live Control interface.",
    ),
    36: (
        "The number of delay commands exceeds the limit",
        "The number of delay commands or position detection commands to be executed cannot exceed 36.",
    ),
    37: (
        "Abnormal movement in Manual Mode",
        "Please check whether the TCP payload setting and mounting setting of the robot arm are correct.",
    ),
    38: (
        "Abnormal Joint Angle",
        "Please stop the xArm by pressing the Emergency Stop Button on the Control Box and then contact "
        "technical support.",
    ),
    39: (
        "Abnormal Communication Between Master and Slave IC of Power Board",
        "Please contact technical support",
    ),
    40: ("Solution failure of error-free joint trajectory", "Please adjust the position."),
    41: (
        "The content of the friction file is invalid.",
        "Please restart the robot with the Emergency Stop Button on the Control Box. If multiple reboots do not "
        "work, please contact technical support.",
    ),
    42: (
        "The content of the calibration file is invalid.",
        "Please restart the robot with the Emergency Stop Button on the Control Box. If multiple reboots do not "
        "work, please contact technical support.",
    ),
    50: ("Six-axis Force Torque Sensor read error", ""),
    51: ("Six-axis Force Torque Sensor set mode error", ""),
    52: ("Six-axis Force Torque Sensor set zero error", ""),
    53: ("Six-axis Force Torque Sensor is overloaded or the reading exceeds the limit", ""),
    60: ("Linear speed exceeded limit in servo_j mode.", ""),
    110: ("Robot Arm Base Board Communication Error", "Please contact technical support."),
    111: ("Control Box External 485 Device Communication Error", "Please contact technical support."),
}

_SERVO = (
    "the joint's drive reported a fault: power-cycle the arm with the control box's emergency stop (press it, "
    "wait 5 s, release it), " + RELEASE + "; if it comes back, read the joint's servo code in UFACTORY Studio"
)

# this app's advice for the codes met while teleoperating (they replace UFACTORY's generic text)
OPERATOR_ADVICE: dict[int, str] = {
    1: "release the red emergency stop button on the control box (twist it until it pops out), " + RELEASE,
    2: "the control box's emergency-stop input (EI) is open: close the external stop circuit, " + RELEASE,
    3: "release the emergency stop button on the three-state enabling switch, " + RELEASE,
    **{code: _SERVO for code in range(10, 18)},
    19: (
        "check the gripper's cable at the arm's end and that UFACTORY Studio's end effector is the xArm Gripper "
        "(RS-485 at 2 Mbps), " + RELEASE
    ),
    22: (
        "the arm stopped before hitting itself: the target led it into its own links. Move it back by hand "
        "(free drive) or steer the target away, " + RELEASE
    ),
    23: (
        "a joint reached its angle limit: move the arm back into range (free drive, or INITIAL POSITION in "
        "UFACTORY Studio) and keep targets inside the reachable workspace, " + RELEASE
    ),
    24: (
        "a joint moved faster than its limit: lower max_joint_step_rad / max_joint_speed (or command_hz) in "
        "rig.toml, check the arm is inside its working range, " + RELEASE
    ),
    31: (
        "collision detected (abnormal joint current): the arm hit something or was pushed. Clear the "
        "obstacle, check the TCP payload in UFACTORY Studio matches the gripper, lower collision_sensitivity "
        "in rig.toml if it trips without contact, " + RELEASE
    ),
    35: (
        "the arm reached the controller's safety boundary: move it back inside by hand (free drive, or manual "
        "mode in UFACTORY Studio) or widen the boundary in Studio, " + RELEASE
    ),
    37: (
        "abnormal motion in free drive / manual mode: check the TCP payload and the mounting (gravity "
        "direction) settings in UFACTORY Studio, " + RELEASE
    ),
    60: (
        "the servo-mode TCP speed limit was exceeded: the commanded steps were too large for the command "
        "rate. Lower max_step_m or command_hz in rig.toml, " + RELEASE
    ),
}

CONTROLLER_WARNINGS: dict[int, tuple[str, str]] = {
    11: ("Current controller cache is full", "commands arrive faster than the controller runs them"),
    12: ("User instruction parameter error", "a command's parameter was out of range"),
    13: ("User command control code does not exist", "the firmware does not know a command: update it"),
    14: ("User instructions and parameters have no solution", "a target pose has no inverse kinematics"),
    15: ("Modbus cmd full", "too many gripper (Modbus) commands queued"),
}

GRIPPER_ERRORS: dict[int, tuple[str, str]] = {
    9: (
        "Gripper Current Detection Error",
        "Restart the xArm with the Emergency Stop Button on the controller.",
    ),
    11: ("Gripper Current Overlimit", "Re-enable the gripper; if it repeats, contact technical support."),
    12: ("Gripper Speed Overlimit", "Re-enable the gripper; if it repeats, contact technical support."),
    14: (
        "Gripper Position Command Overlimit",
        "Re-enable the gripper; if it repeats, contact technical support.",
    ),
    15: (
        "Gripper EEPROM Read and Write Error",
        "Re-enable the gripper; if it repeats, contact technical support.",
    ),
    20: (
        "Gripper Driver IC Hardware Error",
        "Re-enable the gripper; if it repeats, contact technical support.",
    ),
    21: ("Gripper Driver IC Initialization Error", "Re-enable the gripper; if it repeats, contact support."),
    23: (
        "Gripper Large Motor Position Deviation",
        "Check that the gripper's motion is not blocked, then re-enable it.",
    ),
    25: ("Gripper Command Over Software Limit", "Check the gripper command is within 0..850."),
    26: ("Gripper Feedback Position Software Limit", "Please contact technical support."),
    33: ("Gripper Drive Overloaded", "Please contact technical support."),
    34: ("Gripper Motor Overload", "Please contact technical support."),
    36: ("Gripper Driver Type Error", "Re-enable the gripper; if it repeats, contact technical support."),
}

# what the SDK's (code, value) return codes mean (xarm/x3/code.py APIState, XCONF.UxbusState)
API_CODES: dict[int, str] = {
    -12: "running a Blockly app failed",
    -11: "converting a Blockly app failed",
    -10: "no joint with that id",
    -9: "the arm is emergency-stopped",
    -8: "a value is out of range (the SDK's joint limit check)",
    -7: "a joint target is beyond its limit",
    -6: "a Cartesian target is beyond the TCP limit",
    -4: "the command does not exist in this SDK/firmware",
    -3: "the SDK raised an exception (bad parameter?)",
    -2: "the arm is not ready (not enabled, or its state not set to 0)",
    -1: "not connected to the controller",
    0: "ok",
    1: "the controller has an uncleared error",
    2: "the controller has an uncleared warning",
    3: "the controller did not reply in time",
    4: "reply of the wrong length",
    5: "reply with the wrong sequence number",
    6: "reply with the wrong protocol flag",
    7: "reply to a different command",
    8: "sending to the controller failed",
    9: "the arm is not ready to move (stopped, or not enabled)",
    10: "the result is invalid or the command failed",
    11: "other controller error",
    12: "a parameter was refused",
    19: "end effector (gripper) communication failed",
    20: "wrong host id (end effector or linear track)",
    21: "the Modbus baud rate is not supported",
    22: "the end effector's Modbus baud rate is wrong",
    23: "Modbus reply of the wrong length",
    51: "the arm is in the wrong mode for this command",
    100: "timed out waiting for the operation to finish",
    101: "the state check failed too often while waiting",
    102: "the end effector (gripper) has a fault",
    103: "the end effector (gripper) is not enabled",
}


def _sdk_entry(table: str, code: int) -> tuple[str, str] | None:
    """Look a code up in the installed SDK's table (for codes newer than the copy above)."""
    try:
        from xarm.core.config import x_code
    except Exception:  # the SDK is absent, or replaced by a test's fake
        return None
    entries: Any = getattr(x_code, table, {})
    info = entries.get(code) if isinstance(entries, dict) else None
    if not isinstance(info, dict):
        return None
    en = info.get("en", {})
    return str(en.get("title", "")).strip(), str(en.get("desc", "")).strip()


def describe_error(code: int) -> str:
    """One line for controller error `code`: its number and title, then what to do."""
    title, advice = CONTROLLER_ERRORS.get(code) or _sdk_entry("ControllerErrorCodeMap", code) or ("", "")
    advice = OPERATOR_ADVICE.get(code, advice)
    if not title:
        title = "an error this app does not know"
        advice = advice or "look the code up in the xArm user manual (controller error codes), " + RELEASE
    elif not advice:
        advice = "see the xArm user manual for this code, " + RELEASE
    return f"controller error {code} ({title.rstrip('.')}): {advice}"


def describe_warning(code: int) -> str:
    title, meaning = CONTROLLER_WARNINGS.get(code) or _sdk_entry("ControllerWarnCodeMap", code) or ("", "")
    text = f"controller warning {code} ({title or 'unknown warning'})"
    return f"{text}: {meaning}" if meaning else text


def describe_gripper_error(code: int) -> str:
    title, advice = GRIPPER_ERRORS.get(code) or _sdk_entry("GripperErrorCodeMap", code) or ("", "")
    text = f"gripper error {code} ({title or 'unknown gripper error'})"
    return f"{text}: {advice}" if advice else text


def describe_code(code: int) -> str:
    """What an SDK return code means, e.g. 'code 3 (the controller did not reply in time)'."""
    if 129 <= code <= 144:
        return f"code {code} (Modbus TCP exception {code - 0x80})"
    return f"code {code} ({API_CODES.get(code, 'unknown return code')})"
