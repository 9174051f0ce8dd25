"""Running the long stages on Ray: a local Ray with N workers (`--workers N`) or an existing
cluster (`--ray-address ADDR`), with the same outputs as the in-process path.

One pattern serves generation, map building and localization: a pool of actors, each built once
with what its work needs (a Mitsuba scene, a feature extractor, a map and its compiled kernels;
large inputs travel through Ray's object store, one copy per machine), and a list of work items
dispatched to whichever actor is free. Results come back to the driver, which alone writes files
(so the bytes do not depend on the worker count) and counts finished items on one progress bar.
Actors use the driver's torch thread count (not Ray's one thread an actor): torch's CPU kernels
round differently with another count, and the outputs would no longer be bit-identical.
An actor that dies is restarted by Ray and its unfinished item retried (`max_restarts`,
`max_task_retries`); the run finishes with the same output.

`workers <= 1` and no address = the in-process path: Ray is never started.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from dinloc_jax.jax_setup import enable_compilation_cache

MAX_RESTARTS = 3


def wanted(workers: int, address: str | None) -> bool:
    """True when the caller asked for Ray (more than one worker, or a cluster address)."""
    if workers < 1:
        raise ValueError(f"--workers {workers}: need at least 1")
    return workers > 1 or bool(address)


@contextlib.contextmanager
def ray_session(workers: int, address: str | None = None):
    """ray.init for `workers` local CPUs (or joining `address`); shut down on exit if started here."""
    import ray

    started = False
    if not ray.is_initialized():
        # OpenMP threads that sleep rather than spin while waiting: several workers on few cores
        env = {"OMP_WAIT_POLICY": "PASSIVE"}
        if os.environ.get("DINLOC_TEST_CRASH_ONCE"):
            env["DINLOC_TEST_CRASH_ONCE"] = os.environ["DINLOC_TEST_CRASH_ONCE"]
        kw = {"runtime_env": {"env_vars": env}}
        if address:
            ray.init(address=address, log_to_driver=False, **kw)
        else:
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False, configure_logging=False, **kw)
        started = True
    try:
        yield ray
    finally:
        if started:
            ray.shutdown()


def ship_code_by_value(*functions) -> None:
    """Pickles the modules that define `functions` by value when they are sent to Ray workers: a
    scorer written in a script, a notebook or a test module is not importable on a worker (Ray
    pickles functions by module name), so its code travels with it. The library's own modules and
    installed packages stay by reference."""
    import sys

    from ray import cloudpickle

    for fn in functions:
        name = getattr(fn, "__module__", None)
        module = sys.modules.get(name or "")
        if module is None or name == "__main__" or name.split(".")[0] == "dinloc_jax":
            continue
        if "site-packages" in str(getattr(module, "__file__", "")):
            continue                   # an installed package: the workers import it themselves
        cloudpickle.register_pickle_by_value(module)


def _maybe_crash_once(where: str) -> None:
    """Test hook: with DINLOC_TEST_CRASH_ONCE=<marker file>, the first work item anywhere kills its
    worker process (as a machine failure would); the marker records that it happened."""
    marker = os.environ.get("DINLOC_TEST_CRASH_ONCE")
    if marker:
        try:
            fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            return
        os.write(fd, where.encode())
        os.close(fd)
        os._exit(1)


class _Worker:
    """A Ray actor: `setup(*args)` builds its state once; `run(item)` calls `work(state, item)`."""

    def __init__(self, setup: Callable, work: Callable, torch_threads: int, *args):
        import torch


        enable_compilation_cache()          # compiled kernels shared with the driver's runs, across workers
        torch.set_num_threads(torch_threads)   # the driver's count, not Ray's 1 (see the module docstring)
        self.state = setup(*args)
        self.work = work

    def run(self, index: int, item: Any) -> Any:
        _maybe_crash_once(f"item {index}")
        return self.work(self.state, item)


def run_pool(setup: Callable, args: tuple, work: Callable, items: Sequence, *, workers: int,
             address: str | None = None, desc: str = "work", unit: str = "item", progress: bool = True,
             weights: Sequence[int] | None = None) -> Iterator[tuple[int, Any]]:
    """Yields (index, work(state, items[index])) as items finish, from `workers` actors each with
    state = setup(*args) (args put in the object store once). `weights` (per item, e.g. images in a
    chunk) advance the progress bar. Needs an active `ray_session`."""
    import ray
    import torch
    from tqdm import tqdm

    if not items:
        return
    refs = tuple(ray.put(a) for a in args)
    actor_cls = ray.remote(num_cpus=1, max_restarts=MAX_RESTARTS, max_task_retries=MAX_RESTARTS)(_Worker)
    n = max(1, min(workers, len(items)))
    actors = [actor_cls.remote(setup, work, torch.get_num_threads(), *refs)     # top-level refs: resolved by Ray
              for _ in range(n)]
    weights = list(weights) if weights is not None else [1] * len(items)
    bar = tqdm(total=sum(weights), desc=f"{desc} ({n} workers)", unit=unit, disable=not progress)
    pending: dict = {}                      # ref -> (item index, actor)
    nxt = 0

    def submit(actor) -> None:
        nonlocal nxt
        if nxt < len(items):
            pending[actor.run.remote(nxt, items[nxt])] = (nxt, actor)
            nxt += 1

    try:
        for a in actors:                    # two items in flight per actor keeps them busy
            submit(a)
            submit(a)
        while pending:
            (ref,), _ = ray.wait(list(pending), num_returns=1)
            index, a = pending.pop(ref)
            result = ray.get(ref)
            bar.update(weights[index])
            submit(a)
            yield index, result
    finally:
        bar.close()
        for a in actors:
            ray.kill(a)


def run_ordered(setup: Callable, args: tuple, work: Callable, items: Sequence, **kw) -> list:
    """`run_pool`'s results in the order of `items`."""
    out: list = [None] * len(items)
    for i, r in run_pool(setup, args, work, items, **kw):
        out[i] = r
    return out
