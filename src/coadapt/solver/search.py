"""The exact solver's search: uniform-cost (Dijkstra) or A* over ``(state, time)`` nodes,
in numpy batches, with the admissible tour bound of weighted searches (see
``coadapt.env.solver``'s docstring for the cost rewriting that makes it exact)."""

from __future__ import annotations

import itertools
import time as clock
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from coadapt.env import core
from coadapt.errors import SolverBudgetError
from coadapt.solver.instance import _Instance

# Costs are rounded to this many decimals so that equal-cost paths compare equal despite
# floating-point summation order (weights need not be integers).
_COST_DECIMALS = 9
# A step cost below this is not rounding noise: the cost rewriting no longer holds.
_NEGATIVE_COST_TOLERANCE = 1e-4
# Device calls in flight while the host processes the previous results.
_LOOKAHEAD = 2


@dataclass
class Budget:
    """What one solve may spend, over all its searches: expanded states and wall seconds;
    ``progress(states, seconds)`` is called about every ``every`` seconds (first after
    ``every``: a quick solve says nothing)."""

    max_states: int
    max_seconds: float | None = None
    progress: Callable[[int, float], None] | None = None
    every: float = 10.0
    visited: int = 0
    began: float = field(default_factory=clock.perf_counter)
    last_report: float = 0.0

    def spend(self, states: int) -> None:
        self.visited += states
        if self.visited > self.max_states:
            raise SolverBudgetError(
                f"the exact search passed max_states={self.max_states} expanded states; use a "
                "smaller layout or max_steps, or raise max_states (--max-states)"
            )
        self.tick()

    def tick(self) -> None:
        elapsed = clock.perf_counter() - self.began
        if self.max_seconds is not None and elapsed > self.max_seconds:
            raise SolverBudgetError(
                f"the exact search ran out of its {self.max_seconds:g} s budget after "
                f"{self.visited} expanded states; use a smaller layout or max_steps, or raise "
                "the budget (--max-seconds)"
            )
        if self.progress is not None and elapsed - self.last_report >= self.every:
            self.last_report = elapsed
            self.progress(self.visited, elapsed)


class _Table:
    """A sorted int64 key -> float64 columns map, looked up and updated in numpy batches."""

    def __init__(self, n_columns: int) -> None:
        self.keys = np.zeros(0, np.int64)
        self.values = np.zeros((0, n_columns), np.float64)

    def lookup(self, keys: np.ndarray) -> np.ndarray:
        """The stored values; rows of missing keys are ``+inf``."""
        values = np.full((keys.size, self.values.shape[1]), np.inf)
        if self.keys.size:
            pos = np.minimum(np.searchsorted(self.keys, keys), self.keys.size - 1)
            found = self.keys[pos] == keys
            values[found] = self.values[pos[found]]
        return values

    def store(self, keys: np.ndarray, values: np.ndarray) -> None:
        """Set ``keys`` (distinct) to ``values``, inserting the missing ones."""
        pos = np.searchsorted(self.keys, keys)
        found = np.zeros(keys.size, bool)
        if self.keys.size:
            clipped = np.minimum(pos, self.keys.size - 1)
            found = self.keys[clipped] == keys
            self.values[clipped[found]] = values[found]
        self.keys = np.insert(self.keys, pos[~found], keys[~found])
        self.values = np.insert(self.values, pos[~found], values[~found], axis=0)


def _lex_le(a0: Any, a1: Any, b0: Any, b1: Any) -> Any:
    """``(a0, a1) <= (b0, b1)`` lexicographically, elementwise."""
    return (a0 < b0) | ((a0 == b0) & (a1 <= b1))


@dataclass
class _Plan:
    """A complete plan as the search sees it: returns (weighted, plain), length, actions."""

    weighted: float
    plain: float
    length: int
    indices: list[int]

    def beats(self, other: _Plan | None) -> bool:
        if other is None:
            return True
        return (self.weighted, self.plain, -self.length) > (
            other.weighted,
            other.plain,
            -other.length,
        )


#: The tour bound (weighted searches) is built for at most this many resources.
MAX_RESOURCES_FOR_TOUR_BOUND = 5


class _TourBound:
    """An admissible lower bound on the cost still to come under unequal weights (A*).

    Write ``c_top = c_max`` for the top agents and ``c_rest`` for the largest other coefficient.
    Of the ``U`` resources left, say the top agents eat ``m``: each of the other ``U - m`` costs
    at least ``rho * (c_max - c_rest)`` (eaten by another agent, or left at truncation). A top
    agent ``j`` that eats ``r_1 .. r_k`` in this order travels at most one cell per step (moves
    and pushes alike), so the visit fits in the steps left only if the Manhattan tour does, and
    every step that ends off a resource cell costs it ``penalty * c_j * U`` with ``U`` at least
    its own targets still uneaten: ``>= penalty * c_j * sum_i off(r_{i-1}, r_i) * (k - i + 1)``,
    where ``off(a, b)`` is the fewest non-resource cells entered on a path from ``a`` to ``b``.
    The bound is the least total over ``m`` and over the top agents' shares of ``m``.
    """

    def __init__(self, inst: _Instance, coeff: np.ndarray) -> None:
        params = inst.params
        self.inst = inst
        self.rho = float(params.resource_reward)
        self.penalty = float(params.step_penalty)
        c_max = float(coeff.max())
        self.top = np.flatnonzero(coeff >= c_max)
        self.top_coeff = coeff[self.top]
        self.consume_gap = self.rho * (c_max - float(coeff[coeff < c_max].max()))
        self.table = self._tour_table(params)  # [cell, mask, k, steps left] -> weighted offs

    @staticmethod
    def _tour_table(params: core.EnvParams) -> np.ndarray:
        height, width, n_res = params.height, params.width, params.n_resources
        n_cells, horizon = height * width, params.max_steps + 1
        resources = [int(r) * width + int(c) for r, c in np.asarray(params.resources).tolist()]
        is_resource = np.zeros(n_cells, bool)
        is_resource[resources] = True
        rows, cols = np.divmod(np.arange(n_cells), width)
        manhattan = np.abs(rows[:, None] - rows[None, :]) + np.abs(cols[:, None] - cols[None, :])
        # off[a, b]: the fewest non-resource cells entered on a 4-neighbour path (0-1 costs).
        off = np.full((n_cells, n_cells), np.inf)
        for source in range(n_cells):
            dist = off[source]
            dist[source] = 0.0
            frontier = deque([source])
            while frontier:
                cell = frontier.popleft()
                r, c = divmod(cell, width)
                for nr, nc in ((r - 1, c), (r + 1, c), (r, c - 1), (r, c + 1)):
                    if 0 <= nr < height and 0 <= nc < width:
                        nxt = nr * width + nc
                        step = 0.0 if is_resource[nxt] else 1.0
                        if dist[cell] + step < dist[nxt]:
                            dist[nxt] = dist[cell] + step
                            # 0-1 BFS: free steps go first.
                            frontier.appendleft(nxt) if step == 0.0 else frontier.append(nxt)
        table = np.full((n_cells, 2**n_res, n_res + 1, horizon), np.inf)
        table[:, :, 0, :] = 0.0
        for mask in range(2**n_res):
            left = [i for i in range(n_res) if not (mask >> i) & 1]
            for k in range(1, len(left) + 1):
                for order in itertools.permutations(left, k):
                    cells = [resources[i] for i in order]
                    for start in range(n_cells):
                        length, cost, here = 0, 0.0, start
                        for i, cell in enumerate(cells):
                            length += int(manhattan[here, cell])
                            cost += off[here, cell] * (k - i)
                            here = cell
                        if length < horizon:
                            slot = table[start, mask, k, length:]
                            np.minimum(slot, cost, out=slot)
        return table

    def __call__(self, codes: np.ndarray, times: np.ndarray) -> np.ndarray:
        """Lower bounds for nodes ``(codes, times)``."""
        inst = self.inst
        positions, consumed = inst.decode(codes)
        mask = (consumed.astype(np.int64) << np.arange(inst.r, dtype=np.int64)).sum(axis=1)
        left = inst.r - consumed.sum(axis=1)
        steps_left = inst.params.max_steps - times
        shares = None  # [node, m]: the least penalty of the top agents eating m together
        for j, c_j in zip(self.top, self.top_coeff, strict=True):
            cells = positions[:, j, 0] * inst.width + positions[:, j, 1]
            own = self.penalty * c_j * self.table[cells, mask, :, steps_left]
            if shares is None:
                shares = own
            else:  # min-plus convolution over the split of m between agents
                combined = np.full_like(shares, np.inf)
                for a in range(inst.r + 1):
                    for b in range(inst.r + 1 - a):
                        np.minimum(
                            combined[:, a + b], shares[:, a] + own[:, b], out=combined[:, a + b]
                        )
                shares = combined
        assert shares is not None
        m = np.arange(inst.r + 1)[None, :]
        rest = self.consume_gap * (left[:, None] - m)
        total = np.where(m <= left[:, None], shares + rest, np.inf)
        return np.round(total.min(axis=1), _COST_DECIMALS)


def _search(
    inst: _Instance,
    coeff: np.ndarray,
    incumbent: _Plan | None,
    budget: Budget,
    bound: _TourBound | None = None,
) -> tuple[_Plan | None, int]:
    """One uniform-cost search under the reward coefficients ``coeff``: a plan that beats
    ``incumbent`` (or None) and the number of expanded states; past ``budget`` a
    :class:`SolverBudgetError`. With a ``bound`` on the cost to
    come it is A*: nodes are taken by cost plus bound, and a node reached more cheaply after its
    expansion is expanded again, so an admissible bound keeps the search exact."""
    params = inst.params
    n, n_res, n_joint, horizon = inst.n, inst.r, inst.n_joint, inst.horizon
    rho = float(params.resource_reward)
    c_max = float(coeff.max())
    phi0 = rho * c_max * n_res  # the potential at the start
    plain0 = rho * n_res

    # Every node ever queued: its parent node and joint action (index = node id).
    node_parent: list[np.ndarray] = [np.full(1, -1, np.int64)]
    node_action: list[np.ndarray] = [np.full(1, -1, np.int64)]
    n_nodes = 1

    start_code = inst.encode(inst.start_cells[None], np.zeros(1))
    exact = _Table(2)  # (code, time) -> the cheapest (cost, plain) queued
    exact.store(start_code * horizon, np.zeros((1, 2)))
    open_code, open_time = start_code, np.zeros(1, np.int64)
    open_cost, open_plain, open_id = np.zeros(1), np.zeros(1), np.zeros(1, np.int64)
    # The key a node is taken by: its cost plus the bound on the cost still to come.
    open_key = np.zeros(1) if bound is None else bound(start_code, open_time)

    def as_cost(plan: _Plan) -> tuple[float, float, int]:
        return (
            round(phi0 - plan.weighted, _COST_DECIMALS),
            round(plain0 - plan.plain, _COST_DECIMALS),
            plan.length,
        )

    best = as_cost(incumbent) if incumbent is not None else None
    best_node: tuple[int, int] | None = None  # (parent node id, joint action index)
    visited = 0

    while open_code.size:
        low_cost = open_key.min()
        low_plain = open_plain[open_key == low_cost].min()
        take = (open_key == low_cost) & (open_plain == low_plain)
        if best is not None:
            if (low_cost, low_plain) > best[:2]:
                break
            if (low_cost, low_plain) == best[:2]:
                # At the best cost only nodes that can still end sooner matter.
                take &= open_time + 1 < best[2]
                if not take.any():
                    break
        b_code, b_time = open_code[take], open_time[take]
        b_cost, b_plain, b_id = open_cost[take], open_plain[take], open_id[take]
        keep = ~take
        open_code, open_time, open_key = open_code[keep], open_time[keep], open_key[keep]
        open_cost, open_plain, open_id = open_cost[keep], open_plain[keep], open_id[keep]
        # Stale entries: the node was queued again, more cheaply, after these.
        same = exact.lookup(b_code * horizon + b_time)
        fresh = (same[:, 0] == b_cost) & (same[:, 1] == b_plain)
        b_code, b_time = b_code[fresh], b_time[fresh]
        b_cost, b_plain, b_id = b_cost[fresh], b_plain[fresh], b_id[fresh]
        visited += b_code.size
        budget.spend(b_code.size)
        b_left = n_res - inst.decode(b_code)[1].sum(axis=1)

        chunk = inst.batch_sizes[-1]
        chunk_starts = list(range(0, b_code.size, chunk))
        pending: deque[tuple[int, tuple[Any, ...]]] = deque()
        dispatched = 0
        while dispatched < len(chunk_starts) or pending:
            # JAX dispatch is asynchronous: the device works on the next chunks meanwhile.
            while dispatched < len(chunk_starts) and len(pending) < _LOOKAHEAD:
                start = chunk_starts[dispatched]
                stop = start + chunk
                pending.append((start, inst.expand(b_code[start:stop], b_time[start:stop])))
                dispatched += 1
            budget.tick()  # a level of the search can be large: check the clock per batch
            lo, outputs = pending.popleft()
            hi = min(lo + chunk, b_code.size)
            rows = hi - lo
            cells_d, mask_d, rewards_d, term_d, trunc_d, left_d = outputs
            cells = np.asarray(cells_d)[:rows].reshape(rows * n_joint, n)
            mask = np.asarray(mask_d)[:rows].reshape(-1)
            rewards = np.asarray(rewards_d, dtype=np.float64)[:rows].reshape(rows * n_joint, n)
            terminated = np.asarray(term_d)[:rows].reshape(-1)
            truncated = np.asarray(trunc_d)[:rows].reshape(-1)
            left = np.asarray(left_d)[:rows].reshape(-1).astype(np.int64)
            slot = np.repeat(np.arange(lo, hi), n_joint)  # the parent's index in the batch
            action = np.tile(np.arange(n_joint, dtype=np.int64), rows)
            phi = rho * c_max * left
            step_cost = rho * c_max * b_left[slot] - phi - rewards @ coeff
            step_plain = rho * (b_left[slot] - left) - rewards.sum(axis=1)
            if (
                step_cost.size
                and min(step_cost.min(), step_plain.min()) < -_NEGATIVE_COST_TOLERANCE
            ):
                raise RuntimeError(
                    "a step cost is negative: the rewards no longer fit the solver's cost "
                    "rewriting (see coadapt.env.solver's docstring)"
                )
            cost = np.round(b_cost[slot] + np.maximum(step_cost, 0.0), _COST_DECIMALS)
            plain = np.round(b_plain[slot] + np.maximum(step_plain, 0.0), _COST_DECIMALS)
            time = b_time[slot] + 1

            # Complete episodes: the terminal cost is what the potential still promised.
            done = terminated | truncated
            if done.any():
                final_cost = np.round(cost[done] + phi[done], _COST_DECIMALS)
                final_plain = np.round(plain[done] + rho * left[done], _COST_DECIMALS)
                i = np.lexsort((time[done], final_plain, final_cost))[0]
                candidate = (float(final_cost[i]), float(final_plain[i]), int(time[done][i]))
                if best is None or candidate < best:
                    best = candidate
                    where = np.flatnonzero(done)[i]
                    best_node = (int(b_id[slot[where]]), int(action[where]))

            live = ~done
            if best is not None:
                # Branch and bound: a node costlier than the best complete plan cannot win.
                live &= _lex_le(cost, plain, best[0], best[1])
            code = inst.encode(cells[live], mask[live])
            cost, plain, time = cost[live], plain[live], time[live]
            slot, action = slot[live], action[live]
            key = code * horizon + time
            # The cheapest child per node; the first in a stable order on ties.
            order = np.lexsort((plain, cost, key))
            first = np.ones(order.size, bool)
            first[1:] = key[order][1:] != key[order][:-1]
            pick = order[first]
            # Keep only improvements on what was queued before.
            same = exact.lookup(key[pick])
            pick = pick[~_lex_le(same[:, 0], same[:, 1], cost[pick], plain[pick])]
            if bound is None:
                key_pick = cost[pick]
            else:
                key_pick = np.round(cost[pick] + bound(code[pick], time[pick]), _COST_DECIMALS)
                if best is not None:
                    promising = _lex_le(key_pick, plain[pick], best[0], best[1])
                    pick, key_pick = pick[promising], key_pick[promising]
            if pick.size == 0:
                continue
            exact.store(key[pick], np.stack([cost[pick], plain[pick]], axis=1))
            node_parent.append(b_id[slot[pick]])
            node_action.append(action[pick])
            open_code = np.concatenate([open_code, code[pick]])
            open_time = np.concatenate([open_time, time[pick]])
            open_key = np.concatenate([open_key, key_pick])
            open_cost = np.concatenate([open_cost, cost[pick]])
            open_plain = np.concatenate([open_plain, plain[pick]])
            open_id = np.concatenate([open_id, np.arange(n_nodes, n_nodes + pick.size)])
            n_nodes += pick.size

    if best_node is None or best is None:
        return None, visited
    parents = np.concatenate(node_parent)
    actions = np.concatenate(node_action)
    indices = [best_node[1]]
    node = best_node[0]
    while parents[node] >= 0:
        indices.append(int(actions[node]))
        node = int(parents[node])
    indices.reverse()
    plan = _Plan(
        weighted=round(phi0 - best[0], _COST_DECIMALS),
        plain=round(plain0 - best[1], _COST_DECIMALS),
        length=best[2],
        indices=indices,
    )
    return plan, visited
