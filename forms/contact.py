r"""Frictionless contact between two surfaces: Gauss-point-to-surface, small sliding.

The slave surface is sampled at its facet quadrature points :math:`x_s` (weights :math:`w`,
reference area); each is paired with its closest point :math:`x_m` on the master surface (curved
P2 facets, Gauss-Newton projection) and the master's outward unit normal :math:`n` there.  Both
are *frozen* for a solve (small sliding: tangential motion along the interface stays well below
an element size, as for a flap or cap lying back on its bed), so the gap is linear in u,

.. math::

    g = n \cdot (x_s - x_m) = n \cdot \Big(X_s + \sum_a N^s_a u_a - X_m - \sum_b N^m_b u_b\Big),

and the contact energy with penalty :math:`\varepsilon` [MPa/mm] and (augmented Lagrangian)
multipliers :math:`\lambda \ge 0` [MPa] is

.. math::

    \Pi_c = \sum_q \frac{w_q}{2\varepsilon}\,\big\langle \lambda_q - \varepsilon g_q\big\rangle^2,
    \qquad t_q = \langle \lambda_q - \varepsilon g_q \rangle \ (\text{contact pressure}),

whose gradient is :math:`-\sum_q w_q t_q B_q` and whose (exact, symmetric) Hessian is
:math:`\sum_q w_q \varepsilon H(t_q) B_q B_q^T`, with :math:`B_q = \partial g_q/\partial u`.
Pure penalty is :math:`\lambda = 0`; the Uzawa update :math:`\lambda \leftarrow t` after a
converged solve drives the penetration to zero.  The switch :math:`\langle\cdot\rangle` makes
Newton's method chatter where surfaces just touch, so procedures use a primal-dual active set
strategy: the active set is held fixed during a Newton solve (a smooth problem, quadratic
convergence) and updated between solves until it no longer changes (Laursen, *Computational Contact and Impact
Mechanics*, 2002, Ch. 5; Wriggers, *Computational Contact Mechanics*, 2006, Sect. 6.3).

Each contact point couples the six facet nodes of the slave element with the six facet nodes
of the paired master element: a "cell" of 36 dofs for the scatter.
"""

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree
from skfem import ElementTetP2

from .assembly import _element_scalar_dofs, facet_quadrature, values_at_points
from .kinematics import cofactor, det3

__all__ = ["ContactPairs", "pair_surfaces", "contact_force"]

_V = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
_FACES = np.array([[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]])  # face opposite vertex j
_EDGES = ((0, 1), (1, 2), (0, 2), (0, 3), (1, 3), (2, 3))


def _face_nodes(opposite):
    """Local P2 nodes (3 vertices + 3 edges) of the face opposite each local vertex."""
    out = np.empty((len(opposite), 6), dtype=np.int64)
    for j in range(4):
        f = _FACES[j]
        edges = [4 + k for k, (a, b) in enumerate(_EDGES) if a in f and b in f]
        out[opposite == j] = list(f) + edges
    return out


def _local_faces(mesh, facets, tind):
    tv = mesh.t[:, tind]
    fv = mesh.facets[:, facets]
    on = (tv[:, None, :] == fv[None, :, :]).any(axis=1)
    if not np.all(on.sum(axis=0) == 3):
        raise ValueError("facets are not faces of their adjacent elements")
    return np.argmin(on, axis=0)


def _side_elements(mesh, facets, elements):
    f2t = mesh.f2t[:, facets]
    allowed = np.zeros(mesh.t.shape[1], dtype=bool)
    allowed[np.asarray(elements)] = True
    s0 = (f2t[0] >= 0) & allowed[np.maximum(f2t[0], 0)]
    s1 = (f2t[1] >= 0) & allowed[np.maximum(f2t[1], 0)]
    if not np.all(s0 | s1):
        raise ValueError("a contact facet has no adjacent element on its side")
    return np.where(s0, f2t[0], f2t[1])


def _basis(Y):
    """Values (10, n) and reference gradients (10, 3, n) of the P2 tet basis at points Y (3, n)."""
    elem = ElementTetP2()
    phi = np.empty((10, Y.shape[1]))
    dphi = np.empty((10, 3, Y.shape[1]))
    for a in range(10):
        p, d = elem.lbasis(Y, a)
        phi[a] = p
        dphi[a] = d
    return phi, dphi


@dataclass
class ContactPairs:
    """Frozen slave-point / master-point pairs of a contact interface.

    Attributes
    ----------
    dofs : ndarray, shape (n_points, 36)
        Global dofs: the slave facet's 6 nodes, then the master facet's 6 nodes (3 a + i).
    B : ndarray, shape (n_points, 36)
        dg/du at each point.
    g0 : ndarray, shape (n_points,)
        Gap at u = 0 (reference configuration) [mm]: g = g0 + B . u_local.
    weights : ndarray, shape (n_points,)
        Reference area of each slave point [mm^2].
    penalty : float
        epsilon [MPa/mm].
    multipliers : ndarray, shape (n_points,)
        lambda [MPa] (zero: pure penalty).
    """

    dofs: np.ndarray
    B: np.ndarray
    g0: np.ndarray
    weights: np.ndarray
    penalty: float
    multipliers: np.ndarray
    name: str = "contact"
    sets: tuple = None
    """(slave_facets, slave_elements, master_facets, master_elements) it was paired from."""
    active: np.ndarray = None
    """Fixed active set (primal-dual active set strategy) or None (active where t > 0)."""

    def gap(self, u):
        """Gaps [mm] at the contact points (negative: penetration)."""
        return self.g0 + np.einsum("pj,pj->p", self.B, u[self.dofs])

    def trial_pressure(self, u):
        """lambda - epsilon g [MPa]: the contact pressure where the point is in contact."""
        return self.multipliers - self.penalty * self.gap(u)

    def pressure(self, u):
        """Contact pressure [MPa]: <lambda - epsilon g>, or, with a fixed active set,
        lambda - epsilon g on the active points (negative: a tension the next active-set
        update removes) and 0 elsewhere."""
        t = self.trial_pressure(u)
        if self.active is None:
            return np.maximum(t, 0.0)
        return np.where(self.active, t, 0.0)

    def update_active_set(self, u, band=0.0):
        """Primal-dual active set update with an optional hysteresis band.

        With the trial pressure :math:`t = \\lambda - \\epsilon g`, a point becomes active where
        :math:`t > b` and inactive where :math:`t < -b`; for :math:`|t| \\le b` it keeps its
        status (``band`` :math:`b \\ge 0` [MPa]; 0: the plain update, active where t > 0).
        The band bounds what a point that keeps its status can do wrong: an active point may
        carry a tension up to b, an inactive one penetrate up to :math:`b/\\epsilon`.  It stops
        points whose trial pressure is within round-off of zero from switching back and forth
        (the active set "chatter" of Hintermueller, Ito & Kunisch, SIAM J. Optim. 13 (2003)
        865, whose convergence proof assumes strict complementarity).

        Returns the number of points whose status changed.
        """
        if not (np.isfinite(band) and band >= 0.0):
            raise ValueError(f"band = {band!r}: must be finite and >= 0 [MPa]")
        t = self.trial_pressure(u)
        if self.active is None:
            new = t > 0.0
            changed = len(new)
        else:
            new = np.where(self.active, t >= -band, t > band)
            changed = int(np.count_nonzero(new != self.active))
        self.active = new
        return changed

    def update_multipliers(self, u):
        """Uzawa step: lambda <- max(lambda - epsilon g, 0)."""
        self.multipliers = np.maximum(self.trial_pressure(u), 0.0)


def pair_surfaces(mesh, u, slave_facets, slave_elements, master_facets, master_elements,
                  penalty=1.0e3, intorder=2, candidates=4, iterations=12, name="contact"):
    """Pair slave facet quadrature points with their closest master points (current state).

    Parameters
    ----------
    mesh : skfem.MeshTet2
    u : ndarray
        Displacement defining the current configuration used for the pairing.
    slave_facets, master_facets : array of int
        Facet indices of the two surfaces.
    slave_elements, master_elements : array of int
        Elements on the slave / master side (each facet's adjacent element is taken from them).
    penalty : float
        epsilon [MPa/mm], > 0.
    intorder : int
        Triangle rule on the slave facets.
    candidates : int
        Master facets tried per slave point (nearest by centroid).
    iterations : int
        Gauss-Newton iterations of the closest-point projection.

    Returns
    -------
    ContactPairs
    """
    if not (np.isfinite(penalty) and penalty > 0):
        raise ValueError(f"penalty = {penalty!r} MPa/mm: must be finite and > 0")
    slave_facets = np.asarray(slave_facets, dtype=np.int64)
    master_facets = np.asarray(master_facets, dtype=np.int64)
    if slave_facets.size == 0 or master_facets.size == 0:
        raise ValueError("contact: empty slave or master facet set")
    X = mesh.doflocs
    x = X + u.reshape(-1, 3).T
    sd = _element_scalar_dofs(mesh)

    # slave points
    qs = facet_quadrature(mesh, slave_facets, intorder=intorder, elements=slave_elements)
    xs = (qs.points + values_at_points(qs, u)).reshape(-1, 3)
    Xs = qs.points.reshape(-1, 3)
    ws = qs.dx.ravel()
    s_opp = _local_faces(mesh, slave_facets, qs.elements)
    s_nodes = np.take_along_axis(sd[qs.elements], _face_nodes(s_opp), axis=1)  # (nf, 6)
    s_lnodes = _face_nodes(s_opp)
    Ns = np.take_along_axis(qs.N, np.repeat(s_lnodes[:, None, :], qs.n_qp, axis=1), axis=2)
    Ns = Ns.reshape(-1, 6)
    s_nodes = np.repeat(s_nodes, qs.n_qp, axis=0)

    # master facets: element, local face, its reference triangle
    mt = _side_elements(mesh, master_facets, master_elements)
    m_opp = _local_faces(mesh, master_facets, mt)
    face = _FACES[m_opp]
    A, Bv, C = _V[face[:, 0]], _V[face[:, 1]], _V[face[:, 2]]
    m_nodes_all = sd[mt]  # (nm, 10)
    xe = x[:, m_nodes_all]  # (3, nm, 10)
    centre_Y = (A + Bv + C) / 3.0
    phi_c, _ = _basis(centre_Y.T)
    centres = np.einsum("inA,An->ni", xe, phi_c)
    k = min(candidates, len(master_facets))
    _, cand = cKDTree(centres).query(xs, k=k)
    cand = cand.reshape(len(xs), k)

    best_d = np.full(len(xs), np.inf)
    best = {}
    for j in range(k):
        c = cand[:, j]
        st = np.full((len(xs), 2), 1.0 / 3.0)
        for _ in range(iterations):
            Y = A[c] + st[:, :1] * (Bv[c] - A[c]) + st[:, 1:] * (C[c] - A[c])
            phi, dphi = _basis(Y.T)
            xm = np.einsum("inA,An->ni", xe[:, c], phi)
            dY = np.einsum("inA,AJn->niJ", xe[:, c], dphi)  # dx/dY (n, 3, 3)
            T = np.stack([np.einsum("niJ,nJ->ni", dY, Bv[c] - A[c]),
                          np.einsum("niJ,nJ->ni", dY, C[c] - A[c])], axis=-1)  # (n, 3, 2)
            r = xs - xm
            JtJ = np.einsum("nik,nil->nkl", T, T)
            step = np.linalg.solve(JtJ, np.einsum("nik,ni->nk", T, r)[..., None])[..., 0]
            st = st + step
            st = np.clip(st, 0.0, 1.0)
            over = st.sum(axis=1) > 1.0
            st[over] /= st[over].sum(axis=1, keepdims=True)
        Y = A[c] + st[:, :1] * (Bv[c] - A[c]) + st[:, 1:] * (C[c] - A[c])
        phi, dphi = _basis(Y.T)
        xm = np.einsum("inA,An->ni", xe[:, c], phi)
        d = np.linalg.norm(xs - xm, axis=1)
        better = d < best_d
        best_d[better] = d[better]
        dY = np.einsum("inA,AJn->niJ", xe[:, c], dphi)
        for key, val in (("c", c), ("phi", phi.T), ("dY", dY)):
            if key not in best:
                best[key] = np.array(val, copy=True)
            best[key][better] = val[better]
    c = best["c"]
    # outward master normal in the current configuration: cof(dx/dY) n_ref, oriented
    cr = np.cross(Bv[c] - A[c], C[c] - A[c])
    n_ref = cr / np.linalg.norm(cr, axis=1, keepdims=True)
    centre = _V.mean(axis=0)
    n_ref *= np.sign(np.einsum("ni,ni->n", n_ref, (A[c] + Bv[c] + C[c]) / 3.0 - centre))[:, None]
    dY = best["dY"]
    n = np.einsum("niJ,nJ->ni", cofactor(dY), n_ref) * np.sign(det3(dY))[:, None]
    n /= np.linalg.norm(n, axis=1, keepdims=True)

    m_ln = _face_nodes(m_opp[c])
    Nm = np.take_along_axis(best["phi"], m_ln, axis=1)  # (n, 6)
    m_nodes = np.take_along_axis(m_nodes_all[c], m_ln, axis=1)
    Xm = np.einsum("ina,na->ni", X[:, m_nodes], Nm)
    nodes = np.concatenate([s_nodes, m_nodes], axis=1)  # (n, 12)
    dofs = (3 * nodes[:, :, None] + np.arange(3)).reshape(len(xs), 36)
    Bq = np.concatenate([Ns[:, :, None] * n[:, None, :], -Nm[:, :, None] * n[:, None, :]],
                        axis=1).reshape(len(xs), 36)
    g0 = np.einsum("ni,ni->n", n, Xs - Xm)
    return ContactPairs(dofs=dofs, B=Bq, g0=g0, weights=ws, penalty=float(penalty),
                        multipliers=np.zeros(len(xs)), name=name,
                        sets=(slave_facets, np.asarray(slave_elements), master_facets,
                              np.asarray(master_elements)))


def contact_force(pairs, u, want_tangent=True):
    r"""Residual contribution and tangent of the contact energy at the points.

    Returns
    -------
    fe : ndarray, shape (n_points, 36)
        :math:`\partial \Pi_c / \partial u = -w\, t\, B` (enters the residual with a + sign).
    Ke : ndarray, shape (n_points, 36, 36) or None
        :math:`w\, \varepsilon\, H(t)\, B B^T`.
    """
    t = pairs.pressure(u)
    fe = -(pairs.weights * t)[:, None] * pairs.B
    if not want_tangent:
        return fe, None
    active = (t > 0) if pairs.active is None else pairs.active
    c = pairs.weights * pairs.penalty * active.astype(float)
    Ke = c[:, None, None] * pairs.B[:, :, None] * pairs.B[:, None, :]
    return fe, Ke
