"""One DDP step on 2 CPU processes (gloo), run by tests/test_train.py through torchrun: each rank
takes its half of a fixed global batch and its own noise seed, and rank 0 saves the averaged
gradients. The test recomputes them in one process; they must agree."""
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from test_models import tiny_batch, tiny_policy, tiny_vlm  # noqa: E402


def global_batch(B=8):
    """tiny_batch plus grounding targets: DDP needs every parameter used (train.py always passes them)."""
    batch = tiny_batch(B)
    batch["objects"] = torch.rand(B, tiny_vlm().ground_dim, generator=torch.Generator().manual_seed(1))
    return batch


def half(batch, rank, world=2):
    n = batch["actions"].shape[0] // world
    return {k: v[rank * n:(rank + 1) * n] for k, v in batch.items()}


def main(out):
    import torch.distributed as dist
    from torch.nn.parallel import DistributedDataParallel as DDP
    dist.init_process_group("gloo")
    rank = dist.get_rank()
    policy = tiny_policy()
    model, batch = DDP(policy), half(global_batch(), rank)
    torch.manual_seed(100 + rank)                # each rank its own flow times and noise, as in train.py
    _, loss = model(batch)
    loss.backward()                              # DDP all-reduces: the mean of the ranks' gradients
    if rank == 0:
        torch.save({n: p.grad for n, p in policy.named_parameters() if p.grad is not None}, out)
    dist.barrier()
    dist.destroy_process_group()


if __name__ == "__main__":
    main(sys.argv[1])
