<!-- Planar arm of n equal links (1 m in total), built in code by tasks/planar_arm.py:make_model.
     The generator copies the template link `link_1` (with its joint, geom and position actuator)
     n times down the chain, puts the end-effector site at the tip, scales the link length, mass and
     servo gains, and adds a framepos sensor on the end effector. Hinges turn about z; gravity
     (along -z) is perpendicular to the plane of motion and does no work. -->
<mujoco model="planar_arm">
  <compiler angle="radian"/>
  <option timestep="0.002" integrator="implicitfast">
    <flag contact="disable"/>
  </option>

  <visual>
    <global offwidth="640" offheight="480"/>
  </visual>

  <default>
    <joint type="hinge" axis="0 0 1" armature="0.01"/>
    <geom type="capsule" contype="0" conaffinity="0" rgba=".75 .55 .3 1"/>
    <site size=".012" group="2"/>
    <position kp="1" kv="1"/>
  </default>

  <worldbody>
    <light name="light" pos="0 0 3" dir="0 0 -1"/>
    <camera name="top" pos="0 0.25 2.2" xyaxes="1 0 0 0 1 0"/>
    <geom name="table" type="plane" pos="0 0 -0.05" size="1.2 1.2 .01" rgba=".9 .9 .9 1"/>
    <site name="via_point" pos=".5 .5 0" rgba="1 .2 .2 .8"/>
    <body name="base">
      <geom name="base" type="cylinder" size=".03 .02" rgba=".3 .3 .3 1"/>
      <body name="link_1">
        <joint name="joint_1"/>
        <geom name="link_1" fromto="0 0 0 0.5 0 0" size=".01" mass=".5"/>
      </body>
    </body>
  </worldbody>

  <actuator>
    <position name="joint_1" joint="joint_1"/>
  </actuator>

  <sensor/>
</mujoco>
