"""Markers of one step of a run: what RViz or Foxglove draw of robots, beliefs and margins.

Pure: :func:`step_markers` turns a step's state (true poses, belief means and
covariances, detections) and the scenario into plain :class:`Marker` records whose fields
mirror ``visualization_msgs/msg/Marker``; ``viz_node`` copies them into messages.  No
rclpy and no message classes here, so the geometry is tested alone.

Namespaces (``Marker.ns``), id = robot index unless said otherwise:

=============  ==========  ======================================================
``robots``     CYLINDER    true position, diameter ``collision_distance``
``headings``   ARROW       true heading
``beliefs``    SPHERE      belief mean ``m_i``
``ellipses``   CYLINDER    95 % confidence ellipse of ``N(m_i, C_i)``, flattened
``margins``    CYLINDER    safety disc of radius ``d_th / 2 + kappa_eps sqrt(lambda_max(C_i))``,
                           red when eq. (8) fails for some pair
``links``      LINE_LIST   one marker (id 0): the detected pairs, drawn between true
                           positions (belief means when no truth is known)
``obstacles``  CYLINDER    id = obstacle index
``target``     SPHERE      the common target, for the ``target`` task only
``arena``      LINE_STRIP  the arena boundary
=============  ==========  ======================================================

Units: metres and radians, frame of the world (z up, the ground at z = 0).
"""
import math
from dataclasses import dataclass, field
from typing import Dict, Iterable, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from wasser_agent.safety import kappa_eps, lambda_max_2x2

# visualization_msgs/msg/Marker constants (checked against the message in the tests).
ARROW, CUBE, SPHERE, CYLINDER, LINE_STRIP, LINE_LIST = 0, 1, 2, 3, 4, 5
ADD, DELETE = 0, 2

#: chi-square quantile with 2 degrees of freedom at 0.95: ``-2 ln(0.05)`` (~5.991).
CHI2_2DOF_95 = -2.0 * math.log(0.05)

NS_ROBOTS, NS_HEADINGS, NS_BELIEFS = 'robots', 'headings', 'beliefs'
NS_ELLIPSES, NS_MARGINS, NS_LINKS = 'ellipses', 'margins', 'links'
NS_OBSTACLES, NS_TARGET, NS_ARENA = 'obstacles', 'target', 'arena'

Color = Tuple[float, float, float, float]
Point = Tuple[float, float, float]

# matplotlib's tab10, one colour per robot (cycled).
_PALETTE = ((0.122, 0.467, 0.706), (1.000, 0.498, 0.055), (0.173, 0.627, 0.173),
            (0.839, 0.153, 0.157), (0.580, 0.404, 0.741), (0.549, 0.337, 0.294),
            (0.890, 0.467, 0.761), (0.498, 0.498, 0.498), (0.737, 0.741, 0.133),
            (0.090, 0.745, 0.812))
_SAFE: Color = (0.2, 0.8, 0.2, 0.15)
_UNSAFE: Color = (1.0, 0.1, 0.1, 0.45)
_GREY: Color = (0.4, 0.4, 0.4, 1.0)
_LINK: Color = (0.3, 0.3, 0.3, 0.6)
_TARGET: Color = (0.85, 0.1, 0.1, 0.9)

_ROBOT_HEIGHT = 0.04       # [m]
_FLAT = 0.002              # thickness of ellipses and margin discs [m]
_LINE_WIDTH = 0.005        # [m]
_ARROW_LENGTH = 0.08       # [m]
_BELIEF_DIAMETER = 0.02    # [m]


@dataclass(frozen=True)
class Marker:
    """One ``visualization_msgs/msg/Marker`` without header, as plain data.

    ``orientation`` is a quaternion (x, y, z, w); ``scale`` and ``color`` (r, g, b, a in
    [0, 1]) have the message's meaning for ``type``; ``points`` only for line markers.
    """

    ns: str
    id: int
    type: int
    position: Point = (0.0, 0.0, 0.0)
    orientation: Tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    scale: Point = (1.0, 1.0, 1.0)
    color: Color = (1.0, 1.0, 1.0, 1.0)
    points: Tuple[Point, ...] = ()
    action: int = ADD


@dataclass(frozen=True)
class MarkerSettings:
    """The scenario fields that the markers need (see :class:`wasser_sim.scenario.Scenario`).

    Defaults are the scenario defaults; :meth:`from_scenario` reads a scenario mapping.
    """

    d_th: float = 0.15                  # [m]
    eps: float = 0.05                   # chance-constraint level of eq. (7)
    collision_distance: float = 0.11    # robot diameter drawn [m]
    arena: Tuple[float, float, float, float] = (-1.6, 1.6, -1.0, 1.0)  # [m]
    obstacles: Tuple[Tuple[float, float, float], ...] = ()  # x, y, r [m]
    target: Optional[Tuple[float, float]] = None   # drawn when set [m]
    kappa: float = field(init=False)

    def __post_init__(self):
        object.__setattr__(self, 'kappa', kappa_eps(self.eps))

    @classmethod
    def from_scenario(cls, scenario: Mapping) -> 'MarkerSettings':
        """Settings of a scenario mapping (``Scenario.to_dict()`` or a bag's scenario)."""
        d = cls.__dataclass_fields__
        target = None
        if scenario.get('task') == 'target':
            target = tuple(float(v) for v in (scenario.get('target') or (1.2, 0.6)))
        return cls(d_th=float(scenario.get('d_th', d['d_th'].default)),
                   eps=float(scenario.get('eps', d['eps'].default)),
                   collision_distance=float(scenario.get('collision_distance',
                                                         d['collision_distance'].default)),
                   arena=tuple(float(v) for v in scenario.get('arena', d['arena'].default)),
                   obstacles=tuple(tuple(float(v) for v in o)
                                   for o in scenario.get('obstacles') or ()),
                   target=target)


# ------------------------------------------------------------------ geometry

def yaw_quaternion(yaw: float) -> Tuple[float, float, float, float]:
    """Quaternion (x, y, z, w) of a rotation by ``yaw`` [rad] about +z."""
    return (0.0, 0.0, math.sin(0.5 * yaw), math.cos(0.5 * yaw))


def covariance_ellipse(C, chi2: float = CHI2_2DOF_95) -> Tuple[float, float, float]:
    """Semi-axes and orientation of the confidence ellipse ``(p - m)^T C^-1 (p - m) <= chi2``.

    Closed-form eigendecomposition of the symmetric 2x2 ``C = [[a, b], [b, c]]``:
    ``lambda_1,2 = (a + c) / 2 +- sqrt(((a - c) / 2)^2 + b^2)``, major axis at
    ``yaw = atan2(2 b, a - c) / 2``.  With ``chi2`` the chi-square(2) quantile (default
    5.991, 95 %) the ellipse holds that probability mass of ``N(m, C)``.

    Parameters
    ----------
    C : array_like, shape (2, 2)
        Position covariance [m^2] (the off-diagonal is symmetrised).
    chi2 : float
        Squared Mahalanobis radius.

    Returns
    -------
    major, minor : float
        Semi-axes ``sqrt(chi2 lambda_1) >= sqrt(chi2 lambda_2)`` [m].
    yaw : float
        Angle of the major axis from +x [rad], in (-pi/2, pi/2].
    """
    C = np.asarray(C, dtype=float)
    a, c = float(C[0, 0]), float(C[1, 1])
    b = 0.5 * float(C[0, 1] + C[1, 0])
    mid, rad = 0.5 * (a + c), math.hypot(0.5 * (a - c), b)
    lam1, lam2 = max(mid + rad, 0.0), max(mid - rad, 0.0)
    yaw = 0.5 * math.atan2(2.0 * b, a - c)
    return math.sqrt(chi2 * lam1), math.sqrt(chi2 * lam2), yaw


def margin_radius(C, d_th: float, kappa: float) -> float:
    """Radius of robot i's safety disc: ``d_th / 2 + kappa_eps sqrt(lambda_max(C_i))`` [m].

    Conservative per-robot half of eq. (8): since
    ``sqrt(lambda_max(C_i + C_j)) <= sqrt(lambda_max(C_i)) + sqrt(lambda_max(C_j))``,
    two discs that do not overlap (``||m_i - m_j|| >= r_i + r_j``) imply
    ``||m_i - m_j|| >= d_eff`` and so the chance constraint (7).
    """
    return 0.5 * d_th + kappa * math.sqrt(max(float(lambda_max_2x2(C)), 0.0))


def sensing_pairs(detections: Mapping[int, Iterable[int]]) -> List[Tuple[int, int]]:
    """Unordered detected pairs ``(i, j)``, ``i < j``, sorted: i saw j or j saw i."""
    pairs = {(min(i, int(j)), max(i, int(j))) for i, ids in detections.items()
             for j in ids if int(j) != i}
    return sorted(pairs)


def unsafe_robots(means: Mapping[int, Sequence[float]], covs: Mapping[int, np.ndarray],
                  d_th: float, kappa: float) -> List[int]:
    """Robots in some pair with ``||m_i - m_j|| < d_eff`` (eq. (8)), among those given."""
    ids = sorted(set(means) & set(covs))
    if len(ids) < 2:
        return []
    m = np.array([means[i] for i in ids], float)
    C = np.array([covs[i] for i in ids], float)
    dist = np.linalg.norm(m[:, None, :] - m[None, :, :], axis=-1)
    d_eff = d_th + kappa * np.sqrt(np.maximum(lambda_max_2x2(C[:, None] + C[None, :]), 0.0))
    bad = (dist < d_eff) & ~np.eye(len(ids), dtype=bool)
    return [ids[k] for k in np.flatnonzero(bad.any(axis=1))]


def robot_color(i: int, alpha: float = 1.0) -> Color:
    """Colour of robot ``i`` (tab10, cycled)."""
    r, g, b = _PALETTE[i % len(_PALETTE)]
    return (r, g, b, alpha)


# ------------------------------------------------------------------ markers

def step_markers(settings: MarkerSettings, poses: Mapping[int, Sequence[float]] = None,
                 means: Mapping[int, Sequence[float]] = None,
                 covs: Mapping[int, np.ndarray] = None,
                 detections: Mapping[int, Iterable[int]] = None) -> List[Marker]:
    """Every marker of one step; robots missing from a mapping are left out of its layer.

    Parameters
    ----------
    settings : MarkerSettings
    poses : mapping robot id -> (x, y, theta), optional
        True poses [m, m, rad] (``ground_truth``).
    means : mapping robot id -> (x, y), optional
        Belief means ``m_i`` [m].
    covs : mapping robot id -> (2, 2) array, optional
        Belief covariances ``C_i`` [m^2].
    detections : mapping robot id -> detected ids, optional
        Each robot's ``Detections.ids``.

    Returns
    -------
    list of Marker
        In namespace order robots, headings, beliefs, ellipses, margins, links,
        obstacles, target, arena; ids ascending within each.
    """
    poses, means, covs = dict(poses or {}), dict(means or {}), dict(covs or {})
    out: List[Marker] = []
    diameter = settings.collision_distance
    for i in sorted(poses):
        x, y, th = (float(v) for v in poses[i])
        out.append(Marker(NS_ROBOTS, i, CYLINDER, (x, y, 0.5 * _ROBOT_HEIGHT), (0, 0, 0, 1),
                          (diameter, diameter, _ROBOT_HEIGHT), robot_color(i, 0.9)))
    for i in sorted(poses):
        x, y, th = (float(v) for v in poses[i])
        out.append(Marker(NS_HEADINGS, i, ARROW, (x, y, _ROBOT_HEIGHT), yaw_quaternion(th),
                          (_ARROW_LENGTH, 0.012, 0.012), _GREY))
    for i in sorted(means):
        x, y = (float(v) for v in means[i][:2])
        out.append(Marker(NS_BELIEFS, i, SPHERE, (x, y, _ROBOT_HEIGHT + 0.01), (0, 0, 0, 1),
                          (_BELIEF_DIAMETER,) * 3, robot_color(i)))
    with_cov = sorted(set(means) & set(covs))
    for i in with_cov:
        major, minor, yaw = covariance_ellipse(covs[i])
        x, y = (float(v) for v in means[i][:2])
        # A cylinder's scale x, y are its diameters along its own x, y axes.
        out.append(Marker(NS_ELLIPSES, i, CYLINDER, (x, y, 2 * _FLAT), yaw_quaternion(yaw),
                          (2 * major, 2 * minor, _FLAT), robot_color(i, 0.35)))
    unsafe = set(unsafe_robots(means, covs, settings.d_th, settings.kappa))
    for i in with_cov:
        r = margin_radius(covs[i], settings.d_th, settings.kappa)
        x, y = (float(v) for v in means[i][:2])
        out.append(Marker(NS_MARGINS, i, CYLINDER, (x, y, 0.5 * _FLAT), (0, 0, 0, 1),
                          (2 * r, 2 * r, _FLAT), _UNSAFE if i in unsafe else _SAFE))
    if detections is not None:
        out.append(links_marker(sensing_pairs(detections), poses, means))
    for k, (ox, oy, r) in enumerate(settings.obstacles):
        out.append(Marker(NS_OBSTACLES, k, CYLINDER, (ox, oy, 0.05), (0, 0, 0, 1),
                          (2 * r, 2 * r, 0.1), (0.3, 0.3, 0.3, 0.8)))
    if settings.target is not None:
        tx, ty = settings.target
        out.append(Marker(NS_TARGET, 0, SPHERE, (tx, ty, 0.02), (0, 0, 0, 1),
                          (0.05, 0.05, 0.05), _TARGET))
    xmin, xmax, ymin, ymax = settings.arena
    corners = ((xmin, ymin, 0.0), (xmax, ymin, 0.0), (xmax, ymax, 0.0), (xmin, ymax, 0.0),
               (xmin, ymin, 0.0))
    out.append(Marker(NS_ARENA, 0, LINE_STRIP, scale=(0.01, 0.0, 0.0), color=_GREY,
                      points=corners))
    return out


def links_marker(pairs: Sequence[Tuple[int, int]], poses: Mapping[int, Sequence[float]],
                 means: Mapping[int, Sequence[float]]) -> Marker:
    """LINE_LIST of ``pairs`` between true positions, else belief means; DELETE when empty.

    Pairs with an end of unknown position are left out.
    """
    def where(i) -> Optional[Point]:
        p = poses.get(i) if i in poses else means.get(i)
        return None if p is None else (float(p[0]), float(p[1]), 0.01)

    points: List[Point] = []
    for i, j in pairs:
        a, b = where(i), where(j)
        if a is not None and b is not None:
            points += [a, b]
    return Marker(NS_LINKS, 0, LINE_LIST, scale=(_LINE_WIDTH, 0.0, 0.0), color=_LINK,
                  points=tuple(points), action=ADD if points else DELETE)


def namespace_counts(markers: Iterable) -> Dict[str, int]:
    """Markers per namespace (works on :class:`Marker` and on message objects)."""
    counts: Dict[str, int] = {}
    for m in markers:
        counts[m.ns] = counts.get(m.ns, 0) + 1
    return counts
