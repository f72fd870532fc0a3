<!--
  Franka Emika Panda arm and hand, written for ndfjax from published numbers only (no third-party
  model file was copied). Primitive geoms only (capsules, boxes, spheres) so that MJX can use the
  model; the same geoms serve as collision and visual geometry.

  Sources:
  [1] Franka Control Interface documentation, "Robot and interface specifications":
      Craig (modified) DH parameters
        a     = (0, 0, 0, 0.0825, -0.0825, 0, 0.088)            m
        d     = (0.333, 0, 0.316, 0, 0.384, 0, 0)                m
        alpha = (0, -pi/2, pi/2, pi/2, -pi/2, pi/2, pi/2)        rad
      flange d = 0.107 m; the hand is mounted rotated -45 deg about the flange z axis; the TCP is
      0.1034 m from the flange along its z axis. Joint limits
        q1,q3,q5,q7 in [-2.8973, 2.8973]; q2 in [-1.7628, 1.7628]; q4 in [-3.0718, -0.0698];
        q6 in [-0.0175, 3.7525] rad.
  [2] Franka Emika Panda datasheet: joint velocity limits 2.175 rad/s (joints 1-4), 2.61 rad/s
      (joints 5-7); joint torque limits 87 Nm (1-4), 12 Nm (5-7); hand stroke 80 mm (40 mm per
      finger), continuous grasp force 70 N, hand mass about 0.73 kg.
  [3] C. Gaulier et al., "Dynamic identification of the Franka Emika Panda robot with retrieval of
      feasible parameters using penalty-based optimization", IEEE RA-L 2019: link masses
      4.970684, 0.646926, 3.228604, 3.587895, 1.225946, 1.666555, 0.735522 kg (links 1-7).

  Modelling choices (ours, not identified values):
  * Body frames follow the modified DH convention of [1]: body i sits at
    pos = (a_{i-1}, -sin(alpha_{i-1}) d_i, cos(alpha_{i-1}) d_i), quat = Rx(alpha_{i-1}),
    and its hinge turns about its local z axis.
  * Inertias are computed by MuJoCo from the primitive geoms with the masses of [3] assigned to
    them (geom mass attributes); the identified inertia tensors of [3] are not used. The base link
    mass (3 kg) is a placeholder: the base is fixed.
  * Gravity compensation (body gravcomp=1), as the real robot's controller compensates gravity
    internally, so the position actuators only track.
  * Armature and damping values are chosen for numerical stability at a 2 ms timestep.
  * Robot geoms have contype=1 conaffinity=0: they touch world geoms (conaffinity 1) but never
    each other, i.e. no self-collision (joint limits keep the arm clear of itself in our motions).
  * Finger pads: 20 mm wide (x) x 18 mm tall (z) faces, friction 1.8, torsional friction 0.02 m
    (condim 4; 0.01 let a bottle pinched off its centre of mass creep ~2 mm/s). The two finger
    joints are coupled by an equality constraint and driven together through a tendon; ctrl is
    the opening of EACH finger (0 closed .. 0.04 open), and the actuator force limit of 140 N on
    the tendon (coefficients 0.5) gives at most 70 N per finger [2]. The gripper gain kp = 50000
    N/m saturates this force once the fingers are held 2.8 mm short of their target, so closing
    (ctrl 0) on any object wider than ~6 mm squeezes with the full 70 N per finger, like the real
    hand's force-controlled grasp (with kp = 4000 a mug rim got only 8 N and the mug swung out).
    Finger armature 0.2 kg keeps this stiff servo stable at 2 ms.
  * Pad contacts are stiff (solref 0.004 1 = two timesteps, solimp 0.95 0.99 0.5 mm, solmix 100 so
    the pads' values govern their contacts): with MuJoCo's default softness the 70 N squeeze sank
    a pad 6-8 mm into a mug's 4 mm wall pieces and through them (the fingers closed on "nothing").
    Replaying the 18 empty upright-mug grasps of the second GPU evaluation with these values, 8
    then succeeded end to end and 10 held it through the lift; the pads now sink 0.1-0.3 mm.
  * Joint velocity limits [2] are not enforced by MuJoCo; they are stored in the custom numeric
    panda_velocity_limits for the motion planner.
-->
<mujoco model="panda">
  <compiler angle="radian" autolimits="true" inertiafromgeom="auto"/>
  <option timestep="0.002" integrator="implicitfast"/>

  <custom>
    <numeric name="panda_velocity_limits" data="2.175 2.175 2.175 2.175 2.61 2.61 2.61"/>
  </custom>

  <default>
    <default class="panda">
      <joint type="hinge" axis="0 0 1" armature="0.1" damping="1.0"/>
      <geom type="capsule" contype="1" conaffinity="0" group="0" rgba="0.92 0.92 0.95 1"
            friction="1 0.005 0.0001"/>
      <position ctrlrange="-2.8973 2.8973" kp="4500" dampratio="1" forcerange="-87 87"/>
      <default class="wrist">
        <joint armature="0.05" damping="0.5"/>
        <position kp="2000" forcerange="-12 12"/>
      </default>
      <default class="finger">
        <joint type="slide" range="0 0.04" armature="0.2" damping="5"/>
        <geom type="box" rgba="0.2 0.2 0.2 1"/>
      </default>
      <default class="pad">
        <geom type="box" size="0.01 0.004 0.009" friction="1.8 0.02 0.0001" condim="4"
              solref="0.004 1" solimp="0.95 0.99 0.0005" solmix="100"
              rgba="0.35 0.35 0.4 1"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="panda_link0" childclass="panda">
      <geom name="link0_base" type="box" size="0.11 0.09 0.025" pos="-0.04 0 0.025" mass="1.5"/>
      <geom name="link0_body" size="0.065" fromto="0 0 0.05 0 0 0.2" mass="1.5"/>
      <body name="panda_link1" pos="0 0 0.333" gravcomp="1">
        <joint name="panda_joint1" range="-2.8973 2.8973"/>
        <geom name="link1_c0" size="0.065" fromto="0 0 -0.2 0 0 0" mass="4.970684"/>
        <body name="panda_link2" quat="0.7071067811865476 -0.7071067811865476 0 0" gravcomp="1">
          <joint name="panda_joint2" range="-1.7628 1.7628"/>
          <geom name="link2_c0" size="0.06" fromto="0 0 -0.06 0 0 0.06" mass="0.323463"/>
          <geom name="link2_c1" size="0.06" fromto="0 0 0 0 -0.15 0" mass="0.323463"/>
          <body name="panda_link3" pos="0 -0.316 0" quat="0.7071067811865476 0.7071067811865476 0 0" gravcomp="1">
            <joint name="panda_joint3" range="-2.8973 2.8973"/>
            <geom name="link3_c0" size="0.06" fromto="0 0 -0.15 0 0 0" mass="2.0"/>
            <geom name="link3_c1" size="0.055" fromto="0 0 0 0.0825 0 0" mass="1.228604"/>
            <body name="panda_link4" pos="0.0825 0 0" quat="0.7071067811865476 0.7071067811865476 0 0"
                  gravcomp="1">
              <joint name="panda_joint4" range="-3.0718 -0.0698"/>
              <geom name="link4_c0" size="0.06" fromto="0 0 -0.055 0 0 0.055" mass="2.0"/>
              <geom name="link4_c1" size="0.055" fromto="0 0 0 -0.0825 0.08 0" mass="1.587895"/>
              <body name="panda_link5" pos="-0.0825 0.384 0" quat="0.7071067811865476 -0.7071067811865476 0 0"
                    gravcomp="1">
                <joint name="panda_joint5" class="wrist" range="-2.8973 2.8973"/>
                <geom name="link5_c0" size="0.05" fromto="0 0 -0.26 0 0 0" mass="1.225946"/>
                <body name="panda_link6" quat="0.7071067811865476 0.7071067811865476 0 0" gravcomp="1">
                  <joint name="panda_joint6" class="wrist" range="-0.0175 3.7525"/>
                  <geom name="link6_c0" size="0.05" fromto="0 0 -0.05 0 0 0.03" mass="0.9"/>
                  <geom name="link6_c1" size="0.045" fromto="0 0 0 0.088 0 0" mass="0.766555"/>
                  <body name="panda_link7" pos="0.088 0 0" quat="0.7071067811865476 0.7071067811865476 0 0"
                        gravcomp="1">
                    <joint name="panda_joint7" class="wrist" range="-2.8973 2.8973"/>
                    <geom name="link7_c0" size="0.045" fromto="0 0 0 0 0 0.06" mass="0.735522"/>
                    <!-- Flange at d = 0.107 [1]; hand rotated -45 deg about the flange z [1]. -->
                    <body name="panda_hand" pos="0 0 0.107" quat="0.9238795325112867 0 0 -0.3826834323650898"
                          gravcomp="1">
                      <geom name="hand_flange" size="0.04" fromto="0 0 0.005 0 0 0.01"
                            mass="0.1"/>
                      <geom name="hand_body" type="box" size="0.025 0.1 0.025" pos="0 0 0.033"
                            mass="0.6"/>
                      <!-- TCP 0.1034 m from the flange [1]: midway between the pad centres.
                           z = approach, y = closing line; hidden from cameras (group 5). -->
                      <site name="tcp" pos="0 0 0.1034" size="0.005" group="5"/>
                      <body name="panda_left_finger" pos="0 0 0.0584" gravcomp="1">
                        <joint name="panda_finger_joint1" class="finger" axis="0 1 0"/>
                        <geom name="left_finger" class="finger" size="0.01 0.006 0.027"
                              pos="0 0.014 0.027" mass="0.012"/>
                        <geom name="left_pad" class="pad" pos="0 0.004 0.045" mass="0.003"/>
                      </body>
                      <body name="panda_right_finger" pos="0 0 0.0584" gravcomp="1">
                        <joint name="panda_finger_joint2" class="finger" axis="0 -1 0"/>
                        <geom name="right_finger" class="finger" size="0.01 0.006 0.027"
                              pos="0 -0.014 0.027" mass="0.012"/>
                        <geom name="right_pad" class="pad" pos="0 -0.004 0.045" mass="0.003"/>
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
  </worldbody>

  <tendon>
    <fixed name="panda_fingers">
      <joint joint="panda_finger_joint1" coef="0.5"/>
      <joint joint="panda_finger_joint2" coef="0.5"/>
    </fixed>
  </tendon>

  <equality>
    <joint name="panda_finger_coupling" joint1="panda_finger_joint1" joint2="panda_finger_joint2"
           polycoef="0 1 0 0 0" solref="0.005 1" solimp="0.95 0.99 0.001"/>
  </equality>

  <actuator>
    <position name="panda_act1" class="panda" joint="panda_joint1" ctrlrange="-2.8973 2.8973"/>
    <position name="panda_act2" class="panda" joint="panda_joint2" ctrlrange="-1.7628 1.7628"/>
    <position name="panda_act3" class="panda" joint="panda_joint3" ctrlrange="-2.8973 2.8973"/>
    <position name="panda_act4" class="panda" joint="panda_joint4" ctrlrange="-3.0718 -0.0698"/>
    <position name="panda_act5" class="wrist" joint="panda_joint5" ctrlrange="-2.8973 2.8973"/>
    <position name="panda_act6" class="wrist" joint="panda_joint6" ctrlrange="-0.0175 3.7525"/>
    <position name="panda_act7" class="wrist" joint="panda_joint7" ctrlrange="-2.8973 2.8973"/>
    <position name="panda_gripper" class="panda" tendon="panda_fingers" ctrlrange="0 0.04"
              kp="50000" dampratio="1" forcerange="-140 140"/>
  </actuator>

  <keyframe>
    <key name="home" qpos="0 -0.785 0 -2.356 0 1.571 0.785 0.04 0.04"
         ctrl="0 -0.785 0 -2.356 0 1.571 0.785 0.04"/>
  </keyframe>
</mujoco>
