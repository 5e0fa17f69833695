<!-- STS3215-class hobby servos (12 V) for servo6dof/arm.xml, modelled on the motor side of their
     1:345 gearbox: `gear` is the reduction, ctrl is the motor angle (345 x the joint angle, so each
     ctrlrange is 345 x its joint range), kp 1.68e-4 N*m/rad at the motor (20 N*m/rad at the joint),
     forcerange 0.0084 N*m at the motor (a 2.9 N*m stall torque at the joint), rotor inertia 2e-7
     kg*m^2 and back-EMF damping 5e-6 N*m*s/rad at the motor (0.024 kg*m^2 and 0.60 N*m*s/rad at
     the joint: MuJoCo scales both by gear^2). -->
<mujoco>
  <default>
    <default class="sts3215">
      <position gear="345" kp="1.68e-4" forcerange="-0.0084 0.0084" damping="5e-6" armature="2e-7"/>
    </default>
  </default>
  <actuator>
    <position name="pan_servo" class="sts3215" joint="shoulder_pan" ctrlrange="-655.5 655.5"/>
    <position name="lift_servo" class="sts3215" joint="shoulder_lift" ctrlrange="-621 621"/>
    <position name="elbow_servo" class="sts3215" joint="elbow_flex" ctrlrange="-897 897"/>
    <position name="wrist_flex_servo" class="sts3215" joint="wrist_flex" ctrlrange="-621 621"/>
    <position name="wrist_roll_servo" class="sts3215" joint="wrist_roll" ctrlrange="-966 966"/>
    <position name="gripper_servo" class="sts3215" joint="gripper" ctrlrange="-34.5 414"/>
  </actuator>
</mujoco>
