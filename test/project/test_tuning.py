"""``tools/tune.py``'s covariance-level step (the tuning itself runs for minutes: ``tools/tuning.md``)."""
from __future__ import annotations

import importlib.util
import sys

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
