"""The KUKA LBR iiwa 7 R800 in the loop: kinematics, scene composition, IK and control.

* :mod:`sono_mj.robot.kinematics` -- published constants and the DH forward kinematics
  (numpy, the independent reference of the MJCF model);
* :mod:`sono_mj.robot.scene` -- the scan scene for one volume with ``mujoco.MjSpec``;
* :mod:`sono_mj.robot.ik` -- mink differential IK of the probe frame;
* :mod:`sono_mj.robot.control` -- the compliant controller realised with MuJoCo actuators.

The backend that ties them together is :class:`sono_mj.backends.iiwa.IiwaBackend`.
"""
