"""Running a batch's tiles: in this process, on a Dask cluster, or both while the cluster starts.

* :class:`ClusterStart` opens the cluster in a background thread while the client plans: a
  ``LocalCluster`` (scheduler and workers on 127.0.0.1 only, no dashboard unless asked) or a running
  scheduler (refused after ``connect_timeout`` seconds without an answer), then warms every worker up
  (imports, model load, the kernels' first call: :func:`~geonav.pipeline.batch_tiles.warm_up`) before
  its first tile.
* :class:`InProcess` runs tiles on the client's own engine (all cores, two tiles in flight so that one
  tile's writing overlaps the next one's CNN): small runs need no cluster at all, and a run on a
  ``LocalCluster`` starts its first tiles here while the workers import torch.
* :class:`Dispatcher` hands tiles out in the plan's order (rows of neighbouring tiles), keeping each
  worker to a run of neighbours (its GDAL cache may still hold the blocks its halo needs) and at most
  one tile waiting per worker thread, so that little is lost when a worker dies; it records which
  worker was lost while it held which tile (Dask reruns such a tile elsewhere), turns a tile that
  killed every worker it was given to into a failed tile, and stops with :class:`SchedulerLost` when
  the scheduler goes away.

The only module besides :mod:`geonav.pipeline.batch` that imports dask.
"""
from __future__ import annotations

import collections
import logging
import os
import queue
import threading
import time
from concurrent.futures import ThreadPoolExecutor

from geonav.errors import GeonavError, InputError
from geonav.pipeline.batch_tiles import TileJob, classify_tile, cost_tile, warm_up

log = logging.getLogger(__name__)

__all__ = ["ClusterStart", "InProcess", "Dispatcher", "SchedulerLost", "ClusterError"]


class ClusterError(GeonavError, RuntimeError):
    """The Dask cluster cannot be used (it does not answer, or it was lost mid-run)."""


class SchedulerLost(ClusterError):
    """The scheduler went away while tiles were running (the run stops; a rerun resumes)."""


class ClusterStart:
    """A Dask client on a new LocalCluster or a running scheduler, opened in a background thread.

    Parameters
    ----------
    scheduler : str or None
        ``tcp://`` / ``tls://`` address of a running scheduler; None starts a LocalCluster.
    tls : (ca, cert, key) or None
    workers, threads, torch_threads : int
        LocalCluster size, and torch threads per task.
    dashboard : bool
    connect_timeout : float
        Seconds a scheduler has to answer.
    warm_job : TileJob or None
        Every worker builds its engine for this job before its first tile (None: no warm-up).
    """

    def __init__(self, scheduler: str | None, tls, workers: int, threads: int, torch_threads: int, dashboard: bool,
                 connect_timeout: float, warm_job: TileJob | None) -> None:
        self.args = (scheduler, tls, workers, threads, torch_threads, dashboard)
        self.scheduler = scheduler
        self.connect_timeout = float(connect_timeout)
        self.warm_job = warm_job
        self.client = None
        self.cluster = None
        self.desc = ("", 0, 0)
        self.error: BaseException | None = None
        self.connected = threading.Event()
        self.ready = threading.Event()  # connected and every worker warm (or the warm-up gave up)
        self.warm_seconds: list[float] = []
        self._closing = False
        self._thread = threading.Thread(target=self._run, name="lrnav-cluster", daemon=True)

    def start(self) -> "ClusterStart":
        # distributed logs its start-up (scheduler address, workers registered) at INFO: not for the user
        # (the run prints the cluster in its summary); LocalCluster's silence_logs does not cover a
        # cluster started in a thread. Restored by close(); -vv (DEBUG) shows it all.
        # (importing distributed applies its own logging configuration first: import it, then quieten it)
        import distributed  # noqa: F401
        self._dask_log = logging.getLogger("distributed")
        self._dask_level = self._dask_log.level
        if not log.isEnabledFor(logging.DEBUG):
            self._dask_log.setLevel(logging.ERROR)
        self._thread.start()
        return self

    def _run(self) -> None:
        try:
            self.client, self.desc, self.cluster = _open(*self.args, connect_timeout=self.connect_timeout)
        except BaseException as exc:  # noqa: BLE001 - handed to the main thread
            self.error = exc
            self.connected.set()
            self.ready.set()
            return
        self.connected.set()
        try:
            if self.warm_job is not None and not self._closing:
                self._warm()
        except Exception as exc:  # noqa: BLE001 - a warm-up that fails is only a lost head start
            log.debug("worker warm-up failed: %s", exc)
        finally:
            self.ready.set()

    def _warm(self) -> None:
        from distributed import wait
        info = self.client.scheduler_info()
        futs = [self.client.submit(warm_up, self.warm_job, key=f"lrnav-warm-{i}-{os.getpid()}-{time.monotonic_ns()}",
                                   workers=[w], allow_other_workers=False, pure=False)
                for i, w in enumerate(info.get("workers", {}))]
        if not futs:
            return
        wait(futs, timeout=max(60.0, self.connect_timeout))
        for f in futs:
            if f.status == "finished":
                self.warm_seconds.append(f.result()["seconds"])
            else:
                f.cancel()

    def wait_connected(self) -> tuple:
        """Block until the cluster is up; raise what opening it raised."""
        self.connected.wait()
        if self.error is not None:
            raise self.error
        return self.desc

    def close(self) -> None:
        self._closing = True
        if self._thread.is_alive():
            self._thread.join(timeout=max(5.0, self.connect_timeout + 5))
        # closing a client whose scheduler is gone cancels its reconnection loop, which distributed logs
        # as an ERROR with a traceback; the run reports the loss itself, in one line
        quiet = [logging.getLogger(n) for n in ("distributed", "distributed.client", "distributed.core")]
        levels = [q.level for q in quiet]
        if not log.isEnabledFor(logging.DEBUG):
            for q in quiet:
                q.setLevel(logging.CRITICAL)
        try:
            try:
                if self.client is not None:
                    self.client.close(timeout=10)
            except BaseException:  # noqa: BLE001 - a lost scheduler cannot be closed politely
                pass
            try:
                if self.cluster is not None:
                    self.cluster.close(timeout=10)
            except BaseException:  # noqa: BLE001
                pass
        finally:
            for q, lv in zip(quiet, levels):
                q.setLevel(lv)
            if getattr(self, "_dask_log", None) is not None:
                self._dask_log.setLevel(self._dask_level)


def _open(scheduler, tls, w, t, tt, dashboard, *, connect_timeout: float):
    """``(client, (address, workers, threads), LocalCluster or None)``."""
    from distributed import Client, LocalCluster
    if scheduler:
        if not scheduler.startswith(("tcp://", "tls://")):
            raise InputError(f"`scheduler` {scheduler!r} is not a Dask address; use tcp://HOST:PORT or "
                             f"tls://HOST:PORT", param="scheduler")
        security = None
        if scheduler.startswith("tls://"):
            if not tls:
                raise InputError(f"scheduler {scheduler} uses TLS; give `tls` (CA file, certificate, key)", param="tls")
            from distributed.security import Security
            for f in tls:
                if not os.path.isfile(f):
                    raise InputError(f"TLS file {f}: no such file; check the path", param="tls")
            security = Security(tls_ca_file=tls[0], tls_client_cert=tls[1], tls_client_key=tls[2],
                                require_encryption=True)
        import dask
        try:
            with dask.config.set({"distributed.comm.timeouts.connect": f"{connect_timeout}s"}):
                client = Client(scheduler, security=security, timeout=f"{connect_timeout}s")
        except (OSError, TimeoutError) as exc:
            first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise ClusterError(f"the Dask scheduler {scheduler} did not answer within {connect_timeout:g} s "
                               f"(`connect_timeout`; {first}); start it with 'dask scheduler', check the address "
                               f"(and the TLS files for tls://), or allow it longer", param="connect_timeout") from None
        info = client.scheduler_info()
        if not info.get("workers"):
            try:
                client.wait_for_workers(1, timeout=max(60.0, connect_timeout))
            except TimeoutError:
                client.close()
                raise ClusterError(f"the Dask scheduler {scheduler} has no worker; start one with "
                                   f"'dask worker {scheduler}' (one thread per worker)") from None
            info = client.scheduler_info()
        ws = info.get("workers", {}).values()
        return client, (scheduler, len(ws), sum(x.get("nthreads", 1) for x in ws)), None
    env = {k: str(tt) for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS")}
    cluster = LocalCluster(n_workers=w, threads_per_worker=t, processes=True, host="127.0.0.1",
                           dashboard_address="127.0.0.1:8787" if dashboard else None,
                           # no dashboard: Dask's small HTTP routes (health) on a free 127.0.0.1 port
                           scheduler_kwargs=None if dashboard else {"dashboard": False,
                                                                     "dashboard_address": "127.0.0.1:0"},
                           # the workers' own log lines (a heartbeat that fails while the cluster closes on a
                           # busy machine logs a traceback) are not for the user: a tile's error comes back
                           # with its result, a dead worker is counted; -vv shows them
                           silence_logs=logging.DEBUG if log.isEnabledFor(logging.DEBUG) else logging.CRITICAL,
                           env=env)
    try:
        client = Client(cluster)
    except BaseException:
        cluster.close()
        raise
    return client, (cluster.scheduler_address, w, w * t), cluster


class InProcess:
    """Tiles run on the client's own engine, ``slots`` at a time (their compute tiles share its threads)."""

    def __init__(self, slots: int = 2) -> None:
        self.slots = slots
        self.pool = ThreadPoolExecutor(slots, "lrnav-tile")
        self.inflight = 0

    def submit(self, name: str, action: str, job: TileJob, done) -> None:
        fn = classify_tile if action == "classify" else cost_tile
        fut = self.pool.submit(fn, job)
        self.inflight += 1
        fut.add_done_callback(lambda f: done(("local", name, f)))

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


class Dispatcher:
    """Hands tiles to the in-process runner and/or the cluster and yields their results as they finish.

    Parameters
    ----------
    jobs : dict name -> (action, TileJob)
    order : list of str
        The names in the order to run them (neighbours after each other).
    local : InProcess or None
        Runs tiles until the cluster is ready (or all of them, without a cluster).
    cluster : ClusterStart or None
    """

    def __init__(self, jobs: dict, order: list[str], *, local: InProcess | None, cluster: ClusterStart | None) -> None:
        self.jobs = jobs
        self.pending = collections.deque(order)
        self.local = local
        self.cluster = cluster
        self.q: queue.Queue = queue.Queue()
        self.dask_inflight: dict[str, str] = {}   # key -> name
        self.where: dict[str, str] = {}            # name -> worker it was given to
        self.lost: dict[str, list[str]] = {}       # name -> workers lost while they held it
        self.ran_local = 0
        self.ran_cluster = 0
        self._runs: dict[str, collections.deque] = {}  # worker -> its run of neighbouring tiles
        self._info_t = 0.0
        self._workers: dict[str, int] = {}
        self._subscribed = False
        self._keys: dict[str, str] = {}
        self._stopped = False

    # --- cluster side --------------------------------------------------------------------------
    def _on_event(self, event) -> None:
        _, msg = event if isinstance(event, tuple) and len(event) == 2 else (None, event)
        if not isinstance(msg, dict) or msg.get("action") != "remove-worker":
            return
        worker = msg.get("worker", "?")
        for key in msg.get("processing-tasks", ()) or ():
            name = self._keys.get(str(key))
            if name is not None:
                self.lost.setdefault(name, []).append(str(worker))
        self._info_t = 0.0  # refresh the worker list

    def _refresh_workers(self, client) -> None:
        now = time.monotonic()
        if now - self._info_t < 2.0 and self._workers:
            return
        self._info_t = now
        try:
            info = client.scheduler_info()
        except Exception:  # noqa: BLE001 - a lost scheduler shows up in the client's status
            return
        self._workers = {w: max(1, int(v.get("nthreads", 1))) for w, v in info.get("workers", {}).items()}
        for w in self._workers:
            self._runs.setdefault(w, collections.deque())
        for w in [w for w in self._runs if w not in self._workers]:  # a lost worker's run goes back to the pool
            self.pending.extendleft(reversed(self._runs.pop(w)))

    def _split_runs(self) -> None:
        """Cut the pending tiles into one run of neighbours per worker (contiguous in the plan's order)."""
        ws = list(self._workers)
        if not ws:
            return
        todo = list(self.pending)
        self.pending.clear()
        total = sum(self._workers.values())
        k = 0
        for w in ws:
            n = round(len(todo) * self._workers[w] / total) if w != ws[-1] else len(todo) - k
            self._runs[w].extend(todo[k:k + n])
            k += n

    def _next_for(self, worker: str) -> str | None:
        run = self._runs.get(worker)
        if run:
            return run.popleft()
        if self.pending:
            return self.pending.popleft()
        donor = max(self._runs.values(), key=len, default=None)  # steal from the far end of the longest run
        if donor:
            return donor.pop()
        return None

    def _fill_cluster(self) -> None:
        client = self.cluster.client
        self._refresh_workers(client)
        if not self._subscribed:
            try:
                client.subscribe_topic("all", self._on_event)
            except Exception:  # noqa: BLE001 - without it, worker losses are not named in the manifest
                pass
            self._subscribed = True
            self._split_runs()
        busy: dict[str, int] = collections.Counter(self.where[n] for n in self.dask_inflight.values())
        for w, nthreads in self._workers.items():
            while busy[w] < nthreads + 1:
                name = self._next_for(w)
                if name is None:
                    return
                action, job = self.jobs[name]
                fn = classify_tile if action == "classify" else cost_tile
                key = f"lrnav-{action}-{name}-{os.getpid()}-{time.monotonic_ns()}"
                fut = client.submit(fn, job, key=key, workers=[w], allow_other_workers=True, pure=False)
                self._keys[key] = name
                self.dask_inflight[key] = name
                self.where[name] = w
                busy[w] += 1
                fut.add_done_callback(lambda f: self.q.put(("dask", self._keys.get(f.key), f)))

    def _remaining(self) -> int:
        return len(self.pending) + sum(len(r) for r in self._runs.values())

    def stop(self) -> None:
        """Hand out nothing more (tiles already running still finish and are yielded)."""
        self._stopped = True
        self.pending.clear()
        for r in self._runs.values():
            r.clear()

    # --- the loop ------------------------------------------------------------------------------
    def results(self):
        """Yield ``(name, result dict)`` as tiles finish (see the class docstring)."""
        cluster_on = False
        while True:
            c = self.cluster
            if c is not None and not self._stopped and c.ready.is_set() and c.error is None:
                cluster_on = True
                self._fill_cluster()
            use_local = self.local is not None and not self._stopped and (
                c is None or c.error is not None or not c.ready.is_set())
            if c is not None and c.error is not None and not cluster_on and self.local is None:
                raise c.error
            if use_local:
                while self.pending and self.local.inflight < self.local.slots:
                    name = self.pending.popleft()
                    action, job = self.jobs[name]
                    self.local.submit(name, action, job, self.q.put)
            inflight = (self.local.inflight if self.local is not None else 0) + len(self.dask_inflight)
            if inflight == 0 and (self._remaining() == 0 or self._stopped):
                return
            if inflight == 0 and not use_local and not cluster_on:
                c.ready.wait(0.5)  # tiles wait for the cluster, nothing runs here
                continue
            try:
                kind, name, fut = self.q.get(timeout=0.5)
            except queue.Empty:
                if cluster_on:
                    self._check_scheduler()
                continue
            if kind == "local":
                self.local.inflight -= 1
                self.ran_local += 1
                yield name, dict(fut.result(), ran_in_process=True)
                continue
            self.dask_inflight.pop(fut.key, None)
            out = self._dask_result(name, fut)
            if out is None:
                continue
            self.ran_cluster += 1
            yield name, out

    def _dask_result(self, name: str, fut) -> dict | None:
        if fut.status == "cancelled":
            if self._stopped:
                return None
            raise self._lost_error()
        try:
            out = fut.result()
        except Exception as exc:  # noqa: BLE001 - KilledWorker after the retries Dask allows, or a task error
            kind = type(exc).__name__
            if kind == "KilledWorker":
                lost = self.lost.get(name, [])
                out = {"status": "failed", "error_kind": "killed",
                       "error": f"the worker died each time it was given this tile ({len(lost) or 'several'} worker(s) "
                                f"lost: {', '.join(lost[-3:]) or 'see the scheduler log'}); a worker running out of "
                                f"memory, or a crash reading this file, are the usual causes; give the workers more "
                                f"memory or check the file, then rerun with `retry_failed`"}
            elif "cancel" in kind.lower():
                if self._stopped:
                    return None
                raise self._lost_error() from None
            else:
                text = str(exc).splitlines()[0] if str(exc) else ""
                out = {"status": "failed", "error_kind": "input", "error": f"{kind}: {text}"}
        if self.lost.get(name):
            out = dict(out, lost_workers=list(self.lost[name]))
        return out

    def _check_scheduler(self) -> None:
        client = self.cluster.client
        if client is not None and client.status not in ("running", "connecting", "newly-created"):
            raise self._lost_error()

    def _lost_error(self) -> SchedulerLost:
        addr = self.cluster.desc[0] if self.cluster is not None else "?"
        return SchedulerLost(f"lost the Dask scheduler {addr} while tiles were running; the tiles finished so far "
                             f"are kept and recorded in the manifest; restart the scheduler and its workers, then "
                             f"rerun the same command: it resumes where this run stopped")
