"""The OMPL adapter: the only module that imports ompl.

``plan(start, goal, is_valid, bounds)`` plans a 2-D path for a disc-shaped robot; the world
supplies ``is_valid`` (a plain callable). Planning ends on an exact solution or an iteration
budget, never on wall time, so that with a seeded RNG it is reproducible.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from ompl import base as ob
from ompl import geometric as og
from ompl import util as ou

Point = tuple[float, float]

#: Planners by name. RRTConnect is fast and, simplified, within ~2% of the shortest path.
PLANNERS: dict[str, Callable] = {
    "rrtconnect": og.RRTConnect,
    "rrt": og.RRT,
    "prm": og.PRM,
}

#: Where no attempt finds a path within ``max_iterations``, the attempts are made again with
#: the budget times each of these, in turn (long legs through several doors in series, on a
#: plant of Map E's size, miss in about half the attempts at the first budget: a miss is a
#: tenth of a second). A world every leg of which is found at the first budget never reaches
#: them, so its paths are those planned before they were added, draw for draw.
BUDGET_ESCALATION = (4, 16)

_seeded = False


def seed_process(seed: int) -> None:
    """Seed OMPL's RNG. OMPL honours only the first call in a process, before any planner."""
    global _seeded
    if not _seeded:
        ou.setLogLevel(ou.LOG_ERROR)
        ou.RNG.setSeed(max(1, int(seed)))  # seed 0 is invalid in OMPL
        _seeded = True


class PlanningError(RuntimeError):
    """No path was found within the iteration budget."""


def plan(
    start: Point,
    goal: Point,
    is_valid: Callable[[float, float], bool],
    bounds: tuple[float, float, float, float],
    *,
    planner: str = "rrtconnect",
    resolution_m: float = 0.01,
    max_iterations: int = 20000,
    attempts: int = 4,
    segment_free: Callable[[Point, Point], bool] | None = None,
    replay: bool = False,
) -> list[Point]:
    """Plan a simplified collision-free polyline from ``start`` to ``goal``.

    Args:
        start, goal: (x, y) in metres; both must be valid.
        is_valid: whether the robot's centre may be at (x, y).
        bounds: (xmin, ymin, xmax, ymax) of the space.
        planner: a key of :data:`PLANNERS`.
        resolution_m: motion-check resolution; set it below the wall thickness so that
            segments cannot clip a wall between checked states.
        max_iterations: termination budget per attempt (calls of the termination check).
        attempts: independent solves; the shortest simplified path is kept.
        segment_free: a fast whole-segment validity test; when given, paths are simplified
            by :func:`shortcut` with it instead of OMPL's simplifier, whose per-state Python
            callbacks dominate the planning time.
        replay: draw from OMPL's random stream what planning this pair draws, and no more:
            its solves and each found path's simplifier (whose shortcuts use a generator of
            its own, seeded from the stream when it is made); return ``[]``. The string
            pulling and shortcuts, nine tenths of the time, draw nothing from the stream, so
            a process that replays the pairs planned before it was stopped and plans the
            rest gets the paths an unstopped one gets. Needs ``segment_free``.

    Raises:
        PlanningError: when no attempt finds an exact solution, at the budget or at any of
            :data:`BUDGET_ESCALATION`'s larger ones.
    """
    if planner not in PLANNERS:
        raise ValueError(f"unknown planner {planner!r}; use one of {', '.join(PLANNERS)}")
    ou.setLogLevel(ou.LOG_ERROR)
    space = ob.RealVectorStateSpace(2)
    rb = ob.RealVectorBounds(2)
    rb.setLow(0, bounds[0])
    rb.setLow(1, bounds[1])
    rb.setHigh(0, bounds[2])
    rb.setHigh(1, bounds[3])
    space.setBounds(rb)
    ss = og.SimpleSetup(space)
    ss.setStateValidityChecker(lambda s: bool(is_valid(s[0], s[1])))
    extent = math.hypot(bounds[2] - bounds[0], bounds[3] - bounds[1])
    ss.getSpaceInformation().setStateValidityCheckingResolution(resolution_m / extent)
    s0, s1 = space.allocState(), space.allocState()
    s0[0], s0[1] = start
    s1[0], s1[1] = goal
    ss.setStartAndGoalStates(s0, s1)
    ss.setPlanner(PLANNERS[planner](ss.getSpaceInformation()))
    ss.setup()
    if replay and segment_free is None:
        raise ValueError("a replay needs segment_free (it skips what that path draws)")
    best: list[Point] | None = None
    best_len = math.inf
    replayed = False
    budgets = [max_iterations * k for k in (1, *BUDGET_ESCALATION)]
    for attempt in range(attempts * len(budgets)):
        if attempt % attempts == 0 and (best is not None or replayed):
            break  # a round of attempts found a path: no larger budget
        ss.getPlanner().clear()
        ss.getProblemDefinition().clearSolutionPaths()
        budget = [budgets[attempt // attempts]]

        def out_of_budget(budget: list[int] = budget) -> bool:
            budget[0] -= 1
            return budget[0] < 0

        ptc = ob.plannerOrTerminationCondition(
            ob.PlannerTerminationCondition(out_of_budget),
            ob.exactSolnPlannerTerminationCondition(ss.getProblemDefinition()),
        )
        ss.solve(ptc)
        if not ss.haveExactSolutionPath():
            continue
        if replay:
            og.PathSimplifier(ss.getSpaceInformation())  # its generator's seed, drawn
            replayed = True
            continue
        path = ss.getSolutionPath()
        pulled: list[Point] | None = None
        if segment_free is not None:
            # Cheap string pulling first, so OMPL's simplifier starts from a few vertices.
            raw = [(float(st[0]), float(st[1])) for st in path.getStates()]
            pulled = shortcut(raw, segment_free)
            path = og.PathGeometric(ss.getSpaceInformation())
            for x, y in pulled:
                st = space.allocState()
                st[0], st[1] = x, y
                path.append(st)
        # OMPL's shortcutting steps, which check every motion they make. Not simplifyMax:
        # its B-spline smoothing "may slightly touch on an invalid region" (OMPL's words),
        # and on Map A it once returned a path that jumped a wall.
        simplifier = og.PathSimplifier(ss.getSpaceInformation())
        for _ in range(4):
            simplifier.reduceVertices(path)
            simplifier.partialShortcutPath(path)
        simplifier.collapseCloseVertices(path)
        pts = [(float(st[0]), float(st[1])) for st in path.getStates()]
        if segment_free is not None:
            pts = shortcut(pts, segment_free, passes=1)
            if not all(segment_free(pts[i], pts[i + 1]) for i in range(len(pts) - 1)):
                pts = pulled  # never expected; the string-pulled path is valid by construction
        elif not path.check():
            continue
        length = sum(math.dist(pts[i], pts[i + 1]) for i in range(len(pts) - 1))
        if length < best_len:
            best, best_len = pts, length
    if replay and replayed:
        return []
    if best is None:
        raise PlanningError(
            f"no path from {start} to {goal} in {attempts} attempts each of "
            f"{', '.join(str(b) for b in budgets)} iterations"
        )
    # The attempts pick the way round (which doors); pulling the winner taut finishes it.
    return taut(best, segment_free) if segment_free is not None else best


def taut(
    path: list[Point], segment_free: Callable[[Point, Point], bool], step_m: float = 0.2,
    rounds: int = 2,
) -> list[Point]:
    """The shortest polyline through points sampled along ``path`` (every ``step_m``) whose
    segments are free: dynamic programming over the samples, repeated on its own result so
    that the vertices slide towards the corners of the taut path. Greedy string pulling can
    leave a vertex where the input turned; this cannot. Never longer than the input path."""
    out = list(path)
    for _ in range(rounds):
        dense = _densify(out, step_m)
        cost = [0.0] + [math.inf] * (len(dense) - 1)
        prev = [0] * len(dense)
        for j in range(1, len(dense)):
            # The consecutive sample is always reachable (it lies on the input path).
            cost[j] = cost[j - 1] + math.dist(dense[j - 1], dense[j])
            prev[j] = j - 1
            for i in range(j - 1):
                c = cost[i] + math.dist(dense[i], dense[j])
                if c < cost[j] - 1e-9 and segment_free(dense[i], dense[j]):
                    cost[j], prev[j] = c, i
        chain = [len(dense) - 1]
        while chain[-1] != 0:
            chain.append(prev[chain[-1]])
        out = [dense[k] for k in reversed(chain)]
    # Ties keep collinear samples as vertices: drop every vertex that a free segment skips.
    return _pull(out, segment_free)


def shortcut(
    path: list[Point], segment_free: Callable[[Point, Point], bool], step_m: float = 0.1,
    passes: int = 3,
) -> list[Point]:
    """Deterministic string pulling: densify the path, then from each kept vertex jump to the
    furthest later vertex in straight line of sight; repeated, the vertices slide towards the
    corners of the taut path. Never longer than the input path."""
    out = list(path)
    for _ in range(passes):
        dense = _densify(out, step_m)
        out = _pull(dense, segment_free)
    return out


def _densify(path: list[Point], step_m: float) -> list[Point]:
    """``path`` with extra vertices at most ``step_m`` apart."""
    dense: list[Point] = [path[0]]
    for a, b in zip(path, path[1:], strict=False):
        n = max(1, int(math.ceil(math.dist(a, b) / step_m)))
        dense.extend(
            (a[0] + (b[0] - a[0]) * k / n, a[1] + (b[1] - a[1]) * k / n) for k in range(1, n + 1)
        )
    return dense


def _pull(points: list[Point], segment_free: Callable[[Point, Point], bool]) -> list[Point]:
    """From each kept point, jump to the furthest later point in a free straight line."""
    pulled = [points[0]]
    i = 0
    while i < len(points) - 1:
        j = len(points) - 1
        while j > i + 1 and not segment_free(points[i], points[j]):
            j -= 1
        pulled.append(points[j])
        i = j
    return pulled
