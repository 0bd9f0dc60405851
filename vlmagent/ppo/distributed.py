"""What the processes of one run (``accelerate launch`` / ``torchrun``) do together.

Each helper is a no-op for one process (``world == 1``). A collective must be reached by
every process the same number of times: callers make sure of that (see the comments at
each call in :mod:`vlmagent.ppo.trainer`).
"""

from __future__ import annotations

from typing import Any

import torch


def make_accelerator(accelerator: Any = None) -> Any:
    """``accelerator``, or this process's new ``accelerate.Accelerator`` (``cpu=True``
    without CUDA, which is what makes ``accelerate launch --multi_gpu`` / ``torchrun`` use
    gloo on the CPU)."""
    if accelerator is not None:
        return accelerator
    from accelerate import Accelerator

    return Accelerator(cpu=not torch.cuda.is_available())


def all_reduce_sum(values: torch.Tensor, world: int) -> torch.Tensor:
    """Sum a small CPU tensor over processes (through the GPU when the backend is NCCL,
    which reduces CUDA tensors only); returned on the CPU."""
    if world == 1:
        return values
    import torch.distributed as dist

    device = (torch.device("cuda", torch.cuda.current_device())
              if dist.get_backend() == "nccl" else torch.device("cpu"))
    values = values.to(device, copy=True)
    dist.all_reduce(values)
    return values.cpu()


def any_process(flag: bool, world: int) -> bool:
    """Whether ``flag`` is true on any process (every process must call this)."""
    return float(all_reduce_sum(torch.tensor([float(flag)]), world)[0]) > 0


def sum_over_processes(value: float, world: int) -> float:
    return float(all_reduce_sum(torch.tensor([float(value)]), world)[0])


def gather(items: list[Any], world: int) -> list[Any]:
    """Every process's ``items``, concatenated in rank order (picklable objects)."""
    if world == 1:
        return list(items)
    from accelerate.utils import gather_object

    return list(gather_object(items))


def broadcast_object(obj: Any, world: int) -> Any:
    """Rank 0's ``obj`` on every process."""
    if world == 1:
        return obj
    from accelerate.utils import broadcast_object_list

    return broadcast_object_list([obj])[0]


def broadcast_parameters(params: list[torch.nn.Parameter], world: int) -> None:
    """Rank 0's values of ``params`` on every process."""
    if world == 1:
        return
    import torch.distributed as dist

    for p in params:
        dist.broadcast(p.data, src=0)


def sync_gradients(params: list[torch.nn.Parameter], n_local: int, world: int) -> int:
    """Average gradients over processes, weighted by each one's sample count (exactly the
    gradient of the global minibatch mean); returns the total count."""
    if world == 1:
        return n_local
    import torch.distributed as dist

    grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
    flat = torch.cat([g.detach().reshape(-1).float() * n_local for g in grads])
    flat = torch.cat([flat, torch.tensor([float(n_local)], device=flat.device)])
    dist.all_reduce(flat)
    total = int(flat[-1].item())
    flat = flat[:-1] / max(total, 1)
    offset = 0
    for p in params:
        size = p.numel()
        p.grad = flat[offset : offset + size].view_as(p).to(p.dtype)
        offset += size
    return total
