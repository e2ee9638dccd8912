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
