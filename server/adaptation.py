"""Adaptation off the serving process, so that `act` keeps its deadline while robots adapt.

On a 2-core computer an adaptation run in the server's own process competes with the Zenoh handlers for the
interpreter lock and for the cores: `act` replies came late while one ran. Here each adaptation runs in a worker
process (spawned once, at a lower scheduling priority, `--adapt-threads` torch threads: one by default), which
loads the bundle from its directory once and receives the validated demonstrations and settings; it returns the
adapted weights as safetensors bytes and the report as plain data (between our own processes on this machine;
nothing from outside is unpickled). The server builds the acting policy from them and installs it on its own
thread, so an install never waits behind another robot's adaptation.
"""

from __future__ import annotations

import asyncio
import contextlib
import multiprocessing as mp
import os
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from dmil_deploy.algo.dmil import LevelParams
from dmil_deploy.data.demos import Demo
from dmil_deploy.deploy.bundle import Bundle, load_bundle
from dmil_deploy.deploy.runtime import AdaptationReport, AdaptedPolicy, AdaptSettings, adapt

WORKER_NICENESS = 10  # below the server's serving threads
_BUNDLES: dict[tuple[str, str], Bundle] = {}  # a worker's loaded bundles, by (path, the server's name for it)


def _init_worker(server_pid: int, threads: int) -> None:
    threading.Thread(target=_exit_with_parent, args=(server_pid,), daemon=True).start()
    os.environ["OMP_NUM_THREADS"] = str(threads)
    import torch

    torch.set_num_threads(threads)
    with contextlib.suppress(OSError):  # not permitted here: adapt at the same priority
        os.nice(WORKER_NICENESS)


def _exit_with_parent(parent: int) -> None:
    """A worker outlives no server: killed (kill -9) or gone, its worker exits within a second."""
    while os.getppid() == parent:
        time.sleep(1.0)
    os._exit(0)


def _adapt_in_worker(path: str, name: str, demos: list[tuple[Any, Any]], settings: dict) -> tuple[bytes, dict]:
    from safetensors.torch import save

    bundle = _BUNDLES.get((path, name))
    if bundle is None:
        bundle = _BUNDLES[(path, name)] = load_bundle(path)
        bundle.spec["name"] = name
    policy = adapt(bundle, [Demo(o, a) for o, a in demos], AdaptSettings(**settings), backend="numpy")
    return save(policy.params.flat()), policy.report.to_dict()


def _ping() -> int:
    return os.getpid()


class AdaptationPool:
    """Worker processes for adaptations (`workers` at a time; the others wait their turn), `threads` torch threads
    each (the server's --adapt-threads)."""

    def __init__(self, workers: int = 1, threads: int = 1) -> None:
        self.workers, self.threads = max(1, workers), max(1, threads)
        self.pool = self._start()

    def _start(self) -> ProcessPoolExecutor:
        context = mp.get_context("spawn")
        pool = ProcessPoolExecutor(
            self.workers, mp_context=context, initializer=_init_worker, initargs=(os.getpid(), self.threads)
        )
        pool.submit(_ping)  # start the worker now (importing torch takes seconds), not at the first /adapt
        return pool

    async def adapt(self, bundle: Bundle, demos: list[Demo], settings: AdaptSettings, backend: str) -> AdaptedPolicy:
        """`runtime.adapt` in a worker; the InputError it raises (bad input, divergence) comes back as it is."""
        from safetensors.torch import load

        if bundle.path is None:
            raise ValueError("a bundle served by the server has a directory")
        loop = asyncio.get_running_loop()
        plain = [(d.observations, d.actions) for d in demos]
        try:
            raw, report = await loop.run_in_executor(
                self.pool, _adapt_in_worker, str(bundle.path), bundle.name, plain, vars(settings)
            )
        except BrokenProcessPool:  # a worker died (killed, out of memory): the next adaptation gets a new one
            self.pool = self._start()
            raise
        params = LevelParams.from_flat(load(raw))
        return await loop.run_in_executor(None, AdaptedPolicy, bundle, params, AdaptationReport(**report), backend)

    def close(self) -> None:
        processes = list(getattr(self.pool, "_processes", {}).values())  # an adaptation under way is abandoned
        for process in processes:
            process.terminate()
        self.pool.shutdown(wait=True, cancel_futures=True)  # joins them, and frees the pool's queues
