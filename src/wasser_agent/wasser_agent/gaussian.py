"""Gaussian beliefs over 2-D position and their 2-Wasserstein distance.

A robot's belief is ``N(m, C)`` with mean ``m`` (m, shape ``(2,)``) and
covariance ``C`` (m^2, shape ``(2, 2)``, symmetric positive (semi-)definite).
Everything here is closed form for 2x2 matrices and batched over leading
axes, so a robot evaluates all its neighbours in one call with no Python loop
and no eigen-decomposition.

Paper: eq. (4), the 2-Wasserstein distance between Gaussian beliefs.
"""
import numpy as np

__all__ = ['sqrtm_spd_2x2', 'bures_sq', 'w2_sq', 'w2']


def _const(x):
    """A constant operand as a read-only 0-d float64 array.

    The same number as the Python float, but a numpy call converts it faster: on
    the small arrays of one team's step, where a call takes well under a
    microsecond, a Python scalar operand costs a third more.
    """
    c = np.array(x, dtype=float)
    c.flags.writeable = False
    return c


_ZERO, _HALF, _TWO = _const(0.0), _const(0.5), _const(2.0)


def sqrtm_spd_2x2(C):
    """Principal square root of symmetric positive (semi-)definite 2x2 matrices.

    Uses the closed form ``sqrt(A) = (A + s I) / t`` with ``s = sqrt(det A)``
    and ``t = sqrt(tr A + 2 s)``; it follows from Cayley-Hamilton for a 2x2
    matrix ``X = sqrt(A)``: ``X^2 - tr(X) X + det(X) I = 0`` with
    ``det X = s`` and ``tr(X)^2 = tr A + 2 s``.

    Parameters
    ----------
    C : array_like, shape (..., 2, 2)
        SPD (or PSD) matrices, e.g. covariances in m^2. Only the symmetric
        part is used.

    Returns
    -------
    numpy.ndarray, shape (..., 2, 2)
        ``S`` with ``S @ S == C`` (in m for a covariance in m^2). The zero
        matrix maps to the zero matrix.
    """
    a, b, d = _sqrt_parts(C)
    return np.stack([np.stack([a, b], -1), np.stack([b, d], -1)], -2)


def _sqrt_parts(C):
    """Entries ``(S00, S01 = S10, S11)`` of ``sqrtm_spd_2x2(C)``."""
    C = np.asarray(C, dtype=float)
    a, d = C[..., 0, 0], C[..., 1, 1]
    # Filters leave covariances asymmetric by rounding; use the symmetric part
    # so that the root is exactly symmetric.
    b = 0.5 * (C[..., 0, 1] + C[..., 1, 0])
    s, t = _det_trace_roots(a, b, d)
    return (a + s) / t, b / t, (d + s) / t


def _det_trace_roots(a, b, d):
    """``s = sqrt(det A)`` and ``t = sqrt(tr A + 2 s)`` (1 where 0) of ``[[a, b], [b, d]]``."""
    # Rounding can make det(A) of a (near-)singular PSD matrix slightly negative.
    s = np.sqrt(np.maximum(a * d - b * b, _ZERO))
    t = np.sqrt(np.maximum(a + d + _TWO * s, _ZERO))
    # t == 0 only for the zero matrix, whose numerator is zero too.
    if not (t.size and np.minimum.reduce(t, None) > 0.0):
        t = np.where(t > 0.0, t, 1.0)
    return s, t


def _root_rows(C):
    """The roots of :func:`sqrtm_spd_2x2` as rows: ``(S00, S01, S11, 2 S01)``, shape (4, M).

    ``C`` (M, 2, 2).  The same numbers as :func:`_sqrt_parts` (the doubled
    off-diagonal is ``2.0 * S01``, as :func:`_bures_rows` uses it), stacked so
    that :func:`_bures_rows` treats two components in one operation and a
    caller can take each matrix's roots once and index them per pair.
    """
    C = np.asarray(C, dtype=float)
    a, d = C[:, 0, 0], C[:, 1, 1]
    b = _HALF * (C[:, 0, 1] + C[:, 1, 0])
    s, t = _det_trace_roots(a, b, d)
    out = np.empty((4, len(C)))
    np.add(a, s, out=out[0])
    out[1] = b
    np.add(d, s, out=out[2])
    out[:3] /= t
    np.multiply(out[1], _TWO, out=out[3])
    return out


def _bures_rows(Ri, Rj):
    """:func:`bures_sq` from the root rows (:func:`_root_rows`) of ``Ci`` and ``Cj``, (4, K) each.

    Rows ``i`` of ``Ri`` and ``Rj`` are ``(a, b, d, 2b)`` of ``Ci^1/2`` and
    ``Cj^1/2`` (``Rj`` may stop at ``d``: (3, K)); every entry below is the operation
    the formula of
    :func:`bures_sq` names, two of its components per array operation
    (``(a, b)`` and ``(b, d)`` are the views ``[0:2]`` and ``[1:3]``).
    """
    # p = ai aj + 2 bi bj + di dj and q = (bi aj - ai bj) + (di bj - bi dj): only
    # tr X and X10 - X01 of X = Si @ Sj are needed; grouped so that q == 0 exactly
    # when Si == Sj.
    ab = Ri[0:4:3] * Rj[0:2]                       # ai aj, (2 bi) bj
    p = (ab[0] + ab[1]) + Ri[2] * Rj[2]
    z = Ri[1:3] * Rj[0:2] - Ri[0:2] * Rj[1:3]      # bi aj - ai bj, di bj - bi dj
    q = z[0] + z[1]
    r = np.hypot(p, q)
    if r.size and np.minimum.reduce(r) > 0.0:
        c = p / r
    else:
        # X == 0 (a zero covariance): every rotation is optimal, take the identity.
        zero = r == 0.0
        r = np.where(zero, 1.0, r)
        c = np.where(zero, 1.0, p / r)
    s = q / r
    # Sj @ R^T with R = [[c, -s], [s, c]] the polar factor of X: its entries
    # (aj c - bj s, aj s + bj c; bj c - dj s, bj s + dj c).
    x, y = Rj[0:2], Rj[1:3]                        # (aj, bj), (bj, dj)
    e13 = (Ri[0:2] - (x * c - y * s)) ** 2         # entries 00 and 10 of Si - Sj R^T
    e24 = (Ri[1:3] - (x * s + y * c)) ** 2         # entries 01 and 11
    return ((e13[0] + e24[0]) + e13[1]) + e24[1]


def bures_sq(Ci, Cj):
    """Bures term of eq. (4): ``tr(Ci + Cj - 2 (Cj^1/2 Ci Cj^1/2)^1/2)``.

    Derivation (2x2, exact). Let ``M = Cj^1/2 Ci Cj^1/2`` (symmetric PSD).
    For any 2x2 PSD matrix ``tr(sqrt(M)) = sqrt(tr M + 2 sqrt(det M))``
    (square the sum of the two square-rooted eigenvalues), and here
    ``tr M = tr(Ci Cj)`` (cyclic trace) and ``det M = det Ci det Cj``, so::

        bures = tr Ci + tr Cj - 2 sqrt(tr(Ci Cj) + 2 sqrt(det Ci det Cj)).

    Evaluated literally that difference cancels catastrophically when the
    covariances are close (identical beliefs would give about ``1e-16 tr C``
    rather than 0, hence a spurious ``1e-8`` m in ``W2``). It is therefore
    evaluated in the algebraically identical sum-of-squares form
    ``||Ci^1/2 - Cj^1/2 R||_F^2``, where ``R`` is the rotation that attains
    ``tr sqrt(M) = ||Ci^1/2 Cj^1/2||_*`` (nuclear norm). For a 2x2 matrix
    ``X = Ci^1/2 Cj^1/2`` with ``det X >= 0`` that rotation is the transpose
    of the polar factor of ``X``, at angle ``atan2(X10 - X01, X00 + X11)``,
    and ``||X||_* = hypot(X00 + X11, X10 - X01)``, whose square is exactly
    the radicand above. The result is non-negative by construction, exactly
    0 for identical covariances, and accurate to rounding relative to itself.

    Parameters
    ----------
    Ci, Cj : array_like, shape (..., 2, 2)
        SPD (or PSD) covariances in m^2; leading axes broadcast.

    Returns
    -------
    numpy.ndarray, shape (...)
        Bures term in m^2, ``>= 0``.
    """
    Ci, Cj = np.broadcast_arrays(np.asarray(Ci, dtype=float), np.asarray(Cj, dtype=float))
    shape = Ci.shape[:-2]
    if not shape:
        # One pair: numpy scalars, as this function always evaluated it (a scalar's
        # x ** 2 is pow(), which can differ from an array's x * x in the last bit).
        return _bures_parts(*_sqrt_parts(Ci), *_sqrt_parts(Cj))
    return _bures_rows(_root_rows(Ci.reshape(-1, 2, 2)),
                       _root_rows(Cj.reshape(-1, 2, 2))).reshape(shape)


def _bures_parts(ai, bi, di, aj, bj, dj):
    """:func:`bures_sq` from the entries of the roots, component by component.

    The same operations as :func:`_bures_rows` (tested equal on arrays), kept for one
    pair of matrices given as numpy scalars.
    """
    p = ai * aj + 2.0 * bi * bj + di * dj
    q = (bi * aj - ai * bj) + (di * bj - bi * dj)
    r = np.hypot(p, q)
    zero = r == 0.0
    r = np.where(zero, 1.0, r)
    c = np.where(zero, 1.0, p / r)
    s = q / r
    return ((ai - (aj * c - bj * s)) ** 2 + (bi - (aj * s + bj * c)) ** 2
            + (bi - (bj * c - dj * s)) ** 2 + (di - (bj * s + dj * c)) ** 2)


def w2_sq(mi, Ci, mj, Cj):
    """Squared 2-Wasserstein distance between Gaussian beliefs, eq. (4).

    ``W2^2 = ||mi - mj||^2 + tr(Ci + Cj - 2 (Cj^1/2 Ci Cj^1/2)^1/2)``.

    Parameters
    ----------
    mi, mj : array_like, shape (..., 2)
        Means in m.
    Ci, Cj : array_like, shape (..., 2, 2)
        Covariances in m^2. All leading axes broadcast, so the typical call is
        ``mi (2,), Ci (2, 2), mj (K, 2), Cj (K, 2, 2) -> (K,)``.

    Returns
    -------
    numpy.ndarray, shape (...)
        ``W2^2`` in m^2, ``>= 0`` and finite for finite PSD input.
    """
    d = np.asarray(mi, dtype=float) - np.asarray(mj, dtype=float)
    return np.sum(d * d, axis=-1) + bures_sq(Ci, Cj)


def w2(mi, Ci, mj, Cj):
    """2-Wasserstein distance between Gaussian beliefs, eq. (4).

    Parameters
    ----------
    mi, mj : array_like, shape (..., 2)
        Means in m.
    Ci, Cj : array_like, shape (..., 2, 2)
        Covariances in m^2; leading axes broadcast as in :func:`w2_sq`.

    Returns
    -------
    numpy.ndarray, shape (...)
        ``W2`` in m; exactly 0 for identical beliefs, never NaN for finite PSD
        input.
    """
    return np.sqrt(w2_sq(mi, Ci, mj, Cj))
