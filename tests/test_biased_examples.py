"""The plants of examples/biased.py: the built-in systems with other sizes of model bias, reached by
their import path. They keep the nominal model (and so the compiled filter) and scale only the
bias, so the mismatch benchmark's rows at other sizes measure the filter on the plants they say."""

from __future__ import annotations

import numpy as np
import pytest

from sacclf_core import CLFQPFilter, FilterParams, design_clf, make_system
from sacclf_core.config import RunConfig
from sacclf_core.systems import system_class

PAIRS = [("examples.biased:NCTHalfBias", "nct", 0.5), ("examples.biased:NCTDoubleBias", "nct", 2.0),
         ("examples.biased:SatelliteHalfBias", "satellite", 0.5),
         ("examples.biased:SatelliteDoubleBias", "satellite", 2.0)]


@pytest.mark.parametrize(("path", "builtin", "scale"), PAIRS)
def test_the_bias_is_scale_times_the_presets_and_the_model_is_the_builtin_one(path: str, builtin: str,
                                                                              scale: float) -> None:
    cls = system_class(path, what="env.name")
    rng = np.random.default_rng(3)
    for preset in ("both", *[p for p in cls.bias_presets if p not in ("none", "both")]):
        sized, ref = cls(bias=preset), make_system(builtin, bias=preset)
        assert sized.compiled_model() == ref.compiled_model()  # the kernels' model: the nominal one
        for _ in range(5):
            x = ref.sample_initial_state(rng)
            u = rng.uniform(ref.action_low, ref.action_high)
            np.testing.assert_allclose(sized.f(x), ref.f(x), rtol=0, atol=0)
            np.testing.assert_allclose(sized.g(x), ref.g(x), rtol=0, atol=0)
            if preset not in ("both", "inertia"):  # an additive mechanism: the bias is linear in its size
                np.testing.assert_allclose(sized.bias(x, u), scale * ref.bias(x, u), rtol=1e-9, atol=1e-12)
        if preset == "inertia":  # the true inertia's deviation from the model, scaled
            np.testing.assert_allclose(sized.J_true / sized.J - 1.0, scale * (ref.J_true / ref.J - 1.0), rtol=1e-12)
    assert not np.allclose(cls(bias="both").bias(x, u), ref.bias(x, u))


def test_a_sized_plant_runs_with_the_compiled_filter_and_its_config_resolves() -> None:
    cfg = RunConfig.for_env("examples.biased:SatelliteDoubleBias")
    plant = make_system("examples.biased:SatelliteDoubleBias", bias="both")
    flt = CLFQPFilter(plant, design_clf(plant), FilterParams(eta0=0.3))
    x = plant.sample_initial_state(np.random.default_rng(0))
    res = flt.filter(x, np.zeros(3))
    assert cfg.env.horizon == plant.default_horizon and res.u.shape == (3,)
    assert flt.kernel is not None  # the compiled step: the subclass overrides no compiled method
