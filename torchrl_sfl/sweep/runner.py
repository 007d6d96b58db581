"""Running a sweep's trials on Ray: one Ray task per trial, a fresh worker process each.

A local Ray instance (this machine's cores, or ``num_cpus``) is started unless Ray is already
initialised in this process or an ``address`` names a running cluster (``ray start --head`` /
``ray://host:10001`` / ``auto``). Each trial asks ``cpus_per_trial`` CPUs; Ray runs as many at
once as the cluster holds. A worker that dies (killed, out of memory, a lost node) makes Ray run
the task again (``max_retries``) and the trial resumes its checkpoint; a trial stopped by
SIGINT / SIGTERM after a checkpoint is retried too. A recipe that exits with an error is not.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence

from torchrl_sfl.sweep.trial import Trial, TrialInterrupted, read_record, run_trial, write_record

__all__ = ["RAY_MISSING", "import_ray", "run_trials"]

#: what the command says when Ray is not installed
RAY_MISSING = "torchrl-sfl sweep runs its trials on Ray, which is not installed: pip install 'torchrl-sfl[ray]'"


def import_ray():
    """``ray``, or ``ModuleNotFoundError`` with :data:`RAY_MISSING`."""
    try:
        import ray
    except ModuleNotFoundError as e:
        if e.name != "ray":
            raise
        raise ModuleNotFoundError(RAY_MISSING, name="ray") from None
    return ray


def run_trials(trials: Sequence[Trial], *, address: str | None = None, num_cpus: int | None = None,
               cpus_per_trial: float = 1.0, max_retries: int = 3,
               report: Callable[[Trial, dict | None, str | None], None] | None = None) -> dict[str, dict | str]:
    """Run ``trials`` on Ray; returns each trial's ``result.json`` (by cell name) or its error text.

    Args:
        trials: the trials to run (the finished ones already left out).
        address: a running cluster's address; ``None``: ``$RAY_ADDRESS`` when set (``ray job submit``
            sets it), else a local instance.
        num_cpus: CPUs of the local instance (default: this machine's).
        cpus_per_trial: CPUs each trial asks of Ray.
        max_retries: how often a trial whose worker died (or that was stopped by a signal) runs again.
        report: called as each trial ends, with its result or error.
    """
    ray = import_ray()
    address = address or os.environ.get("RAY_ADDRESS") or None  # set by ray job submit, for one
    started = not ray.is_initialized()  # an instance (or connection) of our own: shut down at the end
    if started:
        # the trials write their output to <cell>/trial.log; the console keeps the progress lines
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            # address="local": a new instance, even where `ray start` left a cluster running
            ray.init(address="local", num_cpus=num_cpus, include_dashboard=False, log_to_driver=False)
    try:
        return _run(ray, trials, cpus_per_trial=cpus_per_trial, max_retries=max_retries, report=report)
    finally:
        if started:
            ray.shutdown()


def _run(ray, trials: Sequence[Trial], *, cpus_per_trial: float, max_retries: int,
         report: Callable[[Trial, dict | None, str | None], None] | None) -> dict[str, dict | str]:
    # max_calls=1: each trial in a fresh worker process (no torch state or signal handlers left over)
    task = ray.remote(max_calls=1)(run_trial).options(num_cpus=cpus_per_trial, max_retries=max_retries,
                                                      retry_exceptions=[TrialInterrupted], name="torchrl-sfl-trial")
    pending = {}
    for t in trials:
        pending[task.remote(str(t.cell_dir), str(t.run_folder), list(t.argv), t.cell.train_argv)] = t
    out: dict[str, dict | str] = {}
    while pending:
        done, _ = ray.wait(list(pending), num_returns=1)
        ref = done[0]
        t = pending.pop(ref)
        try:
            result, error = ray.get(ref), None
        except Exception as e:  # the recipe's error, or a worker that died max_retries + 1 times
            result, error = None, f"{type(e).__name__}: {str(e).strip().splitlines()[-1] if str(e).strip() else e}"
            record = read_record(t.cell_dir)
            if record.get("status") != "failed":
                record.update(status="failed", error=error, failed_utc=time.strftime("%Y-%m-%d %H:%M:%S UTC",
                                                                                     time.gmtime()))
                write_record(t.cell_dir, record)
        out[t.cell.name] = result if error is None else error
        if report is not None:
            report(t, result, error)
    return out
