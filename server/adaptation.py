"""Adaptation off the serving process, so that `act` keeps its deadline while robots adapt.

On a 2-core computer an adaptation run in the server's own process competes with the Zenoh handlers for the
interpreter lock and for the cores: `act` replies came late while one ran. Here each adaptation runs in a worker
process (spawned once, at a lower scheduling priority, `--adapt-threads` torch threads: one by default), which
loads the bundle from its directory once and receives the validated demonstrations and settings; it returns the
adapted weights as safetensors bytes and the report as plain data (between our own processes on this machine;
nothing from outside is unpickled). The server builds the one policy that will serve from them, checks its actions
on the demonstrations' states, and installs it on its own thread (so an install never waits behind another robot's
adaptation), writing the weights as the worker returned them. Uploaded files are read in a process of their own
(`readers`, server/reader_pool.py).
"""

from __future__ import annotations

import asyncio
import multiprocessing as mp
import os
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool

from dmil_deploy.algo.dmil import LevelParams
from dmil_deploy.data.demos import Demo
from dmil_deploy.deploy.adaptation import adapt_validated, checked_policy
from dmil_deploy.deploy.adaptation_report import AdaptationReport
from dmil_deploy.deploy.bundle import Bundle, load_bundle
from dmil_deploy.deploy.hierarchy_policy import HierarchyPolicy
from dmil_deploy.settings import AdaptSettings
from server.reader_pool import ReaderPool, exit_with_parent, lower_priority

_BUNDLES: dict[tuple[str, str], Bundle] = {}  # a worker's loaded bundles, by (path, the server's name for it)


def _init_worker(server_pid: int, threads: int) -> None:
    exit_with_parent(server_pid)
    os.environ["OMP_NUM_THREADS"] = str(threads)
    import torch

    torch.set_num_threads(threads)
    lower_priority()


def _adapt_in_worker(path: str, name: str, demos: list[Demo], settings: dict, clipped: int) -> tuple[bytes, dict]:
    from safetensors.torch import save

    bundle = _BUNDLES.get((path, name))
    if bundle is None:
        bundle = _BUNDLES[(path, name)] = load_bundle(path)
        bundle.spec["name"] = name
    params, report = adapt_validated(bundle, demos, AdaptSettings(**settings), clipped)
    return save(params.flat()), report.to_dict()


def _ping() -> int:
    return os.getpid()


class AdaptationPool:
    """Worker processes for adaptations (`workers` at a time; the others wait their turn), `threads` torch threads
    each (the server's --adapt-threads); and the process that reads uploads (`readers`)."""

    def __init__(self, workers: int = 1, threads: int = 1) -> None:
        self.workers, self.threads = max(1, workers), max(1, threads)
        self.pool, self.readers = self._start(), ReaderPool()

    def _start(self) -> ProcessPoolExecutor:
        context = mp.get_context("spawn")
        pool = ProcessPoolExecutor(
            self.workers, mp_context=context, initializer=_init_worker, initargs=(os.getpid(), self.threads)
        )
        pool.submit(_ping)  # start the worker now (importing torch takes seconds), not at the first /adapt
        return pool

    async def adapt(
        self, bundle: Bundle, demos: list[Demo], settings: AdaptSettings, clipped: int, backend: str
    ) -> tuple[HierarchyPolicy, bytes]:
        """`deploy.adaptation.adapt_validated` in a worker, on demonstrations the server validated (clipping
        `clipped` action values); the InputError it raises (divergence) comes back as it is. Returns the policy
        that will serve, checked on the demonstrations' states, and its weights as the worker wrote them."""
        from safetensors.torch import load

        if bundle.path is None:
            raise ValueError("a bundle served by the server has a directory")
        raw, report = await self._in_worker(
            _adapt_in_worker, str(bundle.path), bundle.name, demos, vars(settings), clipped
        )
        params = LevelParams.from_flat(load(raw))
        policy = await asyncio.get_running_loop().run_in_executor(
            None, checked_policy, bundle, params, AdaptationReport(**report), demos, backend
        )
        return policy, raw

    async def _in_worker(self, fn, *args):
        pool = self.pool
        try:
            return await asyncio.get_running_loop().run_in_executor(pool, fn, *args)
        except BrokenProcessPool:  # a worker died (a crash, killed, out of memory): the next call gets a new one
            if self.pool is pool:  # once, however many calls it broke
                pool.shutdown(wait=False)
                self.pool = self._start()
            raise

    def close(self) -> None:
        self.readers.close()
        processes = list(getattr(self.pool, "_processes", {}).values())  # an adaptation under way is abandoned
        for process in processes:
            process.terminate()
        self.pool.shutdown(wait=True, cancel_futures=True)  # joins them, and frees the pool's queues
