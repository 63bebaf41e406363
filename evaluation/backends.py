"""Where an evaluation's tasks run: in the caller's process (``serial``), in forked worker
processes (``process``) or on a dask.distributed cluster (``dask``). A backend runs every task
and hands each record to ``emit`` as it arrives, in any order."""
from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

from artpose.errors import ArtposeError, ConfigError

from evaluation.case_task import CaseTask, init_pool_worker, init_worker, run_task

__all__ = ["BACKENDS", "EvaluationError", "RUNNERS", "run_dask", "run_process", "run_serial"]

BACKENDS = ("process", "serial", "dask")


class EvaluationError(ArtposeError):
    """A run that could not go on (a worker process died); what finished is kept."""


def run_serial(tasks: Sequence[CaseTask], emit: Callable[[dict], None], **_: Any) -> None:
    init_worker()
    for task in tasks:
        emit(run_task(task))


def run_process(tasks: Sequence[CaseTask], emit: Callable[[dict], None], workers: int, **_: Any) -> None:
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    # fork keeps methods registered at run time (plugins, tests) visible in the workers
    context = multiprocessing.get_context("fork")
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=init_pool_worker)
    try:
        futures = [pool.submit(run_task, t) for t in tasks]
        for future in as_completed(futures):
            emit(future.result())
    except BrokenProcessPool as exc:
        raise EvaluationError(f"a worker process died ({exc}); finished cases are kept, rerun to resume "
                              "or use --workers 1 to find the case") from None
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def run_dask(tasks: Sequence[CaseTask], emit: Callable[[dict], None], workers: int,
              client: Any = None, scheduler: str | None = None, **_: Any) -> None:
    try:
        from distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise ConfigError("--backend dask: expected the optional extra, pip install 'artpose[dask]'") from None
    own = None
    if client is None:
        if scheduler:
            own = client = Client(scheduler)
        else:
            cluster = LocalCluster(n_workers=workers, threads_per_worker=1, host="127.0.0.1",
                                   dashboard_address=None, processes=True)
            own = client = Client(cluster)
    try:
        # dask's workers are other processes (not forks): they know only the methods of entry points, so
        # the specs of the run's methods go with the tasks (methods registered at run time failed case by case)
        from functools import partial

        from artpose.registry import method_spec, parse_method

        specs = {base: method_spec(base) for base in {parse_method(t.method)[0] for t in tasks}}
        futures = client.map(partial(_run_task_with_methods, specs), list(tasks), pure=False)
        for future in as_completed(futures):
            emit(future.result())
    finally:
        if own is not None:
            cluster = own.cluster
            own.close()
            if cluster is not None:
                cluster.close()


def _run_task_with_methods(specs: Mapping[str, Any], task: CaseTask) -> dict[str, Any]:
    """:func:`run_task` after registering those of ``specs`` (name -> MethodSpec) this process lacks."""
    from artpose.registry import list_methods, register_method

    known = {spec.name for spec in list_methods()}
    for name, spec in specs.items():
        if name not in known:
            register_method(name, spec.factory, spec.description, global_mode=spec.global_mode, family=spec.family)
    return run_task(task)


RUNNERS = {"serial": run_serial, "process": run_process, "dask": run_dask}
