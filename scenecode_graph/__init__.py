"""scenecode-graph: SceneCode (Zhi et al., CVPR 2019) as a GTSAM factor graph.

Conventions (written down once, here and in the README):

* A pose is a ``gtsam.Pose3`` meaning T_world_cam (camera to world).
  ``T_BA = T_world_B.inverse() * T_world_A`` maps points of camera A into camera B
  (:func:`scenecode_graph.geometry.relative_pose`).
* Pose Jacobians are with respect to GTSAM's own chart: ``pose.retract(xi) = pose * Exp(xi)``,
  ``xi = [omega(3), v(3)]``, rotation first.
* GTSAM keys: ``X(i)`` pose, ``D(i)`` depth code, ``S(i)`` semantic code of keyframe i
  (:mod:`scenecode_graph.keys`).
* Depth is metres; the network is linear in proximity ``p = a / (a + d)``, ``a = 2 m``.
* Images are row-major HxW; pixel (u, v) = (column, row); pixel centres at integer coordinates.
* Classes: the 13 NYUv2 classes of the paper, id 0 = unknown (:mod:`scenecode_graph.classes`).
"""

__version__ = "0.1.0"
