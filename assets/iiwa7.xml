<!--
  KUKA LBR iiwa 7 R800, written from its published kinematics (docs/robot.md lists them).

  Kinematics: standard Denavit-Hartenberg chain, all a_i = 0,
      d     = [0.340, 0, 0.400, 0, 0.400, 0, 0.126] m
      alpha = [-pi/2, pi/2, -pi/2, pi/2, -pi/2, pi/2, 0]
  T_{i-1,i} = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i).  Body link<i> carries the frame {i-1}
  of the DH chain with hinge joint<i> about its local z axis; its child link<i+1> sits at
  pos = (a_i, 0, d_i) with quat = Rx(alpha_i) (MuJoCo applies the joint rotation first).
  The site "flange" is frame {7}: 1.266 m above the base at q = 0.
  Quaternions here are MuJoCo's (w, x, y, z): Rx(-pi/2) = (0.70710678 -0.70710678 0 0).

  Limits (published): ranges +-170 +-120 +-170 +-120 +-170 +-120 +-175 deg,
  speeds 98 98 100 130 140 180 180 deg/s (used by the IK's velocity limit),
  torques 176 176 110 110 110 40 40 N m (joint actuatorfrcrange: clamps the sum of all
  actuator torques on each joint, so the Cartesian impedance actuators added by the scene
  obey the same limits), link masses base..link7 4.86 3.40 3.43 4.00 3.43 2.13 2.31 0.34 kg.
  Inertias: solid cylinders of radius ~60 mm over each link's extent (an approximation;
  KUKA does not publish them).
  Geometry: the KUKA LBR iiwa 7 R800 link meshes of the IFL-CAMP iiwa_stack (BSD 2-Clause,
  assets/iiwa7/LICENSE), made by tools/make_iiwa_meshes.py: visual/link_<i>.stl decimated (group 1,
  no collision), collision/link_<i>.stl the convex hulls of the collision meshes (geoms
  "link<i>_geom", group 3). Each mesh is in its URDF link frame; its pos/quat here is the fixed
  transform from the DH body frame to that frame (the macro's joint origins composed at q = 0,
  with the visual origin; joint 4 turns the other way round in the URDF, q_urdf4 = -q4, the
  others alike). tests/test_iiwa_meshes.py checks the placement against the URDF chain.

  Actuators (a joint-space trajectory servo, see sono_mj/robot/control.py):
    posture<i>      position servo, kp (N m/rad), ctrl = q_ref(t) from the IK;
    velocity<i>     velocity servo, kv (N m s/rad), ctrl = qdot_ref(t);
    feedforward<i>  motor, ctrl = M(q) qddot_ref(t) (N m), the inertial feedforward;
  the scene adds the Cartesian impedance on the probe face.
  Collision: links are contype 2 / conaffinity 2 (arm-arm and arm-environment contacts are
  detected and reported as "self_collision"); adjacent links never collide (MuJoCo default).
-->
<mujoco model="iiwa7">
  <compiler angle="radian" autolimits="true" meshdir="iiwa7"/>

  <default>
    <default class="iiwa">
      <joint type="hinge" axis="0 0 1" damping="2.0" armature="0.05" limited="true"/>
      <geom contype="2" conaffinity="2" condim="1" group="0" material="iiwa_orange"/>
      <default class="iiwa_posture">
        <position kp="150" ctrllimited="false"/>
      </default>
      <default class="iiwa_velocity">
        <velocity kv="15" ctrllimited="false"/>
      </default>
      <default class="iiwa_feedforward">
        <motor ctrllimited="false"/>
      </default>
      <default class="iiwa_grey">
        <geom material="iiwa_grey"/>
      </default>
      <default class="iiwa_visual">
        <geom type="mesh" contype="0" conaffinity="0" group="1"/>
      </default>
      <default class="iiwa_collision">
        <geom type="mesh" group="3" rgba="0.2 0.6 1 0.3"/>
      </default>
    </default>
  </default>

  <asset>
    <material name="iiwa_orange" rgba="0.95 0.45 0.08 1"/>
    <material name="iiwa_grey" rgba="0.35 0.35 0.38 1"/>
    <mesh name="link0_visual" file="visual/link_0.stl"/>
    <mesh name="link0_hull" file="collision/link_0.stl"/>
    <mesh name="link1_visual" file="visual/link_1.stl"/>
    <mesh name="link1_hull" file="collision/link_1.stl"/>
    <mesh name="link2_visual" file="visual/link_2.stl"/>
    <mesh name="link2_hull" file="collision/link_2.stl"/>
    <mesh name="link3_visual" file="visual/link_3.stl"/>
    <mesh name="link3_hull" file="collision/link_3.stl"/>
    <mesh name="link4_visual" file="visual/link_4.stl"/>
    <mesh name="link4_hull" file="collision/link_4.stl"/>
    <mesh name="link5_visual" file="visual/link_5.stl"/>
    <mesh name="link5_hull" file="collision/link_5.stl"/>
    <mesh name="link6_visual" file="visual/link_6.stl"/>
    <mesh name="link6_hull" file="collision/link_6.stl"/>
    <mesh name="link7_visual" file="visual/link_7.stl"/>
    <mesh name="link7_hull" file="collision/link_7.stl"/>
  </asset>

  <worldbody>
    <body name="base" childclass="iiwa">
      <inertial pos="0 0 0.07" mass="4.86" diaginertia="0.0200 0.0200 0.0120"/>
      <geom name="base_visual" class="iiwa_visual" mesh="link0_visual" material="iiwa_grey" pos="0 0 0" quat="1 0 0 0"/>
      <geom name="base_geom" class="iiwa_collision" mesh="link0_hull" pos="0 0 0" quat="1 0 0 0"/>
      <body name="link1">
        <joint name="joint1" range="-2.96706 2.96706" actuatorfrcrange="-176 176"/>
        <inertial pos="0 0 0.25" mass="3.40" diaginertia="0.0144 0.0144 0.0061"/>
        <geom name="link1_visual" class="iiwa_visual" mesh="link1_visual" material="iiwa_orange" pos="0 0 0.1575" quat="1 0 0 0"/>
        <geom name="link1_geom" class="iiwa_collision" mesh="link1_hull" pos="0 0 0.1575" quat="1 0 0 0"/>
        <body name="link2" pos="0 0 0.340" quat="0.70710678118654752 -0.70710678118654752 0 0">
          <joint name="joint2" range="-2.09440 2.09440" actuatorfrcrange="-176 176"/>
          <inertial pos="0 -0.07 0" mass="3.43" diaginertia="0.0104 0.0062 0.0104"/>
          <geom name="link2_visual" class="iiwa_visual" mesh="link2_visual" material="iiwa_orange" pos="0 0 0" quat="0 0 0 1"/>
          <geom name="link2_geom" class="iiwa_collision" mesh="link2_hull" pos="0 0 0" quat="0 0 0 1"/>
          <body name="link3" quat="0.70710678118654752 0.70710678118654752 0 0">
            <joint name="joint3" range="-2.96706 2.96706" actuatorfrcrange="-110 110"/>
            <inertial pos="0 0 0.28" mass="4.00" diaginertia="0.0169 0.0169 0.0072"/>
            <geom name="link3_visual" class="iiwa_visual" mesh="link3_visual" material="iiwa_orange" pos="0 0 0.184" quat="1 0 0 0"/>
            <geom name="link3_geom" class="iiwa_collision" mesh="link3_hull" pos="0 0 0.184" quat="1 0 0 0"/>
            <body name="link4" pos="0 0 0.400" quat="0.70710678118654752 -0.70710678118654752 0 0">
              <joint name="joint4" range="-2.09440 2.09440" actuatorfrcrange="-110 110"/>
              <inertial pos="0 -0.07 0" mass="3.43" diaginertia="0.0104 0.0062 0.0104"/>
              <geom name="link4_visual" class="iiwa_visual" mesh="link4_visual" material="iiwa_orange" pos="0 0 0" quat="0 1 0 0"/>
              <geom name="link4_geom" class="iiwa_collision" mesh="link4_hull" pos="0 0 0" quat="0 1 0 0"/>
              <body name="link5" quat="0.70710678118654752 0.70710678118654752 0 0">
                <joint name="joint5" range="-2.96706 2.96706" actuatorfrcrange="-110 110"/>
                <inertial pos="0 0 0.27" mass="2.13" diaginertia="0.0090 0.0090 0.0038"/>
                <geom name="link5_visual" class="iiwa_visual" mesh="link5_visual" material="iiwa_orange" pos="0 0 0.184" quat="0 0 0 1"/>
                <geom name="link5_geom" class="iiwa_collision" mesh="link5_hull" pos="0 0 0.184" quat="0 0 0 1"/>
                <body name="link6" pos="0 0 0.400" quat="0.70710678118654752 -0.70710678118654752 0 0">
                  <joint name="joint6" range="-2.09440 2.09440" actuatorfrcrange="-40 40"/>
                  <inertial pos="0 -0.02 0" mass="2.31" diaginertia="0.0050 0.0045 0.0050"/>
                  <geom name="link6_visual" class="iiwa_visual" mesh="link6_visual" material="iiwa_orange" pos="0 0 -0.0607" quat="0 0 0 1"/>
                  <geom name="link6_geom" class="iiwa_collision" mesh="link6_hull" pos="0 0 -0.0607" quat="0 0 0 1"/>
                  <body name="link7" quat="0.70710678118654752 0.70710678118654752 0 0">
                    <joint name="joint7" range="-3.05433 3.05433" actuatorfrcrange="-40 40"/>
                    <inertial pos="0 0 0.10" mass="0.34" diaginertia="0.0004 0.0004 0.0003"/>
                    <geom name="link7_visual" class="iiwa_visual" mesh="link7_visual" material="iiwa_grey" pos="0 0 0.0805" quat="1 0 0 0"/>
                    <geom name="link7_geom" class="iiwa_collision" mesh="link7_hull" pos="0 0 0.0805" quat="1 0 0 0"/>
                    <site name="flange" pos="0 0 0.126" size="0.005" rgba="0.1 0.1 0.1 1"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <contact>
    <!-- the base is welded to the world, so MuJoCo's parent-child filter does not apply -->
    <exclude body1="base" body2="link1"/>
    <!-- links 5 and 7 (the wrist's ends): within joint 6's +-120 deg they cannot touch on the real
         arm, but their convex collision polytopes fill link 5's fork and do (30 deg tilts with the
         wrist bent); pairs further apart are checked -->
    <exclude body1="link5" body2="link7"/>
  </contact>

  <actuator>
    <position name="posture1" joint="joint1" class="iiwa_posture"/>
    <position name="posture2" joint="joint2" class="iiwa_posture"/>
    <position name="posture3" joint="joint3" class="iiwa_posture"/>
    <position name="posture4" joint="joint4" class="iiwa_posture"/>
    <position name="posture5" joint="joint5" class="iiwa_posture"/>
    <position name="posture6" joint="joint6" class="iiwa_posture"/>
    <position name="posture7" joint="joint7" class="iiwa_posture"/>
    <velocity name="velocity1" joint="joint1" class="iiwa_velocity"/>
    <velocity name="velocity2" joint="joint2" class="iiwa_velocity"/>
    <velocity name="velocity3" joint="joint3" class="iiwa_velocity"/>
    <velocity name="velocity4" joint="joint4" class="iiwa_velocity"/>
    <velocity name="velocity5" joint="joint5" class="iiwa_velocity"/>
    <velocity name="velocity6" joint="joint6" class="iiwa_velocity"/>
    <velocity name="velocity7" joint="joint7" class="iiwa_velocity"/>
    <motor name="feedforward1" joint="joint1" class="iiwa_feedforward"/>
    <motor name="feedforward2" joint="joint2" class="iiwa_feedforward"/>
    <motor name="feedforward3" joint="joint3" class="iiwa_feedforward"/>
    <motor name="feedforward4" joint="joint4" class="iiwa_feedforward"/>
    <motor name="feedforward5" joint="joint5" class="iiwa_feedforward"/>
    <motor name="feedforward6" joint="joint6" class="iiwa_feedforward"/>
    <motor name="feedforward7" joint="joint7" class="iiwa_feedforward"/>
  </actuator>

  <keyframe>
    <!-- elbow up, flange pointing straight down at (0.55, 0, 0.45) m from the base -->
    <key name="home" qpos="0 0.4399 0 1.4511 0 1.2506 0"/>
  </keyframe>
</mujoco>
