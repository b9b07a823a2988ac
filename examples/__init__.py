"""Example systems brought to SAC-CLF from outside the package (``--env examples.pendulum:Pendulum``)."""
