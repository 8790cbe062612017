"""MJCF of the gap-jumping quadruped (generated here, so leg geometry and the gap are parameters).

A 12-DOF quadruped of roughly the paper's size (0.30 m trunk), Solo-like proportions:

- trunk: box 0.30 × 0.16 × 0.06 m, 1.6 kg (battery and electronics included);
- per leg (×4): hip-abduction link 0.10 kg (joint about x, ±0.5 rad), thigh 0.15 m / 0.20 kg
  (hip flexion about y, −1.6…1.6 rad), shank 0.15 m / 0.10 kg (knee about y, 0.1…2.7 rad, bends
  backwards like the hind leg of a dog), foot sphere r = 1.5 cm with high friction;
- total 3.2 kg; every joint is driven by a PD position servo (``kp`` 60 Nm/rad, ``kv`` 1.2 Nm s/rad)
  whose torque is clamped to ±8 Nm (``forcerange``) — about what a 3 kg robot with quasi-direct-drive
  motors has; joint damping 0.02 and armature 0.005 (rotor inertia behind a 9:1 gear);
- world: the take-off floor (top at z = 0) ends at x = 0, the gap is ``gap`` m wide, the landing
  floor starts at x = ``gap``; the pit bottom is 0.25 m below. Floors are boxes so their edges are
  real edges the robot can hit.

Joint angle conventions (the DMP output is the joint target): hip flexion > 0 swings the foot
backwards, knee > 0 folds the shank backwards under the thigh. Standing pose: hip −0.6, knee 1.2
(the foot sits straight below the hip, 0.25 m of leg height).
"""

from __future__ import annotations

LEGS = ("FL", "FR", "HL", "HR")
JOINTS = ("abd", "hip", "knee")
TRUNK_HALF = (0.15, 0.08, 0.03)
HIP_X, HIP_Y = 0.12, 0.085
THIGH, SHANK, FOOT_R = 0.15, 0.15, 0.015
KP, KV, TORQUE = 60.0, 1.2, 8.0
KV_ABD = None  # damping of the hip abduction servos, Nm s/rad (None: KV, as every other joint)
PIT_DEPTH = 0.25
TIMESTEP = 0.002


def joint_names() -> list[str]:
    return [f"{leg}_{j}" for leg in LEGS for j in JOINTS]


def _leg(leg: str) -> str:
    sx = 1.0 if leg[0] == "F" else -1.0
    sy = 1.0 if leg[1] == "L" else -1.0
    x, y = sx * HIP_X, sy * HIP_Y
    return f"""
      <body name="{leg}_hip" pos="{x} {y} 0">
        <joint name="{leg}_abd" axis="1 0 0" range="-0.5 0.5"/>
        <geom type="cylinder" size="0.02 0.015" euler="90 0 0" mass="0.10" rgba="0.2 0.2 0.2 1"/>
        <body name="{leg}_thigh" pos="0 {sy * 0.025} 0">
          <joint name="{leg}_hip" axis="0 1 0" range="-1.6 1.6"/>
          <geom type="capsule" fromto="0 0 0 0 0 -{THIGH}" size="0.014" mass="0.20" rgba="0.75 0.45 0.1 1"/>
          <site name="{leg}_knee" pos="0 0 -{THIGH}" size="0.005"/>
          <body name="{leg}_shank" pos="0 0 -{THIGH}">
            <joint name="{leg}_knee" axis="0 1 0" range="0.1 2.7"/>
            <geom type="capsule" fromto="0 0 0 0 0 -{SHANK}" size="0.01" mass="0.085" rgba="0.3 0.3 0.35 1"/>
            <geom name="{leg}_foot" type="sphere" pos="0 0 -{SHANK}" size="{FOOT_R}" mass="0.015"
                  friction="1.2 0.02 0.001" rgba="0.1 0.1 0.1 1"/>
            <site name="{leg}_foot" pos="0 0 -{SHANK}" size="0.005"/>
          </body>
        </body>
      </body>"""


def _kv(joint: str) -> float:
    return KV_ABD if KV_ABD is not None and joint.endswith("_abd") else KV


def model_xml(gap: float = 0.25, start_x: float = -0.20) -> str:
    """The MJCF text; ``gap`` (m) is the gap width, ``start_x`` the trunk's initial x (front feet
    a few cm before the edge)."""
    hx, hy, hz = TRUNK_HALF
    legs = "".join(_leg(leg) for leg in LEGS)
    acts = "\n".join(
        f'    <position name="{j}" joint="{j}" kp="{KP}" kv="{_kv(j)}" forcerange="-{TORQUE} {TORQUE}"'
        f' ctrlrange="-3 3"/>' for j in joint_names())
    sensors = "\n".join(
        [f'    <framepos name="trunk_pos" objtype="body" objname="trunk"/>',
         f'    <framezaxis name="trunk_z" objtype="body" objname="trunk"/>',
         f'    <framelinvel name="trunk_vel" objtype="body" objname="trunk"/>']
        + [f'    <framepos name="{leg}_{part}_pos" objtype="site" objname="{leg}_{part}"/>'
           for leg in LEGS for part in ("knee", "foot")]
        + [f'    <framepos name="corner{i}_pos" objtype="site" objname="corner{i}"/>' for i in range(4)]
        + [f'    <actuatorfrc name="{j}_frc" actuator="{j}"/>' for j in joint_names()])
    corners = "\n".join(
        f'      <site name="corner{i}" pos="{sx * hx} {sy * hy} {-hz}" size="0.005"/>'
        for i, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))))
    z0 = 0.25 + FOOT_R + 0.002
    return f"""<mujoco model="quadruped-gap">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" integrator="implicitfast"/>
  <default>
    <joint damping="0.02" armature="0.005" limited="true"/>
    <geom contype="1" conaffinity="1" friction="0.9 0.02 0.001" solref="0.004 1"/>
  </default>
  <visual><global offwidth="640" offheight="480"/></visual>
  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.75 0.8 0.9" rgb2="0.3 0.35 0.45" width="64" height="64"/>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.35 0.4 0.45" rgb2="0.45 0.5 0.55" width="256" height="256"/>
    <material name="floor" texture="grid" texrepeat="8 8"/>
    <material name="pit" rgba="0.55 0.15 0.1 1"/>
  </asset>
  <worldbody>
    <light pos="0 -1 2" dir="0 0.5 -1" directional="true"/>
    <geom name="floor_takeoff" type="box" pos="-1 0 -0.15" size="1 0.6 0.15" material="floor"/>
    <geom name="floor_landing" type="box" pos="{gap + 1} 0 -0.15" size="1 0.6 0.15" material="floor"/>
    <geom name="pit_bottom" type="box" pos="{gap / 2} 0 {-PIT_DEPTH - 0.05}" size="{gap / 2 + 0.001} 0.6 0.05" material="pit"/>
    <body name="trunk" pos="{start_x} 0 {z0}">
      <freejoint name="root"/>
      <geom name="trunk" type="box" size="{hx} {hy} {hz}" mass="1.6" rgba="0.2 0.45 0.8 1"/>
      <camera name="side" pos="0.1 -1.2 0.35" xyaxes="1 0 0 0 0.3 1" mode="trackcom"/>
{corners}{legs}
    </body>
  </worldbody>
  <actuator>
{acts}
  </actuator>
  <sensor>
{sensors}
  </sensor>
</mujoco>
"""
