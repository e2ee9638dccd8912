"""Parameter files: YAML alias bombs refused quickly, the shipped files read, a FIFO never blocks."""
from __future__ import annotations
import os
import time
import pytest
from helpers import REPO
from imu_replay_node.common.errors import ParameterError
rclpy = pytest.importorskip("rclpy")


# -- 3. parameter files ----------------------------------------------------------------------------------
def test_alias_bomb_is_rejected_quickly(tmp_path):
    from imu_replay_node.common.config_files import read_parameters_document
    from helpers import BILLION_LAUGHS
    p = tmp_path / "bomb.yaml"
    p.write_text(BILLION_LAUGHS)
    start = time.monotonic()
    with pytest.raises(ParameterError, match="YAML aliases"):
        read_parameters_document(p)
    assert time.monotonic() - start < 1.0


def test_read_parameters_document_reads_the_shipped_files():
    from imu_replay_node.common.config_files import read_parameters_document
    for name in ("ukf.yaml", "calibration.yaml"):
        doc = read_parameters_document(REPO / "config" / name)
        assert isinstance(doc, dict) and all("ros__parameters" in v for v in doc.values())


@pytest.mark.timeout(60)
def test_fifo_params_file_does_not_block(tmp_path):
    from imu_replay_node.common.config_files import read_parameters_document
    fifo = tmp_path / "fifo.yaml"
    os.mkfifo(fifo)
    with pytest.raises(ParameterError, match="is not a regular file"):
        read_parameters_document(fifo)


# -- 4. a parameters file read without rclpy gives a node what rcl gives it --------------------------------
RCL_CASES = {
    "own then wildcard (a later key wins)": "ukf_orientation_node:\n  ros__parameters:\n    max_dt: 0.1\n"
                                            "/**:\n  ros__parameters:\n    max_dt: 0.2\n    gravity: 9.7\n",
    "wildcard then own": "/**:\n  ros__parameters:\n    max_dt: 0.2\nukf_orientation_node:\n  ros__parameters:\n"
                         "    max_dt: 0.1\n",
    "other nodes' sections": "ukf_orientation_node:\n  ros__parameters:\n    max_dt: 0.1\n"
                             "/**/other_node:\n  ros__parameters:\n    gravity: 1.0\n"
                             "/robot2/ukf_orientation_node:\n  ros__parameters:\n    max_dt: 0.3\n",
    "any namespace, one level": "/*/ukf_orientation_node:\n  ros__parameters:\n    max_dt: 0.4\n"
                                "/**/ukf_orientation_node:\n  ros__parameters:\n    gravity: 9.75\n"
                                "/*:\n  ros__parameters:\n    accel_noise: 0.5\n",
}


@pytest.mark.timeout(120)
@pytest.mark.parametrize("namespace", ["/", "/robot2"])
@pytest.mark.parametrize("case", sorted(RCL_CASES))
def test_read_node_parameters_gives_a_node_what_rcl_gives_it(tmp_path, case, namespace):
    from rclpy.context import Context
    from rclpy.node import Node
    from rclpy.signals import SignalHandlerOptions

    from imu_replay_node.common.config_files import read_node_parameters
    path = tmp_path / "params.yaml"
    path.write_text(RCL_CASES[case])
    ctx = Context()
    rclpy.init(args=["--ros-args", "--params-file", str(path)], context=ctx,
               domain_id=int(os.environ["ROS_DOMAIN_ID"]), signal_handler_options=SignalHandlerOptions.NO)
    try:
        node = Node("ukf_orientation_node", namespace=namespace, context=ctx)
        given = {name: p.value for name, p in node._parameter_overrides.items()}   # noqa: SLF001 - what rcl gave it
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
        ctx.destroy()
    try:
        ours = read_node_parameters(path, "ukf_orientation_node", namespace)
    except ParameterError:
        ours = {}
    assert ours == given
