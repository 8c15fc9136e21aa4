"""One place for the range checks (safe_cce.pipelines.checks.RANGES), covering the config dataclasses."""
from __future__ import annotations

import dataclasses

import pytest

from safe_cce.pipelines.checks import RANGES, check_range
from safe_cce.pipelines.config import FiniteCCEConfig
from safe_cce.pipelines.finite_cac import FiniteCACConfig


@pytest.mark.parametrize("config", [FiniteCCEConfig, FiniteCACConfig])
def test_every_numeric_field_has_one_rule_and_its_default_passes(config):
    defaults = config()
    for f in dataclasses.fields(config):
        value = getattr(defaults, f.name)
        if isinstance(value, (int, float)) and not isinstance(value, bool) or "int" in str(f.type) \
                or "float" in str(f.type):
            assert f.name in RANGES, f"{config.__name__}.{f.name} has no range rule"
            check_range(f.name, value)  # the dataclass default is inside its own range


def test_samples_rule_is_the_cem_trainers():
    """--samples 10 used to pass the flag check (>= 2) and fail later inside the CEM trainer (> 10)."""
    from safe_cce.utils.schedules import MIN_SAMPLES, check_num_samples

    with pytest.raises(ValueError, match="> 10"):
        check_range("samples", MIN_SAMPLES - 1)
    with pytest.raises(ValueError, match="> 10"):
        check_num_samples(MIN_SAMPLES - 1, 0)
    check_range("samples", MIN_SAMPLES)
    assert check_num_samples(MIN_SAMPLES, 0) == MIN_SAMPLES


def test_the_td_presets_are_read_by_the_figures_and_the_sweep():
    from safe_cce.figures import random_mdp, threshold_mdp
    from safe_cce.pipelines.presets import td_preset
    from safe_cce.sweep.methods import recipe_settings

    for module, name in ((threshold_mdp, "threshold_mdp"), (random_mdp, "random_mdp")):
        assert {**module.TD_SETTINGS, "margin": module.TD_MARGIN} == td_preset(name)
        settings = recipe_settings(name, "etd-lstd")
        assert {k: settings[k] for k in td_preset(name)} == td_preset(name)
