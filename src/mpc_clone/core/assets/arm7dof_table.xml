<!-- A Panda-like 7-DOF arm beside a table with a free cube on it (mpc-clone asset).

     Kinematics, masses, joint limits and torque limits follow the Franka Emika Panda's published
     values (link offsets 0.333 / 0.316 / 0.0825 / 0.384 / 0.088 / 0.107 m; 87 N*m on joints 1-4,
     12 N*m on joints 5-7); armature 0.1 kg*m^2, viscous damping and dry friction per joint, torque
     motors. Collision geometry is capsules between joint origins; links two apart overlap at the
     joints by construction and are excluded from self-contact. The hand's two slide fingers are
     position servos: they are not arm joints (off the chain to ee_site... they carry no site) and
     are held open by their own actuators.

     The arm stands on the floor at the origin; the table top spans x 0.30..0.90 m, y -0.45..0.45 m
     at z = 0.22 m. The paper protocol starts at the `home` keyframe (the Panda's ready pose): q = 0
     is outside joint 4's range [-3.07, -0.07] rad. ee_site is the point between the fingertips. -->
<mujoco model="arm7dof_table">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" gravity="0 0 -9.81"/>

  <default>
    <joint armature="0.1" damping="1.0" frictionloss="0.1"/>
    <geom contype="1" conaffinity="1" rgba="0.92 0.92 0.95 1" friction="0.8 0.005 0.0001"/>
    <default class="wrist">
      <joint damping="0.5" frictionloss="0.05"/>
    </default>
    <default class="visual">
      <geom contype="0" conaffinity="0" group="1"/>
    </default>
  </default>

  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="2 2 0.05" rgba="0.85 0.85 0.85 1"/>

    <body name="link0">
      <geom name="link0_geom" type="cylinder" size="0.09 0.05" pos="0 0 0.05" rgba="0.3 0.3 0.35 1"/>
      <body name="link1" pos="0 0 0.333">
        <inertial pos="0.003875 0.002081 -0.04762" mass="4.970684" diaginertia="0.70337 0.70661 0.009117"/>
        <joint name="joint1" axis="0 0 1" range="-2.8973 2.8973"/>
        <geom name="link1_geom" type="capsule" fromto="0 0 -0.2 0 0 0" size="0.06"/>
        <body name="link2" quat="1 -1 0 0">
          <inertial pos="-0.003141 -0.02872 0.003495" mass="0.646926" diaginertia="0.007962 0.02811 0.025995"/>
          <joint name="joint2" axis="0 0 1" range="-1.7628 1.7628"/>
          <geom name="link2_geom" type="capsule" fromto="0 0 0 0 -0.316 0" size="0.055"/>
          <body name="link3" pos="0 -0.316 0" quat="1 1 0 0">
            <inertial pos="0.027518 0.039252 -0.066502" mass="3.228604" diaginertia="0.037242 0.036155 0.01083"/>
            <joint name="joint3" axis="0 0 1" range="-2.8973 2.8973"/>
            <geom name="link3_geom" type="capsule" fromto="0 0 0 0.0825 0 0" size="0.05"/>
            <body name="link4" pos="0.0825 0 0" quat="1 1 0 0">
              <inertial pos="-0.05317 0.104419 0.027454" mass="3.587895" diaginertia="0.025853 0.019552 0.028323"/>
              <joint name="joint4" axis="0 0 1" range="-3.0718 -0.0698"/>
              <geom name="link4_geom" type="capsule" fromto="0 0 0 -0.0825 0.384 0" size="0.045"/>
              <body name="link5" pos="-0.0825 0.384 0" quat="1 -1 0 0">
                <inertial pos="-0.011953 0.041065 -0.038437" mass="1.225946" diaginertia="0.035549 0.029474 0.008627"/>
                <joint name="joint5" class="wrist" axis="0 0 1" range="-2.8973 2.8973"/>
                <geom name="link5_geom" type="sphere" size="0.05"/>
                <body name="link6" quat="1 1 0 0">
                  <inertial pos="0.060149 -0.014117 -0.010517" mass="1.666555" diaginertia="0.001964 0.004354 0.005433"/>
                  <joint name="joint6" class="wrist" axis="0 0 1" range="-0.0175 3.7525"/>
                  <geom name="link6_geom" type="capsule" fromto="0 0 0 0.088 0 0" size="0.045"/>
                  <body name="link7" pos="0.088 0 0" quat="1 1 0 0">
                    <inertial pos="0.010517 -0.004252 0.061597" mass="0.735522" diaginertia="0.012516 0.010027 0.004815"/>
                    <joint name="joint7" class="wrist" axis="0 0 1" range="-2.8973 2.8973"/>
                    <geom name="link7_geom" type="capsule" fromto="0 0 0 0 0 0.07" size="0.035"/>
                    <body name="hand" pos="0 0 0.107" quat="0.9238795 0 0 -0.3826834">
                      <inertial pos="0 0 0.03" mass="0.73" diaginertia="0.001 0.0025 0.0017"/>
                      <geom name="hand_geom" type="box" size="0.02 0.09 0.025" pos="0 0 0.03" rgba="0.2 0.2 0.25 1"/>
                      <site name="ee_site" pos="0 0 0.1034" size="0.01" rgba="0.9 0.3 0.2 1"/>
                      <body name="left_finger" pos="0 0 0.0584">
                        <inertial pos="0 0 0.02" mass="0.015" diaginertia="2.4e-06 2.4e-06 6e-07"/>
                        <joint name="finger_left" type="slide" axis="0 1 0" range="0 0.04" armature="0.01" damping="2" frictionloss="0"/>
                        <geom name="left_finger_geom" type="box" size="0.01 0.008 0.022" pos="0 0.012 0.025"/>
                      </body>
                      <body name="right_finger" pos="0 0 0.0584">
                        <inertial pos="0 0 0.02" mass="0.015" diaginertia="2.4e-06 2.4e-06 6e-07"/>
                        <joint name="finger_right" type="slide" axis="0 -1 0" range="0 0.04" armature="0.01" damping="2" frictionloss="0"/>
                        <geom name="right_finger_geom" type="box" size="0.01 0.008 0.022" pos="0 -0.012 0.025"/>
                      </body>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>

    <body name="table" pos="0.6 0 0">
      <geom name="table_top" type="box" size="0.3 0.45 0.02" pos="0 0 0.2" rgba="0.6 0.45 0.3 1"/>
      <geom name="table_leg1" type="box" size="0.02 0.02 0.09" pos="0.26 0.41 0.09" rgba="0.5 0.38 0.25 1"/>
      <geom name="table_leg2" type="box" size="0.02 0.02 0.09" pos="0.26 -0.41 0.09" rgba="0.5 0.38 0.25 1"/>
      <geom name="table_leg3" type="box" size="0.02 0.02 0.09" pos="-0.26 0.41 0.09" rgba="0.5 0.38 0.25 1"/>
      <geom name="table_leg4" type="box" size="0.02 0.02 0.09" pos="-0.26 -0.41 0.09" rgba="0.5 0.38 0.25 1"/>
    </body>

    <body name="cube" pos="0.62 0.2 0.245">
      <freejoint name="cube_free"/>
      <geom name="cube_geom" type="box" size="0.025 0.025 0.025" mass="0.1" rgba="0.8 0.2 0.2 1"/>
    </body>
  </worldbody>

  <contact>
    <!-- links two apart meet at a joint by construction (capsules between joint origins); the base
         is welded to the world, so MuJoCo does not filter it against link1 by itself -->
    <exclude body1="link0" body2="link1"/>
    <exclude body1="link0" body2="link2"/>
    <exclude body1="link1" body2="link3"/>
    <exclude body1="link2" body2="link4"/>
    <exclude body1="link3" body2="link5"/>
    <exclude body1="link4" body2="link6"/>
    <exclude body1="link5" body2="link7"/>
    <exclude body1="link6" body2="hand"/>
    <exclude body1="link7" body2="left_finger"/>
    <exclude body1="link7" body2="right_finger"/>
    <exclude body1="left_finger" body2="right_finger"/>
  </contact>

  <actuator>
    <motor name="motor1" joint="joint1" ctrlrange="-87 87"/>
    <motor name="motor2" joint="joint2" ctrlrange="-87 87"/>
    <motor name="motor3" joint="joint3" ctrlrange="-87 87"/>
    <motor name="motor4" joint="joint4" ctrlrange="-87 87"/>
    <motor name="motor5" joint="joint5" ctrlrange="-12 12"/>
    <motor name="motor6" joint="joint6" ctrlrange="-12 12"/>
    <motor name="motor7" joint="joint7" ctrlrange="-12 12"/>
    <position name="finger_left_servo" joint="finger_left" kp="200" dampratio="1" ctrlrange="0 0.04" forcerange="-20 20"/>
    <position name="finger_right_servo" joint="finger_right" kp="200" dampratio="1" ctrlrange="0 0.04" forcerange="-20 20"/>
  </actuator>

  <keyframe>
    <!-- arm joints, fingers, then the cube's free joint (position, quaternion) -->
    <key name="home" qpos="0 0 0 -1.5708 0 1.5708 -0.7854 0.04 0.04 0.62 0.2 0.245 1 0 0 0"/>
  </keyframe>
</mujoco>
