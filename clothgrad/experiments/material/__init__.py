"""Material estimation (paper §4.2, Table 2): density, stretching and bending of the 10 measured
fabrics from the wind scene's motion, by gradients through the simulator (ours), by
finite-difference L-BFGS and by a physical estimate; run by ``clothgrad experiment material``.

Modules: ``observations`` (simulated or read frames), ``parametrization`` (the 40 numbers on a
log scale), ``estimators`` (the two optimizers, horizon schedule and budgets), ``baseline`` (the
physical estimate), ``metrics`` (eqs. 22–23), ``runs`` (one self-contained (fabric, method)
run), ``experiment`` (the sweep, summary and Table 2), ``plots``.
"""

from clothgrad.experiments.material.estimators import EstimationSettings
from clothgrad.experiments.material.experiment import PAPER_TABLE_2, format_table, run_material_experiment
from clothgrad.experiments.material.runs import METHODS

__all__ = ["METHODS", "PAPER_TABLE_2", "EstimationSettings", "format_table", "run_material_experiment"]
