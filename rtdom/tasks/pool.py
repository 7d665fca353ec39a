"""The worker pool of the offline experiments: independent jobs, results in job order.

``rtdom eval control`` (episodes), ``rtdom train forest`` (DAgger's rollout episodes) and
``rtdom eval forest`` (held-out problems) each split their work into independent jobs, a
function of a picklable job object alone. :class:`WorkerPool` runs them

- in this process (``workers = 1``): no pickling, no start-up; what tests and small runs use;
- in ``workers`` local processes (``workers > 1``), *spawned* rather than forked: a fresh
  interpreter each, because MuJoCo's renderer and OpenCV are not fork-safe once used; the
  processes live as long as the pool, so a job function may keep a per-process cache
  (DAgger keeps its MuJoCo world there, built once per process instead of once per job);
- on an existing Ray cluster (``ray_address``: ``"auto"``, ``"local"`` to start one on this
  machine, or ``host:port``). Ray is an optional extra (``pip install 'rtdom[ray]'``); it is
  imported only here and only when asked for.

:meth:`WorkerPool.map` yields the results in the order of the jobs, whatever order the
workers finish them in, so the same jobs give the same results — hence the same tables and
model files — in one process, in a local pool or on Ray (DESIGN.md, "Beyond one machine").

Runs in the experiment's main thread; the jobs run wherever the backend puts them.
"""

from __future__ import annotations

import importlib.util
import multiprocessing
import multiprocessing.pool
from collections.abc import Callable, Iterable, Iterator
from types import TracebackType
from typing import Any, TypeVar

__all__ = ["WorkerPool", "check_ray", "check_workers"]

J = TypeVar("J")
R = TypeVar("R")


def check_workers(workers: object) -> int:
    """``workers`` as a count of local processes; ``ValueError("workers: …")`` naming the valid
    choices for anything but an integer >= 1."""
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(
            f"workers: must be an integer >= 1 (1: in this process, N > 1: N local worker "
            f"processes; --ray ADDRESS for a Ray cluster), got {workers!r}"
        )
    return workers


def check_ray(ray_address: object) -> str | None:
    """``ray_address`` (None: no Ray) checked before anything starts: a non-empty string, and
    Ray importable; ``ValueError("ray: …")`` saying how to install the optional extra."""
    if ray_address is None:
        return None
    if not isinstance(ray_address, str) or not ray_address:
        raise ValueError(f"ray: an address 'auto', 'local' or host:port (got {ray_address!r})")
    if importlib.util.find_spec("ray") is None:
        raise ValueError(
            "ray: Ray is not installed; it is an optional extra: pip install 'rtdom[ray]'"
        )
    return ray_address


class WorkerPool:
    """An ordered map over independent jobs on one of three backends (module docstring).

    ``workers``: local processes (1: in this process); ignored when ``ray_address`` is given.
    Use as a context manager (``with WorkerPool(2) as pool: ...``) so the local processes
    are ended on exit, also when a job raised. Not thread-safe.
    """

    def __init__(self, workers: int = 1, ray_address: str | None = None) -> None:
        self.workers = check_workers(workers)
        self.ray_address = check_ray(ray_address)
        self._pool: multiprocessing.pool.Pool | None = None
        self._ray: Any = None

    @property
    def backend(self) -> str:
        """``"ray"``, ``"local"`` (worker processes) or ``"inline"`` (this process)."""
        if self.ray_address is not None:
            return "ray"
        return "local" if self.workers > 1 else "inline"

    def __enter__(self) -> WorkerPool:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def close(self) -> None:
        """End the local worker processes (Ray's cluster is not ours to stop)."""
        if self._pool is not None:
            self._pool.terminate()
            self._pool.join()
            self._pool = None

    def map(self, fn: Callable[[J], R], jobs: Iterable[J]) -> Iterator[R]:
        """``fn(job)`` for every job, yielded in job order as they complete. ``fn`` must be a
        module-level function and the jobs picklable (they cross process boundaries)."""
        items = list(jobs)
        if self.ray_address is not None:
            yield from self._map_ray(fn, items)
        elif self.workers <= 1:
            yield from map(fn, items)
        else:
            if self._pool is None:
                self._pool = multiprocessing.get_context("spawn").Pool(self.workers)
            yield from self._pool.imap(fn, items, chunksize=1)  # ordered

    def _map_ray(self, fn: Callable[[J], R], items: list[J]) -> Iterator[R]:
        if self._ray is None:
            import ray  # type: ignore[import-not-found]  # importable: check_ray

            address = None if self.ray_address == "local" else self.ray_address
            ray.init(address=address, ignore_reinit_error=True)
            self._ray = ray
        remote = self._ray.remote(fn)
        refs = [remote.remote(job) for job in items]
        for ref in refs:  # in job order, whatever order the cluster finishes them in
            yield self._ray.get(ref)
