"""``python -m ukf_orientation_node.problem1``: the ``ekf_parameter_estimation`` command line."""
import sys

from .cli import main

sys.exit(main())
