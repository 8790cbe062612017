<!-- A planar 3-link arm (0.5 + 0.4 + 0.3 m) reaching around a post: the model of the example task
     pi2_obstacle_arm (docs/tasks.md). Hinges turn about z, gravity (along -z) does no work; contacts
     are off, so the post is a keep-out region the cost knows about, not a collision. Each joint has a
     position servo (kp ≈ ω² I, kv ≈ 2 ω I for ω = 60 rad/s and the inertia I it drives). Sites along
     every link, with a framepos sensor each, record the points the cost keeps off the post; the last
     one is the end effector. -->
<mujoco model="obstacle_arm">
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
    <site size=".012" rgba=".2 .2 .8 1"/>
  </default>

  <worldbody>
    <light name="light" pos="0 0 3" dir="0 0 -1"/>
    <camera name="top" pos="0.35 0.45 2.6" xyaxes="1 0 0 0 1 0"/>
    <geom name="table" type="plane" pos="0 0 -0.05" size="1.6 1.6 .01" rgba=".9 .9 .9 1"/>
    <geom name="post" type="cylinder" pos="0.8 0.8 0" size="0.08 0.04" rgba=".85 .2 .2 1"/>
    <site name="target" pos="-0.0177 1.1061 0" size=".025" rgba=".2 .7 .2 1"/>
    <body name="base">
      <geom name="base" type="cylinder" size=".03 .02" rgba=".3 .3 .3 1"/>
      <body name="link_1">
        <joint name="shoulder"/>
        <geom name="link_1" fromto="0 0 0 0.5 0 0" size=".015" mass=".5"/>
        <site name="p1" pos="0.25 0 0"/>
        <site name="p2" pos="0.5 0 0"/>
        <body name="link_2" pos="0.5 0 0">
          <joint name="elbow"/>
          <geom name="link_2" fromto="0 0 0 0.4 0 0" size=".012" mass=".4"/>
          <site name="p3" pos="0.2 0 0"/>
          <site name="p4" pos="0.4 0 0"/>
          <body name="link_3" pos="0.4 0 0">
            <joint name="wrist"/>
            <geom name="link_3" fromto="0 0 0 0.3 0 0" size=".01" mass=".3"/>
            <site name="p5" pos="0.1 0 0"/>
            <site name="p6" pos="0.2 0 0"/>
            <site name="tip" pos="0.3 0 0" size=".02" rgba=".9 .6 .1 1"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <position name="shoulder" joint="shoulder" kp="2100" kv="70"/>
    <position name="elbow" joint="elbow" kp="450" kv="15"/>
    <position name="wrist" joint="wrist" kp="70" kv="2.3"/>
  </actuator>

  <sensor>
    <framepos name="p1" objtype="site" objname="p1"/>
    <framepos name="p2" objtype="site" objname="p2"/>
    <framepos name="p3" objtype="site" objname="p3"/>
    <framepos name="p4" objtype="site" objname="p4"/>
    <framepos name="p5" objtype="site" objname="p5"/>
    <framepos name="p6" objtype="site" objname="p6"/>
    <framepos name="tip" objtype="site" objname="tip"/>
  </sensor>
</mujoco>
