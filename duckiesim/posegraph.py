"""A planar pose graph and its sparse least-squares optimizer (the back end of ``duckiesim map``).

Nodes are poses ``map_T_node`` (x, y, yaw). An edge (i, j) says the pose of j seen from i is ``z``
with information ``omega`` (the inverse covariance of x, y, yaw in i's frame); its error is g2o's
SE(2) edge error, ``t2v(z^-1 * (x_i^-1 * x_j))``. ``optimize`` runs Levenberg-Marquardt over all
nodes at once (node 0 held fixed: it fixes the map frame) with a sparse normal-equation solve
(scipy.sparse: SuperLU with a fill-reducing order; at 3,000 nodes one step takes tens of ms).

Robust edges (loop closures) are weighted by a Cauchy kernel, iteratively reweighted: an edge whose
chi^2 is c^2 counts half, one at 100 c^2 about 1%, so a false closure bends the map a little instead
of folding it; ``disable_outliers`` then switches off robust edges that stay beyond a chi^2 bound
after optimization (a switchable constraint, decided once the rest of the graph has spoken), and
they are counted.

Numerical core: numpy and scipy only.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.sparse.linalg import spsolve

from duckiesim import se2

ODOMETRY, LOOP = "odometry", "loop"
FIXED_NODE_INFORMATION = 1e12  # node 0's prior: its pose does not move


@dataclass(frozen=True)
class OptimizationReport:
    iterations: int
    chi2_before: float
    chi2_after: float
    seconds: float


class PoseGraph:
    """Nodes and edges, grown one at a time; ``optimize`` moves the nodes."""

    def __init__(self, cauchy_scale: float = 1.0):
        self.cauchy_scale = float(cauchy_scale)  # in sqrt(chi^2): the whitened residual where a robust edge counts half
        self._poses = np.zeros((0, 3))
        self._edges_i: list[int] = []
        self._edges_j: list[int] = []
        self._edges_z: list[np.ndarray] = []
        self._edges_sqrt_info: list[np.ndarray] = []  # upper Cholesky factors: whitened error = U e
        self._edges_kind: list[str] = []
        self._edges_robust: list[bool] = []
        self._edges_enabled: list[bool] = []
        self._size = 0

    # --- building ----------------------------------------------------------------------------

    def add_node(self, map_T_node) -> int:
        pose = np.asarray(map_T_node, dtype=float).reshape(3)
        if self._size == len(self._poses):
            grown = np.zeros((max(16, 2 * len(self._poses)), 3))
            grown[:self._size] = self._poses[:self._size]
            self._poses = grown
        self._poses[self._size] = pose
        self._size += 1
        return self._size - 1

    def add_edge(self, i: int, j: int, i_T_j, information, kind: str = ODOMETRY, robust: bool = False) -> int:
        if not (0 <= i < self._size and 0 <= j < self._size) or i == j:
            raise ValueError(f"edge ({i}, {j}) needs two distinct nodes of the {self._size}")
        information = np.asarray(information, dtype=float).reshape(3, 3)
        information = 0.5 * (information + information.T)
        self._edges_i.append(int(i))
        self._edges_j.append(int(j))
        self._edges_z.append(np.asarray(i_T_j, dtype=float).reshape(3).copy())
        self._edges_sqrt_info.append(np.linalg.cholesky(information).T)
        self._edges_kind.append(kind)
        self._edges_robust.append(bool(robust))
        self._edges_enabled.append(True)
        return len(self._edges_i) - 1

    def set_pose(self, node: int, map_T_node) -> None:
        self._poses[node] = np.asarray(map_T_node, dtype=float).reshape(3)

    # --- reading -----------------------------------------------------------------------------

    def __len__(self) -> int:
        return self._size

    @property
    def poses(self) -> np.ndarray:
        """(N, 3) ``map_T_node``, a copy."""
        return self._poses[:self._size].copy()

    def pose(self, node: int) -> np.ndarray:
        return self._poses[node].copy()

    def edges(self) -> list[dict]:
        """Every edge: i, j, z, kind, robust, enabled (for the graph file)."""
        return [{"i": i, "j": j, "z": z.tolist(), "kind": kind, "robust": robust, "enabled": enabled}
                for i, j, z, kind, robust, enabled in zip(self._edges_i, self._edges_j, self._edges_z,
                                                          self._edges_kind, self._edges_robust, self._edges_enabled)]

    def information(self, edge: int) -> np.ndarray:
        """(3, 3) the information an edge was added with."""
        root = self._edges_sqrt_info[edge]
        return root.T @ root

    def edge_table(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(E,) i, j, kind and enabled of every edge, as arrays."""
        return (np.array(self._edges_i, dtype=np.int64), np.array(self._edges_j, dtype=np.int64),
                np.array(self._edges_kind, dtype=object), np.array(self._edges_enabled, dtype=bool))

    def edge_chi2(self) -> np.ndarray:
        """(E,) each edge's chi^2 at the current poses (disabled edges too)."""
        if not self._edges_i:
            return np.zeros(0)
        error = self._errors(self._poses[:self._size])[0]
        whitened = np.einsum("eab,eb->ea", np.array(self._edges_sqrt_info), error)
        return np.einsum("ea,ea->e", whitened, whitened)

    # --- optimizing --------------------------------------------------------------------------

    def optimize(self, max_iterations: int = 20, tolerance: float = 1e-6) -> OptimizationReport:
        """Levenberg-Marquardt to convergence (relative cost change below ``tolerance``).

        The Cauchy kernel is annealed: it starts wide enough that every robust edge counts at least
        half (a true closure found after metres of drift has a huge chi^2 at first, and a narrow
        kernel would ignore it), then narrows by 4x per round down to ``cauchy_scale``; a false
        closure, at odds with the rest, ends far out in the kernel's tail."""
        began = time.perf_counter()
        n = self._size
        if n < 2 or not self._edges_i:
            return OptimizationReport(0, 0.0, 0.0, time.perf_counter() - began)
        enabled = np.array(self._edges_enabled)
        edges = (np.array(self._edges_i)[enabled], np.array(self._edges_j)[enabled], np.array(self._edges_z)[enabled],
                 np.array(self._edges_sqrt_info)[enabled], np.array(self._edges_robust)[enabled])
        poses = self._poses[:n].copy()
        whitened = self._whitened(poses, *edges[:4])
        chi2 = np.einsum("ea,ea->e", whitened, whitened)
        chi2_before = float(chi2.sum())
        widest = float(np.sqrt(chi2[edges[4]].max())) if edges[4].any() else self.cauchy_scale
        scales = [self.cauchy_scale]
        while scales[-1] < widest:
            scales.append(4.0 * scales[-1])
        iterations = 0
        for scale in reversed(scales):
            poses, used = self._levenberg_marquardt(poses, edges, scale, max_iterations, tolerance)
            iterations += used
        self._poses[:n] = poses
        whitened = self._whitened(poses, *edges[:4])
        chi2_after = float(np.einsum("ea,ea->", whitened, whitened))
        return OptimizationReport(iterations, chi2_before, chi2_after, time.perf_counter() - began)

    def _levenberg_marquardt(self, poses, edges, scale, max_iterations, tolerance):
        cost = self._cost(poses, edges, scale)
        damping, iterations = 1e-4, 0
        for iterations in range(1, max_iterations + 1):
            candidate = poses + self._step(poses, edges, scale, damping)
            candidate[:, 2] = se2.wrap_angle(candidate[:, 2])
            new_cost = self._cost(candidate, edges, scale)
            if new_cost <= cost:
                converged = cost - new_cost <= tolerance * max(cost, 1e-12)
                poses, cost, damping = candidate, new_cost, max(damping / 10.0, 1e-9)
                if converged:
                    break
            else:
                damping *= 10.0
                if damping > 1e8:
                    break
        return poses, iterations

    def disable_outliers(self, chi2_bound: float) -> list[int]:
        """Switch off the robust edges whose chi^2 exceeds ``chi2_bound`` now; returns their indices."""
        chi2 = self.edge_chi2()
        off = [k for k, value in enumerate(chi2)
               if self._edges_robust[k] and self._edges_enabled[k] and value > chi2_bound]
        for k in off:
            self._edges_enabled[k] = False
        return off

    # --- the least-squares pieces ------------------------------------------------------------

    def _errors(self, poses, i=None, j=None, z=None):
        """Errors (E, 3) and the Jacobians (E, 3, 3) with respect to x_i and x_j."""
        i = np.array(self._edges_i) if i is None else i
        j = np.array(self._edges_j) if j is None else j
        z = np.array(self._edges_z) if z is None else z
        xi, xj = poses[i], poses[j]
        ci, si = np.cos(xi[:, 2]), np.sin(xi[:, 2])
        cz, sz = np.cos(z[:, 2]), np.sin(z[:, 2])
        dx, dy = xj[:, 0] - xi[:, 0], xj[:, 1] - xi[:, 1]
        # R_i^T (t_j - t_i), then minus t_z, then R_z^T
        local_x, local_y = ci * dx + si * dy, -si * dx + ci * dy
        ux, uy = local_x - z[:, 0], local_y - z[:, 1]
        error = np.column_stack([cz * ux + sz * uy, -sz * ux + cz * uy,
                                 se2.wrap_angle(xj[:, 2] - xi[:, 2] - z[:, 2])])
        # d(R_i^T (t_j - t_i)) / d theta_i
        dlocal_x, dlocal_y = -si * dx + ci * dy, -ci * dx - si * dy
        count = len(i)
        rz_t = np.zeros((count, 2, 2))
        rz_t[:, 0, 0], rz_t[:, 0, 1], rz_t[:, 1, 0], rz_t[:, 1, 1] = cz, sz, -sz, cz
        ri_t = np.zeros((count, 2, 2))
        ri_t[:, 0, 0], ri_t[:, 0, 1], ri_t[:, 1, 0], ri_t[:, 1, 1] = ci, si, -si, ci
        rot = np.einsum("eab,ebc->eac", rz_t, ri_t)  # R_z^T R_i^T
        jacobian_i = np.zeros((count, 3, 3))
        jacobian_j = np.zeros((count, 3, 3))
        jacobian_i[:, :2, :2] = -rot
        jacobian_i[:, :2, 2] = np.einsum("eab,eb->ea", rz_t, np.column_stack([dlocal_x, dlocal_y]))
        jacobian_i[:, 2, 2] = -1.0
        jacobian_j[:, :2, :2] = rot
        jacobian_j[:, 2, 2] = 1.0
        return error, jacobian_i, jacobian_j

    def _whitened(self, poses, i, j, z, sqrt_info):
        return np.einsum("eab,eb->ea", sqrt_info, self._errors(poses, i, j, z)[0])

    @staticmethod
    def _weights(whitened, robust, scale):
        """IRLS weights and the total cost: Cauchy's c^2 log(1 + chi^2 / c^2) on robust edges."""
        chi2 = np.einsum("ea,ea->e", whitened, whitened)
        c2 = scale ** 2
        weight = np.where(robust, 1.0 / (1.0 + chi2 / c2), 1.0)
        cost = np.where(robust, c2 * np.log1p(chi2 / c2), chi2)
        return weight, float(cost.sum())

    def _cost(self, poses, edges, scale) -> float:
        i, j, z, sqrt_info, robust = edges
        return self._weights(self._whitened(poses, i, j, z, sqrt_info), robust, scale)[1]

    def _step(self, poses, edges, scale, damping):
        i, j, z, sqrt_info, robust = edges
        n = len(poses)
        error, jacobian_i, jacobian_j = self._errors(poses, i, j, z)
        whitened = np.einsum("eab,eb->ea", sqrt_info, error)
        weight, _ = self._weights(whitened, robust, scale)
        root = np.sqrt(weight)[:, None, None]
        a_i = root * np.einsum("eab,ebc->eac", sqrt_info, jacobian_i)
        a_j = root * np.einsum("eab,ebc->eac", sqrt_info, jacobian_j)
        residual = (np.sqrt(weight)[:, None] * whitened).ravel()
        count = len(i)
        rows = np.repeat(np.arange(3 * count).reshape(count, 3, 1), 3, axis=2)
        cols_i = (3 * i)[:, None, None] + np.arange(3)[None, None, :] + np.zeros((1, 3, 1), dtype=np.int64)
        cols_j = (3 * j)[:, None, None] + np.arange(3)[None, None, :] + np.zeros((1, 3, 1), dtype=np.int64)
        jacobian = sparse.csr_matrix(
            (np.concatenate([a_i.ravel(), a_j.ravel()]),
             (np.concatenate([rows.ravel(), rows.ravel()]), np.concatenate([cols_i.ravel(), cols_j.ravel()]))),
            shape=(3 * count, 3 * n))
        hessian = (jacobian.T @ jacobian).tocsc()
        gradient = jacobian.T @ residual
        diagonal = hessian.diagonal()
        prior = np.zeros(3 * n)
        prior[:3] = FIXED_NODE_INFORMATION
        hessian = hessian + sparse.diags(damping * np.maximum(diagonal, 1e-9) + prior, format="csc")
        return -np.asarray(spsolve(hessian, gradient)).reshape(n, 3)
