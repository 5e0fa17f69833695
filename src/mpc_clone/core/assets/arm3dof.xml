<!-- The paper's 3-DOF arm (Guegan & Teo), written from SPEC section 1.
     Base yaw (joint1, z), shoulder pitch (joint2, y), elbow pitch (joint3, y). -->
<mujoco model="arm3dof">
  <compiler angle="radian"/>
  <option timestep="0.001" gravity="0 0 -9.81"/>

  <default>
    <joint armature="0.5" frictionloss="0.1"/>
    <geom contype="0" conaffinity="0" rgba="0.7 0.7 0.75 1"/>
  </default>

  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="1.5 1.5 0.05" rgba="0.9 0.9 0.9 1"/>
    <body name="base" pos="0 0 0.05">
      <geom name="base_box" type="box" size="0.15 0.15 0.05" mass="2" rgba="0.3 0.3 0.35 1"/>
      <body name="link1" pos="0 0 0.05">
        <joint name="joint1" type="hinge" axis="0 0 1" pos="0 0 0" range="-3.14 3.14" limited="true" damping="2"/>
        <geom name="link1_geom" type="cylinder" size="0.05 0.15" pos="0 0 0.15" mass="1"/>
        <body name="link2" pos="0 0 0.30">
          <joint name="joint2" type="hinge" axis="0 1 0" pos="0 0 0" range="-1.57 1.57" limited="true" damping="1.5"/>
          <geom name="link2_geom" type="capsule" fromto="0 0 0 0 0 0.30" size="0.04" mass="0.8" rgba="0.2 0.5 0.8 1"/>
          <body name="link3" pos="0 0 0.30">
            <joint name="joint3" type="hinge" axis="0 1 0" pos="0 0 0" range="-2.0 2.0" limited="true" damping="1"/>
            <geom name="link3_geom" type="capsule" fromto="0 0 0 0 0 0.25" size="0.035" mass="0.5" rgba="0.2 0.7 0.5 1"/>
            <body name="end_effector" pos="0 0 0.25">
              <geom name="ee_geom" type="sphere" size="0.04" mass="0.1" rgba="0.9 0.3 0.2 1"/>
              <site name="ee_site" pos="0 0 0" size="0.01"/>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="motor1" joint="joint1" gear="1" ctrlrange="-5 5" ctrllimited="true"/>
    <motor name="motor2" joint="joint2" gear="1" ctrlrange="-5 5" ctrllimited="true"/>
    <motor name="motor3" joint="joint3" gear="1" ctrlrange="-5 5" ctrllimited="true"/>
  </actuator>
</mujoco>
