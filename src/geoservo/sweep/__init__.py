"""Monte Carlo sweeps: scenario perturbations times controllers, through the one pipeline.

:mod:`~geoservo.sweep.config` reads the sweep file, :mod:`~geoservo.sweep.sampling` draws the
trials (pure, seeded), :mod:`~geoservo.sweep.trial` runs one trial with one controller,
:mod:`~geoservo.sweep.runner` executes them on local processes or a Dask cluster, and
:mod:`~geoservo.sweep.report` / :mod:`~geoservo.sweep.figures` write what a person reads.
"""

from geoservo.sweep.config import SweepConfig, SweepError, load_sweep, parse_sweep
from geoservo.sweep.runner import run_sweep
from geoservo.sweep.sampling import Trial, draw_trials

__all__ = ["SweepConfig", "SweepError", "Trial", "draw_trials", "load_sweep", "parse_sweep", "run_sweep"]
