"""SizeBucketBatchSampler: the batch order of every split, per rank.

Training batches group scenes of similar agent counts (little padding), shuffled per epoch from
the seed alone and resumable mid-epoch (`start_at`); under several processes every rank gets the
same number of batches, and evaluation batches hold each scene exactly once over the ranks.
"""

from __future__ import annotations

import torch


def _ceil_div(a: int, b: int) -> int:
    return -(-a // b)


class SizeBucketBatchSampler(torch.utils.data.Sampler[list[int]]):
    """Batches of scenes with similar agent counts, so padding costs little.

    Padding every scene to the batch's largest agent count makes the model run over empty agent
    slots: with 1-61 agents per scene a random batch is about 3x padding. For training, indices
    are shuffled, cut into pools of `pool_batches` batches, each pool sorted by agent count and
    cut into batches, and the batches shuffled again (the length-grouping of NLP loaders). For
    evaluation (`shuffle=False`) scenes are simply taken in order of agent count.

    Under DDP every rank gets the same number of batches, or the ranks with fewer would leave
    the others waiting in the gradient all-reduce (and an evaluation rank would be one
    `sync_dist` short). Training, like Lightning's `DistributedSampler`: the epoch's batches
    are padded by repeating its first batches up to a multiple of `world_size`
    (`drop_last=True` drops the remainder instead, with the incomplete last batch), and each
    rank takes every world_size-th batch of the same permutation. Evaluation repeats nothing,
    so metrics count every scene exactly once: the scenes (in order of agent count) are cut
    into `world_size` x ceil(N / (world_size x batch_size)) batches of near-equal size, at
    most `batch_size` each, dealt round-robin to the ranks.

    Resuming: `start_at(epoch, batch)` makes the next iteration serve that epoch's batches from
    index `batch` on (the ones a killed run had not trained on yet), so a resumed run sees the
    same batches in the same order as an uninterrupted one. The order of an epoch depends only
    on (seed, epoch), never on the global RNG.
    """

    def __init__(self, counts, batch_size: int, shuffle: bool, seed: int = 0,
                 pool_batches: int = 50, drop_last: bool = False, rank: int = 0, world_size: int = 1):
        self.counts = torch.as_tensor(counts)
        self.batch_size = int(batch_size)
        self.shuffle = bool(shuffle)
        self.seed = int(seed)
        self.pool = int(pool_batches) * self.batch_size
        self.drop_last = drop_last
        self.rank, self.world_size = int(rank), int(world_size)
        self.epoch = 0
        self.served_epoch = 0  # the epoch of the batches the current iteration serves
        self._skip = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def start_at(self, epoch: int, batch: int) -> None:
        """Let the next iteration serve epoch `epoch` from its batch `batch` on (resume)."""
        if batch < 0 or batch > len(self):
            raise ValueError(f"cannot resume at batch {batch} of an epoch of {len(self)} batches")
        self.epoch, self._skip = int(epoch), int(batch)

    def _batches(self, epoch: int) -> list[list[int]]:
        """This rank's batches of epoch `epoch`."""
        n = len(self.counts)
        if not self.shuffle:
            order = torch.argsort(self.counts, stable=True)
            if self.world_size == 1:
                return [b.tolist() for b in order.split(self.batch_size)]
            if n < self.world_size:
                raise ValueError(f"{n} evaluation scenes cannot give each of the {self.world_size} "
                                 "ranks a batch: evaluate on fewer devices (trainer.devices)")
            parts = order.tensor_split(self.world_size * self._per_rank_eval())
            return [b.tolist() for b in parts[self.rank::self.world_size]]
        g = torch.Generator().manual_seed(self.seed + epoch)
        order = torch.randperm(n, generator=g)
        pools = [order[i:i + self.pool] for i in range(0, n, self.pool)]
        pools = [p[torch.argsort(self.counts[p], stable=True)] for p in pools]
        batches = [b.tolist() for p in pools for b in p.split(self.batch_size)]
        perm = torch.randperm(len(batches), generator=g).tolist()
        batches = [batches[i] for i in perm]
        if self.drop_last:
            batches = [b for b in batches if len(b) == self.batch_size]
            batches = batches[:len(batches) - len(batches) % self.world_size]
        else:
            short = -len(batches) % self.world_size
            batches += (batches * (1 + short // max(1, len(batches))))[:short]
        return batches[self.rank::self.world_size]

    def _per_rank_eval(self) -> int:
        return _ceil_div(len(self.counts), self.world_size * self.batch_size)

    def __iter__(self):
        # A generator: nothing happens until the first batch is asked for. DataLoader calls
        # iter() twice on its first multi-process iteration and drops one iterator unstarted;
        # an eager __iter__ would advance the epoch twice there (serving epoch 1's order in
        # epoch 0, then again in epoch 1).
        return self._serve()

    def _serve(self):
        epoch, skip = self.epoch, self._skip
        self.served_epoch, self._skip = epoch, 0
        # the epoch advances by itself so a run without set_epoch still reshuffles
        self.epoch = epoch + 1
        yield from self._batches(epoch)[skip:]

    def __len__(self) -> int:
        n = len(self.counts)
        if not self.shuffle:
            return _ceil_div(n, self.batch_size) if self.world_size == 1 else self._per_rank_eval()
        if self.drop_last:
            return (n // self.batch_size) // self.world_size
        return _ceil_div(_ceil_div(n, self.batch_size), self.world_size)
