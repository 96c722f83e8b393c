<!--
  A C5-1B-class convex (curved-array, 1-5 MHz abdominal) ultrasound transducer on a
  flange holder, for the KUKA iiwa's flange. The exact C5-1B geometry is not published;
  these are the defaults we picked (all in metres, probe frame P below):

    holder  cylinder r 0.040, z 0 .. 0.025            (flange adapter, 0.25 kg)
    handle  box 0.032 (x) x 0.048 (y) x 0.090 (z), z 0.025 .. 0.115   (0.20 kg)
    neck    box 0.026 x 0.057 x 0.023, z 0.115 .. 0.138               (0.05 kg)
    face    convex mesh: a 70 deg arc of radius 0.050 (matches
            sono_mj.imaging.ConvexProbe: radius 50 mm, 70 deg field of view) in the
            y-z plane, 0.022 thick along x (elevation), apex of the arc at z = 0.160;
            footprint 57 mm (along the array) x 22 mm.
    tip     contact element: sphere r 0.002 whose lowest point is the face centre.

  Frame: the body frame is the mount frame (= the flange frame {7}); the beam runs
  along +z. The site "probe_face" at (0, 0, 0.160) is the probe frame P (sono_mj/pose.py):
  origin at the centre of the probe face, z_P along the beam into the patient, y_P
  along the transducer array, x_P normal to the image plane.

  Contact models (sono_mj.robot.scene.SceneOptions.probe_contact; docs/robot.md, "Probe
  contact models"): "tip" (default, below) or "face": the scene then switches the tip off
  (contype 0) and adds 21 spheres "probe_face_contact<k>" to this body, r 0.002, whose
  surfaces touch the face's arc from inside at 7 angles over +-35 deg, in rows at
  x = -9, 0, +9 mm (sono_mj.robot.scene.face_contact_spheres), against a soft contact
  (solref 30 ms / 1, solimp 0.5-0.7: 0.62 mm of penetration at 5 N on one sphere, 0.21 mm
  upright where three share it) with the same gel friction (mu = 0.1). The face then rests
  where its arc puts it (rolled 30 deg in plane, its centre 6.7 mm above the skin); the
  backend aims so that the central beam enters the skin at the commanded point (the image's
  and the task's probe frame).

  Tip model: only the 2 mm tip sphere touches the patient (contype 1 / conaffinity 1).
  Friction is the patient's (the height field has the higher priority: condim 3, gel
  friction mu = 0.1, sono_mj.robot.scene.SceneOptions.contact_friction). The sphere stands
  for the acoustic coupling point at the face centre: a rigid 50 mm arc would roll off its
  centre when tilted in-plane, where a real probe indents the tissue (the indentation is
  modelled in the image, sono_mj/compression.py). Tilted by beta against the skin normal, the sphere
  holds the face centre r (1 - cos beta) above the skin (0.27 mm at 30 deg); the backend
  aims its IK at that point so the servo and the contact agree. The curved face and the handle are visual only.
  The site "probe_touch" (a box 28 x 64 x 28 mm about z = 0.150) covers the tip and the face
  spheres for the touch sensor (normal contact force, N, of this body's colliding geoms).
-->
<mujoco model="c5_1b_probe">
  <compiler angle="radian"/>
  <asset>
    <material name="probe_shell" rgba="0.88 0.88 0.90 1"/>
    <material name="probe_face" rgba="0.15 0.15 0.18 1"/>
    <material name="holder" rgba="0.20 0.22 0.25 1"/>
    <mesh name="c5_face" vertex="
      -0.01100 -0.02868 0.15096  -0.01100 -0.02347 0.15415  -0.01100 -0.01792 0.15668
      -0.01100 -0.01210 0.15851  -0.01100 -0.00609 0.15963  -0.01100 0.00000 0.16000
      -0.01100 0.00609 0.15963  -0.01100 0.01210 0.15851  -0.01100 0.01792 0.15668
      -0.01100 0.02347 0.15415  -0.01100 0.02868 0.15096  -0.01100 -0.02868 0.13800
      -0.01100 0.02868 0.13800  0.01100 -0.02868 0.15096  0.01100 -0.02347 0.15415
      0.01100 -0.01792 0.15668  0.01100 -0.01210 0.15851  0.01100 -0.00609 0.15963
      0.01100 0.00000 0.16000  0.01100 0.00609 0.15963  0.01100 0.01210 0.15851
      0.01100 0.01792 0.15668  0.01100 0.02347 0.15415  0.01100 0.02868 0.15096
      0.01100 -0.02868 0.13800  0.01100 0.02868 0.13800"/>
  </asset>
  <worldbody>
    <body name="probe">
      <geom name="probe_holder" type="cylinder" size="0.040 0.0125" pos="0 0 0.0125" mass="0.25"
            material="holder" contype="0" conaffinity="0" group="1"/>
      <geom name="probe_handle" type="box" size="0.016 0.024 0.045" pos="0 0 0.070" mass="0.20"
            material="probe_shell" contype="0" conaffinity="0" group="1"/>
      <geom name="probe_neck" type="box" size="0.013 0.0285 0.0115" pos="0 0 0.1265" mass="0.05"
            material="probe_shell" contype="0" conaffinity="0" group="1"/>
      <geom name="probe_face_geom" type="mesh" mesh="c5_face" mass="0.02"
            material="probe_face" contype="0" conaffinity="0" group="1"/>
      <geom name="probe_tip" type="sphere" size="0.002" pos="0 0 0.158" mass="0.001"
            contype="1" conaffinity="1" condim="1" solref="0.004 1" solimp="0.95 0.99 0.001 0.5 2"
            priority="1" group="3" rgba="0.1 0.6 1 1"/>
      <site name="probe_face" pos="0 0 0.160" size="0.002" rgba="0 1 0 1" group="4"/>
      <site name="probe_touch" type="box" pos="0 0 0.150" size="0.014 0.032 0.014" rgba="0 0 1 0.3" group="5"/>
    </body>
  </worldbody>
  <sensor>
    <touch name="probe_touch" site="probe_touch"/>
  </sensor>
</mujoco>
