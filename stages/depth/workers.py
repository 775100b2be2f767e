"""The views on Ray actors (depth.ray_workers), each on one core with its own copy of the field."""
from __future__ import annotations



from .views import DepthViews


def ray_views(views: DepthViews, args: tuple, selected: list[int], workers: int, log):
    """Each selected view's ``compute`` on Ray actors (one per worker, each loading the field and the
    photos once), yielded in the order asked whatever order they finish in; ``None`` where Ray is not
    installed. An actor that dies is restarted and its view retried by Ray (max_restarts, max_task_retries)."""
    try:
        import ray
    except ImportError:
        log("[depth] warning: depth.ray_workers is set but Ray is not installed: rendering in this process")
        return None

    def results():
        import os

        started_here = not ray.is_initialized()
        if started_here:
            address = os.environ.get("RAY_ADDRESS") or None
            ray.init(address=address, include_dashboard=False, log_to_driver=False,
                     **({} if address else {"num_cpus": workers}))
        try:
            gpus = 1.0 / workers if views.device.type == "cuda" else 0
            actor = ray.remote(num_cpus=1, num_gpus=gpus, max_restarts=3, max_task_retries=3)(DepthActor)
            actors = [actor.remote(*args) for _ in range(workers)]
            refs = [actors[k % workers].compute.remote(index) for k, index in enumerate(selected)]
            for ref in refs:
                yield ray.get(ref)
        finally:
            if started_here:
                ray.shutdown()

    return results()


class DepthActor:
    def __init__(self, *args):
        import torch

        torch.set_num_threads(1)  # one core per actor: Ray places them
        self.views = DepthViews(*args)

    def compute(self, index):
        return self.views.compute(index)
