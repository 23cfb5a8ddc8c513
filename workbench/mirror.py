"""States carried between the half model and the mirrored full model of the actuator.

The mirrored full mesh (``mesh.mirror = true``, :func:`geometry.build_actuator_mesh`) is the
half mesh plus its image in the plane y = 0, so every degree of freedom of the full model sits
where a dof of the half model or its image sits. A half-model state extends to the full model
by the mirror S(x, y, z) = (x, -y, z):

    u_full(X) = u_half(X),              X in the half (y >= 0),
    u_full(S X) = S u_half(X)           (u_x, u_z even, u_y odd; the solid pressure even),

and a full-model state restricts to the half model by its part on y >= 0. The restriction of a
mirror-symmetric state extends back to it exactly; what the round trip changes is the state's
antisymmetric part (:meth:`MirrorMap.asymmetry`). The cavity pressure (the multiplier) is
carried as it is: the half and the full model prescribe the same device.

Under MPI the two models are partitioned independently: the source's owned values are
gathered on every rank (a few 10^4 numbers), each rank picks its own entries by index.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from mpi4py import MPI
from scipy.spatial import cKDTree


def owned_dof_coordinates(problem) -> tuple[np.ndarray, np.ndarray]:
    """Coordinates (n, 3) and kind of each owned entry of the problem's state array.

    kind = 3 i + c: component c of sub-field i (0: displacement, 1: the mixed formulation's
    solid pressure or the shell's director rotation).
    """
    space = problem.space
    n_owned = problem.system.n_owned
    coords = np.full((n_owned, 3), np.nan)
    kind = np.full(n_owned, -1, dtype=np.int64)
    if space.num_sub_spaces:  # a mixed space: (u, p_s) of the solid, (u, theta) of the shell
        subs = [space.sub(i).collapse() for i in range(space.num_sub_spaces)]
    else:
        n_local = space.dofmap.index_map.size_local + space.dofmap.index_map.num_ghosts
        subs = [(space, np.arange(n_local * space.dofmap.index_map_bs))]
    for i, (sub, parent) in enumerate(subs):
        parent = np.asarray(parent).ravel()  # 0.11: a list holding one array
        bs = sub.dofmap.index_map_bs
        X = sub.tabulate_dof_coordinates()
        j = np.arange(len(parent))
        owned = parent < n_owned
        coords[parent[owned]] = X[j[owned] // bs]
        kind[parent[owned]] = 3 * i + j[owned] % bs
    if np.any(kind < 0):
        raise RuntimeError("mirror map: an owned state entry belongs to no sub-field")
    return coords, kind


class MirrorMap:
    """Maps between the states of a half model and of its mirrored full model (collective).

    Args:
        comm: Communicator of both problems.
        half: The half model's :class:`workbench.problem.CavityProblem` (mirror plane y = 0).
        full: The full model's, on the mirrored full mesh of the same geometry and mesh size.

    Raises:
        RuntimeError: If a dof of one model has no counterpart in the other (different meshes).
    """

    def __init__(self, comm: MPI.Comm, half, full):
        self.comm = comm
        self.half, self.full = half, full
        x_h, k_h = owned_dof_coordinates(half)
        x_f, k_f = owned_dof_coordinates(full)
        extent = comm.allreduce(float(np.ptp(x_f, axis=0).max()) if len(x_f) else 0.0, MPI.MAX)
        self._tol = 1e-9 * extent
        # full <- half: each full dof reads the half dof at its image in y >= 0
        image = x_f.copy()
        image[:, 1] = np.abs(image[:, 1])
        self._from_half = self._match(x_h, k_h, image, k_f, "full", "half")
        # The odd entries (u_y; the shell's theta_1) on y < 0 change sign under the mirror.
        odd = np.isin(k_f, full.mirror_odd_kinds)
        self._sign = np.where(odd & (x_f[:, 1] < -self._tol), -1.0, 1.0)
        # half <- full: each half dof reads the full dof at the same place
        self._from_full = self._match(x_f, k_f, x_h, k_h, "half", "full")

    def _match(self, x_src, k_src, x_dst, k_dst, dst: str, src: str) -> np.ndarray:
        """Index into the gathered source entries for each owned destination entry."""
        xs = np.concatenate(self.comm.allgather(x_src))
        ks = np.concatenate(self.comm.allgather(k_src))
        index = np.full(len(x_dst), -1, dtype=np.int64)
        for kind in np.unique(k_dst):
            src_ids = np.nonzero(ks == kind)[0]
            dst_ids = np.nonzero(k_dst == kind)[0]
            if len(src_ids) == 0:
                continue
            dist, nearest = cKDTree(xs[src_ids]).query(x_dst[dst_ids])
            hit = dist <= self._tol
            index[dst_ids[hit]] = src_ids[nearest[hit]]
        missing = self.comm.allreduce(int(np.sum(index < 0)), MPI.SUM)
        if missing:
            raise RuntimeError(
                f"mirror map: {missing} dofs of the {dst} model have no counterpart in the "
                f"{src} model (the full mesh is not the mirrored half mesh)"
            )
        return index

    def _carry(self, x_src: np.ndarray, src, dst, index: np.ndarray, sign=1.0) -> np.ndarray:
        values = np.concatenate(self.comm.allgather(x_src[: src.system.n_owned]))
        out = np.empty(dst.system.n_owned + (1 if dst.system.owns_multiplier else 0))
        out[: dst.system.n_owned] = sign * values[index]
        dst.system.set_multiplier_in_array(out, src.system.multiplier_from_array(x_src))
        return out

    def extend(self, x_half: np.ndarray) -> np.ndarray:
        """The full model's state (this rank's bordered entries) mirrored from a half state."""
        return self._carry(x_half, self.half, self.full, self._from_half, self._sign)

    def restrict(self, x_full: np.ndarray) -> np.ndarray:
        """The half model's state: the part of a full state on y >= 0."""
        return self._carry(x_full, self.full, self.half, self._from_full)

    def asymmetry(self, x_full: np.ndarray) -> float:
        """Largest displacement of a full state's antisymmetric part (mm, max norm).

        x - extend(restrict(x)) is 0 on y >= 0 and u(S X) - S u(X) on y < 0: twice the
        antisymmetric part there.
        """
        return 0.5 * self.full.max_displacement(x_full - self.extend(self.restrict(x_full)))


@dataclass
class Discretisation:
    """One model a :class:`workbench.device_cycle.DeviceCycleRunner` can step.

    Attributes:
        problem: Its :class:`workbench.problem.CavityProblem` (with the relaxation term).
        term: Its :class:`workbench.relaxation.RelaxationTerm`.
        probe: Its :class:`workbench.stability.InertiaProbe`.
        observe: Records a state as the runner's ``observe`` does.
        shift: Added to the probe's negative pivots per device, so that the counts of every
            discretisation share the first one's offset (the count at rest).
    """

    problem: object
    term: object
    probe: object
    observe: Callable
    shift: dict = field(default_factory=lambda: {"volume": 0, "pressure": 0, "gas": 0})


class MirrorFollower:
    """The half model where the state is mirror symmetric, the mirrored full model where not.

    The device cycle steps the half model while no antisymmetric mode is unstable (the mirror
    probe's count at each recorded state, ``antisymmetric_negative_pivots``); at the first
    state where one is, that state and the last stable one are extended to the full model,
    which resolves the crossing as its own step would (bisection, the kick along its critical
    mode, branch switch or snap). Once a snap lands on a mirror-symmetric state (or the
    unloading starts on one) it goes back to the half model. The full model is built on the
    first hand-over.

    Args:
        half: The half model.
        build_full: ``build_full(offset) -> (Discretisation, MirrorMap)``: the full model and
            the map, its counts shifted to the half model's ``offset`` (negative pivots at rest
            per device).
        records: The recorded states (shared with the runner).
        tolerance: A full state is symmetric when its antisymmetric part is at most this
            fraction of its largest displacement.
    """

    def __init__(self, half: Discretisation, build_full: Callable, records: list,
                 tolerance: float = 1e-6):  # fmt: skip
        self.half = half
        self._build_full = build_full
        self.records = records
        self.tolerance = tolerance
        self.full: Discretisation | None = None
        self.map: MirrorMap | None = None
        self.handovers: list[dict] = []

    def breaks_at(self, index: int) -> bool:
        """Whether an antisymmetric mode is unstable at a recorded half-model state."""
        count = self.records[index]["antisymmetric_negative_pivots"]
        return count >= 0 and count > self.records[0]["antisymmetric_negative_pivots"]

    def full_model(self, offset: dict) -> Discretisation:
        """The full model (built on first use)."""
        if self.full is None:
            self.full, self.map = self._build_full(offset)
        return self.full

    def symmetric(self, x_full: np.ndarray) -> tuple[bool, float]:
        """Whether a full state is mirror symmetric, and its antisymmetric part (mm)."""
        asym = self.map.asymmetry(x_full)
        scale = self.full.problem.max_displacement(x_full)
        return asym <= self.tolerance * max(scale, 1e-300), asym
