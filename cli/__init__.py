"""The ``cdpr-ti`` command line (Typer): a thin adapter over :mod:`cdpr_ti.apps`."""
