"""Graph SLAM for ``duckiesim map`` (worlds and logs alike): the scan-matching front end
(``slam.py``) places each scan against a local map; its keyframes become the nodes of a pose graph
(``posegraph.py``), linked in order by the front end's relative motion with the information its
registration carried. Every ``submap_nodes`` consecutive nodes make a submap: a rigid local
occupancy grid in its first node's frame. Loops close when a node's scan is found in an earlier
submap near where the graph puts it:

1. **candidates**: finished submaps that ended at least ``min_separation_nodes`` nodes ago and have
   a node within ``search_radius_m`` of the current node's estimate, nearest first;
2. **search**: the branch-and-bound global search over the submap's grid
   (``localization/global_search.py``), restricted to 1.5 x the gate around where the graph puts
   the node: ``gate_m`` plus ``gate_per_m`` per metre driven since the last accepted closure (the
   front end's drift), at most ``max_gate_m``, and likewise in yaw;
3. **verification**: the best hypothesis within the gate, refined point to point against the
   submap's points (kiss-icp, as the front end registers), must score ``min_score`` with
   ``min_inlier_share`` of its points on surfaces, and be clearly ahead of every other place found
   (``ambiguity_margin``): a submap with two look-alike places proves nothing; a match that would
   move the node by more than ``confirm_free_m`` / ``confirm_free_deg`` waits until a second one,
   within ``confirm_window_nodes``, implies the same correction;
4. **edge**: the match becomes a robust (Cauchy) loop edge; the graph is optimized incrementally
   (every ``optimize_every`` closures, or at once when one moves the estimate by more than
   ``optimize_innovation_m``), closures the optimized graph contradicts (chi^2 above
   ``outlier_chi2``) are switched off, and the front end is re-anchored on the moved keyframes.

Every scan's pose is its node's optimized pose composed with the front end's motion since it.
Numerical core: no simulator, no viewer.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import numpy as np
from kiss_icp.mapping import VoxelHashMap
from kiss_icp.registration import Registration

from duckiesim import se2
from duckiesim.errors import ConfigError
from duckiesim.localization.global_search import GlobalSearch
from duckiesim.mapping import BackEndConfig, FrontEndConfig, OccupancyMapper
from duckiesim.posegraph import LOOP, ODOMETRY, PoseGraph
from duckiesim.slam import ScanMatchingFrontEnd, voxel_thin, xyz


@dataclass
class Submap:
    """Nodes ``first`` .. ``first + len(members) - 1``; their scans in the first node's frame."""

    first: int
    members: list[int] = field(default_factory=list)
    # the members' poses in the first node's frame, as its grid was built from them
    member_poses: np.ndarray | None = None
    search: GlobalSearch | None = None
    points: VoxelHashMap | None = None  # its scans' points, for the point-level refinement
    finished: bool = False
    closed_at: int = -10**9  # the last node that closed a loop into it
    failed: bool = False  # its grid could not be searched (no free space, no surface)


@dataclass(frozen=True)
class Closure:
    """One loop-closure try that found a match: node, the submap member it is tied to (the one the
    match lies nearest; "outside the gate" records keep the submap's first node), the node's pose
    seen from it, and what happened."""

    node: int
    anchor: int
    anchor_T_base: tuple[float, float, float]
    score: float
    inlier_share: float
    status: str  # accepted | rejected: <why> | switched off
    edge: int | None = None


def _closure(node, anchor, anchor_T_base, hypothesis, status: str, edge: int | None = None) -> Closure:
    return Closure(node, anchor, tuple(float(v) for v in anchor_T_base), float(hypothesis.score),
                   float(hypothesis.inlier_share), status, edge)


# A submap wider than this many times its range has its nodes spread by an odometry jump (a log's
# glitch), not by driving: it gets no grid (which could be vast).
SUBMAP_MAX_EXTENT_FACTOR = 6.0
# what a closure says (m, deg) along a direction its scan leaves free: nothing much
CLOSURE_FREE_SIGMAS = (1.0, 10.0)


class GraphSlam:
    """``step`` every scan in order; ``scan_poses()`` gives them all, optimized."""

    def __init__(self, base_T_laser, start_map_T_base, front_end: FrontEndConfig = FrontEndConfig(),
                 back_end: BackEndConfig = BackEndConfig(), beam_increment_rad: float = math.radians(0.25)):
        self.config = back_end
        self.base_T_laser = np.asarray(base_T_laser, dtype=float)
        self.front_end = ScanMatchingFrontEnd(base_T_laser, start_map_T_base, front_end, beam_increment_rad)
        self.graph = PoseGraph(back_end.cauchy_scale)
        self._registration = Registration(max_num_iterations=front_end.max_iterations,
                                          convergence_criterion=front_end.convergence, max_num_threads=1)
        # the last node's pose in the front end's frame (the front end's motion since it places each scan)
        self._last_node_front_end_pose: np.ndarray | None = None
        self._node_points: list[np.ndarray] = []  # each node's scan (laser frame)
        self.node_stamps: list[float] = []
        self._keyframe_nodes: list[int] = []  # the nodes that are front-end keyframes, in order
        self._scan_node: list[int] = []  # per scan: its node, and its pose from that node
        self._scan_offset: list[np.ndarray] = []
        self.submaps: list[Submap] = []
        self.closures: list[Closure] = []
        self._unoptimized = 0
        self._driven_since_closure = 0.0  # m along the node chain since the last accepted closure
        self._pending: list[tuple] = []  # matches that would move the graph, awaiting a second
        self.optimizations = 0
        self.optimization_seconds = 0.0
        self.search_seconds = 0.0
        self.searches = 0
        self.front_end_seconds = 0.0
        # called with this object when the graph grew by ``listen_every_nodes`` nodes or was
        # optimized (a recording of the graph as it grows: viz.GraphRecording)
        self.listener = None
        self.listen_every_nodes = 10

    # --- per scan ---------------------------------------------------------------------------

    def step(self, stamp: float, odom_T_base, points_laser) -> np.ndarray:
        """Register one scan; returns its map_T_base as the graph knows it now."""
        points_laser = np.asarray(points_laser, dtype=float).reshape(-1, 2)
        points_laser = points_laser[np.all(np.isfinite(points_laser), axis=1)]
        began = time.perf_counter()
        pose = self.front_end.step(odom_T_base, points_laser)
        self.front_end_seconds += time.perf_counter() - began
        if self.front_end.keyframe or not len(self.graph):
            # the scan is the node: no offset (a closure it triggers may re-anchor the front end,
            # whose earlier frame ``pose`` is in)
            self._add_node(stamp, pose, points_laser, self.front_end.keyframe)
            offset = np.zeros(3)
        else:
            offset = se2.between(self._last_node_front_end_pose, pose)
        node = len(self.graph) - 1
        self._scan_node.append(node)
        self._scan_offset.append(offset)
        return se2.compose(self.graph.pose(node), offset)

    def finish(self) -> None:
        """A last optimization with every closure found."""
        if self._unoptimized:
            self._optimize()

    def scan_poses(self, without_closures: bool = False) -> np.ndarray:
        """(S, 3) map_T_base of every scan stepped, from the optimized nodes; ``without_closures``:
        from the nodes chained by the front end's edges alone (what the front end alone makes)."""
        if not self._scan_node:
            return np.zeros((0, 3))
        nodes = self.graph.poses if not without_closures else self._chained()
        poses = nodes[np.array(self._scan_node)]
        offsets = np.array(self._scan_offset)
        c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
        return np.column_stack([poses[:, 0] + c * offsets[:, 0] - s * offsets[:, 1],
                                poses[:, 1] + s * offsets[:, 0] + c * offsets[:, 1],
                                se2.wrap_angle(poses[:, 2] + offsets[:, 2])])

    def _chained(self) -> np.ndarray:
        chained = [self.graph.pose(0)] if len(self.graph) else []
        for edge in self.graph.edges():
            if edge["kind"] == ODOMETRY:  # node k's edge from k - 1, in order
                chained.append(se2.compose(chained[edge["i"]], edge["z"]))
        return np.array(chained).reshape(-1, 3)

    # --- nodes and submaps ------------------------------------------------------------------

    def _add_node(self, stamp: float, front_end_pose: np.ndarray, points_laser: np.ndarray, keyframe: bool) -> None:
        """``keyframe``: the scan is in the front end's local map (a first scan without points is not)."""
        if not len(self.graph):
            node = self.graph.add_node(front_end_pose)
        else:
            previous = len(self.graph) - 1
            motion = se2.between(self._last_node_front_end_pose, front_end_pose)
            node = self.graph.add_node(se2.compose(self.graph.pose(previous), motion))
            self._driven_since_closure += math.hypot(motion[0], motion[1])
            self.graph.add_edge(previous, node, motion, self._edge_information(), ODOMETRY)
        if keyframe:
            self._keyframe_nodes.append(node)
        self._last_node_front_end_pose = np.asarray(front_end_pose, dtype=float).copy()
        self._node_points.append(points_laser)
        self.node_stamps.append(float(stamp))
        if not self.submaps or len(self.submaps[-1].members) >= self.config.submap_nodes:
            if self.submaps:
                self.submaps[-1].finished = True
            self.submaps.append(Submap(first=node))
        self.submaps[-1].members.append(node)
        if self.config.enabled and node % self.config.closure_every_nodes == 0:
            self._try_closures(node)
        if self.listener is not None and node % self.listen_every_nodes == 0:
            self.listener(self)

    def _edge_information(self) -> np.ndarray:
        information = self.front_end.information
        if not np.any(information):  # the registration said nothing: the odometry's word alone
            fe = self.front_end.config
            information = np.diag([fe.odometry_sigma_m ** -2, fe.odometry_sigma_m ** -2,
                                   np.radians(fe.odometry_sigma_deg) ** -2])
        return self._about_base(information)

    def _closure_information(self, first_T_base: np.ndarray, points_laser: np.ndarray) -> np.ndarray:
        """A closure's information: its stated precision along the directions the node's scan fixes
        at the matched pose, next to nothing along those it leaves free (a scan from a doorway into
        a corridor matches anywhere along it)."""
        config = self.config
        fixed = (config.closure_sigma_m, config.closure_sigma_deg)
        first_T_laser = se2.compose(first_T_base, self.base_T_laser)
        constraint = self.front_end.constraint_directions(first_T_laser, points_laser)
        if constraint is None:
            information = np.diag([fixed[0] ** -2, fixed[0] ** -2, math.radians(fixed[1]) ** -2])
        else:
            information = self.front_end.information_along(*constraint, first_T_laser[2], fixed, CLOSURE_FREE_SIGMAS)
        return self._about_base(information)

    def _about_base(self, information: np.ndarray) -> np.ndarray:
        """Information over the laser's (x, y, yaw) as information over the base's."""
        laser_T_base = se2.inverse(self.base_T_laser)
        c, s = np.cos(laser_T_base[2]), np.sin(laser_T_base[2])
        rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return rotation.T @ information @ rotation + np.eye(3) * 1e-6

    def _submap_search(self, submap: Submap) -> GlobalSearch | None:
        if submap.search is None and not submap.failed:
            config = self.config
            anchor = self.graph.pose(submap.first)
            laser_poses, clouds = [], []
            submap.member_poses = np.array([se2.between(anchor, self.graph.pose(member)) for member in submap.members])
            for member, member_pose in zip(submap.members, submap.member_poses):
                laser_pose = se2.compose(member_pose, self.base_T_laser)
                points = self._node_points[member]
                points = points[np.hypot(points[:, 0], points[:, 1]) <= config.submap_range_m]
                laser_poses.append(laser_pose)
                clouds.append(points)
            reach = np.vstack([se2.transform_points(p, c) for p, c in zip(laser_poses, clouds)] +
                              [np.array(laser_poses)[:, :2]])
            margin = 5 * config.submap_resolution_m
            low, high = reach.min(axis=0) - margin, reach.max(axis=0) + margin
            if np.any(high - low > SUBMAP_MAX_EXTENT_FACTOR * config.submap_range_m):
                submap.failed = True  # its nodes are spread over an odometry jump: no grid for it
                return None
            mapper = OccupancyMapper(config.submap_resolution_m, (low[0], low[1], high[0], high[1]))
            for laser_pose, points in zip(laser_poses, clouds):
                ranges = np.hypot(points[:, 0], points[:, 1])
                angles = np.arctan2(points[:, 1], points[:, 0])
                mapper.integrate(laser_pose, ranges, angles, np.inf)
            fe = self.front_end.config
            submap.points = VoxelHashMap(fe.voxel_size_m, 1e6, fe.max_points_per_voxel)
            submap.points.add_points(xyz(np.vstack([se2.transform_points(p, c) for p, c in zip(laser_poses, clouds)])))
            try:
                submap.search = GlobalSearch(mapper.to_grid(), config.global_search)
            except ConfigError:  # no occupied cell: nothing to match against
                submap.failed = True
            if submap.search is not None and submap.search.num_candidate_cells == 0:
                submap.search, submap.failed = None, True
        return submap.search

    # --- loop closure -----------------------------------------------------------------------

    def _candidates(self, node: int) -> list[Submap]:
        config = self.config
        poses = self.graph.poses
        distances = np.hypot(*(poses[:, :2] - poses[node, :2]).T)  # every node's from this one
        found = []
        for submap in self.submaps:
            if (not submap.finished or submap.members[-1] > node - config.min_separation_nodes
                    or node - submap.closed_at < config.submap_cooldown_nodes):
                continue
            distance = distances[submap.first:submap.members[-1] + 1].min()  # its members are consecutive
            if distance <= config.search_radius_m:
                found.append((distance, submap.first, submap))
        found.sort(key=lambda item: item[:2])
        return [submap for _, _, submap in found[:config.max_candidates]]

    def _try_closures(self, node: int) -> None:
        config = self.config
        points = self._node_points[node]
        if len(points) < self.front_end.config.min_points:
            return
        for submap in self._candidates(node):
            search = self._submap_search(submap)
            if search is None:
                continue
            anchor = submap.first
            predicted = se2.between(self.graph.pose(anchor), self.graph.pose(node))
            laser_T_base = se2.inverse(self.base_T_laser)
            gate_m = min(config.gate_m + config.gate_per_m * self._driven_since_closure, config.max_gate_m)
            gate_rad = math.radians(min(config.gate_deg + config.gate_deg_per_m * self._driven_since_closure,
                                        config.max_gate_deg))
            began = time.perf_counter()
            # searched a little beyond the gate, so that a rival just outside it still shows
            window = (se2.compose(predicted, self.base_T_laser), 1.5 * gate_m, min(1.5 * gate_rad, math.pi))
            hypotheses = search.search_detailed(points, window=window).hypotheses
            self.search_seconds += time.perf_counter() - began
            self.searches += 1
            if not hypotheses:
                continue
            in_gate = []
            for hypothesis in hypotheses:
                anchor_T_base = se2.compose(np.asarray(hypothesis.map_T_laser), laser_T_base)
                deviation = se2.between(predicted, anchor_T_base)
                if math.hypot(deviation[0], deviation[1]) <= gate_m and abs(deviation[2]) <= gate_rad:
                    in_gate.append((hypothesis, anchor_T_base))
            if not in_gate:
                best = hypotheses[0]
                self._record(node, anchor, se2.compose(np.asarray(best.map_T_laser), laser_T_base), best,
                             "rejected: outside the gate")
                continue
            best, anchor_T_base = in_gate[0]
            # the search's pose is as good as its grid (its walls sit on cell faces, up to half a
            # cell off the true surfaces): the point-level registration the front end uses finishes it
            anchor_T_base = self._refine(submap, points, anchor_T_base)
            information = self._closure_information(anchor_T_base, points)
            # the match is tied to the member it lies nearest: a submap bent by the front end's
            # drift then misplaces it by the bend near that node, not by the bend over the submap
            anchor, anchor_T_base = self._nearest_member(submap, anchor_T_base)
            predicted = se2.between(self.graph.pose(anchor), self.graph.pose(node))
            rivals = [h for h in hypotheses if h is not best and h.score >= best.score - config.ambiguity_margin]
            if best.score < config.min_score or best.inlier_share < config.min_inlier_share:
                self._record(node, anchor, anchor_T_base, best, "rejected: weak match")
            elif rivals:
                self._record(node, anchor, anchor_T_base, best, "rejected: ambiguous")
            else:
                self._consider(node, anchor, anchor_T_base, predicted, best, information, submap)

    def _consider(self, node: int, anchor: int, anchor_T_base: np.ndarray, predicted: np.ndarray, hypothesis,
                  information: np.ndarray, submap: Submap) -> None:
        """A verified match becomes an edge at once if it agrees with where the graph puts the node
        (``confirm_free_m`` / ``confirm_free_deg``). One that would move the node further waits for a
        second match, found within ``confirm_window_nodes``, that implies the same correction: the
        two corrected nodes must stand to each other as the front end says they do (within
        ``confirm_m`` / ``confirm_deg``). A wrong match (a corridor's repeating doors, a look-alike
        room) seldom repeats itself consistently from two places."""
        config = self.config
        correction = se2.between(predicted, anchor_T_base)
        small = (math.hypot(correction[0], correction[1]) <= config.confirm_free_m
                 and abs(correction[2]) <= math.radians(config.confirm_free_deg))
        confirmed = []
        if not small:
            corrected = se2.compose(self.graph.pose(anchor), anchor_T_base)
            self._pending = [p for p in self._pending if node - p[0] <= config.confirm_window_nodes]
            for pending in self._pending:
                other, other_anchor, other_z = pending[:3]
                other_corrected = se2.compose(self.graph.pose(other_anchor), other_z)
                disagreement = se2.between(se2.between(other_corrected, corrected),
                                           se2.between(self.graph.pose(other), self.graph.pose(node)))
                if (math.hypot(disagreement[0], disagreement[1]) <= config.confirm_m
                        and abs(disagreement[2]) <= math.radians(config.confirm_deg)):
                    confirmed.append(pending)
            if not confirmed:
                self._pending.append((node, anchor, anchor_T_base, hypothesis, information, submap, len(self.closures)))
                self._record(node, anchor, anchor_T_base, hypothesis, "rejected: unconfirmed")
                return
        for pending in confirmed:  # the earlier match, now confirmed, becomes an edge too
            self._pending.remove(pending)
            self._add_closure(*pending)
        self._add_closure(node, anchor, anchor_T_base, hypothesis, information, submap)
        if (self._unoptimized >= config.optimize_every
                or math.hypot(correction[0], correction[1]) >= config.optimize_innovation_m):
            self._optimize()

    def _add_closure(self, node, anchor, anchor_T_base, hypothesis, information, submap,
                     record: int | None = None) -> None:
        """The match as a robust loop edge; ``record``: the index of its "unconfirmed" record to
        overwrite (a confirmed earlier match), else a new record."""
        edge = self.graph.add_edge(anchor, node, anchor_T_base, information, LOOP, robust=True)
        closure = _closure(node, anchor, anchor_T_base, hypothesis, "accepted", edge)
        if record is None:
            self.closures.append(closure)
        else:
            self.closures[record] = closure
        submap.closed_at, self._driven_since_closure = node, 0.0
        self._unoptimized += 1

    @staticmethod
    def _nearest_member(submap: Submap, first_T_base: np.ndarray) -> tuple[int, np.ndarray]:
        """The submap member nearest a pose in the submap's frame, and the pose seen from it."""
        nearest = int(np.argmin(np.hypot(*(submap.member_poses[:, :2] - first_T_base[:2]).T)))
        return submap.members[nearest], se2.between(submap.member_poses[nearest], first_T_base)

    def _refine(self, submap: Submap, points_laser: np.ndarray, anchor_T_base: np.ndarray) -> np.ndarray:
        fe = self.front_end.config
        guess = se2.to_matrix4(se2.compose(anchor_T_base, self.base_T_laser))
        aligned = self._registration.align_points_to_map(xyz(voxel_thin(points_laser, fe.scan_voxel_m)), submap.points,
                                                         guess, fe.max_correspondence_m, fe.kernel_m2)
        refined = se2.compose(se2.from_matrix(np.asarray(aligned)), se2.inverse(self.base_T_laser))
        moved = se2.between(anchor_T_base, refined)
        # a registration that wandered off (a few cm is its job) keeps the search's pose
        return refined if math.hypot(moved[0], moved[1]) < 0.2 and abs(moved[2]) < math.radians(5) else anchor_T_base

    def _record(self, node, anchor, anchor_T_base, hypothesis, status) -> None:
        self.closures.append(_closure(node, anchor, anchor_T_base, hypothesis, status))

    def _optimize(self) -> None:
        began = time.perf_counter()
        before = self.graph.poses
        self.graph.optimize()
        switched_off = self.graph.disable_outliers(self.config.outlier_chi2)
        if switched_off:
            for k, closure in enumerate(self.closures):
                if closure.edge in switched_off:
                    self.closures[k] = dataclasses.replace(closure, status="switched off")
            for node, pose in enumerate(before):
                self.graph.set_pose(node, pose)
            self.graph.optimize()
        self._unoptimized = 0
        self.optimizations += 1
        self.optimization_seconds += time.perf_counter() - began
        self._reanchor()
        if self.listener is not None:
            self.listener(self)

    def _reanchor(self) -> None:
        """The front end continues from the moved graph: its current pose through the last node,
        its local map from the window's keyframes (the last nodes) where they now are."""
        last = len(self.graph) - 1
        since_last = se2.between(self._last_node_front_end_pose, self.front_end.map_T_base)
        window = self.front_end.window_size
        nodes = self._keyframe_nodes[len(self._keyframe_nodes) - window:]
        poses = self.graph.poses
        self.front_end.reanchor(se2.compose(poses[last], since_last), [poses[k] for k in nodes])
        self._last_node_front_end_pose = poses[last].copy()  # the front end's frame is now the graph's

    def loop_edges(self) -> tuple[np.ndarray, np.ndarray]:
        """(K, 2) node pairs of the loop closures added, and (K,) whether each is still enabled."""
        i, j, kind, enabled = self.graph.edge_table()
        loop = kind == LOOP
        return np.column_stack([i[loop], j[loop]]).reshape(-1, 2), enabled[loop]

    def latest_scan_in_map(self) -> np.ndarray:
        node = len(self.graph) - 1
        return se2.transform_points(se2.compose(self.graph.pose(node), self.base_T_laser), self._node_points[node])

    # --- reporting --------------------------------------------------------------------------

    def figures(self) -> dict:
        statuses = [closure.status for closure in self.closures]
        return {
            "nodes": len(self.graph), "submaps": len(self.submaps),
            "closure_searches": self.searches,
            "closures_found": len(self.closures),
            "closures_accepted": sum(status == "accepted" for status in statuses),
            "closures_rejected": sum(status.startswith("rejected") for status in statuses),
            "closures_switched_off": sum(status == "switched off" for status in statuses),
            "closures_rejected_by_reason": {reason: statuses.count(reason) for reason in sorted(set(statuses))
                                            if reason.startswith("rejected")},
            "optimizations": self.optimizations,
            "optimization_seconds": self.optimization_seconds,
            "closure_search_seconds": self.search_seconds,
            "front_end_seconds": self.front_end_seconds,
        }

    def graph_document(self) -> dict:
        """Nodes, edges and closures, for PREFIX.graph.json (see ``outputs``)."""
        return {
            "nodes": [{"id": k, "stamp": stamp, "pose": pose.tolist()}
                      for k, (stamp, pose) in enumerate(zip(self.node_stamps, self.graph.poses))],
            "edges": self.graph.edges(),
            "submaps": [{"first": s.first, "nodes": len(s.members)} for s in self.submaps],
            "closures": [{"node": c.node, "anchor": c.anchor, "anchor_T_base": list(c.anchor_T_base),
                          "score": c.score, "inlier_share": c.inlier_share, "status": c.status, "edge": c.edge}
                         for c in self.closures],
        }
