"""Where independent work runs: one function mapped over work items, in this process, in spawned
processes on this machine, or as Ray tasks, with the same results on every engine.

Every kind of run uses it: Figure 4's shards (:mod:`cst_torchrl.experiments.figure4`), the agents of
``cst-torchrl train`` (:func:`cst_torchrl.experiments.train.train_agents`), and the trajectories of
``ChangepointDetector.segment(..., engine=...)``, behind ``cst-torchrl segment`` and
:meth:`cst_torchrl.transform.CSTTransform.segment_batch`.

* :class:`EngineConfig` is the one home of the settings ``engine`` (:class:`Engine`: ``local``,
  spawned processes, ``workers`` of them; ``ray``, Ray tasks of one CPU each on a local instance of
  ``workers`` CPUs, or on the cluster at ``ray_address``, whose workers need the package), and the
  experiment configs extend it (``engine=ray workers=4`` on their command lines).
* :func:`imap` maps a picklable, module-level function over the items (``None`` as the engine: in
  this process) and yields ``(index, result)`` as each item finishes; :func:`map_list` returns the
  results in item order. A result depends only on its item, so it is the same on every engine.
* Items and results travel as plain pickles (``pickle``, protocol 5) on every engine, not through
  ``multiprocessing``'s torch reductions (shared-memory file descriptors, one per tensor). An item
  is read and pickled only when it is sent, with two a worker (a Ray CPU) in flight.
* Each worker computes on one thread (``torch.set_num_threads(1)``): the workers share the cores.
* Ctrl-C. The terminal's Ctrl-C reaches every local worker; one sent to this process alone is
  passed on to them, and Ray tasks are cancelled (a running task gets ``KeyboardInterrupt``). A
  local worker raises ``KeyboardInterrupt`` once, in the item it runs (a later copy of the signal,
  or one while it waits, is only noted), and starts no item after it. Then :func:`imap` waits for
  every item's own outcome and raises :class:`Interrupted` with them: a function that turns the
  interruption into a result (the training loop writes its checkpoint) has it there.
* ``keep=True`` keeps the workers (a local pool, or the Ray instance this module started) for the
  next call with the same engine, as a replay buffer's writes want; :func:`shutdown` releases them
  (and exit does).
"""

from __future__ import annotations

import atexit
import importlib.util
import os
import pickle
import signal
from dataclasses import dataclass
from enum import Enum
from typing import Any, Callable, Iterator, Optional, Sequence

__all__ = ["Engine", "EngineConfig", "Interrupted", "check_engine", "imap", "map_list", "shutdown", "kept_workers"]


class Engine(str, Enum):
    """Where independent runs execute: ``local``, spawned processes on this machine (``workers`` of
    them); ``ray``, Ray tasks on a local instance (``workers`` CPUs) or the cluster at ``ray_address``
    (the ``[ray]`` extra)."""

    local = "local"
    ray = "ray"


@dataclass
class EngineConfig:
    """The engine's settings, the one definition the experiment configs extend: ``engine``,
    ``workers`` (local processes, or a local Ray instance's CPUs), ``ray_address`` (a Ray cluster,
    e.g. ``ray://HOST:10001``; ``None``: a local instance)."""

    engine: Engine = Engine.local
    workers: int = 2
    ray_address: Optional[str] = None


class Interrupted(KeyboardInterrupt):
    """Ctrl-C during :func:`imap`, raised once every worker has stopped: ``outcomes[i]`` is item
    ``i``'s result, or the exception that ended it (``KeyboardInterrupt`` for an item stopped or
    never started), for every item :func:`imap` had not yielded yet."""

    def __init__(self, outcomes: dict[int, Any]):
        super().__init__()
        self.outcomes = outcomes


def check_engine(engine: EngineConfig) -> None:
    """Refuse settings that cannot run, in one line, before any work."""
    if engine.workers < 1:
        raise ValueError(f"workers={engine.workers}: give at least 1")
    if Engine(engine.engine) is Engine.ray and importlib.util.find_spec("ray") is None:
        raise ValueError("engine=ray needs the ray package (pip install -e '.[ray]')")


def map_list(fn: Callable, items: Sequence, engine: EngineConfig | None = None, *, keep: bool = False) -> list:
    """``[fn(item) for item in items]`` on ``engine`` (:func:`imap`), in item order; its
    :class:`Interrupted` holds the outcomes of every item (those finished before the Ctrl-C too)."""
    out, finished = [None] * len(items), {}
    try:
        for i, result in imap(fn, items, engine, keep=keep):
            out[i] = finished[i] = result
    except Interrupted as e:
        e.outcomes = dict(sorted((finished | e.outcomes).items()))
        raise
    return out


def imap(fn: Callable, items: Sequence, engine: EngineConfig | None = None, *,
         keep: bool = False) -> Iterator[tuple[int, Any]]:
    """Yield ``(i, fn(items[i]))`` for every item as it finishes, on ``engine`` (``None``: here, in
    order). ``fn`` must be picklable by reference (a module-level function) and so must the items and
    results; an exception of ``fn`` is raised here. ``keep``: keep the workers for the next call.
    An item is read (``items[i]``) and pickled only when it is sent, in order, with at most two a
    worker in flight: a ``Sequence`` that makes its items on demand holds only those in memory."""
    if engine is None:
        for i in range(len(items)):
            yield i, fn(items[i])
        return
    check_engine(engine)
    if not len(items):
        return

    def payload(i: int) -> bytes:
        return pickle.dumps((fn, items[i]), protocol=5)

    if Engine(engine.engine) is Engine.ray:
        yield from _ray_map(payload, len(items), engine, keep)
    else:
        yield from _local_map(payload, len(items), engine, keep)


# ---------------------------------------------------------------- in a worker
_interrupted = False  # this worker had its Ctrl-C: it starts no further item
_running = False  # ... and is inside an item, where a Ctrl-C stops it (idle, it only notes one)


def _interrupt_once(signum, frame) -> None:
    """A local worker's SIGINT: the first one while it runs an item raises ``KeyboardInterrupt``;
    later ones (the parent's forwarded copy among them), and one while it waits for work (whose
    death would break the pool), are only noted."""
    global _interrupted
    first, _interrupted = not _interrupted, True
    if first and _running:
        raise KeyboardInterrupt


def _init_local_worker() -> None:
    signal.signal(signal.SIGINT, _interrupt_once)
    _one_thread()


def _one_thread() -> None:
    import torch

    torch.set_num_threads(1)


def _run_local(payload: bytes) -> bytes:
    global _running
    if _interrupted:
        raise KeyboardInterrupt
    fn, item = pickle.loads(payload)
    _running = True
    try:
        result = fn(item)
    finally:
        _running = False
    return pickle.dumps(result, protocol=5)


def _run_ray(payload: bytes) -> bytes:
    _one_thread()
    fn, item = pickle.loads(payload)
    return pickle.dumps(fn(item), protocol=5)


# ---------------------------------------------------------------- local processes
_pools: dict[int, Any] = {}  # kept local pools, by worker count


def _local_map(payload: Callable[[int], bytes], n: int, engine: EngineConfig,
               keep: bool) -> Iterator[tuple[int, Any]]:
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    if keep:
        pool = _pools.get(engine.workers)
        if pool is None:
            pool = _pools[engine.workers] = ProcessPoolExecutor(engine.workers, mp_context=mp.get_context("spawn"),
                                                                initializer=_init_local_worker)
    else:
        pool = ProcessPoolExecutor(min(engine.workers, n), mp_context=mp.get_context("spawn"),
                                   initializer=_init_local_worker)
    left: dict = {}  # the futures in flight, not yielded yet, and their items
    sent, clean = 0, False
    try:
        while sent < n or left:
            while sent < n and len(left) < 2 * engine.workers:
                left[pool.submit(_run_local, payload(sent))] = sent
                sent += 1
            done, _ = wait(left, return_when=FIRST_COMPLETED)
            for f in sorted(done, key=left.get):
                result = pickle.loads(f.result())
                yield left.pop(f), result
        clean = True
    except KeyboardInterrupt:
        for p in _processes(pool):  # a Ctrl-C sent to this process alone
            try:
                os.kill(p.pid, signal.SIGINT)
            except ProcessLookupError:
                pass
        outcomes = {i: _outcome(f) for f, i in left.items()} | {i: KeyboardInterrupt() for i in range(sent, n)}
        _drop(pool)
        clean = True
        raise Interrupted(outcomes) from None
    finally:
        if not clean:  # an error, or a consumer that stopped early: the other items are abandoned
            for f in left:
                f.cancel()
            for p in _processes(pool):
                if p.is_alive():
                    p.terminate()
            _drop(pool, wait=False)
        elif not keep:
            pool.shutdown(wait=True)


def _processes(pool) -> list:
    """The worker processes of a ``ProcessPoolExecutor`` (none once it is shut down)."""
    return list((getattr(pool, "_processes", None) or {}).values())


def _outcome(future) -> Any:
    """A future's result after a Ctrl-C, or the exception that ended it."""
    try:
        return pickle.loads(future.result())
    except BaseException as e:  # noqa: BLE001 - KeyboardInterrupt, BrokenProcessPool, the function's own
        return e


def _drop(pool, wait: bool = True) -> None:
    """Shut ``pool`` down and forget it if it was kept (its workers may have had a Ctrl-C)."""
    for k, p in list(_pools.items()):
        if p is pool:
            del _pools[k]
    pool.shutdown(wait=wait, cancel_futures=True)


# ---------------------------------------------------------------- Ray
_ray_started = False  # this module started the Ray instance that is up (keep=True leaves it up)


def _ray_map(payload: Callable[[int], bytes], n: int, engine: EngineConfig, keep: bool) -> Iterator[tuple[int, Any]]:
    global _ray_started
    import ray

    if not ray.is_initialized():
        ray.init(address=engine.ray_address, num_cpus=None if engine.ray_address else engine.workers,
                 include_dashboard=False, log_to_driver=True)
        _ray_started = True
    task = ray.remote(num_cpus=1)(_run_ray)
    cpus = max(1, int(ray.cluster_resources().get("CPU", engine.workers)))
    left: dict = {}  # the tasks in flight, not yielded yet, and their items
    sent, clean = 0, False
    try:
        while sent < n or left:
            while sent < n and len(left) < 2 * cpus:
                left[task.remote(payload(sent))] = sent
                sent += 1
            done, _ = ray.wait(list(left), num_returns=1)
            result = pickle.loads(ray.get(done[0]))
            yield left.pop(done[0]), result
        clean = True
    except KeyboardInterrupt:
        for r in left:
            ray.cancel(r)  # a running task gets KeyboardInterrupt, a queued one never starts
        outcomes = {}
        for r, i in left.items():
            try:
                outcomes[i] = pickle.loads(ray.get(r))
            except BaseException as e:  # noqa: BLE001 - TaskCancelledError, RayTaskError, ...
                outcomes[i] = e
        outcomes |= {i: KeyboardInterrupt() for i in range(sent, n)}
        clean = True
        raise Interrupted(outcomes) from None
    finally:
        if not clean:  # an error, or a consumer that stopped early: the other tasks are abandoned
            for r in left:
                ray.cancel(r, force=True)
        if _ray_started and not keep:
            _ray_shutdown()


def _ray_shutdown() -> None:
    global _ray_started
    import ray

    ray.shutdown()
    _ray_started = False


def kept_workers() -> list[int]:
    """The process ids of the local workers kept by ``keep=True`` (for measurements: their memory)."""
    return [p.pid for pool in _pools.values() for p in _processes(pool)]


def shutdown() -> None:
    """Release the workers kept by ``keep=True``: the local pools, and the Ray instance this module
    started."""
    for pool in list(_pools.values()):
        _drop(pool)
    if _ray_started:
        _ray_shutdown()


atexit.register(shutdown)
