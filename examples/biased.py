"""The built-in plants with model biases of other sizes than their presets', as user systems.

A bias preset fixes one size of mismatch: NCT's ``weak-actuator`` is an actuator gain of 0.7, its
``drift`` a coefficient of 0.5; the satellite's ``inertia`` scales the true inertia by (1.3, 0.9,
1.2), its ``torque`` adds (0.02, -0.02, 0.01) N m. These classes keep the nominal model and every
preset's name and change only the size, ``scale`` times the preset's deviation from the model
(``scale`` 1 is the built-in plant). They are ordinary subclasses reached by an import path, so
they run through the whole lab with no other code, the compiled filter included (they override no
method the kernels compile)::

    sacclf train --env examples.biased:NCTDoubleBias --set env.bias=both --out runs/nct2x

``benchmarks/mismatch_bench.py`` trains the learned mismatch model on them
(``benchmarks/results/mismatch.md``, *other sizes of bias*).
"""

from __future__ import annotations

from typing import Any

from sacclf_core.systems.nct import NCT
from sacclf_core.systems.satellite import Satellite

#: the presets' sizes (the built-in constructors' defaults)
NCT_GAIN, NCT_DRIFT = 0.7, 0.5
SAT_INERTIA_SCALE, SAT_DISTURBANCE = (1.3, 0.9, 1.2), (0.02, -0.02, 0.01)


def nct_sizes(scale: float) -> dict[str, Any]:
    """NCT's bias parameters at ``scale`` times the presets' deviation from the nominal model."""
    return {"actuator_gain": 1.0 - scale * (1.0 - NCT_GAIN), "drift": scale * NCT_DRIFT}


def satellite_sizes(scale: float) -> dict[str, Any]:
    """The satellite's bias parameters at ``scale`` times the presets' deviation from the model."""
    return {"inertia_scale": tuple(1.0 + scale * (s - 1.0) for s in SAT_INERTIA_SCALE),
            "disturbance": tuple(scale * d for d in SAT_DISTURBANCE)}


class NCTHalfBias(NCT):
    """NCT with half the presets' bias: actuator gain 0.85, drift 0.25."""

    name = "nct-half-bias"
    scale = 0.5

    def __init__(self, **kw: Any) -> None:
        super().__init__(**{**nct_sizes(self.scale), **kw})


class NCTDoubleBias(NCTHalfBias):
    """NCT with twice the presets' bias: actuator gain 0.4, drift 1.0."""

    name = "nct-double-bias"
    scale = 2.0


class SatelliteHalfBias(Satellite):
    """The satellite with half the presets' bias: inertia x (1.15, 0.95, 1.1), torque (0.01, -0.01, 0.005)."""

    name = "satellite-half-bias"
    scale = 0.5

    def __init__(self, **kw: Any) -> None:
        super().__init__(**{**satellite_sizes(self.scale), **kw})


class SatelliteDoubleBias(SatelliteHalfBias):
    """The satellite with twice the presets' bias: inertia x (1.6, 0.8, 1.4), torque (0.04, -0.04, 0.02)."""

    name = "satellite-double-bias"
    scale = 2.0
