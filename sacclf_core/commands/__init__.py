"""Subcommands of the ``sacclf`` CLI; see :mod:`sacclf_core.cli`."""
