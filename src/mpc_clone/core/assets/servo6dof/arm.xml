<!-- servo6dof: a low-cost 6-joint desktop arm of the LeRobot/SO-100 kind (mpc-clone asset).

     Five arm hinges (shoulder_pan, shoulder_lift, elbow_flex, wrist_flex, wrist_roll) and a gripper
     jaw, each driven by an STS3215-class position servo (servos.xml, <include>d: gear 345, motor-side
     gains, rotor armature and back-EMF damping). Links are binary STL meshes under meshes/ (compiler
     meshdir). The gripper jaw is off the chain to ee_site, so it is not an arm joint: the simulation
     holds it at its initial angle with its own servo. The paper protocol starts at the `home`
     keyframe (q = 0 is the arm standing straight up, a singular pose). -->
<mujoco model="servo6dof">
  <compiler angle="radian" meshdir="meshes" autolimits="true"/>
  <option timestep="0.002" gravity="0 0 -9.81"/>

  <asset>
    <mesh name="base" file="base.stl"/>
    <mesh name="pan" file="pan.stl"/>
    <mesh name="upper_arm" file="upper_arm.stl"/>
    <mesh name="forearm" file="forearm.stl"/>
    <mesh name="wrist" file="wrist.stl"/>
    <mesh name="fixed_jaw" file="fixed_jaw.stl"/>
    <mesh name="moving_jaw" file="moving_jaw.stl"/>
  </asset>

  <default>
    <!-- bearing friction and a little joint-side damping; the servo's own inertia and damping
         come with the actuator (servos.xml) -->
    <joint damping="0.05" frictionloss="0.05"/>
    <geom type="mesh" contype="1" conaffinity="1" rgba="0.95 0.95 0.9 1"/>
  </default>

  <worldbody>
    <light pos="0 0 2" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="1 1 0.05" rgba="0.85 0.85 0.85 1"/>
    <body name="base">
      <geom name="base_geom" mesh="base" rgba="0.2 0.2 0.2 1"/>
      <body name="pan_link" pos="0 0 0.04">
        <joint name="shoulder_pan" axis="0 0 1" range="-1.9 1.9"/>
        <geom name="pan_geom" mesh="pan" mass="0.12"/>
        <body name="upper_arm" pos="0 0 0.05">
          <joint name="shoulder_lift" axis="0 1 0" range="-1.8 1.8"/>
          <geom name="upper_arm_geom" mesh="upper_arm" mass="0.15"/>
          <body name="forearm" pos="0 0 0.11">
            <joint name="elbow_flex" axis="0 1 0" range="-2.6 2.6"/>
            <geom name="forearm_geom" mesh="forearm" mass="0.12"/>
            <body name="wrist" pos="0 0 0.125">
              <joint name="wrist_flex" axis="0 1 0" range="-1.8 1.8"/>
              <geom name="wrist_geom" mesh="wrist" mass="0.07"/>
              <body name="gripper" pos="0 0 0.045">
                <joint name="wrist_roll" axis="0 0 1" range="-2.8 2.8"/>
                <geom name="fixed_jaw_geom" mesh="fixed_jaw" mass="0.08" rgba="0.9 0.4 0.1 1"/>
                <site name="ee_site" pos="-0.002 0 0.075" size="0.006" rgba="0.9 0.2 0.2 1"/>
                <body name="moving_jaw" pos="0.006 0 0.015">
                  <joint name="gripper" axis="0 1 0" range="-0.1 1.2"/>
                  <geom name="moving_jaw_geom" mesh="moving_jaw" mass="0.03" rgba="0.9 0.4 0.1 1"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <contact>
    <!-- the base is welded to the world, so MuJoCo does not filter it against its child; links two
         apart meet at a joint -->
    <exclude body1="base" body2="pan_link"/>
    <exclude body1="base" body2="upper_arm"/>
    <exclude body1="pan_link" body2="forearm"/>
    <exclude body1="upper_arm" body2="wrist"/>
    <exclude body1="forearm" body2="gripper"/>
    <exclude body1="wrist" body2="moving_jaw"/>
  </contact>

  <include file="servos.xml"/>

  <keyframe>
    <!-- shoulder_pan, shoulder_lift, elbow_flex, wrist_flex, wrist_roll, gripper -->
    <key name="home" qpos="0 -0.2 1.3 0.9 0 0.2"/>
  </keyframe>
</mujoco>
