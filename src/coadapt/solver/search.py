"""The exact solver's search: uniform-cost (Dijkstra) or A* over ``(state, time)`` nodes,
in numpy batches, with the admissible tour bound of weighted searches (see
``coadapt.solver``'s docstring for the cost rewriting that makes it exact)."""

from __future__ import annotations

import itertools
import time as clock
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from coadapt.env import core
from coadapt.solver.instance import Budget, _Instance

# Costs are rounded to this many decimals so that equal-cost paths compare equal despite
# floating-point summation order (weights need not be integers).
_COST_DECIMALS = 9
# A step cost below this is not rounding noise: the cost rewriting no longer holds.
_NEGATIVE_COST_TOLERANCE = 1e-4
# Device calls in flight while the host processes the previous results.
_LOOKAHEAD = 2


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

    def __init__(
        self, inst: _Instance, coeff: np.ndarray, tick: Callable[[], None] | None = None
    ) -> None:
        params = inst.params
        self.inst = inst
        self.rho = float(params.resource_reward)
        self.penalty = float(params.step_penalty)
        c_max = float(coeff.max())
        self.top = np.flatnonzero(coeff >= c_max)
        self.top_coeff = coeff[self.top]
        self.consume_gap = self.rho * (c_max - float(coeff[coeff < c_max].max()))
        # [cell, mask, k, steps left] -> weighted offs
        self.table = self._tour_table(params, tick)

    @staticmethod
    def _off_from(source: int, is_resource: np.ndarray, height: int, width: int) -> np.ndarray:
        """``off[source, b]`` for every cell ``b``: the fewest non-resource cells entered on a
        4-neighbour path from ``source`` to ``b`` (a 0-1 breadth-first search)."""
        dist = np.full(height * width, np.inf)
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
        return dist

    @staticmethod
    def _tour_table(params: core.EnvParams, tick: Callable[[], None] | None = None) -> np.ndarray:
        """``[start cell, consumed mask, k, steps left]``: the least ``sum_i off(r_{i-1}, r_i)
        * (k - i + 1)`` over the orders of ``k`` resources left whose Manhattan tour from the
        start fits in the steps left (``inf`` where none fits); ``tick`` is called often."""
        height, width, n_res = params.height, params.width, params.n_resources
        n_cells, horizon = height * width, params.max_steps + 1
        check = tick if tick is not None else (lambda: None)
        resources = [int(r) * width + int(c) for r, c in np.asarray(params.resources).tolist()]
        is_resource = np.zeros(n_cells, bool)
        is_resource[resources] = True
        rows, cols = np.divmod(np.arange(n_cells), width)
        res_rows, res_cols = rows[resources], cols[resources]
        # [cell, i]: Manhattan distance from a cell to resource i.
        to_res = np.abs(rows[:, None] - res_rows[None, :]) + np.abs(cols[:, None] - res_cols)
        # Only legs that end on a resource are needed. Reversing a path swaps which end is
        # entered, so off(a, r) = off(r, a) - [a is no resource]: one search per resource.
        from_res = np.empty((n_res, n_cells))
        for i, cell in enumerate(resources):
            from_res[i] = _TourBound._off_from(cell, is_resource, height, width)
            check()
        off_to = from_res.T - (~is_resource)[:, None]  # [cell, i] = off(cell, resource i)
        between = from_res[:, resources]  # [i, j] = off(resource i, resource j)
        starts = np.arange(n_cells)
        table = np.full((n_cells, 2**n_res, n_res + 1, horizon), np.inf)
        table[:, :, 0, :] = 0.0
        for mask in range(2**n_res):
            left = [i for i in range(n_res) if not (mask >> i) & 1]
            for k in range(1, len(left) + 1):
                # [start, length]: the least cost of a visit of k resources in that many steps.
                exact = np.full((n_cells, horizon), np.inf)
                for order in itertools.permutations(left, k):
                    length = to_res[:, order[0]].copy()
                    cost = off_to[:, order[0]] * k
                    for i in range(1, k):
                        a, b = order[i - 1], order[i]
                        length += abs(int(res_rows[a] - res_rows[b])) + abs(
                            int(res_cols[a] - res_cols[b])
                        )
                        cost = cost + between[a, b] * (k - i)
                    fits = length < horizon
                    where = (starts[fits], length[fits])
                    exact[where] = np.minimum(exact[where], cost[fits])
                # A visit that fits in t steps fits in every longer horizon too.
                table[:, mask, k, :] = np.minimum.accumulate(exact, axis=1)
                check()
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


def _device_calls(
    inst: _Instance, size: int, unit: int
) -> Iterator[tuple[int, int, int, int, int]]:
    """The device calls of a level of ``size`` states, in order: ``(unit lo, unit hi, lo, hi,
    block)``, each of at most ``inst.rows_per_call`` states (read as each call is made, so a
    shrink takes effect at once) times one block of joint actions."""
    for lo in range(0, size, unit):
        hi = min(lo + unit, size)
        sub_lo = lo
        while sub_lo < hi:
            sub_hi = min(sub_lo + inst.rows_per_call, hi)
            for block in range(inst.n_blocks):
                yield lo, hi, sub_lo, sub_hi, block
            sub_lo = sub_hi


_Pending = deque[tuple[tuple[int, int, int, int, int], tuple[Any, ...]]]


def _dispatch(
    inst: _Instance,
    pending: _Pending,
    calls: Iterator[tuple[int, int, int, int, int]],
    codes: np.ndarray,
    times: np.ndarray,
) -> None:
    """Keep ``_LOOKAHEAD`` device calls in flight: JAX dispatch is asynchronous, so the device
    works on the next calls while the host processes a unit."""
    while len(pending) < _LOOKAHEAD:
        call = next(calls, None)
        if call is None:
            return
        states = slice(call[2], call[3])
        pending.append((call, inst.expand(codes[states], times[states], call[4])))


def _join(parts: list[tuple[np.ndarray, ...]], n_blocks: int) -> list[np.ndarray]:
    """One unit's outputs ``(states, joint actions, ...)`` from its calls' (in call order)."""
    if len(parts) == 1:
        return list(parts[0])
    groups = [parts[i : i + n_blocks] for i in range(0, len(parts), n_blocks)]
    return [
        np.concatenate([np.concatenate([p[f] for p in g], axis=1) for g in groups], axis=0)
        for f in range(len(parts[0]))
    ]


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

        # The host takes the states in units of inst.batch_sizes[-1] states times every joint
        # action, whatever the device calls (fewer states, or a block of the joint actions,
        # each call checked against the clock): the same units, so the same order and ties.
        unit = inst.batch_sizes[-1]
        calls = _device_calls(inst, b_code.size, unit)
        pending: _Pending = deque()
        parts: list[tuple[np.ndarray, ...]] = []

        _dispatch(inst, pending, calls, b_code, b_time)
        while pending:
            budget.tick()  # a level of the search can be large: check the clock per call
            (lo, hi, sub_lo, sub_hi, block), outputs = pending.popleft()
            waited = clock.perf_counter()
            n_act = min(inst.block, n_joint - block * inst.block)  # the last block is padded
            parts.append(tuple(np.asarray(x)[: sub_hi - sub_lo, :n_act] for x in outputs))
            if clock.perf_counter() - waited > budget.call_allowance():
                inst.shrink()  # one call took too long a share of the time
            _dispatch(inst, pending, calls, b_code, b_time)
            if sub_hi < hi or block < inst.n_blocks - 1:
                continue  # the unit is not complete yet
            budget.tick()  # and again between the device's work and the host's
            cells_d, mask_d, rewards_d, term_d, trunc_d, left_d = _join(parts, inst.n_blocks)
            parts = []
            rows = hi - lo
            budget.advance(rows)
            cells = cells_d.reshape(rows * n_joint, n)
            mask = mask_d.reshape(-1)
            rewards = rewards_d.astype(np.float64).reshape(rows * n_joint, n)
            terminated = term_d.reshape(-1)
            truncated = trunc_d.reshape(-1)
            left = left_d.reshape(-1).astype(np.int64)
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
                    "rewriting (see coadapt.solver's docstring)"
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
            budget.tick()  # storing grows with the table: a check before it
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
