"""Writes robot.xml: our 27-DoF Tiangong-2.0-Pro-like humanoid built from primitive geoms.

Numbers come from ../../../shared/reference/robot-facts.md (the project's robot-facts note,
copied into docs/robot.md). The left side is written out; the right side mirrors y and the
signs of roll/yaw limits. Run ``python robots/tiangong2pro/build_mjcf.py`` after editing it
or robot.yaml; ``tests/robot/test_robot.py`` checks that robot.xml is up to date.

Actuation is NOT written here: the gains, effort limits and armature come from robot.yaml (the
single source of truth) and are written into robot.xml as one ``<position>`` actuator per joint
(kp, kv = robot.yaml's kd, forcerange = +-effort) and each joint's ``armature``, so robot.xml
alone is the plant lalo trains on (MuJoCo's ``simulate``, other MJCF tools). ``lalo.robot``
checks at load that robot.xml and robot.yaml agree.
"""
from __future__ import annotations

from pathlib import Path

import yaml

HERE = Path(__file__).resolve().parent


def _actuation() -> dict[str, dict]:
    """robot.yaml's ``joints`` table (joint order = actuator order)."""
    return yaml.safe_load((HERE / "robot.yaml").read_text())["joints"]


def _num(x: float) -> str:
    """Shortest text that parses back to the same float64 (robot.yaml's values exactly)."""
    s = repr(float(x))
    return s[:-2] if s.endswith(".0") else s


def _v(*xs: float) -> str:
    return " ".join(f"{x:.6g}" for x in xs)


def _mirror_range(lo: float, hi: float, side: str, kind: str) -> tuple[float, float]:
    if side == "left" or kind == "pitch":
        return lo, hi
    return -hi, -lo  # roll / yaw limits mirror on the right side


# (name, axis kind, range lo, hi)
LEG = [
    ("hip_roll", "roll", -0.785, 0.785),
    ("hip_pitch", "pitch", -2.793, 2.094),
    ("hip_yaw", "yaw", -1.047, 1.047),
    ("knee_pitch", "pitch", 0.0, 2.391),
    ("ankle_pitch", "pitch", -1.222, 0.524),
    ("ankle_roll", "roll", -0.436, 0.436),
]
ARM = [
    ("shoulder_pitch", "pitch", -2.967, 2.967),
    ("shoulder_roll", "roll", -1.047, 1.833),
    ("shoulder_yaw", "yaw", -2.967, 2.967),
    ("elbow_pitch", "pitch", -2.618, 0.262),
    ("elbow_yaw", "yaw", -2.967, 2.967),
    ("wrist_pitch", "pitch", -0.785, 1.047),
    ("wrist_roll", "roll", -1.658, 1.309),
]
AXIS = {"roll": "1 0 0", "pitch": "0 1 0", "yaw": "0 0 1"}
SOLE_Z = -0.057  # ankle axes -> sole


def _joint(side: str, name: str, kind: str, lo: float, hi: float) -> str:
    lo, hi = _mirror_range(lo, hi, side, kind)
    armature = _num(_actuation()[f"{side}_{name}"]["armature"])
    return f'<joint name="{side}_{name}" axis="{AXIS[kind]}" range="{_v(lo, hi)}" armature="{armature}"/>'


def _waist_armature() -> str:
    return _num(_actuation()["waist_yaw"]["armature"])


def actuators() -> str:
    """One position actuator per joint of robot.yaml, in its order: implicit PD, tau = kp (q* - q) - kv dq."""
    rows = []
    for name, j in _actuation().items():
        e = _num(j["effort"])
        rows.append(f'    <position name="{name}" joint="{name}" kp="{_num(j["kp"])}" kv="{_num(j["kd"])}" '
                    f'forcelimited="true" forcerange="-{e} {e}" ctrllimited="false"/>')
    return "\n".join(rows)


def leg(side: str) -> str:
    s = 1.0 if side == "left" else -1.0
    j = {n: _joint(side, n, k, lo, hi) for n, k, lo, hi in LEG}
    fx0, fx1, fw = -0.08, 0.15, 0.08
    r = 0.012  # sole contact spheres
    spheres = "\n".join(
        f'<geom name="{side}_foot_c{i}" class="foot_contact" pos="{_v(x, y, SOLE_Z + r)}" size="{r}"/>'
        for i, (x, y) in enumerate([(fx0 + r, fw / 2 - r), (fx0 + r, -fw / 2 + r), (fx1 - r, fw / 2 - r), (fx1 - r, -fw / 2 + r)])
    )
    return f"""
<body name="{side}_hip_roll_link" pos="{_v(0, s * 0.028, -0.0857)}">
  <inertial pos="0 0 0" mass="0.673" diaginertia="0.0035 0.003 0.001"/>
  {j['hip_roll']}
  <geom class="visual" type="cylinder" size="0.045 0.05" quat="0.7071 0.7071 0 0" pos="{_v(0, s * 0.06, -0.02)}"/>
  <body name="{side}_hip_pitch_link" pos="{_v(0, s * 0.122, -0.046)}">
    <inertial pos="0 0 -0.03" mass="3.952" diaginertia="0.0156 0.0109 0.0093"/>
    {j['hip_pitch']}
    <geom class="visual" type="cylinder" size="0.055 0.05" quat="0.7071 0.7071 0 0"/>
    <body name="{side}_thigh_link" pos="0 0 -0.0987">
      <inertial pos="0 0 -0.121" mass="6.671" diaginertia="0.0534 0.0496 0.0179"/>
      {j['hip_yaw']}
      <geom name="{side}_thigh" class="visual" type="capsule" size="0.055" fromto="0 0 0 0 0 -0.27"/>
      <geom name="{side}_thigh_col" class="undesired" type="capsule" size="0.05" fromto="0 0 -0.05 0 0 -0.25"/>
      <body name="{side}_shank_link" pos="0 0 -0.3013">
        <inertial pos="0 0 -0.179" mass="2.313" diaginertia="0.0309 0.0304 0.0027"/>
        {j['knee_pitch']}
        <geom class="visual" type="capsule" size="0.045" fromto="0 0 0 0 0 -0.37"/>
        <geom name="{side}_knee_col" class="undesired" type="sphere" size="0.05" pos="0.02 0 0"/>
        <geom name="{side}_shank_col" class="undesired" type="capsule" size="0.04" fromto="0 0 -0.08 0 0 -0.3"/>
        <body name="{side}_ankle_pitch_link" pos="0 0 -0.4">
          <inertial pos="0 0 0" mass="0.112" diaginertia="1e-4 1e-4 1e-4"/>
          {j['ankle_pitch']}
          <body name="{side}_foot_link">
            <inertial pos="0.021 0 -0.033" mass="1.017" diaginertia="0.0063 0.0061 0.00095"/>
            {j['ankle_roll']}
            <geom class="visual" type="box" size="{_v((fx1 - fx0) / 2, fw / 2, 0.015)}" pos="{_v((fx1 + fx0) / 2, 0, SOLE_Z + 0.015)}"/>
            {spheres}
            <site name="{side}_foot" pos="{_v(0, 0, SOLE_Z)}" size="0.01"/>
          </body>
        </body>
      </body>
    </body>
  </body>
</body>"""


def arm(side: str) -> str:
    s = 1.0 if side == "left" else -1.0
    j = {n: _joint(side, n, k, lo, hi) for n, k, lo, hi in ARM}
    return f"""
<body name="{side}_shoulder_pitch_link" pos="{_v(0, s * 0.1444, 0.3771)}" euler="{_v(s * 0.0872665, 0, 0)}">
  <inertial pos="0 0 0" mass="1.033" diaginertia="0.001 0.001 0.001"/>
  {j['shoulder_pitch']}
  <geom class="visual" type="cylinder" size="0.045 0.04" quat="0.7071 0.7071 0 0" pos="{_v(0, s * 0.03, 0)}"/>
  <body name="{side}_shoulder_roll_link" pos="{_v(0, s * 0.068, 0)}">
    <inertial pos="0 0 -0.03" mass="0.441" diaginertia="5e-4 5e-4 5e-4"/>
    {j['shoulder_roll']}
    <body name="{side}_upper_arm_link" pos="0 0 -0.1025">
      <inertial pos="0 0 -0.1" mass="1.365" diaginertia="0.0097 0.0096 0.0012"/>
      {j['shoulder_yaw']}
      <geom class="visual" type="capsule" size="0.04" fromto="0 0 0.08 0 0 -0.17"/>
      <body name="{side}_elbow_link" pos="0.02 0 -0.1975">
        <inertial pos="-0.01 0 -0.03" mass="1.627" diaginertia="0.002 0.002 0.001"/>
        {j['elbow_pitch']}
        <geom class="visual" type="cylinder" size="0.04 0.035" quat="0.7071 0.7071 0 0"/>
        <body name="{side}_forearm_link" pos="-0.02 0 -0.0543">
          <inertial pos="0 0 -0.09" mass="0.987" diaginertia="0.0031 0.003 0.00058"/>
          {j['elbow_yaw']}
          <geom class="visual" type="capsule" size="0.035" fromto="0 0 0 0 0 -0.17"/>
          <body name="{side}_wrist_pitch_link" pos="0 0 -0.1887">
            <inertial pos="0 0 0" mass="0.262" diaginertia="1e-4 1e-4 1e-4"/>
            {j['wrist_pitch']}
            <body name="{side}_wrist_roll_link" pos="0 0 -0.02">
              <inertial pos="0 0 0" mass="0.132" diaginertia="1e-4 1e-4 1e-4"/>
              {j['wrist_roll']}
              <body name="{side}_paddle" pos="0 0 -0.05">
                <inertial pos="0 0 -0.09" mass="0.8" diaginertia="0.0022 0.0018 0.0006"/>
                <geom name="{side}_paddle" class="paddle" type="box" size="0.06 0.01 0.09" pos="0 0 -0.09"/>
                <site name="{side}_hand" pos="{_v(0, -s * 0.01, -0.09)}" size="0.01"/>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </body>
</body>"""


def robot_xml() -> str:
    return f"""<!-- GENERATED by build_mjcf.py from it and robot.yaml: edit those, then run it. -->
<mujoco model="tiangong2pro">
  <compiler angle="radian" autolimits="true"/>
  <default>
    <default class="tiangong2pro">
      <joint damping="0" frictionloss="0" limited="true"/>
      <geom contype="0" conaffinity="0"/>
      <default class="visual">
        <geom group="1" density="0" rgba="0.75 0.77 0.8 1"/>
      </default>
      <default class="foot_contact">
        <geom type="sphere" group="3" contype="0" conaffinity="1" condim="3" friction="1.0 0.005 0.0001" solref="0.005 1" rgba="0.9 0.3 0.2 1"/>
      </default>
      <default class="undesired">
        <geom group="3" contype="0" conaffinity="1" condim="1" rgba="0.2 0.6 0.9 0.4"/>
      </default>
      <default class="paddle">
        <geom group="1" contype="0" conaffinity="2" condim="4" friction="1.2 0.005 0.0001" rgba="0.25 0.25 0.3 1"/>
      </default>
    </default>
  </default>
  <worldbody>
    <body name="pelvis" pos="0 0 0.891" childclass="tiangong2pro">
      <freejoint name="root"/>
      <inertial pos="0 0 0" mass="6.0" diaginertia="0.045 0.025 0.05"/>
      <geom class="visual" type="box" size="0.07 0.13 0.06" pos="0 0 -0.03"/>
      <geom name="pelvis_col" class="undesired" type="box" size="0.07 0.12 0.06" pos="0 0 -0.03"/>
      <site name="imu" pos="0 0 0" size="0.01"/>
      {leg("left")}
      {leg("right")}
      <body name="torso_link" pos="0 0 0">
        <inertial pos="0 0 0.22" mass="25.3" diaginertia="0.493 0.436 0.203"/>
        <joint name="waist_yaw" axis="0 0 1" range="-2.967 3.142" armature="{_waist_armature()}"/>
        <geom class="visual" type="box" size="0.1 0.14 0.2" pos="0 0 0.25"/>
        <geom class="visual" type="sphere" size="0.09" pos="0 0 0.65"/>
        <geom class="visual" type="capsule" size="0.04" fromto="0 0 0.45 0 0 0.56"/>
        <geom name="torso_col" class="undesired" type="box" size="0.1 0.14 0.2" pos="0 0 0.25"/>
        <site name="head_top" pos="0 0 0.74" size="0.01"/>
        {arm("left")}
        {arm("right")}
      </body>
    </body>
  </worldbody>
  <!-- actuation from robot.yaml: kp, kv (= robot.yaml's kd), forcerange = +-effort -->
  <actuator>
{actuators()}
  </actuator>
</mujoco>
"""


if __name__ == "__main__":
    (HERE / "robot.xml").write_text(robot_xml())
    print("wrote", HERE / "robot.xml")
