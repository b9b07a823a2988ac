"""The SAC-CLF live dashboard: a viser server over a background training worker.

Run it with ``sacclf-dashboard`` (or ``python -m app``); see :mod:`app.__main__` for the options.
Modules: :mod:`app.worker` (thread or process running the training runner), :mod:`app.scene`
(3-D satellite / NCT phase plane, the LQR ghost), :mod:`app.plots` (uPlot charts),
:mod:`app.learning` (learning curve, reference costs, chart markers, the ghost's flight, y ticks),
:mod:`app.controls` (GUI widgets and status text), :mod:`app.access` (who may change the run),
:mod:`app.checks` (what a client may send), :mod:`app.gate` (the access policy's GUI),
:mod:`app.server` (the controller every browser tab shares).
"""
