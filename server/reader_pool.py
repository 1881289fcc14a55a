"""Uploads are read in a process of their own: libhdf5 and pyarrow are native parsers of untrusted bytes, and a
corrupt file can crash one (a segfault) or send it into an endless loop (a corrupt HDF5 attribute message did).
Either ends that process (killed past its deadline), never the one that serves the robots; the next upload gets a
new one. The process is light (numpy, h5py, pyarrow: no torch) and apart from the adaptation workers, so a read
never waits behind an adaptation and killing a hung read never ends one."""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import logging
import multiprocessing as mp
import os
import signal
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool

from dmil_deploy.data.demos import Demo
from dmil_deploy.data.readers import read_upload
from server.errors import ServerError

log = logging.getLogger("dmil.server")
WORKER_NICENESS = 10  # below the server's serving threads
PR_SET_PDEATHSIG = 1  # linux/prctl.h: the signal a process gets when its parent dies
DEADLINE_S, DEADLINE_S_PER_MB = 10.0, 1.0  # then the reader is killed (generous: reads go at >= 40 MB/s here)


def exit_with_parent(parent: int) -> None:
    """A worker outlives no server: killed (kill -9) or gone, its worker ends. On Linux the kernel kills it (a
    worker stuck in native code that holds the interpreter lock, as a parser in an endless loop does, runs no
    Python thread); elsewhere, and as well, a thread sees the parent gone within a second."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    threading.Thread(target=_watch_parent, args=(parent,), daemon=True).start()


def _watch_parent(parent: int) -> None:
    while os.getppid() == parent:  # also catches a parent gone before prctl was called
        time.sleep(1.0)
    os._exit(0)


def lower_priority() -> None:
    with contextlib.suppress(OSError):  # not permitted here: run at the same priority
        os.nice(WORKER_NICENESS)


def _init_reader(server_pid: int) -> None:
    exit_with_parent(server_pid)
    lower_priority()


class ReaderPool:
    """One reader process; `read` is `dmil_deploy.data.readers.read_upload` there, within a deadline."""

    def __init__(self) -> None:
        self.pool = self._start()

    def _start(self) -> ProcessPoolExecutor:
        pool = ProcessPoolExecutor(1, mp_context=mp.get_context("spawn"), initializer=_init_reader,
                                   initargs=(os.getpid(),))  # fmt: skip
        pool.submit(os.getpid)  # start it now, not at the first upload
        return pool

    async def read(self, data: bytes, filename: str, slots: list[tuple[str, int]], budget: int) -> list[Demo]:
        """The upload's demonstrations; the reader's InputError as it is; 500 adaptation_failed when the reader
        died on the file or ran past its deadline (then it is killed: the next read gets a new one)."""
        pool, deadline = self.pool, DEADLINE_S + DEADLINE_S_PER_MB * len(data) / 2**20
        try:
            future = pool.submit(read_upload, data, filename, slots, budget)
            return await asyncio.wait_for(asyncio.wrap_future(future), deadline)
        except BrokenProcessPool:
            what = "the process reading it ended (a crash of the file's parser)"
        except TimeoutError:
            what = f"reading it took longer than {deadline:.0f} s (its parser was stopped)"
        log.error("upload %r: %s; a new reader starts", filename[:80], what)
        self._replace(pool)
        raise ServerError(500, "adaptation_failed", f"{filename!r:.80}: {what}; nothing changed")

    def _replace(self, pool: ProcessPoolExecutor) -> None:
        if self.pool is pool:  # once, however many reads it failed
            self.pool = self._start()
            _kill(pool)

    def close(self) -> None:
        _kill(self.pool)


def _kill(pool: ProcessPoolExecutor) -> None:
    for process in list(getattr(pool, "_processes", {}).values()):  # a read under way is abandoned
        process.kill()
    pool.shutdown(wait=True, cancel_futures=True)
