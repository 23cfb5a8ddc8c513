"""Matrix assembly with insertion positions found once (the Jacobian's hot path).

DOLFINx's assembler adds each cell's element matrix through the local-to-global map, searching
every entry's place in its row (``MatSetValuesLocal``); for the mixed P2-P1 element's 34 x 34
entries per cell that search was ~40 % of a Jacobian assembly (README "Speed"). Here the
element kernels FFCx generated for the form are called from a small C loop (compiled once per
machine with cffi and the C compiler DOLFINx's JIT uses), which adds each element matrix
into this rank's local CSR array (owned and ghost rows, local columns) at positions computed
once from the dofmap. The caller hands the array to PETSc (the bordered system: as the values
of its matrix's COO layout, ``MatSetValuesCOO``, which sums the ghost rows into their
owners). Dirichlet rows and columns are skipped as DOLFINx skips them, with 1 on the owned
diagonals. The matrix is DOLFINx's (the same element matrices summed in the same order on one
rank; to round-off of the ghost rows' order on several).

Forms with interior facet integrals or elements that need dof transformations are not
handled here (:meth:`PositionedAssembler.handles` says so); the callers keep DOLFINx's
assembler for them.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import os
import sys
import tempfile
from pathlib import Path

import cffi
import numpy as np
from dolfinx import fem
from petsc4py import PETSc

# A_local[pos[k, e]] += A_e[e] for every entity k: the kernel of each cell (or exterior facet:
# its cell and local facet index) tabulated into A_e, its cell's coordinates gathered first.
_C_SOURCE = r"""
#include <stdint.h>
#include <string.h>
typedef void (*kernel_t)(double*, const double*, const double*, const double*, const int*,
                         const uint8_t*, void*);
void add_element_matrices(int n, const int32_t* cells, const int32_t* local_facets,
                          uintptr_t kernel_address, const double* w, int w_stride,
                          const double* c, const double* x, const int32_t* x_dofmap, int nx,
                          int nd, const int32_t* pos, double* values)
{
  kernel_t kernel = (kernel_t)kernel_address;
  double Ae[nd * nd];
  double coordinates[3 * nx];
  uint8_t permutation[2] = {0, 0};
  for (int k = 0; k < n; ++k)
  {
    const int32_t* xd = x_dofmap + (int64_t)cells[k] * nx;
    for (int j = 0; j < nx; ++j)
      memcpy(coordinates + 3 * j, x + 3 * (int64_t)xd[j], 3 * sizeof(double));
    memset(Ae, 0, sizeof(double) * nd * nd);
    kernel(Ae, w + (int64_t)k * w_stride, c, coordinates,
           local_facets ? local_facets + k : NULL, permutation, NULL);
    const int32_t* p = pos + (int64_t)k * nd * nd;
    for (int e = 0; e < nd * nd; ++e)
      if (p[e] >= 0)
        values[p[e]] += Ae[e];
  }
}
"""
_C_DECLARATION = """
void add_element_matrices(int n, const int32_t* cells, const int32_t* local_facets,
                          uintptr_t kernel_address, const double* w, int w_stride,
                          const double* c, const double* x, const int32_t* x_dofmap, int nx,
                          int nd, const int32_t* pos, double* values);
"""


@functools.cache
def _library():
    """The compiled C loop (built into the user's cache once; atomic, so ranks may race)."""
    digest = hashlib.sha256((_C_SOURCE + _C_DECLARATION + sys.version).encode()).hexdigest()
    name = f"_workbench_assembly_{digest[:16]}"
    cache = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "workbench"
    cache.mkdir(parents=True, exist_ok=True)
    suffix = importlib.machinery.EXTENSION_SUFFIXES[0]
    target = cache / f"{name}{suffix}"
    if not target.exists():
        ffi = cffi.FFI()
        ffi.cdef(_C_DECLARATION)
        ffi.set_source(name, _C_SOURCE, extra_compile_args=["-O2"])
        with tempfile.TemporaryDirectory(dir=cache) as build:
            built = ffi.compile(tmpdir=build, verbose=False)
            os.replace(built, target)
    spec = importlib.util.spec_from_file_location(name, target)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


class PositionedAssembler:
    """Assembles one bilinear form's matrix with precomputed insertion positions.

    Args:
        form: The compiled bilinear form (both arguments on ``space``).
        space: Its function space.
        bcs: The Dirichlet conditions whose rows and columns ``tabulate(..., apply_bcs=True)``
            leaves out (1 on the owned diagonals instead).
    """

    CELL, EXTERIOR_FACET = fem.IntegralType.cell, fem.IntegralType.exterior_facet

    @staticmethod
    def handles(form: fem.Form, space: fem.FunctionSpace) -> bool:
        """Whether this assembler gives DOLFINx's matrix for ``form`` (else use DOLFINx's)."""
        types = set(form.integral_types)
        return (
            types <= {PositionedAssembler.CELL, PositionedAssembler.EXTERIOR_FACET}
            and not space.element.needs_dof_transformations
            and np.dtype(form.dtype) == np.float64
            and form.rank == 2
        )

    def __init__(self, form: fem.Form, space: fem.FunctionSpace, bcs: list[fem.DirichletBC]):
        self._lib = _library()
        ffi = self._lib.ffi
        cpp_form, ufcx = form._cpp_object, form.ufcx_form
        mesh = space.mesh
        x = np.ascontiguousarray(mesh.geometry.x, dtype=np.float64)
        x_dofmap = np.ascontiguousarray(mesh.geometry.dofmaps[0], dtype=np.int32)
        bs = space.dofmap.index_map_bs
        imap = space.dofmap.index_map
        n_local = (imap.size_local + imap.num_ghosts) * bs
        blocks = space.dofmap.list
        # Unrolled cell dofs in the element tensor's order (node-major, then component).
        cell_dofs = (bs * blocks[:, :, None] + np.arange(bs)[None, None, :]).reshape(
            blocks.shape[0], -1
        )
        self._nd = cell_dofs.shape[1]
        # One entry per integral: (type, its index among the type's coefficient packs,
        # cells, local facets or None, kernel address); ufcx lists cell integrals first,
        # then exterior facets (form_integral_offsets).
        integrals = []
        for slot, kind in enumerate((self.CELL, self.EXTERIOR_FACET)):
            for i in range(cpp_form.num_integrals(kind, 0)):
                kernel = ufcx.form_integrals[ufcx.form_integral_offsets[slot] + i]
                address = int(ffi.cast("uintptr_t", kernel.tabulate_tensor_float64))
                domain = np.asarray(cpp_form.domains(kind, i))
                if kind == self.CELL:
                    cells, facets = np.ascontiguousarray(domain, dtype=np.int32), None
                else:
                    cells = np.ascontiguousarray(domain[:, 0], dtype=np.int32)
                    facets = np.ascontiguousarray(domain[:, 1], dtype=np.int32)
                integrals.append((kind, i, cells, facets, address))
        # This rank's CSR over local rows (owned + ghost) from every entity's cell dofs:
        # key = row * n_local + column, sorted.
        entity_dofs = [cell_dofs[cells].astype(np.int64) for _, _, cells, _, _ in integrals]
        keys = [(d[:, :, None] * n_local + d[:, None, :]).reshape(len(d), -1) for d in entity_dofs]
        pattern = np.sort(np.concatenate([k.ravel() for k in keys]))
        pattern = pattern[np.concatenate([[True], pattern[1:] != pattern[:-1]])]
        rows, columns = np.divmod(pattern, n_local)
        counts = np.bincount(rows, minlength=n_local)
        self._indptr = np.concatenate([[0], np.cumsum(counts)]).astype(PETSc.IntType)
        self._indices = columns.astype(PETSc.IntType)
        positions = [np.searchsorted(pattern, k).astype(np.int32) for k in keys]
        positions = {False: positions}
        # With the conditions: their rows and columns left out, 1 on the owned diagonals.
        constrained = np.zeros(n_local, dtype=bool)
        for bc in bcs:
            constrained[bc.dof_indices()[0]] = True
        with_bcs = []
        for p, d in zip(positions[False], entity_dofs, strict=True):
            skip = constrained[d]
            q = p.copy()
            q[(skip[:, :, None] | skip[:, None, :]).reshape(len(d), -1)] = -1
            with_bcs.append(q)
        positions[True] = with_bcs
        owned = np.flatnonzero(constrained[: imap.size_local * bs])
        self._diagonal = np.searchsorted(pattern, owned.astype(np.int64) * (n_local + 1))
        self._none = np.zeros(1)  # a valid pointer for an empty coefficient or constant pack
        # The C arguments that do not change between assemblies (each from_buffer pointer
        # keeps its array alive).
        self._geometry = (
            ffi.from_buffer("double[]", x),
            ffi.from_buffer("int32_t[]", x_dofmap),
            x_dofmap.shape[1],
        )
        self._calls = {
            flag: [
                (
                    (kind, i),
                    len(cells),
                    ffi.from_buffer("int32_t[]", cells),
                    ffi.NULL if facets is None else ffi.from_buffer("int32_t[]", facets),
                    address,
                    ffi.from_buffer("int32_t[]", pos),
                )
                for (kind, i, cells, facets, address), pos in zip(
                    integrals, positions[flag], strict=True
                )
            ]
            for flag in (False, True)
        }

    @property
    def local_csr(self) -> tuple[np.ndarray, np.ndarray]:
        """(indptr, columns) of the rank's local CSR, in :meth:`tabulate`'s order.

        Local rows (owned, then ghost) and local columns, each row's columns sorted.
        """
        return self._indptr, self._indices

    def tabulate(
        self,
        constants: np.ndarray,
        coefficients: dict,
        apply_bcs: bool = True,
        out: np.ndarray | None = None,
    ) -> np.ndarray:
        """The rank's local CSR values of the form's matrix (its entities' contributions).

        Args:
            constants: ``fem.pack_constants(form)``.
            coefficients: ``fem.pack_coefficients(form)``.
            apply_bcs: Leave out the conditions' rows and columns, 1 on their owned diagonals.
            out: Where to write them (contiguous float64, one per CSR entry); else a new
                array.

        Returns:
            The values (``out`` if given).
        """
        ffi = self._lib.ffi
        if out is None:
            values = np.zeros(len(self._indices))
        else:
            values = out
            values[:] = 0.0

        def pointer(array):
            array = np.ascontiguousarray(array, dtype=np.float64)
            return ffi.from_buffer("double[]", array if array.size else self._none), array

        c, _c = pointer(constants)
        target = ffi.from_buffer("double[]", values)
        for key, n_entities, cells, facets, address, pos in self._calls[apply_bcs]:
            w = coefficients[key]
            w_ptr, _w = pointer(w)
            self._lib.lib.add_element_matrices(
                n_entities,
                cells,
                facets,
                address,
                w_ptr,
                w.shape[1],
                c,
                *self._geometry,
                self._nd,
                pos,
                target,
            )
        if apply_bcs:
            values[self._diagonal] = 1.0
        return values
