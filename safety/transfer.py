"""The planned part of the stack: a collision-free joint-space transfer from wherever the arm stands
to a pose the learned policy was trained from, followed through the safety layer like any command.

The policies are trained from start poses near the ready pose (`READY_Q_RAD` within `READY_SPREAD_RAD`,
the `ready` start envelope). An arm parked stowed, or left anywhere by the last task, first moves to a
handoff pose inside that envelope along a path planned here, then the policy takes over:

- `JointSpacePlanner.plan`: the straight joint-space segment when it is clear, or the ready posture
  at the start's base yaw and the base turned in it; else RRT-Connect (Kuffner and LaValle 2000)
  between start and handoff; then shortcuts. A configuration is clear when
  every clearance row of the safety filter (`safety.constraints.ClearanceRows`: the conductive arm
  against energized conductors at MAD + position uncertainty + the filter's margin, arm and tool
  against obstacles, the ground, other conductors and the arm itself) holds `clearance_extra_m` more
  than the filter needs, and a segment is clear when configurations no more than `step_rad` apart
  along it are. The extra keeps the path out of the layer's way: the filter does not bend it. Where
  no path keeps it (a passage between two posts), the smaller `fallback_extras_m` are tried in turn;
  the filter's own requirements hold along every path.
- `Transfer`: the nominal joint velocity each cycle, pursuing a point a little ahead on the path at
  `speed_fraction` of the joints' limits, slowing into the handoff pose; None once there.
- `start_problem`: a start configuration outside the joint range, in contact or inside a clearance,
  named by the joint or the pair and the value, so it is refused before anything moves.

Planning is deterministic (a seeded generator) and runs once, with the arm at rest, before the first
command; the layer still filters, smooths and monitors every transfer setpoint.
"""

from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass
from enum import Enum

import numpy as np
from scipy.optimize import linprog

from hotstick.core.robot import (
    DQ_MAX_RAD_S,
    FOLDING_JOINTS,
    HOME_Q_RAD,
    JOINT_NAMES,
    N_JOINTS,
    Q_MAX_RAD,
    Q_MIN_RAD,
    READY_SPREAD_RAD,
    fold_sector,
    wound_past_a_fold,
)
from hotstick.safety.constraints import ClearanceRows
from hotstick.safety.filter import SafetyConfig

READY_Q_RAD = HOME_Q_RAD
"""The centre of the `ready` start envelope: upper arm up, forearm toward +x, tool up."""
TUCK_ELBOW_RAD = 0.9
"""How far the elbow folds the forearm up, from the ready posture, to turn the base compactly."""
NEAR_LINE_STD_RAD = np.array([0.8, 0.6, 0.6, 0.25, 0.25, 0.25])
"""Spread of the RRT samples drawn about the straight segment from start to handoff."""
ESCAPE_STEPS = 40
"""Gradient steps at most out of a tight start (`JointSpacePlanner._escape`)."""
CLIMB_STEPS = 30
"""Linear programs at most in climbing to a handoff pose (`JointSpacePlanner._climb_slack`)."""
CLIMB_TRUST_RAD = 0.1
"""How far a joint may move in one of those steps, at first; halved on a step that gains nothing."""
CLIMB_MIN_TRUST_RAD = 1e-3
"""The climb stops when its trust radius falls below this."""
CLIMB_MIN_GAIN_M = 1e-6
"""A climbing step is kept when it raises the smallest slack by more than this."""
MOVING_JACOBIAN_M_PER_RAD = 1e-9
"""A row whose Jacobian is below this in every joint does not move with the arm (the shoulder's height
over the ground): nothing the planner does changes it."""
START_TOLERANCE_M = 1e-4
"""How much a row the start holds tighter than wanted may lose along the path (numerical slack)."""


def revolutions_from_ready(q_rad: np.ndarray) -> np.ndarray:
    """Whole revolutions, in radians (multiples of 2 pi), by which each joint stands turned from the
    nearest copy of the ready pose. Fixed for an episode where the policy takes over (its start, or
    the transfer's handoff) and taken off what the policy is shown from then on (`policy_view`)."""
    q = np.asarray(q_rad, float)
    return 2 * np.pi * np.round((q - READY_Q_RAD) / (2 * np.pi))


def policy_view(q_rad: np.ndarray, revolutions_rad: np.ndarray) -> np.ndarray:
    """The joint angles as the policy is shown them: turned back by the episode's whole revolutions
    (`revolutions_from_ready` where the policy took over). A joint turned by a whole revolution is
    the same arm, and the policy was only ever shown angles about the ready pose; the layer, the
    drives and the planner keep the true angles. Zero revolutions (every ready start) shows the
    angles bit for bit as measured, also when a joint later moves more than pi from the ready pose."""
    q = np.asarray(q_rad, float)
    return q if not np.any(revolutions_rad) else q - revolutions_rad


def ready_copy_near(q_rad: np.ndarray) -> np.ndarray:
    """The ready pose turned, joint by joint, by whole revolutions so it is reachable from `q_rad`
    with the least winding, within the joint range: the same arm. The shoulder, elbow, wrist 1 and
    wrist 2 cannot pass their folds (`core.robot.FOLD_RAD`: the upper arm into the ground, the forearm
    onto the upper arm and the shoulder, wrist 3 onto the forearm), so theirs is the copy between the
    same two folds as `q_rad`; the base and wrist 3 turn freely and take the nearest copy."""
    q = np.asarray(q_rad, float)
    out = READY_Q_RAD.copy()
    for j in range(N_JOINTS):
        copies = READY_Q_RAD[j] + 2 * np.pi * np.arange(-2, 3)
        lo, hi = Q_MIN_RAD[j] + READY_SPREAD_RAD[j], Q_MAX_RAD[j] - READY_SPREAD_RAD[j]
        copies = copies[(copies >= lo) & (copies <= hi)]
        if j in FOLDING_JOINTS:
            same = copies[fold_sector(copies, j) == fold_sector(q[j], j)]
            copies = same if same.size else copies
        out[j] = copies[np.argmin(np.abs(copies - q[j]))]
    return out


def in_ready_envelope(q_rad: np.ndarray) -> bool:
    """Within the `ready` envelope, up to whole revolutions: the policy can start here as it is."""
    q = np.asarray(q_rad, float)
    return bool(np.all(np.abs(q - revolutions_from_ready(q) - READY_Q_RAD) <= READY_SPREAD_RAD + 1e-9))


@dataclass(frozen=True)
class TransferConfig:
    """How the transfer is planned and followed."""

    clearance_extra_m: float = 0.03
    """Kept beyond every row's requirement in the filter along the whole path."""
    fallback_extras_m: tuple[float, ...] = (0.01,)
    """Smaller extras tried in turn when no path keeps `clearance_extra_m`: a passage between posts
    narrower than that, which the filter's own requirements still allow."""
    step_rad: float = 0.04
    """Largest joint change between two configurations checked along a segment."""
    extend_rad: float = 0.4
    """Largest joint change of one RRT extension."""
    max_samples: int = 6000
    """RRT-Connect samples before the planner gives up."""
    shortcut_passes: int = 60
    """Random shortcut attempts on the path found."""
    speed_fraction: float = 0.3
    """The transfer's speed as a fraction of each joint's speed limit (the policies' own cap)."""
    lookahead_rad: float = 0.1
    """How far along the path, in the largest joint's radians, the follower aims."""
    arrive_rad: float = 0.01
    """The handoff pose counts as reached within this distance, the command then at rest."""
    approach_gain_per_s: float = 2.0
    """Near the handoff pose the command is this gain times the remaining joint error."""
    handoff_tries: int = 300
    """Poses of the ready envelope tried when its centre is not clear in this scene."""
    seed: int = 0
    """Seed of the planner's generator (the same start and scene give the same path)."""


class PlanStatus(Enum):
    OK = "ok"
    """A path from the start to the handoff pose, every segment clear."""
    IN_ENVELOPE = "in ready envelope"
    """The start is already a pose the policy handles: no transfer."""
    START_BLOCKED = "start refused"
    """The start is outside the joint range, in contact or inside a clearance (`start_problem`)."""
    WOUND = "wound past a fold"
    """A folding joint would have to turn through a fold or a joint limit (`wound_past_a_fold`)."""
    NO_HANDOFF = "no clear handoff pose"
    NO_PATH = "no path found"


@dataclass(frozen=True)
class TransferPlan:
    status: PlanStatus
    waypoints_rad: np.ndarray
    """(n, 6): the start, the path's corners, the handoff pose; empty unless OK or IN_ENVELOPE."""
    checks: int = 0
    """Configurations checked while planning."""

    @property
    def ok(self) -> bool:
        return self.status in (PlanStatus.OK, PlanStatus.IN_ENVELOPE)

    @property
    def path_length_rad(self) -> float:
        """Sum over segments of the largest joint change (what sets the transfer's duration)."""
        w = self.waypoints_rad
        return float(np.abs(np.diff(w, axis=0)).max(axis=1).sum()) if len(w) > 1 else 0.0


def start_problem(rows: ClearanceRows, q_rad: np.ndarray, config: SafetyConfig | None = None) -> str | None:
    """Why a start configuration must be refused, naming the joint or the pair and the value: outside
    the joint range, non-finite, in contact (any distance below zero; the tool to a conductor it must
    not touch below the scene's position uncertainty) or the conductive arm inside MAD + position
    uncertainty of an energized conductor. The filter's own margins (`config`) are not asked of a
    start: the layer only lets such a start move away. None when it is a start."""
    cfg = config or SafetyConfig()
    q = np.asarray(q_rad, float)
    if q.shape != (N_JOINTS,) or not np.all(np.isfinite(q)):
        return f"q0_rad = {q.tolist()}: six finite joint angles needed"
    for j in range(N_JOINTS):
        if not Q_MIN_RAD[j] <= q[j] <= Q_MAX_RAD[j]:
            return (
                f"{JOINT_NAMES[j]} = {q[j]:.3f} rad: outside the joint range [{Q_MIN_RAD[j]:.3f}, {Q_MAX_RAD[j]:.3f}]"
            )
    d, _ = rows.evaluate(q)
    margin = np.where(rows.is_conductor_row, cfg.clearance_margin_m, cfg.contact_margin_m)
    margin = np.where(rows.is_self_row, cfg.self_margin_m, margin)
    floor = np.where(rows.active, rows.d_min - margin, -np.inf)
    worst = int(np.argmin(d - floor))
    if d[worst] < floor[worst]:
        what = "inside the clearance" if rows.is_conductor_row[worst] else "in contact"
        return f"{rows.names[worst]}: {d[worst]:.3f} m, at least {floor[worst]:.3f} m needed ({what})"
    return None


class JointSpacePlanner:
    """Allocate once per scene and target (it holds the filter's rows); `plan` per start."""

    def __init__(
        self, rows: ClearanceRows, config: TransferConfig | None = None, safety: SafetyConfig | None = None
    ) -> None:
        """`rows`: the safety filter's (`SafetyFilter.rows`), whose margins `safety` are."""
        self.rows = rows
        # The tool keeps off its target conductor as off any other: the policy brings it there, a
        # transfer has no business touching it (planned to the filter's touching requirement, a
        # transfer's chord between checks laid the tool on its line, which then held it there for the
        # rest of the episode: 5 of 14 stowed liveline episodes lost through the layer).
        self._d_min = rows.d_min.copy()
        if rows.target_row >= 0:
            self._d_min[rows.target_row] = rows.tool_off_conductor_m
        self.cfg = config or TransferConfig()
        self.safety = safety or SafetyConfig()
        self._extra_m = self.cfg.clearance_extra_m
        self._wanted = self._need = self._wanted_with(self._extra_m)
        self.checks = 0

    def _wanted_with(self, extra_m: float) -> np.ndarray:
        """Each row's requirement plus `extra_m`. The extra is asked against hazards and the ground;
        the arm's own links keep the filter's margin only (a wrist beside the forearm has no more
        room than that in many poses)."""
        extra = np.where(self.rows.is_self_row, 0.0, extra_m)
        return np.where(self.rows.active, self._d_min + extra, -np.inf)

    def _distances(self, q_rad: np.ndarray) -> np.ndarray:
        """Each row's distance at q; +inf for a row no motion changes (the shoulder capsule's height
        over the ground turns with the base about the vertical axis and stays where it is)."""
        d, jac = self.rows.evaluate(q_rad)
        return np.where(np.abs(jac).max(axis=1) > MOVING_JACOBIAN_M_PER_RAD, d, np.inf)

    def _needs_between(self, q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
        """What each row must keep along a path from `q0` to `q1`: its requirement plus the extra, or,
        for a row an end holds tighter (a folded arm's own links, the shoulder's fixed height over the
        ground, a handoff pose beside a post), no less than at that end: the path may leave a tight
        spot and enter one, never go deeper than either end."""
        d = np.minimum(self._distances(q0), self._distances(q1))
        return np.minimum(self._wanted, d - START_TOLERANCE_M)

    def _slack(self, q_rad: np.ndarray) -> float:
        """The smallest margin over the planner's requirement (the filter's, the tool off its target
        line), of every active row."""
        d = self._distances(q_rad)
        return float(np.min(np.where(self.rows.active, d - self._d_min, np.inf)))

    def clear(self, q_rad: np.ndarray) -> bool:
        """Every row at least its requirement plus the extra, and inside the joint range."""
        self.checks += 1
        q = np.asarray(q_rad, float)
        if np.any(q < Q_MIN_RAD) or np.any(q > Q_MAX_RAD):
            return False
        return bool(np.all(self._distances(q) >= self._need))

    def segment_clear(self, a: np.ndarray, b: np.ndarray) -> bool:
        """Configurations at most `step_rad` apart from a to b (both ends included) all clear."""
        n = max(1, int(np.ceil(np.abs(b - a).max() / self.cfg.step_rad)))
        return all(self.clear(a + (b - a) * (k / n)) for k in range(1, n + 1))

    def handoff_pose(self, q_start_rad: np.ndarray, rng: np.random.Generator) -> np.ndarray | None:
        """The pose of the ready envelope (its copy nearest the start, `ready_copy_near`) farthest
        inside the filter's requirements: its centre when that keeps the extra on every row, else the
        best of `handoff_tries` drawn inside it. When no draw meets the requirements (a post beside
        the envelope leaves a narrow clear corner the draws miss), the envelope's slack is climbed
        (`_climb_slack`) from the start's nearest pose of the envelope and from the clearest of the
        centre and the draws. A handoff, drawn or climbed, has more slack than `START_TOLERANCE_M`,
        which a path to it may lose (`_needs_between`); None when no pose found has."""
        centre = ready_copy_near(q_start_rad)
        if self._slack(centre) >= self._extra_m:
            return centre
        best, best_slack = None, START_TOLERANCE_M
        top, top_slack = centre, self._slack(centre)
        for _ in range(self.cfg.handoff_tries):
            q = centre + rng.uniform(-1.0, 1.0, N_JOINTS) * READY_SPREAD_RAD
            slack = self._slack(q)
            if slack > top_slack:
                top, top_slack = q, slack
            if slack > best_slack:
                best, best_slack = q, slack
                if slack >= self._extra_m:
                    break
        if best is not None:
            return best
        lo, hi = centre - READY_SPREAD_RAD, centre + READY_SPREAD_RAD
        for seed in (np.clip(np.asarray(q_start_rad, float), lo, hi), top):
            q = self._climb_slack(seed, lo, hi)
            slack = self._slack(q)
            if slack > best_slack:
                best, best_slack = q, slack
        return best

    def _climb_slack(self, q_rad: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """A pose in the box [lo, hi] with more slack (`_slack`) than `q_rad`, or `q_rad`: sequential
        linear programs, each raising the smallest slack of the rows linearized about the pose, a
        joint moving at most a trust radius; a step is kept only when the true slack rises, else the
        radius halves. Deterministic (no draws), so a plan stays a function of its start and scene."""
        q = np.clip(np.asarray(q_rad, float), lo, hi)
        slack, trust = self._slack(q), CLIMB_TRUST_RAD
        objective = np.r_[np.zeros(N_JOINTS), -1.0]  # maximize t, the smallest linearized slack
        for _ in range(CLIMB_STEPS):
            d, jac = self.rows.evaluate(q)
            rows = self.rows.active & (np.abs(jac).max(axis=1) > MOVING_JACOBIAN_M_PER_RAD)
            # d + J dq - d_min >= t  <=>  -J dq + t <= d - d_min
            a_ub = np.hstack([-jac[rows], np.ones((int(rows.sum()), 1))])
            b_ub = d[rows] - self._d_min[rows]
            bounds = [(max(lo[j] - q[j], -trust), min(hi[j] - q[j], trust)) for j in range(N_JOINTS)]
            # The dual simplex pinned: the same vertex whichever solver "highs" would pick.
            step = linprog(objective, A_ub=a_ub, b_ub=b_ub, bounds=[*bounds, (None, None)], method="highs-ds")
            if step.status != 0:
                break
            nxt = np.clip(q + step.x[:N_JOINTS], lo, hi)
            nxt_slack = self._slack(nxt)
            if nxt_slack > slack + CLIMB_MIN_GAIN_M:
                q, slack = nxt, nxt_slack
            else:
                trust *= 0.5
                if trust < CLIMB_MIN_TRUST_RAD:
                    break
        return q

    def plan(self, q_start_rad: np.ndarray) -> TransferPlan:
        """A path from `q_start_rad` to a handoff pose of the ready envelope (see the module docstring)."""
        self.checks = 0
        q0 = np.asarray(q_start_rad, float).copy()
        if in_ready_envelope(q0):
            return TransferPlan(PlanStatus.IN_ENVELOPE, q0[None], 0)
        if start_problem(self.rows, q0, self.safety) is not None:
            return TransferPlan(PlanStatus.START_BLOCKED, np.zeros((0, N_JOINTS)), self.checks)
        if wound_past_a_fold(q0) is not None:
            return TransferPlan(PlanStatus.WOUND, np.zeros((0, N_JOINTS)), self.checks)
        for extra_m in (self.cfg.clearance_extra_m, *self.cfg.fallback_extras_m):
            plan = self._plan_keeping(q0, extra_m, np.random.default_rng(self.cfg.seed))
            if plan.status != PlanStatus.NO_PATH:
                break
        self._extra_m, self._wanted = self.cfg.clearance_extra_m, self._wanted_with(self.cfg.clearance_extra_m)
        return dataclasses.replace(plan, checks=self.checks)

    def _plan_keeping(self, q0: np.ndarray, extra_m: float, rng: np.random.Generator) -> TransferPlan:
        """The plan with every row kept `extra_m` beyond its requirement (see `plan`)."""
        self._extra_m, self._wanted = extra_m, self._wanted_with(extra_m)
        self._need = self._wanted
        goal = self.handoff_pose(q0, rng)
        if goal is None:
            return TransferPlan(PlanStatus.NO_HANDOFF, np.zeros((0, N_JOINTS)), self.checks)
        self._need = self._needs_between(q0, goal)
        escape = self._escape(q0)
        q1 = escape[-1]
        self._need = self._needs_between(q1, goal)
        for path in self._direct_paths(q1, goal):
            if all(self.segment_clear(a, b) for a, b in itertools.pairwise(path)):
                return TransferPlan(PlanStatus.OK, np.stack(escape[:-1] + list(self._shortcut(path, rng))), self.checks)
        path = self._rrt_connect(q1, goal, rng)
        if path is None:
            return TransferPlan(PlanStatus.NO_PATH, np.zeros((0, N_JOINTS)), self.checks)
        return TransferPlan(PlanStatus.OK, np.stack(escape[:-1] + list(self._shortcut(path, rng))), self.checks)

    def _escape(self, q0: np.ndarray) -> list[np.ndarray]:
        """Out of a tight start: steps of `step_rad` up the gradients of the rows the start holds
        tighter than wanted (a folded wrist against the forearm), each step clear and none losing
        clearance, until every such row has its requirement plus the extra or no step gains. The
        layer asks the same of a start inside its margins: the first motions must gain on them."""
        path = [q0]
        q = q0.copy()
        for _ in range(ESCAPE_STEPS):
            d, jac = self.rows.evaluate(q)
            moving = np.abs(jac).max(axis=1) > MOVING_JACOBIAN_M_PER_RAD
            deficit = np.where(self.rows.active & moving, self._wanted - d, 0.0)
            if not np.any(deficit > 0):
                break
            rows = np.flatnonzero(deficit > 0)
            g = (jac[rows] / np.linalg.norm(jac[rows], axis=1, keepdims=True) * deficit[rows, None]).sum(axis=0)
            if np.abs(g).max() < 1e-12:
                break
            nxt = q + g * (self.cfg.step_rad / np.abs(g).max())
            self._need = np.minimum(self._need, d - START_TOLERANCE_M)  # nothing loses on the way out
            if not self.clear(nxt):
                break
            q = nxt
            path.append(q.copy())
        return path

    @staticmethod
    def _direct_paths(q0: np.ndarray, goal: np.ndarray) -> list[list[np.ndarray]]:
        """Paths tried before sampling. The straight segment; then the ready posture at the start's
        base yaw, the base turned in it, the handoff pose (an arm parked facing away unfolds where it
        is, out of the work, and turns as compact as the ready posture is); the same with the wrists
        set to the handoff's first, or once upright (wrist 2 changes branch best where the forearm
        stands clear of wrist 3); and turning tucked, the forearm raised, for a handoff among posts."""
        upright = ready_copy_near(q0)
        upright[0] = q0[0]
        turned = upright.copy()
        turned[0] = goal[0]
        wrists_first = q0.copy()
        wrists_first[3:] = goal[3:]
        upright_own_wrists = upright.copy()
        upright_own_wrists[3:] = q0[3:]
        tucked, tucked_turned = upright.copy(), turned.copy()
        tucked[2] = tucked_turned[2] = upright[2] - TUCK_ELBOW_RAD
        return [
            [q0, goal],
            [q0, upright, turned, goal],
            [q0, wrists_first, upright, turned, goal],
            [q0, upright_own_wrists, upright, turned, goal],
            [q0, upright, tucked, tucked_turned, turned, goal],
        ]

    # -- RRT-Connect ------------------------------------------------------------------------------
    def _steer(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        step = np.abs(b - a).max()
        return b if step <= self.cfg.extend_rad else a + (b - a) * (self.cfg.extend_rad / step)

    def _extend(self, nodes: list[np.ndarray], parents: list[int], target: np.ndarray) -> int | None:
        """One step of the tree toward `target`: the new node's index, or None when blocked."""
        near = int(np.argmin([np.abs(n - target).max() for n in nodes]))
        new = self._steer(nodes[near], target)
        if not self.segment_clear(nodes[near], new):
            return None
        nodes.append(new)
        parents.append(near)
        return len(nodes) - 1

    def _connect(self, nodes: list[np.ndarray], parents: list[int], target: np.ndarray) -> int | None:
        """Extend toward `target` until it is reached (its index) or blocked (None)."""
        while True:
            k = self._extend(nodes, parents, target)
            if k is None:
                return None
            if np.abs(nodes[k] - target).max() < 1e-12:
                return k

    @staticmethod
    def _branch(nodes: list[np.ndarray], parents: list[int], k: int) -> list[np.ndarray]:
        out = []
        while k >= 0:
            out.append(nodes[k])
            k = parents[k]
        return out

    def _rrt_connect(self, q0: np.ndarray, goal: np.ndarray, rng: np.random.Generator) -> list[np.ndarray] | None:
        trees = ([q0], [-1]), ([goal], [-1])
        span_lo = np.minimum(np.minimum(q0, goal) - np.pi, Q_MAX_RAD)
        span_hi = np.maximum(np.maximum(q0, goal) + np.pi, Q_MIN_RAD)
        lo, hi = np.maximum(Q_MIN_RAD, span_lo), np.minimum(Q_MAX_RAD, span_hi)
        for i in range(self.cfg.max_samples):
            a, b = trees if i % 2 == 0 else trees[::-1]
            if rng.random() < 0.5:
                sample = rng.uniform(lo, hi)
            else:
                # Near the straight segment, the wrists held close to it: where the wrist may be is a
                # narrow band (the forearm beside wrist 3), which uniform samples rarely hit.
                u = rng.random()
                sample = np.clip(q0 + u * (goal - q0) + rng.normal(0.0, NEAR_LINE_STD_RAD), lo, hi)
            k = self._extend(*a, sample)
            if k is None:
                continue
            j = self._connect(*b, a[0][k])
            if j is not None:
                side_a, side_b = self._branch(*a, k)[::-1], self._branch(*b, j)
                path = side_a + side_b[1:]
                return path if a is trees[0] else path[::-1]
        return None

    def _shortcut(self, path: list[np.ndarray], rng: np.random.Generator) -> np.ndarray:
        """Random shortcuts between two points of the path's segments, kept when clear."""
        pts = [p.copy() for p in path]
        for _ in range(self.cfg.shortcut_passes):
            if len(pts) < 3:
                break
            i, j = sorted(rng.choice(len(pts), 2, replace=False))
            if j - i < 2:
                continue
            if self.segment_clear(pts[i], pts[j]):
                pts = pts[: i + 1] + pts[j:]
        return np.stack(pts)


class Transfer:
    """Follows a plan: a nominal joint velocity each cycle until the handoff pose, then None.

    Pure pursuit in joint space: the arm's nearest point on the path (searched forward from the last
    one), and the point `lookahead_rad` further along as the aim, at `speed_fraction` of the joints'
    limits; into the handoff pose the command is `approach_gain_per_s` times the remaining error. So
    the arm stays on the planned path instead of cutting its corners."""

    def __init__(self, plan: TransferPlan, config: TransferConfig | None = None) -> None:
        if not plan.ok:
            raise ValueError(f"no transfer to follow: {plan.status.value}")
        self.cfg = config or TransferConfig()
        self.waypoints = plan.waypoints_rad
        seg = np.diff(self.waypoints, axis=0)
        self._seg_len = np.abs(seg).max(axis=1) if len(seg) else np.zeros(0)
        self._s_at = np.concatenate([[0.0], np.cumsum(self._seg_len)])
        self._s = 0.0
        self.done = len(self.waypoints) < 2 or self._s_at[-1] < 1e-9
        self._limit = self.cfg.speed_fraction * DQ_MAX_RAD_S

    @property
    def handoff_rad(self) -> np.ndarray:
        return self.waypoints[-1]

    def _point(self, s: float) -> np.ndarray:
        """The path's configuration at arc length s (max-norm radians from the start)."""
        s = min(max(s, 0.0), self._s_at[-1])
        i = min(int(np.searchsorted(self._s_at, s, side="right")) - 1, len(self._seg_len) - 1)
        f = 0.0 if self._seg_len[i] == 0 else (s - self._s_at[i]) / self._seg_len[i]
        return self.waypoints[i] + f * (self.waypoints[i + 1] - self.waypoints[i])

    def _project(self, q: np.ndarray) -> float:
        """The arc length of the path point nearest q, no further back than the last one found and at
        most one lookahead ahead (so a path that doubles back is followed in order)."""
        lo, hi = self._s, min(self._s + 2 * self.cfg.lookahead_rad, self._s_at[-1])
        grid = np.linspace(lo, hi, 17)
        return float(grid[np.argmin([np.abs(self._point(g) - q).max() for g in grid])])

    def command(self, q_rad: np.ndarray) -> np.ndarray | None:
        """The nominal joint velocity (rad/s) from the measured `q_rad`; None once handed over."""
        if self.done:
            return None
        q = np.asarray(q_rad, float)
        self._s = self._project(q)
        end = self._s_at[-1]
        err_end = self.waypoints[-1] - q
        if end - self._s < self.cfg.lookahead_rad:
            if np.abs(err_end).max() < self.cfg.arrive_rad:
                self.done = True
                return None
            v = self.cfg.approach_gain_per_s * err_end
            return np.clip(v, -self._limit, self._limit)
        err = self._point(self._s + self.cfg.lookahead_rad) - q
        # Every joint arrives together: the largest time any joint needs at its speed sets the pace.
        t = max(float(np.max(np.abs(err) / self._limit)), 1e-9)
        return err / t
