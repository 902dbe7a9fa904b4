"""GMapping's trajectory tree: every particle's path as parent pointers into earlier scans.

Each processed scan adds one *step*: the pose of every particle after that scan and, for each,
the index of its parent (its ancestor's node) in the previous step.  After resampling many
nodes have no descendants any more; :meth:`TrajectoryTree.prune` drops them, walking back from
the newest step only as far as something changed, so the tree stays about one node per scan
once the particles' ancestries have coalesced (Grisetti et al. 2007, section V).

Storage is flat and compact: the nodes of all steps are consecutive rows of one ``int32``
parent array and one ``(n, 3)`` float64 pose array, a step being the row range
``offsets[s]:offsets[s + 1]``; the arrays grow geometrically.  A node costs 28 bytes and a
step 16, instead of two small numpy arrays and an object per scan (~0.5 kB), which matters on
a long log (13 631 Intel scans).  Pruning compacts only the tail of steps it changed.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


class TrajectoryTree:
    """Parent-pointer tree of processed poses."""

    def __init__(self, capacity: int = 1024) -> None:
        cap = max(int(capacity), 1)
        self._parent = np.empty(cap, dtype=np.int32)  #: node -> node in the previous step
        self._poses = np.empty((cap, 3), dtype=np.float64)
        self._source = np.empty(cap, dtype=np.int64)  #: step -> scan source_index
        self._offsets = np.zeros(cap + 1, dtype=np.int64)  #: step s = rows [off[s], off[s+1])
        self._steps = 0

    def __len__(self) -> int:
        return self._steps

    @property
    def nodes(self) -> int:
        return int(self._offsets[self._steps])

    def nbytes(self) -> int:
        """Bytes held by the tree's arrays (capacity included)."""
        return int(
            self._parent.nbytes + self._poses.nbytes + self._source.nbytes + self._offsets.nbytes
        )

    def _reserve(self, nodes: int, steps: int) -> None:
        if nodes > self._parent.shape[0]:
            cap = max(nodes, 2 * self._parent.shape[0])
            used = self.nodes
            parent = np.empty(cap, dtype=np.int32)
            parent[:used] = self._parent[:used]
            poses = np.empty((cap, 3), dtype=np.float64)
            poses[:used] = self._poses[:used]
            self._parent, self._poses = parent, poses
        if steps > self._source.shape[0]:
            cap = max(steps, 2 * self._source.shape[0])
            source = np.empty(cap, dtype=np.int64)
            source[: self._steps] = self._source[: self._steps]
            offsets = np.zeros(cap + 1, dtype=np.int64)
            offsets[: self._steps + 1] = self._offsets[: self._steps + 1]
            self._source, self._offsets = source, offsets

    def _step_parents(self, s: int) -> npt.NDArray[np.int32]:
        return self._parent[self._offsets[s] : self._offsets[s + 1]]

    def add(self, source_index: int, parents: npt.NDArray[np.int64], poses: FloatArray) -> None:
        """Append a step: node ``k`` has pose ``poses[k]`` and parent ``parents[k]``."""
        parents = np.asarray(parents)
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
        n = int(parents.shape[0])
        if poses.shape[0] != n:
            raise ValueError(f"{n} parents for {poses.shape[0]} poses")
        if self._steps:
            s = self._steps - 1
            prev = int(self._offsets[s + 1] - self._offsets[s])
            if parents.size and (parents.min() < 0 or parents.max() >= prev):
                raise ValueError("parent index out of range")
        lo = self.nodes
        self._reserve(lo + n, self._steps + 1)
        self._parent[lo : lo + n] = parents
        self._poses[lo : lo + n] = poses
        self._source[self._steps] = int(source_index)
        self._steps += 1
        self._offsets[self._steps] = lo + n

    def path(self, node: int) -> list[tuple[int, FloatArray]]:
        """(source_index, pose) from the first step to ``node`` of the newest step."""
        index, poses = self.path_arrays(node)
        return [(int(i), poses[k].copy()) for k, i in enumerate(index.tolist())]

    def path_arrays(self, node: int) -> tuple[npt.NDArray[np.int64], FloatArray]:
        """``path(node)`` as arrays: ``(source_index[steps], poses[steps, 3])``."""
        steps = self._steps
        rows = np.empty(steps, dtype=np.int64)
        offsets = self._offsets.tolist()
        parent = self._parent
        k = int(node)
        for s in range(steps - 1, -1, -1):
            row = offsets[s] + k
            rows[s] = row
            k = int(parent[row])
        return self._source[:steps].copy(), self._poses[rows]

    def prune(self) -> int:
        """Drop nodes that no node of the newest step descends from; returns how many."""
        if self._steps < 2:
            return 0
        masks: dict[int, npt.NDArray[np.bool_]] = {}  # step -> its surviving nodes
        new_parent: dict[int, npt.NDArray[np.int32]] = {}  # step -> remapped parents of kept
        child_parent = self._step_parents(self._steps - 1)
        first = self._steps
        for t in range(self._steps - 1, 0, -1):
            step_parent = self._step_parents(t - 1)
            alive = np.zeros(step_parent.shape[0], dtype=bool)
            alive[child_parent] = True
            if alive.all():
                break
            remap = np.cumsum(alive, dtype=np.int64) - 1
            new_parent[t] = remap[child_parent].astype(np.int32)
            masks[t - 1] = alive
            first = t - 1
            child_parent = step_parent[alive]
        if not masks:
            return 0
        # compact the rows of steps first..newest in place (writes never pass unread rows)
        removed = 0
        write = int(self._offsets[first])
        for s in range(first, self._steps):
            lo, hi = int(self._offsets[s]), int(self._offsets[s + 1])
            mask = masks.get(s)
            idx = np.arange(lo, hi) if mask is None else lo + np.flatnonzero(mask)
            removed += (hi - lo) - int(idx.size)
            parents = new_parent.get(s)
            if parents is None:
                parents = self._parent[idx]
            poses = self._poses[idx]
            m = int(idx.size)
            self._parent[write : write + m] = parents
            self._poses[write : write + m] = poses
            self._offsets[s] = write
            write += m
        self._offsets[self._steps] = write
        return removed
