"""The in-process dynamic batcher of the uvicorn server (Dynamic batching): concurrent
``/v1/act`` calls and the steps of concurrent ``/v1/navigate`` episodes each submit one decision; a worker
task gathers what is queued (up to ``max_batch_size``, waiting at most ``max_wait_s`` after the first
decision for more) and runs them as one policy forward on a single worker thread, so the event loop keeps
accepting requests while the model runs. ``max_batch_size=1`` turns batching off (the benchmark baseline).
Under Ray Serve the same role is played by ``@serve.batch`` (:mod:`vlndist.serve.ray_app`)."""

from __future__ import annotations

import asyncio
from concurrent.futures import ThreadPoolExecutor


class MicroBatcher:
    def __init__(self, fn, max_batch_size: int = 32, max_wait_s: float = 0.002):
        """``fn(list of items) -> list of results`` (same order), called on one worker thread."""
        if max_batch_size < 1:
            raise ValueError(f"max_batch_size must be >= 1, got {max_batch_size}")
        if max_wait_s < 0:
            raise ValueError(f"max_wait_s must be >= 0, got {max_wait_s}")
        self.fn, self.max_batch_size, self.max_wait_s = fn, int(max_batch_size), float(max_wait_s)
        self._queue: asyncio.Queue | None = None
        self._task: asyncio.Task | None = None
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="vlndist-forward")

    async def __call__(self, item):
        """Submit one item; resolves to its result (or raises what ``fn`` raised for its batch)."""
        loop = asyncio.get_running_loop()
        if self._queue is None or self._task is None or self._task.done():
            self._queue = asyncio.Queue()
            self._task = loop.create_task(self._run())
        fut = loop.create_future()
        self._queue.put_nowait((item, fut))
        return await fut

    async def _gather(self) -> list:
        batch = [await self._queue.get()]
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.max_wait_s
        while len(batch) < self.max_batch_size:
            if not self._queue.empty():
                batch.append(self._queue.get_nowait())
                continue
            left = deadline - loop.time()
            if left <= 0:
                break
            try:
                batch.append(await asyncio.wait_for(self._queue.get(), left))
            except asyncio.TimeoutError:
                break
        return batch

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            batch = await self._gather()
            live = [(i, f) for i, f in batch if not f.cancelled()]
            if not live:
                continue
            try:
                results = await loop.run_in_executor(self._pool, self.fn, [i for i, _ in live])
            except Exception as e:  # the whole batch fails together; the batcher keeps running
                for _, f in live:
                    if not f.done():
                        f.set_exception(e)
                continue
            for (_, f), r in zip(live, results):
                if not f.done():
                    f.set_result(r)

    def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
        self._pool.shutdown(wait=False)
