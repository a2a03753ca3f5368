"""Motion control (paper §4.3, Table 3): drop a cloth from the table into the basket.

- :mod:`~clothgrad.experiments.control.task`: the task (scene, schedule, metric, rollouts);
- :mod:`~clothgrad.experiments.control.open_loop`: "ours", open-loop forces by gradient descent;
- :mod:`~clothgrad.experiments.control.fc_policy`: "ours + FC", a policy trained through the simulator;
- :mod:`~clothgrad.experiments.control.point_mass`: the point-mass baseline;
- :mod:`~clothgrad.experiments.control.ppo`: PPO on the Gymnasium environment ``clothgrad/Basket-v0``;
- :mod:`~clothgrad.experiments.control.experiment`: the command's table, JSON, plot and video.
"""

from clothgrad.experiments.control.experiment import (
    METHODS,
    PAPER_TABLE_3,
    QUICK_BUDGETS,
    QUICK_SETTINGS,
    format_table,
    run_control,
)
from clothgrad.experiments.control.task import BasketTask, MethodResult, TaskSettings

__all__ = [
    "METHODS", "PAPER_TABLE_3", "QUICK_BUDGETS", "QUICK_SETTINGS", "BasketTask", "MethodResult", "TaskSettings",
    "format_table", "run_control",
]
