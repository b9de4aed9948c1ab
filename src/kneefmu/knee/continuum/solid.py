"""A hyperelastic solid on a scikit-fem 3-D mesh: total-Lagrangian energy, internal force and consistent tangent.

Formulation. Reference (undeformed) configuration X = the mesh nodes (m, in the body's frame, the frame of the
global vector); displacement u(X) (m) interpolated by first-order Lagrange elements (``MeshTet1`` with
``ElementTetP1``, ``MeshWedge1`` with ``ElementWedge1``, ``MeshHex1`` with ``ElementHex1``, isoparametric).
F = I + ∇_X u, C = FᵀF, strain energy Π(u) = ∫_Ω₀ Ψ(F) dV (J), internal force r = ∂Π/∂u,
r_(a,i) = ∫ P_iI ∂N_a/∂X_I dV with the first Piola–Kirchhoff stress P = F S (N), and consistent tangent
K = ∂r/∂u, K_(a,i)(b,k) = ∫ ∂N_a/∂X_I 𝔸_iIkL ∂N_b/∂X_L dV with 𝔸_iIkL = δ_ik S_IL + F_iJ F_kK A_JIKL (N/m;
symmetric). S and A = 2 ∂S/∂C come from :class:`kneefmu.knee.continuum.materials.MaterialField`. External loads
(dead loads, contact, ...) are other terms of the total energy (:mod:`kneefmu.knee.continuum.newton`).

Quadrature (full integration, exact for the patch test): tetrahedra 1 point (F constant per element), wedges 6
points (3-point triangle rule × 2-point Gauss through the thickness), hexahedra 2x2x2 Gauss. Elements may be given
in either orientation (the volume measure is |det ∂X/∂ξ|). A quadrature point with J = det F <= 0 raises
:class:`InvertedElementError` naming the elements (the Newton solver cuts back on it).

DOF ordering (scikit-fem's ``ElementVector`` over a nodal element, checked in the tests): the body's local dof of
node n, component c (0 = x, 1 = y, 2 = z) is 3 n + c; in the global vector it is ``offset + 3 n + c``
(:meth:`SolidBody.dof`, :attr:`SolidBody.nodal_dofs`). Several bodies (and rigid-body unknowns) share one global
vector of length ``n_global`` by giving each an ``offset``; :meth:`SolidBody.evaluate` reads its slice of u and
returns a gradient and hessian of the global size.

Outputs per element are the volume averages over the element's quadrature points (weights dV) of the Green–
Lagrange strain E = ½ (C − I) and of the Cauchy stress σ = F S Fᵀ / J (Pa, tension positive, in the body's
frame); principal values are the eigenvalues of those averages, in descending order.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from skfem import Basis, ElementHex1, ElementTetP1, ElementVector, ElementWedge1, MeshHex1, MeshTet1, MeshWedge1
from skfem.mesh import Mesh

from kneefmu.errors import InputError
from kneefmu.knee.continuum.materials import Composite, MaterialField, NeoHookean, det3
from kneefmu.knee.continuum.newton import InadmissibleStateError

__all__ = ["SolidBody", "InvertedElementError", "wedge_quadrature", "ELEMENTS"]

#: mesh type -> (scalar element, quadrature order or None for the custom rule)
ELEMENTS = {MeshTet1: (ElementTetP1, 1), MeshWedge1: (ElementWedge1, None), MeshHex1: (ElementHex1, 2)}


#: the independent index pairs (J, I) of a symmetric 3 x 3 tensor (Voigt order) for the element tangents
_VOIGT = ((0, 0), (1, 1), (2, 2), (0, 1), (1, 2), (0, 2))


class InvertedElementError(InadmissibleStateError):
    """J = det F <= 0 at a quadrature point; ``details['elements']`` lists the elements, ``details['min_J']``."""


def wedge_quadrature() -> tuple[np.ndarray, np.ndarray]:
    """6-point rule on the reference wedge {x, y >= 0, x + y <= 1, 0 <= z <= 1}: the degree-2 triangle rule
    (points (1/6, 1/6), (2/3, 1/6), (1/6, 2/3), weights 1/6) times the 2-point Gauss rule in z."""
    tri = np.array([[1 / 6, 1 / 6], [2 / 3, 1 / 6], [1 / 6, 2 / 3]])
    gz = 0.5 + np.array([-0.5, 0.5]) / np.sqrt(3.0)
    X = np.array([[x, y, z] for z in gz for x, y in tri]).T
    W = np.full(6, 1.0 / 12.0)
    return X, W


class SolidBody:
    """A hyperelastic body on ``mesh`` (MeshTet1, MeshWedge1 or MeshHex1; node coordinates in m) made of
    ``material`` (a MaterialField with per-element parameters, or a point-wise NeoHookean / Composite for a uniform
    body), living at ``offset`` in a global vector of length ``n_global`` (default offset + 3 n_nodes).

    ``chunk`` elements are evaluated at a time (bounds the memory of the tangent).
    """

    def __init__(self, mesh: Mesh, material: MaterialField | NeoHookean | Composite, *, offset: int = 0,
                 n_global: int | None = None, chunk: int = 8192):
        kind = next((k for k in ELEMENTS if type(mesh) is k), None)
        if kind is None:
            raise InputError(f"mesh of type {type(mesh).__name__}", column="mesh",
                             allowed=", ".join(k.__name__ for k in ELEMENTS))
        if not isinstance(material, MaterialField):
            material = MaterialField.from_material(material)
        self.mesh = mesh
        self.material = material
        elem_cls, intorder = ELEMENTS[kind]
        self.element = elem_cls()
        quad = {"quadrature": wedge_quadrature()} if intorder is None else {"intorder": intorder}
        self.basis = Basis(mesh, self.element, **quad)  # scalar basis: gradients and dV at the quadrature points
        self.n_nodes = mesh.p.shape[1]
        self.n_elements = mesh.t.shape[1]
        self.n_points = self.basis.X.shape[1]
        self.n_local = 3 * self.n_nodes
        if not (isinstance(offset, (int, np.integer)) and offset >= 0):
            raise InputError(f"offset = {offset}", column="offset", allowed="an integer >= 0")
        self.offset = int(offset)
        self.n_global = self.offset + self.n_local if n_global is None else int(n_global)
        if self.n_global < self.offset + self.n_local:
            raise InputError(f"global size {self.n_global} < offset {offset} + {self.n_local} dofs", column="n_global",
                             allowed=f">= {self.offset + self.n_local}")
        counts = material.element_counts()
        if counts - {self.n_elements}:
            raise InputError(f"material parameters for {sorted(counts)} elements on a mesh of {self.n_elements}",
                             column="material", allowed=f"scalars or arrays of first dimension {self.n_elements}")
        for arr in [material.E, material.nu] + [x for f in material.fibres for x in (f.p1, f.p2)]:
            if arr.ndim > 2 or (arr.ndim == 2 and arr.shape[1] != self.n_points):
                raise InputError(f"material parameter array of shape {arr.shape}", column="material",
                                 allowed=f"(), ({self.n_elements},) or ({self.n_elements}, {self.n_points})")
        nb = self.basis.Nbfun
        #: ∂N_a/∂X_I at the quadrature points, (n_basis, 3, n_elements, n_points); dV, (n_elements, n_points)
        self.grad_N = np.stack([self.basis.basis[a][0].grad for a in range(nb)])
        self.dV = self.basis.dx
        #: local dofs of the elements, (3 n_basis, n_elements), row 3 a + i = node a of the element, component i
        self.element_dofs = (3 * mesh.t[:, None, :] + np.arange(3)[None, :, None]).reshape(3 * nb, -1)
        self.chunk = int(chunk)
        self._pattern: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    # ---- dofs ------------------------------------------------------------------------------------------------------
    @property
    def dofs(self) -> np.ndarray:
        """Global indices of the body's dofs, in local order (3 n + c)."""
        return self.offset + np.arange(self.n_local)

    @property
    def nodal_dofs(self) -> np.ndarray:
        """Global dofs (3, n_nodes): row c = component c of every node."""
        return self.offset + 3 * np.arange(self.n_nodes)[None, :] + np.arange(3)[:, None]

    def dof(self, node, component) -> np.ndarray:
        """Global dof(s) of ``node`` (index or array) and ``component`` (0, 1, 2 or array), broadcast."""
        node, component = np.asarray(node), np.asarray(component)
        if np.any((node < 0) | (node >= self.n_nodes)) or np.any((component < 0) | (component > 2)):
            raise InputError("node or component out of range", column="node",
                             allowed=f"0 <= node < {self.n_nodes}, component in 0, 1, 2")
        return self.offset + 3 * node + component

    def local(self, u: np.ndarray) -> np.ndarray:
        """The body's slice of the global vector u."""
        u = np.asarray(u, dtype=float)
        if u.shape != (self.n_global,):
            raise InputError(f"global vector of shape {u.shape}", column="u", allowed=f"({self.n_global},)")
        return u[self.offset:self.offset + self.n_local]

    def nodal_displacements(self, u: np.ndarray) -> np.ndarray:
        """(3, n_nodes) displacements (m) from the global vector."""
        return self.local(u).reshape(-1, 3).T

    # ---- kinematics --------------------------------------------------------------------------------------------
    def _F(self, ul: np.ndarray, sl: slice) -> np.ndarray:
        ue = ul[self.element_dofs[:, sl]].reshape(-1, 3, self.element_dofs[:, sl].shape[1])
        F = np.einsum("aie,aIeq->iIeq", ue, self.grad_N[:, :, sl])
        F[0, 0] += 1.0
        F[1, 1] += 1.0
        F[2, 2] += 1.0
        return F

    def _chunks(self):
        for s in range(0, self.n_elements, self.chunk):
            yield slice(s, min(s + self.chunk, self.n_elements))

    def _checked_F(self, ul: np.ndarray, sl: slice) -> tuple[np.ndarray, np.ndarray]:
        F = self._F(ul, sl)
        J = det3(F)
        if not np.all(J > 0.0):
            bad = np.unique(np.nonzero(~(J > 0.0))[0]) + sl.start
            raise InvertedElementError(f"inverted element(s) {bad[:10].tolist()}{' ...' if bad.size > 10 else ''} "
                                       f"({bad.size} in all, min J = {np.nanmin(J):.3g})",
                                       details={"elements": bad, "min_J": float(np.nanmin(J))})
        return F, J

    def deformation_gradient(self, u: np.ndarray) -> np.ndarray:
        """F at the quadrature points, (3, 3, n_elements, n_points)."""
        ul = self.local(u)
        return np.concatenate([self._F(ul, sl) for sl in self._chunks()], axis=2)

    # ---- energy, force, tangent --------------------------------------------------------------------------------
    def _ensure_pattern(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self._pattern is None:
            m = self.element_dofs.shape[0]
            rows = np.broadcast_to(self.element_dofs.T[:, :, None], (self.n_elements, m, m)).ravel()
            cols = np.broadcast_to(self.element_dofs.T[:, None, :], (self.n_elements, m, m)).ravel()
            keys, where = np.unique(rows.astype(np.int64) * self.n_local + cols, return_inverse=True)
            r, c = np.divmod(keys, self.n_local)
            indptr = np.searchsorted(r, np.arange(self.n_local + 1)).astype(np.int64)
            n_pre, n_post = self.offset, self.n_global - self.offset - self.n_local
            indptr = np.concatenate([np.zeros(n_pre, np.int64), indptr, np.full(n_post, keys.size, np.int64)])
            self._pattern = (where.ravel(), (c + self.offset).astype(np.int32), indptr)
        return self._pattern

    def evaluate(self, u: np.ndarray, order: int = 2) -> tuple[float, np.ndarray | None, sp.csr_matrix | None]:
        """(Π J, ∂Π/∂u (n_global,) N, ∂²Π/∂u² (n_global, n_global) CSR N/m) at the global vector u; ``order`` 0 or
        1 skips the tangent (and the force). Raises InvertedElementError on J <= 0."""
        ul = self.local(u)
        energy = 0.0
        force = np.zeros(self.n_local) if order >= 1 else None
        blocks = []
        for sl in self._chunks():
            F, _ = self._checked_F(ul, sl)
            resp = self.material.evaluate(F, order, elements=sl)
            dV = self.dV[sl]
            energy += float(np.sum(resp.energy * dV))
            if order < 1:
                continue
            G = self.grad_N[:, :, sl]
            assert resp.stress is not None and force is not None
            P = np.einsum("iJeq,JIeq->iIeq", F, resp.stress)
            fe = np.einsum("iIeq,aIeq,eq->aie", P, G, dV).reshape(-1, F.shape[2])
            force += np.bincount(self.element_dofs[:, sl].ravel(), weights=fe.ravel(), minlength=self.n_local)
            if order < 2:
                continue
            blocks.append(self._element_matrices(F, resp.stress, resp.tangent, G, dV))
        grad = None
        if force is not None:
            grad = np.zeros(self.n_global)
            grad[self.offset:self.offset + self.n_local] = force
        if order < 2:
            return energy, grad, None
        where, indices, indptr = self._ensure_pattern()
        data = np.bincount(where, weights=np.concatenate(blocks).ravel(), minlength=indices.size)
        K = sp.csr_matrix((data, indices, indptr), shape=(self.n_global, self.n_global))
        return energy, grad, K

    @staticmethod
    def _element_matrices(F, S, A, G, dV) -> np.ndarray:
        """(n_elements, 3 n_basis, 3 n_basis) element tangents, summed over the quadrature points with dV: material
        part Bᵀ D B in Voigt form (A's minor symmetries, A = 2 ∂S/∂C: the strain variation δE_(JI) of node a,
        component i is B_(ai),(JI) = sym(F_iJ G_aI), D = A on the 6 independent index pairs), geometric part
        (G S Gᵀ)_ab δ_ik. The quadrature points are stacked into one batched matrix product per element."""
        nb, _, ne, nq = G.shape
        Fe = np.moveaxis(F, (2, 3), (0, 1))                        # (ne, nq, 3 i, 3 J)
        Ge = np.moveaxis(G, (2, 3), (0, 1))                        # (ne, nq, nb a, 3 I)
        B = np.empty((ne, nq, nb, 3, 6))
        D = np.empty((ne, nq, 6, 6))
        A4 = A.reshape(3, 3, 3, 3, ne, nq)
        for v, (J, I) in enumerate(_VOIGT):
            b = Ge[:, :, :, None, I] * Fe[:, :, None, :, J]
            if J != I:
                b = b + Ge[:, :, :, None, J] * Fe[:, :, None, :, I]
            B[..., v] = b
            for w, (c, d) in enumerate(_VOIGT):
                D[:, :, v, w] = A4[J, I, c, d]
        D *= dV[:, :, None, None]
        B = B.reshape(ne, nq, 3 * nb, 6)
        M = B @ D                                                  # (ne, nq, 3 nb, 6)
        Km = np.swapaxes(M, 1, 2).reshape(ne, 3 * nb, 6 * nq) @ np.swapaxes(B, 2, 3).reshape(ne, 6 * nq, 3 * nb)
        GS = Ge @ (np.moveaxis(S, (2, 3), (0, 1)) * dV[:, :, None, None])
        Kg = np.swapaxes(GS, 1, 2).reshape(ne, nb, 3 * nq) @ np.swapaxes(Ge, 1, 2).reshape(ne, nb, 3 * nq).transpose(
            0, 2, 1)
        K = Km.reshape(ne, nb, 3, nb, 3)
        K += Kg[:, :, None, :, None] * np.eye(3)[None, None, :, None, :]
        K = K.reshape(ne, 3 * nb, 3 * nb)
        return 0.5 * (K + np.swapaxes(K, 1, 2))

    def energy(self, u: np.ndarray) -> float:
        """Π (J) at u."""
        return self.evaluate(u, order=0)[0]

    def internal_force(self, u: np.ndarray) -> np.ndarray:
        """∂Π/∂u (n_global,) N at u."""
        g = self.evaluate(u, order=1)[1]
        assert g is not None
        return g

    # ---- outputs -----------------------------------------------------------------------------------------------
    def _average(self, T: np.ndarray, sl: slice) -> np.ndarray:
        dV = self.dV[sl]
        return np.einsum("IJeq,eq->IJe", T, dV) / dV.sum(axis=1)

    def green_lagrange(self, u: np.ndarray) -> np.ndarray:
        """Element-average Green–Lagrange strain E = ½ (C − I), (3, 3, n_elements)."""
        ul = self.local(u)
        out = []
        for sl in self._chunks():
            F = self._F(ul, sl)
            E = 0.5 * (np.einsum("kIeq,kJeq->IJeq", F, F) - np.eye(3)[:, :, None, None])
            out.append(self._average(E, sl))
        return np.concatenate(out, axis=2)

    def _stress(self, u: np.ndarray, *, cauchy: bool) -> np.ndarray:
        ul = self.local(u)
        out = []
        for sl in self._chunks():
            F, J = self._checked_F(ul, sl)
            S = self.material.evaluate(F, 1, elements=sl).stress
            assert S is not None
            out.append(self._average(np.einsum("iIeq,IJeq,jJeq->ijeq", F, S, F) / J if cauchy else S, sl))
        return np.concatenate(out, axis=2)

    def cauchy_stress(self, u: np.ndarray) -> np.ndarray:
        """Element-average Cauchy stress σ = F S Fᵀ / J (Pa), (3, 3, n_elements)."""
        return self._stress(u, cauchy=True)

    def second_piola_kirchhoff(self, u: np.ndarray) -> np.ndarray:
        """Element-average S (Pa), (3, 3, n_elements)."""
        return self._stress(u, cauchy=False)

    @staticmethod
    def _principal(T: np.ndarray) -> np.ndarray:
        return np.linalg.eigvalsh(np.moveaxis(T, 2, 0))[:, ::-1].T

    def principal_stresses(self, u: np.ndarray) -> np.ndarray:
        """Principal Cauchy stresses (Pa) of the element averages, (3, n_elements), descending."""
        return self._principal(self.cauchy_stress(u))

    def principal_strains(self, u: np.ndarray) -> np.ndarray:
        """Principal Green–Lagrange strains of the element averages, (3, n_elements), descending."""
        return self._principal(self.green_lagrange(u))

    def jacobians(self, u: np.ndarray) -> np.ndarray:
        """J = det F at the quadrature points, (n_elements, n_points)."""
        return det3(self.deformation_gradient(u))

    def vector_basis(self) -> Basis:
        """scikit-fem's ElementVector basis of this body (same mesh and quadrature), for user forms; its dof order is
        the body's local order. Memory: 9 n_basis arrays of (n_elements, n_points)."""
        return self.basis.with_element(ElementVector(self.element))

