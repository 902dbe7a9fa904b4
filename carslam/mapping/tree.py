"""GMapping's trajectory tree: every particle's path as parent pointers into earlier scans.

Each processed scan adds one *step*: the pose of every particle after that scan and, for each,
the index of its parent (its ancestor's node) in the previous step.  After resampling many
nodes have no descendants any more; :meth:`TrajectoryTree.prune` drops them, walking back from
the newest step only as far as something changed, so the tree stays about one node per scan
once the particles' ancestries have coalesced (Grisetti et al. 2007, section V).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


@dataclass
class _Step:
    source_index: int
    parent: npt.NDArray[np.int32]  #: (n,) node index in the previous step (-1 for the first)
    poses: FloatArray  #: (n, 3)


class TrajectoryTree:
    """Parent-pointer tree of processed poses."""

    def __init__(self) -> None:
        self._steps: list[_Step] = []

    def __len__(self) -> int:
        return len(self._steps)

    @property
    def nodes(self) -> int:
        return sum(int(s.parent.shape[0]) for s in self._steps)

    def add(self, source_index: int, parents: npt.NDArray[np.int64], poses: FloatArray) -> None:
        """Append a step: node ``k`` has pose ``poses[k]`` and parent ``parents[k]``."""
        if self._steps:
            prev = self._steps[-1].parent.shape[0]
            if parents.size and (parents.min() < 0 or parents.max() >= prev):
                raise ValueError("parent index out of range")
        self._steps.append(
            _Step(
                int(source_index),
                np.asarray(parents, dtype=np.int32),
                np.array(poses, dtype=np.float64),
            )
        )

    def path(self, node: int) -> list[tuple[int, FloatArray]]:
        """(source_index, pose) from the first step to ``node`` of the newest step."""
        out: list[tuple[int, FloatArray]] = []
        k = int(node)
        for step in reversed(self._steps):
            out.append((step.source_index, step.poses[k].copy()))
            k = int(step.parent[k])
        out.reverse()
        return out

    def prune(self) -> int:
        """Drop nodes that no node of the newest step descends from; returns how many."""
        removed = 0
        for t in range(len(self._steps) - 1, 0, -1):
            child, step = self._steps[t], self._steps[t - 1]
            alive = np.zeros(step.parent.shape[0], dtype=bool)
            alive[child.parent] = True
            if alive.all():
                break
            remap = np.cumsum(alive, dtype=np.int64) - 1
            child.parent = remap[child.parent].astype(np.int32)
            removed += int((~alive).sum())
            self._steps[t - 1] = _Step(step.source_index, step.parent[alive], step.poses[alive])
        return removed
