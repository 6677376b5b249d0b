"""A collection fitted by several processes (torch.distributed): instances sharded, the shared model all-reduced.

Layout of a P-process run (``torchrun --nproc_per_node=P scripts/fit_collection.py COLLECTION``):

* The collection's instance ids are split into P contiguous blocks; rank r prepares, holds and updates only its
  block (crops, multiplexes, coefficients, residuals, textures, their RowAdam moments). The global instance order
  is the concatenation of the blocks, which is the single-process order.
* Every mini-batch is the *global* one: the same permutation of the N instances from the same seed on every
  rank; each rank renders the rows of the batch it owns. The shared model's gradient (a plain sum over the batch's
  instances) is all-reduced (SUM) before the shared Adam step, so every rank takes the identical step and a
  P-process run follows the one-process schedule. It differs only by float reduction order: the sum over a
  batch's instances is formed per rank and then across ranks, and rendering a smaller batch may vectorise
  differently, so the shared model drifts from the one-process one by float rounding, which the alternation
  can amplify over rounds (see ``tests/test_distributed.py`` for the tolerance).
* What uses every instance at once is made collection-wide: the initial mean colour (all-reduced sums), the
  restart budget (candidates all-gathered and ranked globally), basis growth (residuals all-gathered), the
  logged statistics (per-instance values all-gathered) and the pass losses (all-reduced).
* Restarts (nlopt) and pruning are per instance, so they run on the rank that owns the instance, seeded by the
  instance's *global* index.

:class:`DistContext` is the only thing the fitter knows about it; ``None`` (or a world of one) is a plain
single-process fit, bit for bit.
"""
from __future__ import annotations

import contextlib
import datetime
import logging
import os
from collections.abc import Iterator
from dataclasses import dataclass

import torch

log = logging.getLogger(__name__)

__all__ = ["DistContext", "init_from_env", "process_group", "close_group", "shard_bounds", "launch_local"]


def shard_bounds(n: int, world: int, rank: int) -> tuple[int, int]:
    """``[start, stop)`` of rank ``rank``'s contiguous block of ``n`` items split as evenly as possible.

    Raises:
        ValueError when there are more ranks than items (a rank would hold nothing to fit).
    """
    if world > n:
        raise ValueError(f"{world} processes for {n} instances: every process needs at least one instance; "
                         f"launch at most {n} (torchrun --nproc_per_node / --nnodes)")
    base, extra = divmod(n, world)
    start = rank * base + min(rank, extra)
    return start, start + base + (1 if rank < extra else 0)


@dataclass
class DistContext:
    """This process's place in a distributed fit.

    Attributes:
        rank, world: this process's rank and the number of processes.
        device: where collectives run (CPU tensors for gloo, the GPU for nccl).
        offset: global index of this rank's first instance (set once the shard is known).
        counts: instances held by each rank, in rank order (set once the shard is known).
    """

    rank: int
    world: int
    device: torch.device
    offset: int = 0
    counts: tuple[int, ...] = ()

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def n_global(self) -> int:
        return int(sum(self.counts))

    def set_counts(self, n_local: int) -> None:
        """All-gather every rank's number of instances; this rank's block starts after the lower ranks'."""
        c = torch.tensor([n_local], dtype=torch.long, device=self.device)
        out = [torch.zeros_like(c) for _ in range(self.world)]
        torch.distributed.all_gather(out, c)
        self.counts = tuple(int(x) for x in out)
        self.offset = int(sum(self.counts[:self.rank]))

    # -- collectives ---------------------------------------------------------------------------------------------
    def all_reduce_(self, x: torch.Tensor) -> torch.Tensor:
        """In-place SUM over ranks (moved to the collective device and back)."""
        y = x.to(self.device)
        torch.distributed.all_reduce(y)
        if y is not x:
            x.copy_(y)
        return x

    def all_reduce_floats(self, values: list[float]) -> list[float]:
        """SUM over ranks of a few Python floats (float64, so the logged sums lose nothing)."""
        t = torch.tensor(values, dtype=torch.float64, device=self.device)
        torch.distributed.all_reduce(t)
        return [float(v) for v in t.cpu()]

    def gather_rows(self, x: torch.Tensor) -> torch.Tensor:
        """The (N, ...) concatenation over ranks of every rank's (n_r, ...) rows, on every rank.

        Blocks may differ in size by one (or more after skipped instances), and all_gather wants equal shapes,
        so each block is padded to the largest and the padding dropped.
        """
        m = max(self.counts)
        pad = torch.zeros((m,) + tuple(x.shape[1:]), dtype=x.dtype, device=self.device)
        pad[:x.shape[0]] = x.to(self.device)
        out = [torch.empty_like(pad) for _ in range(self.world)]
        torch.distributed.all_gather(out, pad)
        return torch.cat([o[:c] for o, c in zip(out, self.counts)]).to(x.device)

    def gather_objects(self, obj) -> list:
        """Every rank's picklable ``obj``, in rank order, on every rank."""
        out = [None] * self.world
        torch.distributed.all_gather_object(out, obj)
        return out

    def broadcast_(self, x: torch.Tensor, src: int = 0) -> torch.Tensor:
        y = x.to(self.device)
        torch.distributed.broadcast(y, src)
        if y is not x:
            x.copy_(y)
        return x

    def barrier(self) -> None:
        torch.distributed.barrier()


def init_from_env(device: str = "cpu", timeout_s: float = 1800.0) -> DistContext | None:
    """Join the process group torchrun (or Slurm with the same variables) describes, or None for one process.

    torchrun sets ``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``, ``MASTER_ADDR`` and ``MASTER_PORT``. The backend is
    gloo on CPU and nccl on GPUs; on GPUs each process takes the GPU of its ``LOCAL_RANK``.

    Args:
        device: the fit's device ("cpu", "cuda"); "cuda" becomes "cuda:LOCAL_RANK".
        timeout_s: how long a collective waits for a missing rank before failing (a dead rank ends the run
            instead of hanging it; ``--resume`` continues from the last checkpoint).
    Returns:
        The context, or None when ``WORLD_SIZE`` is unset or 1.
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return None
    rank = int(os.environ["RANK"])
    local = int(os.environ.get("LOCAL_RANK", "0"))
    dev = torch.device(device)
    if dev.type == "cuda":
        dev = torch.device("cuda", local if dev.index is None else dev.index)
        torch.cuda.set_device(dev)
    if not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if dev.type == "cuda" else "gloo",
                                             timeout=datetime.timedelta(seconds=timeout_s))
    log.info("distributed fit: rank %d of %d (%s, %s)", rank, world, torch.distributed.get_backend(), dev)
    return DistContext(rank=rank, world=world, device=dev)


def context_of_group(device: str | torch.device = "cpu") -> DistContext | None:
    """The context of an already initialised process group (tests spawn their own), or None."""
    if not torch.distributed.is_available() or not torch.distributed.is_initialized():
        return None
    world = torch.distributed.get_world_size()
    if world <= 1:
        return None
    return DistContext(rank=torch.distributed.get_rank(), world=world, device=torch.device(device))


def close_group(completed: bool) -> None:
    """Tear this process's group down. After a completed run every rank first waits for the others: a rank that
    destroys its group while another still holds their gloo connection can abort in gloo's threads ("terminate
    called without an active exception"). After a failure there is no waiting (the other ranks may never come).
    """
    if not torch.distributed.is_initialized():
        return
    try:
        if completed:
            torch.distributed.barrier()
    finally:
        torch.distributed.destroy_process_group()


@contextlib.contextmanager
def process_group(device: str = "cpu") -> Iterator[DistContext | None]:
    """:func:`init_from_env` for the body of a command, and :func:`close_group` after it (waiting for the other
    ranks only when the body completed). Yields None for one process."""
    dist = init_from_env(device)
    completed = False
    try:
        yield dist
        completed = True
    finally:
        if dist is not None:
            close_group(completed)


def _free_port() -> int:
    import socket
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _local_worker(rank: int, world: int, port: int, threads: int, result_dir: str, fn, args, kwargs) -> None:
    import pickle
    from pathlib import Path
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(threads)
    torch.distributed.init_process_group("gloo", rank=rank, world_size=world,
                                         timeout=datetime.timedelta(seconds=600))
    completed = False
    try:
        out = fn(*args, dist=context_of_group(), **kwargs)
        (Path(result_dir) / f"rank{rank}.pkl").write_bytes(pickle.dumps(out))
        completed = True
    finally:
        close_group(completed)


def launch_local(world: int, fn, *args, threads: int = 1, **kwargs) -> list:
    """Run ``fn(*args, dist=DistContext, **kwargs)`` in ``world`` processes on this machine (gloo over loopback),
    as torchrun would, and return every rank's result: for tests and benchmarks, which cannot call torchrun.

    ``fn`` must be importable by name (a module-level function) and its arguments and result picklable. A failing
    rank raises here (``torch.multiprocessing.ProcessRaisedException``).
    """
    import pickle
    import tempfile
    from pathlib import Path

    import torch.multiprocessing as mp
    with tempfile.TemporaryDirectory() as tmp:
        mp.spawn(_local_worker, args=(world, _free_port(), threads, tmp, fn, args, kwargs), nprocs=world, join=True)
        return [pickle.loads((Path(tmp) / f"rank{r}.pkl").read_bytes()) for r in range(world)]
