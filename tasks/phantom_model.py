"""MJCF of the Phantom-like 3-DOF arm with variable-gain PD servos (generated in code; loads offline).

Kinematics of the SensAble Phantom Premium 1.5 (paper Fig. 3): a base yaw joint (about z), a shoulder
pitch and an elbow pitch (both about y), two 0.21 m links. Masses: upper link 0.35 kg, forearm
0.25 kg, the stylus at the tip 0.05 kg; gravity on. Joint damping (viscous friction) 0.01 by default, armature 0.005.

A PD law with a *time-varying* gain stays open loop (known before the rollout, so it runs in
``mujoco.rollout``) with three actuators per joint::

    <j>_ff : force = ctrl                       ctrl = K_p q_des + K_d q̇_des
    <j>_kp : force = −q · ctrl   (affine gain)  ctrl = K_p
    <j>_kd : force = −q̇ · ctrl   (affine gain)  ctrl = K_d
    sum    : K_p (q_des − q) + K_d (q̇_des − q̇)

(``gaintype="affine"``: gain = gainprm[0] + gainprm[1]·length + gainprm[2]·velocity, and the
actuator length of a joint transmission is the joint angle.)
"""

from __future__ import annotations

JOINTS = ("yaw", "shoulder", "elbow")
L1, L2 = 0.21, 0.21
TIMESTEP = 0.002


def model_xml(via_point=(0.0, 0.0, 0.0), payload: float = 0.0, friction: float = 0.01) -> str:
    """The MJCF text; ``via_point (3,)`` only places a marker for rendering; ``payload`` (kg) is a
    load carried at the tip (a point mass in the stylus body); ``friction`` the viscous joint
    friction (Nm s/rad) of every joint."""
    acts = []
    for j in JOINTS:
        acts.append(f'    <general name="{j}_ff" joint="{j}" gainprm="1" biasprm="0 0 0"/>')
        acts.append(f'    <general name="{j}_kp" joint="{j}" gaintype="affine" gainprm="0 -1 0" biasprm="0 0 0"/>')
        acts.append(f'    <general name="{j}_kd" joint="{j}" gaintype="affine" gainprm="0 0 -1" biasprm="0 0 0"/>')
    vx, vy, vz = via_point
    return f"""<mujoco model="phantom-gains">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" integrator="implicitfast"/>
  <default>
    <joint damping="{friction}" armature="0.005"/>
    <geom contype="0" conaffinity="0"/>
  </default>
  <visual><global offwidth="640" offheight="480"/></visual>
  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.75 0.8 0.9" rgb2="0.3 0.35 0.45" width="64" height="64"/>
  </asset>
  <worldbody>
    <light pos="0 -0.5 1.2" dir="0 0.3 -1" directional="true"/>
    <geom name="floor" type="plane" pos="0 0 -0.25" size="1 1 0.01" rgba="0.8 0.8 0.82 1"/>
    <geom name="base" type="cylinder" pos="0 0 -0.17" size="0.08 0.08" rgba="0.25 0.25 0.25 1"/>
    <site name="via" pos="{vx} {vy} {vz}" size="0.012" rgba="0.9 0.1 0.1 0.8"/>
    <camera name="side" pos="0.45 -0.75 0.5" mode="targetbody" target="upper"/>
    <body name="turret" pos="0 0 0">
      <joint name="yaw" axis="0 0 1" range="-1.5 1.5"/>
      <geom type="cylinder" size="0.04 0.03" mass="0.3" rgba="0.3 0.3 0.3 1"/>
      <body name="upper" pos="0 0 0">
        <joint name="shoulder" axis="0 -1 0" range="-0.5 1.6"/>
        <geom type="capsule" fromto="0 0 0 {L1} 0 0" size="0.012" mass="0.35" rgba="0.75 0.75 0.8 1"/>
        <body name="fore" pos="{L1} 0 0">
          <joint name="elbow" axis="0 -1 0" range="-2.5 0.5"/>
          <geom type="capsule" fromto="0 0 0 {L2} 0 0" size="0.01" mass="0.25" rgba="0.75 0.75 0.8 1"/>
          <body name="stylus" pos="{L2} 0 0">
            <geom type="sphere" size="0.012" mass="{0.05 + payload}" rgba="0.9 0.6 0.1 1"/>
            <site name="tip" size="0.005"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
{chr(10).join(acts)}
  </actuator>
  <sensor>
    <framepos name="tip_pos" objtype="site" objname="tip"/>
  </sensor>
</mujoco>
"""
