"""The worker: a job loop with leases (worker.loop) and the handlers that drive online runs
through the hierarchical-DAgger code (worker.handlers). Start it with `ladder worker`.

    from worker import Worker, WorkerSettings
    from worker.handlers import HANDLERS, Sweep
    Worker(Database(url), get_settings(), WorkerSettings(), handlers=HANDLERS, sweep=Sweep()).run()
"""

from worker.loop import Deferred, FinalFailure, JobContext, LeaseLost, Worker
from worker.settings import WorkerSettings

__all__ = ["Deferred", "FinalFailure", "JobContext", "LeaseLost", "Worker", "WorkerSettings"]
