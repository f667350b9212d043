"""The one Ray runtime of optical-models: start or join Ray, set up each worker, run named tasks.

Batch renders (``app/batch.py``) and data-parallel fits both use it:

    from optical_models import cluster
    cluster.start()                          # a local Ray on this machine's cores (idempotent)
    cluster.start(address="HOST:6379")       # or join a cluster made with `ray start --head`
    results, failures = cluster.run_tasks(render_one, {"view_000": {...}, ...}, workers=2,
                                          variant=mi.variant(), desc="render")
    # an actor of your own: ray.remote(Cls).options(**cluster.worker_options(2)).remote(...),
    # whose __init__ calls cluster.worker_setup(variant) before touching Mitsuba

``start(address=None, object_store_mb=256)`` starts a private local Ray (``address="local"``:
never another user's ``ray start`` cluster, and ``$RAY_ADDRESS`` is not read) with a modest
object store and no dashboard, or joins ``address`` ("HOST:PORT", "ray://HOST:PORT" or "auto").
A second call does nothing (but probes its address). Ray prints nothing on the user's terminal: worker output stays in
Ray's session logs (``log_to_driver=False``), and the C++ lines ``ray.init`` writes on stderr
are swallowed. An address where no Ray answers is an ``InputError`` in one line after a 3 s
connection probe (``ray.init`` itself would retry for minutes).

``worker_options(workers)`` are the Ray options of one of ``workers`` workers: its share of the
cluster's CPUs (a whole number above one CPU, a fraction below; at most one node's CPUs). ``worker_setup(variant)``,
called in the worker process before any Mitsuba work, does what ``om.use()`` does there (sets
the variant and registers the project's plugins) and sets Dr.Jit's thread count to the CPUs
Ray assigned to the worker. It is idempotent, so a worker process that Ray reuses for the next
task keeps its variant and its in-memory kernel cache.

``run_tasks(fn, tasks, workers, retries=1, ...)`` runs ``fn(**kwargs)`` for each ``name:
kwargs`` of ``tasks``, at most ``workers`` at a time, with one aggregated tqdm bar (tasks done)
on stderr. A task that fails is run again up to ``retries`` times, except on ``InputError``
(bad input fails again). Each result is handed to ``on_result(name, value)`` as it arrives
(which may write it and return something smaller to keep, a path), so a later failure loses
nothing; an ``InputError`` there fails that task only. Returns ``(results, failures)``:
``{name: value or on_result's return}`` and ``{name: Failure}``, a ``Failure`` being the
one-line reason (a ``str``) with ``bad_input`` true for an ``InputError``. One failed task
never stops the others. Ctrl-C cancels the tasks in flight.
"""
import contextlib
import logging
import os
import socket
import sys
import tempfile

from optical_models.errors import InputError

PROBE_SECONDS = 3.0        # connection probe of a cluster address before ray.init
_worker_state = {}         # this process's (variant, threads) once worker_setup ran


@contextlib.contextmanager
def _quiet_stderr():
    """Send file descriptor 2 to a temporary file (Ray's C++ logging writes there directly)."""
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as sink:
        os.dup2(sink.fileno(), 2)
        try:
            yield
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)


def _probe(address):
    """Refuse, in one line, an address in the wrong form or where nothing answers."""
    if address == "auto":
        return
    hostport = address.split("://", 1)[1] if address.startswith("ray://") else address
    host, sep, port = hostport.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise InputError("--address %s: expected HOST:PORT, ray://HOST:PORT or auto" % address)
    try:
        socket.create_connection((host, int(port)), timeout=PROBE_SECONDS).close()
    except OSError as e:
        raise InputError("--address %s: no Ray cluster answers there (%s); start one with 'ray start --head' "
                         "or leave --address out for a local Ray" % (address, e.strerror or type(e).__name__)
                         ) from None


def start(address=None, object_store_mb=256):
    """Start a private local Ray, or join the cluster at ``address``; nothing if Ray already runs."""
    import ray
    if address:
        _probe(address)   # also when Ray runs already: a bad address is refused all the same
    if ray.is_initialized():
        return
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    options = dict(log_to_driver=False, logging_level=logging.ERROR, include_dashboard=False)
    if not address:
        options.update(num_cpus=len(os.sched_getaffinity(0)), object_store_memory=object_store_mb * 2 ** 20)
    try:
        with _quiet_stderr():
            ray.init(address=address or "local", **options)
    except (ConnectionError, ValueError) as e:
        raise InputError("--address %s: %s" % (address, " ".join(str(e).split()))) from None


def shutdown():
    """Stop (or leave) Ray."""
    import ray
    if ray.is_initialized():
        ray.shutdown()


def cpus():
    """CPUs of the whole cluster (Ray must have started)."""
    import ray
    return max(1.0, float(ray.cluster_resources().get("CPU", 1)))


def worker_options(workers):
    """Ray options (``num_cpus``) of one of ``workers`` workers sharing the cluster's CPUs, at most
    the CPUs of its largest node (a larger share could never be scheduled)."""
    import ray
    largest = max([n["Resources"].get("CPU", 0) for n in ray.nodes() if n.get("Alive")] or [1])
    share = min(cpus() / max(1, int(workers)), max(1.0, largest))
    return {"num_cpus": float(int(share)) if share >= 1 else share}


def worker_setup(variant=None, threads=None):
    """In a worker process: set the variant, register the plugins, fit Dr.Jit's threads. Returns threads.

    ``threads`` defaults to the CPUs Ray assigned to this worker (at least one).
    """
    import drjit as dr
    from optical_models.variant import use
    if threads is None:
        import ray
        assigned = ray.get_runtime_context().get_assigned_resources().get("CPU", 1)
        threads = max(1, int(assigned))
    variant = use(variant)
    if _worker_state.get("threads") != threads:
        dr.set_thread_count(int(threads))
    _worker_state.update(variant=variant, threads=threads)
    return threads


def _run_one(fn, variant, kwargs):
    worker_setup(variant)
    return fn(**kwargs)


class Failure(str):
    """Why a task failed, in one line; ``bad_input`` is true when it raised ``InputError``."""

    def __new__(cls, e):
        cause = getattr(e, "cause", None) or e   # the task's own exception, not Ray's wrapper
        text = " ".join(str(cause).split()) or type(cause).__name__
        bad_input = isinstance(cause, InputError)
        self = super().__new__(cls, text if bad_input else "%s: %s" % (type(cause).__name__, text[:300]))
        self.bad_input = bad_input
        return self


def run_tasks(fn, tasks, workers=1, retries=1, variant=None, desc="tasks", progress=True, on_result=None):
    """Run ``fn(**kwargs)`` for each ``name: kwargs`` of ``tasks`` on Ray; returns (results, failures)."""
    import ray
    from tqdm import tqdm
    start()
    remote = ray.remote(max_retries=0, **worker_options(workers))(_run_one)
    queue, running = list(tasks.items()), {}
    tries = {name: 0 for name in tasks}
    results, failures = {}, {}
    bar = tqdm(total=len(queue), desc=desc, unit="task", leave=False, disable=not progress, file=sys.stderr)
    try:
        while queue or running:
            while queue and len(running) < max(1, int(workers)):
                name, kwargs = queue.pop(0)
                tries[name] += 1
                running[remote.remote(fn, variant, kwargs)] = (name, kwargs)
            [ref], _ = ray.wait(list(running), num_returns=1)
            name, kwargs = running.pop(ref)
            try:
                value = ray.get(ref)
            except Exception as e:
                cause = getattr(e, "cause", None) or e
                if tries[name] <= retries and not isinstance(cause, InputError):
                    queue.append((name, kwargs))
                    continue
                failures[name] = Failure(e)
            else:
                try:
                    results[name] = value if on_result is None else on_result(name, value)
                except InputError as e:   # e.g. its file cannot be written: that task failed, not the run
                    failures[name] = Failure(e)
            bar.update(1)
    except BaseException:
        for ref in running:
            ray.cancel(ref, force=True)
        raise
    finally:
        bar.close()
    return results, failures
