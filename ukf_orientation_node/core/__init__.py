"""The filter core, no ROS needed: the compiled kernels (:mod:`.kernels`, every ``@njit`` function),
the Python API (:mod:`.ukf`: ``QuaternionUKF``, ``run_filter``), the parameter table and
``FilterConfig`` (:mod:`.parameters`), the shipped profiles (:mod:`.profiles`), the input rules
shared by node and batch (:mod:`.inputs`), sensor-fault detection (:mod:`.faults`) and the kernel
cache (:mod:`.compile`).

Imports: numpy, numba, :mod:`imu_replay_node.common` and :mod:`imu_replay_node.sensor`. Only this
folder imports :mod:`.kernels`; everything else goes through :mod:`.ukf`.
"""
