"""Independent tasks run in-process, on a local Ray instance, or on a Ray cluster.

``run_tasks(function, tasks, workers=N)`` starts a local Ray instance with N CPUs (the embedded
default: no server to set up), runs one Ray task per item, and shuts Ray down again;
``address="HOST:PORT"`` (or ``"auto"``) connects to a running cluster instead and leaves it
running. Without either, the tasks run one after the other in this process. Results come back in
the order of ``tasks`` whatever the order they finish in. The function must be importable by
the workers (a module-level function) and each task must be deterministic on its own (fresh
state, fixed thread count): then Ray and serial runs give bitwise the same results on CPU.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, TypeVar

Task = TypeVar("Task")


def run_tasks(
    function: Callable[[Task], Any],
    tasks: Sequence[Task],
    *,
    workers: int | None = None,
    address: str | None = None,
    description: str = "tasks",
    progress: bool = True,
) -> list[Any]:
    """``[function(task) for task in tasks]``, serially or as Ray tasks.

    Args:
        function: A module-level function of one task.
        tasks: The tasks (picklable).
        workers: CPUs of a local Ray instance started (and stopped) here; ``None`` with no
            ``address``: run in-process.
        address: A Ray cluster's address (``ray.init(address=...)``); the cluster stays up.
        description: Progress bar label.
        progress: Show a progress bar of finished tasks.

    Raises:
        ValueError: For ``workers`` < 1, or both ``workers`` and ``address``.
    """
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise ValueError(f"workers must be a positive int, got {workers!r}")
    if workers is not None and address is not None:
        raise ValueError("give either workers (a local Ray instance) or address (a Ray cluster), not both")
    from tqdm import tqdm

    if workers is None and address is None:
        return [function(task) for task in tqdm(tasks, desc=description, unit="task", disable=not progress)]

    import ray

    if address is not None:
        ray.init(address=address, log_to_driver=False)
    else:
        # one CPU per task; one torch/OpenMP thread per worker (Ray sets OMP_NUM_THREADS from num_cpus)
        ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
    try:
        remote = ray.remote(num_cpus=1)(function)
        pending = {remote.remote(task): i for i, task in enumerate(tasks)}
        results: list[Any] = [None] * len(tasks)
        with tqdm(total=len(tasks), desc=f"{description} (ray)", unit="task", disable=not progress) as bar:
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                for ref in done:
                    results[pending.pop(ref)] = ray.get(ref)
                    bar.update(1)
        return results
    finally:
        ray.shutdown()
