"""The frame graph: which edges join which frames at a given time, chains and cycles.

Edges are the dataset's ``transforms`` (each gives ``T_parent_child``): *known* (a fixed value),
*unknown* (a graph variable) or *stream* (measured per sample). At a time ``t`` the active graph
holds the fixed edges and the streams that have a sample at ``t``. Its spanning tree is built from
the fixed edges first, so that every stream edge left out of the tree closes exactly one cycle
(a pose-chain factor, e.g. AX = YB when a tracker sees a marker that the robot carries), and every
observation's chain is the tree path from its sensor frame to its target frame.

A chain is a tuple of ``(edge_index, forward)`` steps from frame A to frame B:
``T_A_B = prod(T_step)``, with ``T_step = T_parent_child`` when walking parent -> child
(``forward``) and its inverse otherwise.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .errors import InputError

#: Observations match stream samples when their timestamps agree this closely (DESIGN §6).
TIME_MATCH_TOL_S = 1e-6
#: A sensor with a temporal offset sees a stream interpolated between its two samples around
#: t + dt, but only across an interval at most this many times the stream's median sample
#: period: a longer interval is a gap in the recording, not something to interpolate over.
MAX_INTERP_GAP_PERIODS = 3.0


def stream_patterns(active: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(active, axis=0, return_inverse=True)`` of an (N, n_streams) bool array of
    active streams (the distinct patterns in lexicographic order, each row's pattern index):
    each row packed into one integer, the first stream the most significant bit, so that
    numeric order is numpy's row order; 25x faster than numpy's row-wise unique on 27,000 rows
    (the same patterns and indices, tests/test_engine.py)."""
    active = np.asarray(active, dtype=bool)
    n = active.shape[1] if active.ndim == 2 else -1
    if not 0 < n <= 62:
        patterns, inverse = np.unique(active, axis=0, return_inverse=True)
        return patterns, np.asarray(inverse).reshape(-1)
    code = active.astype(np.int64) @ (np.int64(1) << np.arange(n - 1, -1, -1, dtype=np.int64))
    codes, inverse = np.unique(code, return_inverse=True)
    patterns = (codes[:, None] >> np.arange(n - 1, -1, -1, dtype=np.int64)) & 1
    return patterns.astype(bool), np.asarray(inverse).reshape(-1)

Chain = tuple[tuple[int, bool], ...]


@dataclass(frozen=True)
class Topology:
    """Spanning tree of the graph active at some time and the cycles it leaves."""

    parent_of: dict  # frame -> (parent frame, edge index, forward step from parent to frame)
    root_of: dict  # frame -> root frame of its tree
    cycles: tuple[Chain, ...]  # each closes at the child frame of its first (stream) edge


def nearest_sample(ts: np.ndarray, t) -> np.ndarray:
    """Index of the sample of the sorted times ``ts`` (non-empty) nearest each time t (the
    earlier one on a tie)."""
    t = np.atleast_1d(np.asarray(t, dtype=float))
    i = np.clip(np.searchsorted(ts, t), 1, max(len(ts) - 1, 1))
    i0 = np.clip(i - 1, 0, len(ts) - 1)
    i1 = np.clip(i, 0, len(ts) - 1)
    return np.where(np.abs(ts[i0] - t) <= np.abs(ts[i1] - t), i0, i1)


def matched_sample(ts: np.ndarray, t) -> np.ndarray:
    """:func:`nearest_sample`, -1 where it is not within TIME_MATCH_TOL_S (the same time)."""
    t = np.atleast_1d(np.asarray(t, dtype=float))
    if len(ts) == 0:
        return np.full(t.shape, -1)
    pick = nearest_sample(ts, t)
    return np.where(np.abs(ts[pick] - t) <= TIME_MATCH_TOL_S, pick, -1)


class FrameGraph:
    def __init__(self, edges):
        self.edges = list(edges)
        self.frames = sorted({e.parent for e in self.edges} | {e.child for e in self.edges})
        self.fixed = tuple(e.index for e in self.edges if e.kind != "stream")
        self.streams = tuple(e.index for e in self.edges if e.kind == "stream")
        self._by_index = {e.index: e for e in self.edges}
        self._check_fixed_cycles()

    def edge(self, index: int):
        return self._by_index[index]

    def name(self, index: int) -> str:
        e = self._by_index[index]
        return f"T_{e.parent}_{e.child}"

    # --- time matching -----------------------------------------------------------------------
    def sample_index(self, edge_index: int, t: np.ndarray) -> np.ndarray:
        """Index of each time's sample in a stream, -1 where the stream has none within tol."""
        return matched_sample(self._by_index[edge_index].stream.t, t)

    def bracket(self, edge_index: int, s: np.ndarray):
        """For stream times s (n,): the interval k (n,) with ``t_k <= s <= t_{k+1}`` (clipped
        to the stream's intervals), ``alpha = (s - t_k) / (t_{k+1} - t_k)`` clipped to [0, 1] (a
        time outside the stream holds its end sample: never extrapolated) and whether s is
        covered (inside the stream and its interval no gap, see MAX_INTERP_GAP_PERIODS)."""
        ts = self._by_index[edge_index].stream.t
        s = np.atleast_1d(np.asarray(s, dtype=float))
        if len(ts) < 2:
            return np.zeros(s.shape, int), np.zeros(s.shape), np.zeros(s.shape, bool)
        k = np.clip(np.searchsorted(ts, s, side="right") - 1, 0, len(ts) - 2)
        dt = ts[k + 1] - ts[k]
        raw = (s - ts[k]) / dt
        gap = MAX_INTERP_GAP_PERIODS * float(np.median(np.diff(ts)))
        covered = (raw >= 0.0) & (raw <= 1.0) & (dt <= gap)
        return k, np.clip(raw, 0.0, 1.0), covered

    def covering_streams(self, s: np.ndarray) -> np.ndarray:
        """(len(s), n_streams) bool: which streams can be interpolated at each stream time."""
        cols = [self.bracket(i, s)[2] for i in self.streams]
        return np.stack(cols, axis=1) if cols else np.zeros((len(np.atleast_1d(s)), 0), bool)

    def active_streams(self, t: np.ndarray) -> np.ndarray:
        """(len(t), n_streams) bool: which streams have a sample at each time."""
        cols = [self.sample_index(i, t) >= 0 for i in self.streams]
        return np.stack(cols, axis=1) if cols else np.zeros((len(np.atleast_1d(t)), 0), bool)

    # --- topology ----------------------------------------------------------------------------
    def topology(self, active_streams: tuple[int, ...]) -> Topology:
        return self._topology(tuple(sorted(active_streams)))

    @lru_cache(maxsize=None)
    def _topology(self, active_streams: tuple[int, ...]) -> Topology:
        order = list(self.fixed) + list(active_streams)  # fixed edges first, in declared order
        adjacency: dict[str, list] = {f: [] for f in self.frames}
        in_tree: set[int] = set()
        comp = {f: f for f in self.frames}

        def find(f):
            while comp[f] != f:
                comp[f] = comp[comp[f]]
                f = comp[f]
            return f

        left_out = []
        for i in order:
            e = self._by_index[i]
            a, b = find(e.parent), find(e.child)
            if a == b:
                left_out.append(i)
                continue
            comp[a] = b
            in_tree.add(i)
            adjacency[e.parent].append((e.child, i, True))
            adjacency[e.child].append((e.parent, i, False))
        parent_of, root_of = {}, {}
        for f in self.frames:
            if f in root_of:
                continue
            root_of[f] = f
            queue = deque([f])
            while queue:
                g = queue.popleft()
                for h, i, fwd in adjacency[g]:
                    if h not in root_of:
                        root_of[h] = f
                        parent_of[h] = (g, i, fwd)
                        queue.append(h)
        topo = Topology(parent_of, root_of, ())
        cycles = []
        for i in left_out:
            e = self._by_index[i]
            # Log(measured^-1 * predicted): T_child_parent (measured, inverted) then the tree path.
            path = self._tree_path(topo, e.parent, e.child)
            cycles.append(((i, False),) + path)
        return Topology(parent_of, root_of, tuple(cycles))

    def _tree_path(self, topo: Topology, a: str, b: str) -> Chain | None:
        if topo.root_of.get(a) is None or topo.root_of.get(a) != topo.root_of.get(b):
            return None

        def to_root(f):
            steps = []  # steps from the root down to f, reversed
            while f in topo.parent_of:
                g, i, fwd = topo.parent_of[f]
                steps.append((g, f, i, fwd))
                f = g
            return steps

        up_a, up_b = to_root(a), to_root(b)
        # strip the common part near the root
        while up_a and up_b and up_a[-1][2] == up_b[-1][2]:
            up_a.pop()
            up_b.pop()
        chain = [(i, not fwd) for (_, _, i, fwd) in up_a]  # a up to the meeting frame
        chain += [(i, fwd) for (_, _, i, fwd) in reversed(up_b)]  # then down to b
        return tuple(chain)

    def chain(self, active_streams: tuple[int, ...], a: str, b: str) -> Chain | None:
        """The chain T_a_b through the graph active with these streams, or None."""
        return self._chain(tuple(sorted(active_streams)), a, b)

    @lru_cache(maxsize=None)
    def _chain(self, active_streams, a, b):
        if a == b:
            return ()
        return self._tree_path(self._topology(active_streams), a, b)

    def static_chain(self, a: str, b: str) -> Chain | None:
        """The chain with every stream active (to name what is missing at a time)."""
        return self.chain(self.streams, a, b)

    def _check_fixed_cycles(self):
        topo = self._topology(())
        for cyc in topo.cycles:
            names = ", ".join(self.name(i) for i, _ in cyc)
            raise InputError(
                "dataset.yaml",
                "transforms",
                "no cycle made only of known and unknown edges (nothing measures it)",
                f"a cycle through {names}",
            )
