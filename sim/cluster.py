"""tiwm-sim on a Ray cluster (`--ray ADDRESS`), as nuPlan runs its simulations: each scenario a Ray
task, and the held-out candidates' expert logs recorded as tasks too.

Every node needs this package installed and the run's `--out` on storage that every node sees (the
scenarios write their folders, and the expert logs, there). A scenario runs in its own network
namespace on its node, so a node's Ray workers must be allowed to make one (root or CAP_SYS_ADMIN).
In lockstep the results equal the local executor's: nothing in a run depends on where or when it ran.
"""

from __future__ import annotations

import concurrent.futures
import os

RUNTIME_CPUS = 2  # one runtime scenario per 2 cores, as measured on this machine (docs/closed-loop.md)
BASELINE_CPUS = 1


def connect(address: str) -> None:
    """`local` starts a cluster on this machine; anything else (`auto`, `ray://host:10001`) joins one."""
    import ray

    if address == "local":
        ray.init(num_cpus=os.cpu_count(), include_dashboard=False, log_to_driver=False)
    else:
        ray.init(address=address, log_to_driver=False)


class RayExecutor(concurrent.futures.Executor):
    """concurrent.futures on Ray: each call a task holding `num_cpus`, its future Ray's own; how many
    run at once is the cluster's to decide, by its free CPUs."""

    def __init__(self, num_cpus: float):
        self.num_cpus = num_cpus
        self._remote: dict = {}

    def submit(self, fn, /, *args, **kwargs) -> concurrent.futures.Future:
        import ray

        if fn not in self._remote:
            self._remote[fn] = ray.remote(num_cpus=self.num_cpus)(fn)
        return self._remote[fn].remote(*args, **kwargs).future()


def executor(_workers: int, cpus: int) -> RayExecutor:
    """run_all's executor factory: the cluster decides concurrency, each task holds its CPUs."""
    return RayExecutor(cpus)


def map_tasks(fn, items) -> list:
    """map() as a batch of tasks, in order (held_out's candidate logs); fn may be a partial."""
    pool = RayExecutor(BASELINE_CPUS)
    return [f.result() for f in [pool.submit(_apply, fn, item) for item in items]]


def _apply(fn, item):
    return fn(item)
