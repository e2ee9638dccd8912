"""``tools/tune.py``'s covariance-level step (the tuning itself runs for minutes: ``tools/tuning.md``)."""
from __future__ import annotations

import importlib.util
import sys

import numpy as np
import pytest
from helpers import REPO

from ukf_orientation_node.core.parameters import FilterConfig


def _tune():
    spec = importlib.util.spec_from_file_location("tune", REPO / "tools" / "tune.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["tune"] = module          # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def test_covariance_levels_bring_the_nees_to_its_expected_value():
    """A filter whose NEES scales as 1 / level (what noise_scaled does): the filter's level comes
    from its online NEES, the smoother's scale from the smoothed NEES at that level."""
    tune = _tune()
    base = FilterConfig(smoother_noise_scale=3.0)          # a previous scale is not compounded

    def nees(level: float, smoother_scale: float, smooth: bool) -> float:
        assert smoother_scale == 1.0
        return (0.64 if smooth else 1.31) / level

    cfg, level = tune.calibrate_levels(base, nees, 2.0)
    assert level == 0.66
    assert cfg.process_noise[0] == pytest.approx(0.66 * base.process_noise[0])
    assert cfg.measurement_noise == pytest.approx(tuple(0.66 * x for x in base.measurement_noise))
    assert cfg.smoother_noise_scale == pytest.approx(float(f"{0.64 / 0.66 / 2.0:.2g}"))
    assert tune.covariance_level(3.0, 3.0) == 1.0


def test_the_rig_tuning_starts_from_the_rig_profiles_structure():
    """The leave-one-out figures (docs/accuracy.md, the README) score ``tools/tune.py``'s procedure from
    ``RIG_START``: every setting the procedure does not write (``RIG_KEYS``) must be the shipped rig
    profile's, and an extension the profile has off (a zero variance) must be off there too."""
    from dataclasses import fields
    from ukf_orientation_node.core.profiles import load_filter_config, rig_params_file
    tune = _tune()
    rig = load_filter_config(rig_params_file())
    for f in fields(FilterConfig):
        start, shipped = getattr(tune.RIG_START, f.name), getattr(rig, f.name)
        if f.name not in tune.RIG_KEYS:
            assert start == shipped, (f.name, start, shipped)
        elif isinstance(shipped, float) and shipped == 0.0:
            assert start == 0.0, (f.name, start)


def test_simulated_logs_weigh_as_a_group_by_their_relative_error(monkeypatch):
    """With ``--sim-logs``, each log's RMSE is taken relative to the reference configuration's, and the
    simulated logs' mean carries ``SIM_WEIGHT`` of the objective however many there are (their errors are
    several times the Vicon logs', so in degrees they would outvote the board)."""
    tune = _tune()
    reference, other = FilterConfig(), FilterConfig(process_noise=(1e-6,) * 3 + (1.0,) * 3)
    per_log = {reference: [2.0, 1.0, 10.0, 20.0, 30.0], other: [1.0, 1.0, 5.0, 20.0, 30.0]}
    monkeypatch.setattr(tune, "log_scores", lambda cfgs, cal, logs, smooth, sims=(): np.array(
        [per_log[c][:len(logs) + len(sims)] for c in cfgs]))
    objective = tune.rig_objective(None, ["log 1", "log 2"], False, ["sim"] * 3, reference=reference)
    w = tune.SIM_WEIGHT
    assert objective([reference]) == pytest.approx([1.0])
    # log 1 halves its error, the first simulated log halves its error: each counts by its group's share
    assert objective([other]) == pytest.approx([(1 - w) * (0.5 + 1.0) / 2 + w * (0.5 + 1.0 + 1.0) / 3])
    # without simulated logs: the plain mean in degrees
    assert tune.rig_objective(None, ["log 1", "log 2"], False)([other]) == pytest.approx([1.0])
