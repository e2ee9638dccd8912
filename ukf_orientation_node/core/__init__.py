"""The filter core, no ROS needed: the compiled kernels (:mod:`.kernels`, every ``@njit`` function),
the Python API (:mod:`.ukf`: ``QuaternionUKF``, ``run_filter``), the parameter table and
``FilterConfig`` (:mod:`.parameters`), the shipped profiles (:mod:`.profiles`), sensor faults and
set-up mistakes (:mod:`.faults`) and the kernel cache (:mod:`.compile`). The input rules that the
node and the batch share (gates, stamp order, clock jumps) are part of the compiled step
(``kernels._admit``; their outcomes: ``ukf.OUTCOMES``).

Imports: numpy, numba, :mod:`imu_replay_node.common` and :mod:`imu_replay_node.sensor`. Only this
folder imports :mod:`.kernels`; everything else goes through :mod:`.ukf`.
"""
