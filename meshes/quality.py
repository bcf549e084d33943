"""Element validity and quality measures for quadratic tetrahedral meshes.

Functions here take a :class:`skfem.MeshTet2` (or any scikit-fem tetrahedral
mesh) and evaluate the Jacobian determinant of the element map, the figures a
mesh builder reports and the checks a loader runs before any solve.
"""

from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np
from numpy import ndarray
from skfem.quadrature import get_quadrature
from skfem.refdom import RefTet, RefTri

__all__ = [
    "MeshQuality",
    "InvertedElementError",
    "jacobian_determinants",
    "check_orientation",
    "scaled_jacobian",
    "mesh_quality",
    "facet_points",
    "SurfaceDeviation",
    "height_deviation",
    "radius_deviation",
]


class InvertedElementError(ValueError):
    """An element of the mesh has a non-positive Jacobian determinant."""


def _sample_points(intorder: int) -> ndarray:
    """Reference points: quadrature points of ``intorder`` and the 10 P2 nodes."""
    if intorder < 1:
        raise ValueError(f"intorder must be >= 1, got {intorder}")
    X, _ = get_quadrature(RefTet, intorder)
    nodes = np.array([
        [0.0, 1.0, 0.0, 0.0, 0.5, 0.5, 0.0, 0.0, 0.5, 0.0],
        [0.0, 0.0, 1.0, 0.0, 0.0, 0.5, 0.5, 0.0, 0.0, 0.5],
        [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.5, 0.5, 0.5],
    ])
    return np.hstack((X, nodes))


def jacobian_determinants(mesh, intorder: int = 4) -> ndarray:
    """Jacobian determinant of the element map at reference sample points.

    Parameters
    ----------
    mesh : skfem.MeshTet2 or skfem.MeshTet1
        The mesh.
    intorder : int, optional
        Order of the tetrahedral quadrature rule whose points are sampled
        (4 is the default rule of ``skfem.Basis`` for P2). The ten P2 nodes
        of the reference element are sampled as well.

    Returns
    -------
    ndarray, shape (nelements, npoints)
        Signed determinant of the Jacobian, positive for a correctly
        oriented element.
    """
    X = _sample_points(intorder)
    return mesh._mapping().detDF(X)


def check_orientation(mesh, intorder: int = 4, element_labels=None) -> ndarray:
    """Raise if any element has a non-positive Jacobian determinant.

    Parameters
    ----------
    mesh : skfem.MeshTet2 or skfem.MeshTet1
        The mesh.
    intorder : int, optional
        Quadrature order whose points are checked (see
        :func:`jacobian_determinants`).
    element_labels : array_like, optional
        An external label for each element (e.g. gmsh element tags), quoted
        in the error message.

    Returns
    -------
    ndarray, shape (nelements,)
        The minimum determinant of each element.

    Raises
    ------
    InvertedElementError
        If an element's determinant is <= 0 at any sample point; the message
        names the first such element and how many there are.
    """
    detj = jacobian_determinants(mesh, intorder)
    if not np.all(np.isfinite(detj)):
        bad = np.nonzero(~np.isfinite(detj).all(axis=1))[0]
        raise InvertedElementError(
            f"{bad.size} element(s) have a non-finite Jacobian determinant, "
            f"first: element {bad[0]}" + _label(element_labels, bad[0])
        )
    mins = detj.min(axis=1)
    bad = np.nonzero(mins <= 0.0)[0]
    if bad.size:
        e = bad[0]
        raise InvertedElementError(
            f"{bad.size} inverted element(s): element {e}"
            + _label(element_labels, e)
            + f" has Jacobian determinant {mins[e]:.6g} <= 0 (allowed: > 0) "
            f"with corners at {np.round(mesh.p[:, mesh.t[:4, e]].T, 6).tolist()}"
        )
    return mins


def _label(labels, e) -> str:
    if labels is None:
        return ""
    return f" (gmsh element tag {int(np.asarray(labels)[e])})"


def scaled_jacobian(mesh) -> ndarray:
    """Scaled Jacobian of the straight-sided tetrahedron on each element's corners.

    The minimum over the four corners of ``det(e1, e2, e3) / (|e1| |e2| |e3|)``
    with the three edges leaving that corner, scaled so that the regular
    tetrahedron has 1; 0 for a flat element, negative for an inverted one.

    Parameters
    ----------
    mesh : skfem.MeshTet2 or skfem.MeshTet1

    Returns
    -------
    ndarray, shape (nelements,)
    """
    x = mesh.p[:, mesh.t[:4]]  # (3, 4, ne)
    # edges leaving each corner, ordered so a positive tet gives det > 0
    corners = ((0, 1, 2, 3), (1, 2, 0, 3), (2, 0, 1, 3), (3, 1, 0, 2))
    out = np.full(x.shape[2], np.inf)
    for c, a, b, d in corners:
        e1, e2, e3 = x[:, a] - x[:, c], x[:, b] - x[:, c], x[:, d] - x[:, c]
        det = np.einsum("ij,ij->j", np.cross(e1, e2, axis=0), e3)
        norms = (np.linalg.norm(e1, axis=0) * np.linalg.norm(e2, axis=0)
                 * np.linalg.norm(e3, axis=0))
        out = np.minimum(out, np.sqrt(2.0) * det / norms)
    return out


@dataclass(frozen=True)
class MeshQuality:
    """Quality figures of a tetrahedral mesh.

    Attributes
    ----------
    min_scaled_jacobian, median_scaled_jacobian : float
        Of the corner (straight-sided) tetrahedra, see :func:`scaled_jacobian`.
    min_detj_ratio, median_detj_ratio : float
        Per element ``min det J / max det J`` over the sample points (1 for
        an affine element; measures the distortion by curved mid-nodes).
    min_detj : float
        Smallest Jacobian determinant anywhere (mm^3 per reference volume).
    """

    min_scaled_jacobian: float
    median_scaled_jacobian: float
    min_detj_ratio: float
    median_detj_ratio: float
    min_detj: float

    def __str__(self) -> str:
        return (f"scaled Jacobian min {self.min_scaled_jacobian:.3f} "
                f"median {self.median_scaled_jacobian:.3f}; "
                f"detJ min/max ratio min {self.min_detj_ratio:.3f} "
                f"median {self.median_detj_ratio:.3f}; "
                f"min detJ {self.min_detj:.3e}")


def mesh_quality(mesh, intorder: int = 4) -> MeshQuality:
    """Summarise element quality, see :class:`MeshQuality`."""
    sj = scaled_jacobian(mesh)
    detj = jacobian_determinants(mesh, intorder)
    ratio = detj.min(axis=1) / detj.max(axis=1)
    return MeshQuality(
        min_scaled_jacobian=float(sj.min()),
        median_scaled_jacobian=float(np.median(sj)),
        min_detj_ratio=float(ratio.min()),
        median_detj_ratio=float(np.median(ratio)),
        min_detj=float(detj.min()),
    )


# ---------------------------------------------------------------------------
# how closely a boundary set reproduces the surface it should lie on


def facet_points(mesh, facets, intorder: int = 4):
    r"""Points of the quadratic facet map at triangle quadrature points.

    The face of a P2 tetrahedron is the six-node triangle of its three
    vertices and three edge nodes,
    :math:`x(\lambda) = \sum_i \lambda_i (2\lambda_i - 1) x_i
    + \sum_{i<j} 4 \lambda_i \lambda_j x_{ij}` (barycentric
    :math:`\lambda`), evaluated here directly from ``mesh.doflocs`` (no
    inverse element map, so it also works on the thinnest lens elements).

    Parameters
    ----------
    mesh : skfem.MeshTet2
    facets : array_like of int
        scikit-fem facet indices (e.g. ``mesh.boundaries["anterior"]``).
    intorder : int, optional
        Order of the triangle quadrature rule (default 4, as the facet
        bases of the models).

    Returns
    -------
    points : ndarray, shape (3, nfacets, npoints)
    nodes : ndarray of int, shape (6, nfacets)
        The P2 nodes of each facet (three vertices, then the edge nodes of
        the edges (0, 1), (1, 2), (0, 2)).
    """
    tri = mesh.facets[:, np.asarray(facets, dtype=np.int64)].astype(np.int64)
    nv = mesh.nvertices
    keys = mesh.edges[0].astype(np.int64) * nv + mesh.edges[1]
    order = np.argsort(keys)

    def edge_node(a, b):
        a, b = np.minimum(a, b), np.maximum(a, b)
        pos = np.minimum(np.searchsorted(keys[order], a * nv + b), keys.size - 1)
        if np.any(keys[order][pos] != a * nv + b):
            raise ValueError("facet vertices that are not joined by a mesh edge")
        return nv + order[pos]

    v0, v1, v2 = tri
    nodes = np.vstack((v0, v1, v2, edge_node(v0, v1), edge_node(v1, v2), edge_node(v0, v2)))
    X, _ = get_quadrature(RefTri, intorder)
    l1, l2 = X
    l0 = 1.0 - l1 - l2
    shape = np.vstack((l0 * (2 * l0 - 1), l1 * (2 * l1 - 1), l2 * (2 * l2 - 1),
                       4 * l0 * l1, 4 * l1 * l2, 4 * l0 * l2))
    return np.einsum("ikf,kq->ifq", mesh.doflocs[:, nodes], shape), nodes


@dataclass(frozen=True)
class SurfaceDeviation:
    """Largest distance of a boundary set from the surface it should lie on.

    Attributes
    ----------
    name : str
        The boundary set.
    vertices_mm, edge_nodes_mm : float
        Largest deviation at its vertices and at its P2 edge (mid-side) nodes.
    quadrature_mm : float
        Largest deviation at the facet quadrature points (:func:`facet_points`):
        the P2 interpolation error of the surface between the nodes.
    worst_point : tuple
        (x, y, z) of the quadrature point with the largest deviation (mm).
    """

    name: str
    vertices_mm: float
    edge_nodes_mm: float
    quadrature_mm: float
    worst_point: tuple

    def __str__(self) -> str:
        x, y, _ = self.worst_point
        return (f"{self.name}: max deviation at vertices {1e3 * self.vertices_mm:.2e} um, "
                f"edge nodes {1e3 * self.edge_nodes_mm:.2e} um, facet quadrature points "
                f"{1e3 * self.quadrature_mm:.3f} um (worst at r = {np.hypot(x, y):.2f} mm)")


def _deviation(mesh, name, gap, intorder, within):
    facets = np.asarray(mesh.boundaries[name])
    if within is not None:
        centre = mesh.p[:2, mesh.facets[:, facets]].mean(axis=1)
        facets = facets[np.hypot(*centre) <= within]
    if facets.size == 0:
        raise ValueError(f"boundary set {name!r} has no facets"
                         + ("" if within is None else f" within r <= {within} mm"))
    points, nodes = facet_points(mesh, facets, intorder)
    nodes = np.unique(nodes)
    at_nodes = gap(mesh.doflocs[:, nodes])
    at_points = gap(points.reshape(3, -1))
    vertex = nodes < mesh.nvertices
    worst = points.reshape(3, -1)[:, int(np.argmax(at_points))]
    return SurfaceDeviation(name=name, vertices_mm=float(at_nodes[vertex].max(initial=0.0)),
                            edge_nodes_mm=float(at_nodes[~vertex].max(initial=0.0)),
                            quadrature_mm=float(at_points.max()),
                            worst_point=tuple(float(c) for c in worst))


def height_deviation(mesh, name: str, surface: Callable, intorder: int = 4,
                     within: Optional[float] = None) -> SurfaceDeviation:
    """Deviation ``|z - surface(x, y)|`` of a boundary set from a surface ``z = f(x, y)``.

    Parameters
    ----------
    mesh : skfem.MeshTet2
    name : str
        A boundary set of ``mesh`` (e.g. ``"anterior"``).
    surface : callable
        ``z = surface(x, y)`` (mm), vectorised.
    intorder : int, optional
        Triangle quadrature order of the sampled points.
    within : float, optional
        Only the facets whose centroid lies within this radius (mm) of the axis.
    """
    return _deviation(mesh, name,
                      lambda x: np.abs(x[2] - np.asarray(surface(x[0], x[1]), dtype=float)),
                      intorder, within)


def radius_deviation(mesh, name: str, radius: float, intorder: int = 4) -> SurfaceDeviation:
    """Deviation ``|sqrt(x^2 + y^2) - radius|`` of a boundary set from a vertical cylinder
    (the limbus face, a side cut, an incision)."""
    return _deviation(mesh, name, lambda x: np.abs(np.hypot(x[0], x[1]) - radius),
                      intorder, None)
