"""Many independent jobs (session files, Monte-Carlo runs) on dask.distributed.

`--workers N` starts a LocalCluster of N processes with one thread each, bound to 127.0.0.1,
dashboard off; `--scheduler tcp://HOST:PORT` uses a running cluster whose workers see the same
files (pass paths, not data). Neither: the jobs run here, one after another, the same way.

A local cluster is fitted to the work (`fit_to_jobs`): no more workers than the cores this
process may use, and at least MIN_JOBS_PER_WORKER jobs for each, since its start, each worker's
first load and its stop cost about as much as that many ten-minute sessions' calibration; when
fewer than two workers remain the jobs run here, and the command says so. A `--scheduler`
cluster is the lab's own: taken as it is.

Each job is guarded: a LabkitError (a bad session) becomes that job's error and the others go
on. A worker process that dies mid-job is restarted by its nanny and the scheduler runs the job
again (up to `distributed.scheduler.allowed-failures` times, 3 by default).

It stands on the core floor and imports nothing above it: any floor may hand it work, and
the jobs themselves live with what they do (labkit.flows.calibrate, labkit.report.build).
"""
from __future__ import annotations

import contextlib
import dataclasses
import functools
import logging
import os
import re
import sys
import traceback
import uuid
from dataclasses import dataclass
from typing import Callable, Iterable

from labkit.core import extras
from labkit.core.errors import LabkitError

_SCHEDULER = re.compile(r"^(tcp|tls)://[^\s:/]+:\d+$")
# Jobs a local worker must have to repay its share of the cluster's fixed cost: start, each
# worker's first load, stop; about 2 s on a quiet 2-core machine, 5-10 s on a loaded one
# (benchmarks/fleet_speed.py, docs/scale.md), where one ten-minute 133 Hz session calibrates
# in about 1 s.
MIN_JOBS_PER_WORKER = 8


class FleetError(LabkitError):
    """The cluster could not be started or reached."""


@dataclass(frozen=True)
class FleetOptions:
    workers: int | None = None        # a LocalCluster of this many processes
    scheduler: str | None = None      # or an existing cluster's scheduler address
    connect_timeout_s: float = 10.0   # how long to try reaching that scheduler

    def __post_init__(self):
        if self.workers is not None and self.scheduler is not None:
            raise FleetError("give --workers or --scheduler, not both")
        if self.workers is not None and self.workers < 1:
            raise FleetError(f"--workers must be at least 1, got {self.workers}")
        if self.scheduler is not None and not _SCHEDULER.match(self.scheduler):
            raise FleetError(f"--scheduler {self.scheduler!r}: expected tcp://HOST:PORT")

    @property
    def distributed(self) -> bool:
        return self.workers is not None or self.scheduler is not None


@dataclass
class Outcome:
    """What one job gave: its value, or the error that stopped it (naming its item)."""

    item: object
    value: object = None
    error: str | None = None
    unexpected: bool = False           # not a LabkitError: a bug, with its traceback in detail
    detail: str | None = None
    exit_code: int | None = None       # the error's own exit status, if it has one
    hdf5_write_failed: bool = False    # the process must leave without HDF5's teardown

    @property
    def ok(self) -> bool:
        return self.error is None


def usable_cpus() -> int:
    """The cores this process may run on (its affinity, else the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def fit_to_jobs(options: FleetOptions, n_jobs: int,
                cpus: int | None = None) -> tuple[FleetOptions, str | None]:
    """The options a local cluster should run n_jobs with, and a note when they differ from
    those asked for: workers capped at the usable cores and at one per MIN_JOBS_PER_WORKER
    jobs; below two workers, none (the jobs run here, one after another)."""
    if options.workers is None:
        return options, None
    cpus = usable_cpus() if cpus is None else cpus
    n = min(options.workers, cpus, n_jobs // MIN_JOBS_PER_WORKER)
    if n >= options.workers or options.workers == 1:    # one worker: asked for as such
        return options, None
    why = []
    if cpus < options.workers:
        why.append(f"{cpus} core{'s' if cpus > 1 else ''} here")
    if n_jobs // MIN_JOBS_PER_WORKER < min(options.workers, cpus):
        why.append(f"a local cluster repays its start-up from {MIN_JOBS_PER_WORKER} jobs a worker")
    jobs = f"{n_jobs} job{'s' if n_jobs != 1 else ''}"
    if n < 2:
        return (dataclasses.replace(options, workers=None),
                f"--workers {options.workers}: {jobs} run in this process, one after another "
                f"({'; '.join(why)})")
    return (dataclasses.replace(options, workers=n),
            f"--workers {options.workers}: {jobs} on {n} workers ({'; '.join(why)})")


def add_arguments(parser) -> None:
    """--workers / --scheduler on any argparse parser (commands and validation scripts)."""
    g = parser.add_mutually_exclusive_group()
    g.add_argument("--workers", type=int, metavar="N",
                   help="run the jobs on a local dask cluster of N processes")
    g.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="run the jobs on an existing dask cluster (workers must see the files)")
    parser.add_argument("--scheduler-timeout", type=float, default=10.0, metavar="S",
                        help="seconds to try reaching the scheduler (default 10)")


def options_from_args(args) -> FleetOptions:
    return FleetOptions(workers=getattr(args, "workers", None),
                        scheduler=getattr(args, "scheduler", None),
                        connect_timeout_s=getattr(args, "scheduler_timeout", 10.0))


def send_by_value(module_name: str) -> None:
    """Ship a module's functions to the workers by value: for scripts (validation/*.py) and
    tests, which the workers cannot import. A script run as __main__ is shipped so already."""
    try:
        import cloudpickle
    except ImportError:                     # no fleet extra: every job runs here, unpickled
        return
    module = sys.modules.get(module_name)   # absent (loaded from a file spec): by value anyway
    if module_name != "__main__" and module is not None:
        cloudpickle.register_pickle_by_value(module)


def _guarded(fn: Callable, item) -> Outcome:
    try:
        return Outcome(item, value=fn(item))
    except LabkitError as e:
        return Outcome(item, error=str(e), exit_code=getattr(e, "exit_code", None),
                       hdf5_write_failed=getattr(e, "hdf5_write_failed", False))
    except Exception as e:   # noqa: BLE001 - one job's bug must not lose the others' results
        return Outcome(item, error=f"{item}: unexpected {type(e).__name__}: {e}", unexpected=True,
                       detail=traceback.format_exc())


@contextlib.contextmanager
def client(options: FleetOptions):
    """A dask Client for the options (LocalCluster or existing scheduler), closed after."""
    extras.require("fleet", "--workers and --scheduler (a dask cluster)", FleetError)
    from distributed import Client, LocalCluster

    if options.scheduler:
        try:
            c = Client(options.scheduler, timeout=f"{options.connect_timeout_s}s")
        except (OSError, TimeoutError) as e:
            raise FleetError(f"cannot reach the dask scheduler {options.scheduler}: {e}") from e
        try:
            yield c
        finally:
            c.close()
        return
    # The scheduler keeps an HTTP endpoint (health, metrics) whatever the dashboard setting:
    # on a free loopback port, with the dashboard itself off.
    cluster = LocalCluster(n_workers=options.workers, threads_per_worker=1, processes=True,
                           host="127.0.0.1", scheduler_port=0, dashboard_address="127.0.0.1:0",
                           worker_dashboard_address=None, scheduler_kwargs={"dashboard": False},
                           silence_logs=logging.ERROR)
    try:
        with Client(cluster) as c:
            yield c
    finally:
        cluster.close()


def _note_to_stderr(name: str, note: str) -> None:
    command = name.partition("-")[0]                # "calibrate", "report-calibrate": the command
    print(f"labkit {command}: note: {note}" if command != "job" else f"labkit: note: {note}",
          file=sys.stderr, flush=True)


def run(fn: Callable, items: Iterable, options: FleetOptions | None = None, *,
        on_outcome: Callable[[Outcome], None] | None = None, name: str = "job",
        dask_client=None, notice: Callable[[str], None] | None = None) -> list[Outcome]:
    """fn(item) for every item; outcomes in the order of items. fn must be importable by the
    workers (a module-level function). on_outcome sees each outcome as it arrives; notice
    hears how a local cluster was fitted to the jobs (default: a line on stderr naming the
    command, the first word of `name`)."""
    items = list(items)
    options, note = fit_to_jobs(options or FleetOptions(), len(items))
    if note is not None:
        (notice or functools.partial(_note_to_stderr, name))(note)
    if not options.distributed and dask_client is None:
        out = []
        for item in items:
            out.append(_guarded(fn, item))
            if on_outcome:
                on_outcome(out[-1])
        return out
    if dask_client is not None:
        return _on_cluster(dask_client, fn, items, on_outcome, name)
    with client(options) as c:
        return _on_cluster(c, fn, items, on_outcome, name)


def _loaded_and_guarded(fn_bytes: bytes, item_bytes: bytes, label: str) -> Outcome:
    """On the worker: unpickle the job here, so that one the worker cannot load (a module it
    cannot import) fails as that job's error instead of stalling the worker's connection."""
    import cloudpickle

    try:
        fn, item = cloudpickle.loads(fn_bytes), cloudpickle.loads(item_bytes)
    except Exception as e:   # noqa: BLE001
        return Outcome(label, error=f"{label}: the worker cannot load this job ({type(e).__name__}: "
                                    f"{e}); is its module importable there? (fleet.send_by_value)",
                       unexpected=True)
    out = _guarded(fn, item)
    out.item = label                     # the caller puts its own item back
    return out


def _on_cluster(c, fn, items, on_outcome, name) -> list[Outcome]:
    import cloudpickle
    from distributed import as_completed
    from distributed.scheduler import KilledWorker

    job = functools.partial(_loaded_and_guarded, cloudpickle.dumps(fn))
    batch = uuid.uuid4().hex[:12]
    keys = [f"{name}-{batch}-{i}" for i in range(len(items))]
    futures = c.map(job, [cloudpickle.dumps(i) for i in items], [str(i) for i in items],
                    key=keys, pure=False)
    index = {f.key: i for i, f in enumerate(futures)}
    out: list[Outcome | None] = [None] * len(items)
    for fut in as_completed(futures):
        i = index[fut.key]
        try:
            res = fut.result()
        except KilledWorker as e:
            res = Outcome(items[i], error=f"{items[i]}: its worker died every time it ran it "
                                          f"({e})")
        except Exception as e:   # noqa: BLE001 - e.g. a result that could not be sent back
            res = Outcome(items[i], error=f"{items[i]}: {type(e).__name__}: {e}", unexpected=True)
        res.item = items[i]
        out[i] = res
        fut.release()
        if on_outcome:
            on_outcome(res)
    done = [o for o in out if o is not None]
    if len(done) != len(out):      # as_completed yields every future: a gap is a bug here
        raise RuntimeError(f"{len(out) - len(done)} of {len(out)} items got no outcome")
    return done
