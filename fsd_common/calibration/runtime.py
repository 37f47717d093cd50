"""Numpy-only evaluators of every stored calibration model (what the compensator runs per sample).

Nothing here imports scikit-learn: an artifact holds plain arrays, and these classes turn them into
fast callables. Each evaluator checks its arrays at construction (shapes, finiteness, tree
structure) and raises `ValueError` with the reason; `artifact.py` turns that into
`CalibrationError`.

Evaluators
----------
- `BernsteinEval`   tensor-product Bernstein polynomial in (roll, tilt), normalised over the
                    calibrated range; outside it the edge value plus the physics model's change.
- `PhysicsEval`     F = A g + b_F,  τ = c × (A g) + b_τ, with g gravity in the end-effector frame.
- `LinearEval`      y = W x + b.
- `MLPEval`         standardised input, dense layers with an activation, identity output, de-standardised.
- `ForestEval`      mean of regression trees given as node arrays; thresholds compared against the
                    input cast to float32, exactly as scikit-learn does.
- `Domain`          per-feature bounds, a Mahalanobis distance threshold and half-spaces around
                    the training data's convex hull.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np

from fsd_common.kinematics import G
from fsd_common.rig import CONVENTIONS, DEFAULT_CONVENTION, gravity_in_ee

_TOL = 1e-9


# --- Bernstein basis (shared with the estimator in bernstein.py) -----------------------------------


def binomials(n: int) -> np.ndarray:
    """C(n, j) for j = 0..n as float64."""
    return np.array([math.comb(n, j) for j in range(n + 1)], dtype=np.float64)


def bernstein_basis(t: np.ndarray, n: int) -> np.ndarray:
    """b_{j,n}(t) = C(n, j) t^j (1 - t)^(n - j), shape (len(t), n + 1).

    This is the basis of the paper's equations; its text writes P(x) as a monomial sum and uses the
    binomial C(n, j) in the tilt basis B_{k,n} where C(n, k) is meant — both are typos.
    """
    t = np.asarray(t, dtype=np.float64).reshape(-1, 1)
    j = np.arange(n + 1, dtype=np.float64)
    return binomials(n) * t**j * (1.0 - t) ** (n - j)


def bernstein_to_monomial(n: int) -> np.ndarray:
    """T with b_{j,n}(t) = Σ_i T[j, i] t^i: T[j, i] = (-1)^(i-j) C(n, i) C(i, j) for i >= j."""
    T = np.zeros((n + 1, n + 1))
    for j in range(n + 1):
        for i in range(j, n + 1):
            T[j, i] = (-1) ** (i - j) * math.comb(n, i) * math.comb(i, j)
    return T


def bernstein_to_centred(n: int) -> np.ndarray:
    """T with b_{j,n}(t) = Σ_i T[j, i] (t - ½)^i: the power basis about the centre of [0, 1], far
    better conditioned than powers of t (round-off ~1e-14 relative at n = 12, against ~1e-7)."""
    S = np.zeros((n + 1, n + 1))
    for k in range(n + 1):
        for i in range(k + 1):
            S[k, i] = math.comb(k, i) * 0.5 ** (k - i)
    return bernstein_to_monomial(n) @ S


def tensor_design(u: np.ndarray, v: np.ndarray, n: int) -> np.ndarray:
    """Rows A_j(u_i) B_k(v_i) flattened in (j, k) order: shape (len(u), (n + 1)²)."""
    a = bernstein_basis(u, n)
    b = bernstein_basis(v, n)
    return (a[:, :, None] * b[:, None, :]).reshape(len(a), -1)


def elevate(coef: np.ndarray, n: int, m: int) -> np.ndarray:
    """Exact degree elevation of tensor Bernstein coefficients (n+1, n+1, ...) to degree m >= n."""
    c = np.asarray(coef, dtype=np.float64)
    for deg in range(n, m):
        c = _elevate_axis(c, deg, 0)
        c = _elevate_axis(c, deg, 1)
    return c


def _elevate_axis(c: np.ndarray, n: int, axis: int) -> np.ndarray:
    c = np.moveaxis(c, axis, 0)
    out = np.empty((n + 2,) + c.shape[1:])
    out[0] = c[0]
    out[n + 1] = c[n]
    for j in range(1, n + 1):
        w = j / (n + 1)
        out[j] = w * c[j - 1] + (1.0 - w) * c[j]
    return np.moveaxis(out, 0, axis)


# --- gravity ----------------------------------------------------------------------------------------


def gravity_ee(roll: np.ndarray, tilt: np.ndarray, convention: str = DEFAULT_CONVENTION) -> np.ndarray:
    """Gravity in the end-effector frame, R(roll, tilt)ᵀ g_world, shape (N, 3), m/s²
    (`fsd_common.rig.gravity_in_ee`: roll-tilt G · (sin t cos r, -sin r, -cos t cos r))."""
    return gravity_in_ee(roll, tilt, convention)


def _finite(name: str, a: np.ndarray) -> np.ndarray:
    a = np.asarray(a)
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        raise ValueError(f"{name}: non-finite values")
    return a


def _shape(name: str, a: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    a = _finite(name, np.asarray(a, dtype=np.float64))
    if a.shape != shape:
        raise ValueError(f"{name}: shape {a.shape}, expected {shape}")
    return a


class PhysicsEval:
    """Rigid-body gravity wrench: F = A g + b_F, τ = c × (A g) + b_τ (A = m R_mountᵀ, 3×3), with g
    the gravity in the end-effector frame under the robot's roll/tilt `convention`."""

    def __init__(self, A: np.ndarray, c: np.ndarray, bias: np.ndarray, convention: str = DEFAULT_CONVENTION) -> None:
        if convention not in CONVENTIONS:
            raise ValueError(f"roll/tilt convention {convention!r} is not one of {', '.join(CONVENTIONS)}")
        self.convention = convention
        self.A = _shape("A", A, (3, 3))
        self.c = _shape("c", c, (3,))
        self.bias = _shape("bias", bias, (6,))
        # the wrench is linear in g: [F; τ] = [A; [c]ₓ A] g + bias, one (6, 3) product (np.cross costs
        # tens of µs on small arrays, and this runs on every hot reload's probes)
        cx, cy, cz = self.c.tolist()
        skew = np.array([[0.0, -cz, cy], [cz, 0.0, -cx], [-cy, cx, 0.0]])
        self._M = np.ascontiguousarray(np.vstack([self.A, skew @ self.A]))
        self._MT = np.ascontiguousarray(self._M.T)

    def predict(self, roll: np.ndarray, tilt: np.ndarray) -> np.ndarray:
        """(N, 6) wrench [N, N·m] at N poses."""
        return gravity_ee(roll, tilt, self.convention).reshape(-1, 3) @ self._MT + self.bias

    def __call__(self, roll: float, tilt: float) -> np.ndarray:
        if self.convention != DEFAULT_CONVENTION:
            return self._M @ gravity_in_ee(roll, tilt, self.convention).reshape(3) + self.bias
        cr = math.cos(roll)
        g = np.array([math.sin(tilt) * cr * G, -math.sin(roll) * G, -math.cos(tilt) * cr * G])
        return self._M @ g + self.bias


class BernsteinEval:
    """Tensor-product Bernstein polynomial per wrench axis over the calibrated (roll, tilt) box.

    coef: ((n+1)², 6), row index j·(n+1) + k for A_j(roll) B_k(tilt). lo, hi: (2,) range in rad.
    Outside the box the value is the polynomial at the nearest point of the box plus the change of
    the physics model from there (when one is given), and the call reports `outside=True`.
    """

    def __init__(self, coef: np.ndarray, degree: int, lo: Sequence[float], hi: Sequence[float],
                 physics: PhysicsEval | None = None) -> None:
        if not (isinstance(degree, int) and 0 <= degree <= 20):
            raise ValueError(f"degree {degree!r} not an integer in 0..20")
        self.degree = degree
        k = (degree + 1) ** 2
        self.coef = _shape("coef", coef, (k, 6))
        self.lo = _shape("lo", np.asarray(lo, dtype=np.float64), (2,))
        self.hi = _shape("hi", np.asarray(hi, dtype=np.float64), (2,))
        if not np.all(self.hi > self.lo):
            raise ValueError("range: hi must exceed lo on both roll and tilt")
        self.physics = physics
        self._span = self.hi - self.lo
        self._j = np.arange(degree + 1, dtype=np.float64)
        # per-sample path: the same polynomial in powers of (u - ½), P = p(u)ᵀ M p(v) per axis,
        # stored as (n+1, (n+1)*6) for the two-step contraction p(u) @ M, then p(v) @ ...
        T = bernstein_to_centred(degree)
        n1 = degree + 1
        M = np.einsum("ji,jka,kl->ila", T, self.coef.reshape(n1, n1, 6), T)
        self._m2 = np.ascontiguousarray(M.reshape(n1, n1 * 6))
        # the power form must reproduce the Bernstein form (it does to ~1e-14 relative for n <= 12)
        probe = np.linspace(0.0, 1.0, 5)
        ref = tensor_design(np.repeat(probe, 5), np.tile(probe, 5), degree) @ self.coef
        fast = self._poly_many(np.repeat(probe, 5), np.tile(probe, 5))
        scale = max(float(np.abs(self.coef).max()), 1e-300)
        if np.abs(fast - ref).max() > 1e-10 * scale + 1e-12:
            raise ValueError(f"degree {degree}: power form does not reproduce the polynomial (ill-conditioned)")
        self._lo_r, self._lo_t = float(self.lo[0]), float(self.lo[1])
        self._hi_r, self._hi_t = float(self.hi[0]), float(self.hi[1])
        self._sr, self._st = float(self._span[0]), float(self._span[1])

    def _poly_many(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """`_poly` for (N,) u and v at once: (N, 6)."""
        pu = (u[:, None] - 0.5) ** self._j
        pv = (v[:, None] - 0.5) ** self._j
        return np.matmul(pv[:, None, :], (pu @ self._m2).reshape(-1, self.degree + 1, 6))[:, 0, :]

    def _poly(self, u: float, v: float) -> np.ndarray:
        j = self._j
        return ((v - 0.5) ** j) @ (((u - 0.5) ** j) @ self._m2).reshape(-1, 6)

    def __call__(self, roll: float, tilt: float) -> tuple[np.ndarray, bool]:
        """(6,) wrench at one pose and whether the pose is outside the calibrated range."""
        u = (roll - self._lo_r) / self._sr
        v = (tilt - self._lo_t) / self._st
        if -_TOL <= u <= 1.0 + _TOL and -_TOL <= v <= 1.0 + _TOL:
            j = self._j
            return ((v - 0.5) ** j) @ (((u - 0.5) ** j) @ self._m2).reshape(-1, 6), False
        uc, vc = min(max(u, 0.0), 1.0), min(max(v, 0.0), 1.0)
        y = self._poly(uc, vc)
        if self.physics is not None:
            rc = self._lo_r + uc * self._sr
            tc = self._lo_t + vc * self._st
            y = y + self.physics(roll, tilt) - self.physics(rc, tc)
        return y, True

    def predict(self, roll: np.ndarray, tilt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Batch form: (N, 6) wrenches and (N,) outside flags (the per-sample power form, vectorised:
        a handful of numpy calls whatever N, so a small backlog costs little more than one sample)."""
        roll = np.asarray(roll, dtype=np.float64).ravel()
        tilt = np.asarray(tilt, dtype=np.float64).ravel()
        u = (roll - self._lo_r) / self._sr
        v = (tilt - self._lo_t) / self._st
        outside = (u < -_TOL) | (u > 1 + _TOL) | (v < -_TOL) | (v > 1 + _TOL)
        any_outside = bool(outside.any())
        if any_outside:  # clipped onto the box, as the per-sample path does
            u = np.where(outside, np.clip(u, 0.0, 1.0), u)
            v = np.where(outside, np.clip(v, 0.0, 1.0), v)
        y = self._poly_many(u, v)
        if self.physics is not None and any_outside:
            rc = self.lo[0] + u * self._span[0]
            tc = self.lo[1] + v * self._span[1]
            y = y + np.where(outside[:, None], self.physics.predict(roll, tilt) - self.physics.predict(rc, tc), 0.0)
        return y, outside


class ToolWeightEval:
    """A sensor's tool-weight model: Bernstein (with physics continuation) or physics alone."""

    def __init__(self, model: BernsteinEval | PhysicsEval, lo: Sequence[float], hi: Sequence[float]) -> None:
        self.model = model
        self.lo = np.asarray(lo, dtype=np.float64)
        self.hi = np.asarray(hi, dtype=np.float64)
        self._box = (float(self.lo[0]) - _TOL, float(self.hi[0]) + _TOL,
                     float(self.lo[1]) - _TOL, float(self.hi[1]) + _TOL)
        # the per-sample path: the Bernstein model's own call (it flags), else this wrapper's; while
        # the robot holds still every drill sample asks for the same pose, so the last answer is kept
        # (one tuple, replaced whole, so a reader on another thread never sees half of it)
        self._eval = model.__call__ if isinstance(model, BernsteinEval) else self.__call__
        self._last: tuple[float, float, tuple[np.ndarray, bool]] = (math.nan, math.nan, (np.zeros(6), False))

    @property
    def physics_eval(self) -> PhysicsEval | None:
        """The rigid-body model (alone, or the Bernstein model's continuation)."""
        if isinstance(self.model, PhysicsEval):
            return self.model
        return self.model.physics

    def fn(self, roll: float, tilt: float) -> tuple[np.ndarray, bool]:
        """`__call__` with a one-pose memo; the array it returns is read-only (it may be shared)."""
        last = self._last
        if last[0] == roll and last[1] == tilt:
            return last[2]
        y, outside = out = self._eval(roll, tilt)
        y.flags.writeable = False
        self._last = (roll, tilt, out)
        return out

    def __call__(self, roll: float, tilt: float) -> tuple[np.ndarray, bool]:
        if isinstance(self.model, BernsteinEval):
            return self.model(roll, tilt)
        r0, r1, t0, t1 = self._box
        return self.model(roll, tilt), not (r0 <= roll <= r1 and t0 <= tilt <= t1)

    def predict(self, roll: np.ndarray, tilt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if isinstance(self.model, BernsteinEval):
            return self.model.predict(roll, tilt)
        roll = np.asarray(roll, dtype=np.float64).ravel()
        tilt = np.asarray(tilt, dtype=np.float64).ravel()
        r0, r1, t0, t1 = self._box
        outside = (roll < r0) | (roll > r1) | (tilt < t0) | (tilt > t1)
        return self.model.predict(roll, tilt), outside


# --- hand-force regressors -------------------------------------------------------------------------


def signed_squares(X6: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """z ⊙ |z| with z = frame · x for each row x of the (N, k) wrench features (frame (k, k))."""
    Z = np.asarray(X6, dtype=np.float64) @ np.asarray(frame, dtype=np.float64).T
    return Z * np.abs(Z)


class LinearEval:
    """y = W x + b; W (6, F), b (6,). With `squares` (Z, S), both (6, 6): y += S (z ⊙ |z|), z = Z x[:6]
    (the stiffening model: the wrench features taken into the frame where the parts stiffen, the
    drill sensor's, and a signed square per axis there; handforce.StiffeningLeakageRegressor)."""

    kind = "linear"  # "stiffening" with squares

    def __init__(self, W: np.ndarray, b: np.ndarray, squares: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        W = _finite("W", np.asarray(W, dtype=np.float64))
        if W.ndim != 2 or W.shape[0] != 6:
            raise ValueError(f"W: shape {W.shape}, expected (6, F)")
        self.W = W
        self.b = _shape("b", b, (6,))
        self.n_features = W.shape[1]
        self.squares: tuple[np.ndarray, np.ndarray] | None = None
        if squares is not None:
            if self.n_features < 6:
                raise ValueError(f"squares need the 6 wrench features, W takes {self.n_features}")
            self.squares = (_shape("squares_frame", squares[0], (6, 6)), _shape("squares_W", squares[1], (6, 6)))
            self.kind = "stiffening"

    def __call__(self, x: np.ndarray) -> np.ndarray:
        if self.squares is None:
            return self.W @ x + self.b
        Z, S = self.squares
        z = Z @ x[:6]
        return self.W @ x + self.b + S @ (z * np.abs(z))

    def predict(self, X: np.ndarray) -> np.ndarray:
        X = np.asarray(X, dtype=np.float64)
        if self.squares is None:
            return X @ self.W.T + self.b
        Z, S = self.squares
        return X @ self.W.T + self.b + signed_squares(X[:, :6], Z) @ S.T


_ACTIVATIONS = ("identity", "relu", "tanh", "logistic")


def _activate(name: str, z: np.ndarray) -> np.ndarray:
    if name == "relu":
        return np.maximum(z, 0.0)
    if name == "tanh":
        return np.tanh(z)
    if name == "logistic":
        return 1.0 / (1.0 + np.exp(-z))
    return z


class MLPEval:
    """Standardised input → dense layers (activation on hidden, identity out) → de-standardised output.

    weights[i]: (fan_in, fan_out) as scikit-learn's `coefs_`; biases[i]: (fan_out,) as `intercepts_`.
    """

    kind = "mlp"

    def __init__(self, weights: Sequence[np.ndarray], biases: Sequence[np.ndarray], activation: str,
                 x_mean: np.ndarray, x_scale: np.ndarray, y_mean: np.ndarray, y_scale: np.ndarray,
                 linear: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        if activation not in _ACTIVATIONS:
            raise ValueError(f"activation {activation!r} not one of {_ACTIVATIONS}")
        if len(weights) != len(biases) or not weights:
            raise ValueError("weights and biases: need one bias per layer, at least one layer")
        self.weights = [_finite(f"W{i}", np.asarray(w, dtype=np.float64)) for i, w in enumerate(weights)]
        self.biases = [_finite(f"b{i}", np.asarray(b, dtype=np.float64)) for i, b in enumerate(biases)]
        fan_in = self.weights[0].shape[0] if self.weights[0].ndim == 2 else -1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            if w.ndim != 2 or b.shape != (w.shape[1],) or w.shape[0] != fan_in:
                raise ValueError(f"layer {i}: inconsistent shapes {w.shape} / {b.shape}")
            fan_in = w.shape[1]
        if fan_in != 6:
            raise ValueError(f"output layer has {fan_in} outputs, expected 6")
        self.n_features = self.weights[0].shape[0]
        self.activation = activation
        self.x_mean = _shape("x_mean", x_mean, (self.n_features,))
        self.x_scale = _shape("x_scale", x_scale, (self.n_features,))
        if np.any(self.x_scale == 0):
            raise ValueError("x_scale: zero entries")
        self.y_mean = _shape("y_mean", y_mean, (6,))
        self.y_scale = _shape("y_scale", y_scale, (6,))
        # per-sample path: input standardisation folded into the first layer, output scaling into
        # the last (the same function; rounding differs by ~1e-16 relative)
        ws = [w.copy() for w in self.weights]
        bs = [b.copy() for b in self.biases]
        inv = 1.0 / self.x_scale
        bs[0] = bs[0] - (self.x_mean * inv) @ ws[0]
        ws[0] = ws[0] * inv[:, None]
        ws[-1] = ws[-1] * self.y_scale
        bs[-1] = bs[-1] * self.y_scale + self.y_mean
        # optional linear part (standardised units) added to the output: y += (x_std W_l + b_l) y_scale
        self._lin: np.ndarray | None = None
        if linear is not None:
            Wl = _shape("linear_W", linear[0], (self.n_features, 6))
            bl = _shape("linear_b", linear[1], (6,))
            self._lin = np.ascontiguousarray(Wl * inv[:, None] * self.y_scale)
            bs[-1] = bs[-1] + (bl - (self.x_mean * inv) @ Wl) * self.y_scale
        self._hidden = [(np.ascontiguousarray(w), b) for w, b in zip(ws[:-1], bs[:-1], strict=True)]
        self._wout, self._bout = np.ascontiguousarray(ws[-1]), bs[-1]
        acts: dict[str, Callable[[np.ndarray], np.ndarray]] = {
            "relu": _relu1, "tanh": np.tanh, "logistic": _logistic1, "identity": _ident}
        self._act = acts[activation]

    def __call__(self, x: np.ndarray) -> np.ndarray:
        h = x
        act = self._act
        for w, b in self._hidden:
            h = act(h @ w + b)
        if self._lin is None:
            return h @ self._wout + self._bout
        return h @ self._wout + x @ self._lin + self._bout

    def gated(self, domain: Domain) -> Callable[[np.ndarray], np.ndarray | None] | None:
        """`x -> model(x)` when `domain.contains(x)`, else None, with the domain's whitening computed in
        the same matrix product as the first layer: on the per-sample path a numpy call costs more
        than its arithmetic (and several times more on a cold cache), so this halves the calls.
        None when there is no hidden layer to share the product with."""
        if not self._hidden:
            return None
        (w0, b0), rest = self._hidden[0], self._hidden[1:]
        n_hidden = w0.shape[1]
        n_dist = domain._whiten.shape[1]
        parts, offs = [w0, domain._whiten], [b0, -(domain.mean @ domain._whiten)]
        if domain._hs_t is not None and domain._hs_c is not None:  # the half-spaces in the same product
            parts.append(domain._hs_t)
            offs.append(-domain._hs_c)
        hull = domain._hs_t is not None
        W = np.ascontiguousarray(np.hstack(parts))
        b = np.concatenate(offs)
        inside_box, t2 = domain.inside_box, domain._t2
        act, wout, bout, lin = self._act, self._wout, self._bout, self._lin
        end = n_hidden + n_dist

        def evaluate(x: np.ndarray) -> np.ndarray | None:
            z = x @ W + b
            m = z[n_hidden:end]
            if float(m @ m) > t2 or not inside_box(x) or (hull and float(z[end:].max()) > 0.0):
                return None
            h = act(z[:n_hidden])
            for w, bb in rest:
                h = act(h @ w + bb)
            return h @ wout + bout if lin is None else h @ wout + x @ lin + bout

        return evaluate

    def predict(self, X: np.ndarray) -> np.ndarray:
        x = h = np.asarray(X, dtype=np.float64)
        for w, b in self._hidden:
            h = _activate(self.activation, h @ w + b)
        out = h @ self._wout + self._bout
        return out if self._lin is None else out + x @ self._lin


def _relu1(z: np.ndarray) -> np.ndarray:
    return np.maximum(z, 0.0)


def _logistic1(z: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-z))


def _ident(z: np.ndarray) -> np.ndarray:
    return z


class ForestEval:
    """Mean of regression trees stored as concatenated node arrays (scikit-learn's tree_ layout).

    feature (N,) int, threshold (N,) float64, left/right (N,) absolute child indices with -1 at
    leaves, value (N, 6) leaf means (in standardised target units), roots (T,) the root of each
    tree. A node's children must come after it (as scikit-learn builds them), which proves that
    every walk ends. Predictions are de-standardised with y_mean / y_scale.
    """

    kind = "forest"

    def __init__(self, feature: np.ndarray, threshold: np.ndarray, left: np.ndarray, right: np.ndarray,
                 value: np.ndarray, roots: np.ndarray, y_mean: np.ndarray, y_scale: np.ndarray,
                 n_features: int) -> None:
        n = len(feature)
        feature = np.asarray(feature)
        left, right, roots = np.asarray(left), np.asarray(right), np.asarray(roots)
        for name, a in (("feature", feature), ("left", left), ("right", right), ("roots", roots)):
            if a.dtype.kind != "i" or a.ndim != 1:
                raise ValueError(f"{name}: expected a 1-D integer array")
        threshold = _finite("threshold", np.asarray(threshold, dtype=np.float64))
        value = _finite("value", np.asarray(value, dtype=np.float64))
        if threshold.shape != (n,) or left.shape != (n,) or right.shape != (n,) or value.shape != (n, 6):
            raise ValueError("node arrays of different lengths")
        if n == 0 or len(roots) == 0:
            raise ValueError("empty forest")
        leaf = left == -1
        if np.any(leaf != (right == -1)):
            raise ValueError("a node with exactly one child")
        idx = np.arange(n)
        internal = ~leaf
        if np.any(left[internal] <= idx[internal]) or np.any(right[internal] <= idx[internal]):
            raise ValueError("a child index not after its parent (cycle or corrupt tree)")
        if np.any(left[internal] >= n) or np.any(right[internal] >= n):
            raise ValueError("child index out of range")
        if np.any(roots < 0) or np.any(roots >= n):
            raise ValueError("root index out of range")
        if np.any((feature[internal] < 0) | (feature[internal] >= n_features)):
            raise ValueError("split feature out of range")
        # runtime form: leaves point to themselves, so a fixed number of steps walks every tree
        self.left = np.where(leaf, idx, left).astype(np.intp)
        self.right = np.where(leaf, idx, right).astype(np.intp)
        self.feature = np.where(leaf, 0, feature).astype(np.intp)
        self.threshold = np.where(leaf, np.inf, threshold)
        self.value = value
        self.roots = roots.astype(np.intp)
        self.n_features = int(n_features)
        self.y_mean = _shape("y_mean", y_mean, (6,))
        self.y_scale = _shape("y_scale", y_scale, (6,))
        self.depth = _max_depth(left, right, internal, self.roots)
        self._inv_t = 1.0 / len(self.roots)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        xf = np.asarray(x, dtype=np.float32).astype(np.float64)
        node = self.roots
        feat, thr, lft, rgt = self.feature, self.threshold, self.left, self.right
        for _ in range(self.depth):
            node = np.where(xf[feat[node]] <= thr[node], lft[node], rgt[node])
        return self.value[node].sum(axis=0) * self._inv_t * self.y_scale + self.y_mean

    def predict(self, X: np.ndarray) -> np.ndarray:
        X = np.asarray(X, dtype=np.float32).astype(np.float64)
        rows = np.arange(len(X))[:, None]
        node = np.broadcast_to(self.roots, (len(X), len(self.roots))).copy()
        for _ in range(self.depth):
            node = np.where(X[rows, self.feature[node]] <= self.threshold[node], self.left[node], self.right[node])
        return self.value[node].sum(axis=1) * self._inv_t * self.y_scale + self.y_mean


def _max_depth(left: np.ndarray, right: np.ndarray, internal: np.ndarray, roots: np.ndarray) -> int:
    """Deepest leaf over all trees: depths propagate parent -> children until nothing changes."""
    n = len(left)
    depth = np.full(n, -1, dtype=np.int64)
    depth[roots] = 0
    par = np.flatnonzero(internal)
    for _ in range(n + 1):
        d = depth[par]
        known = d >= 0
        new = np.full(n, -1, dtype=np.int64)
        new[roots] = 0
        new[left[par[known]]] = d[known] + 1
        new[right[par[known]]] = d[known] + 1
        if np.array_equal(new, depth):
            return int(depth.max())
        depth = new
    raise ValueError("tree walk does not end")  # unreachable when children follow parents


class Domain:
    """Training input domain: per-feature bounds, a Mahalanobis distance threshold and, optionally,
    half-spaces that bound the training data's convex hull.

    A point is inside when every feature lies within [lo, hi], the distance
    sqrt((x - mean)ᵀ P (x - mean)) is at most `threshold` (P the inverse covariance) and, with
    `halfspaces` (A (K, F), c (K,)), A x <= c. A fitted domain (`handforce.fit_domain`) takes each
    of the three from the training data's extremes widened by a margin, so each contains the
    training data's convex hull: a sample inside the region the trials covered is inside. An
    artifact written before the half-spaces existed has none (box and distance alone, as then).
    """

    def __init__(self, lo: np.ndarray, hi: np.ndarray, mean: np.ndarray, precision: np.ndarray,
                 threshold: float, halfspaces: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        lo = _finite("lo", np.asarray(lo, dtype=np.float64))
        f = lo.shape[0] if lo.ndim == 1 else -1
        if f <= 0:
            raise ValueError("domain lo: expected a 1-D array")
        self.lo = lo
        self.hi = _shape("hi", hi, (f,))
        self.mean = _shape("mean", mean, (f,))
        self.precision = _shape("precision", precision, (f, f))
        if not (isinstance(threshold, (int, float)) and math.isfinite(threshold) and threshold > 0):
            raise ValueError(f"threshold {threshold!r} not a positive number")
        if np.any(self.hi < self.lo):
            raise ValueError("domain: hi below lo")
        self.threshold = float(threshold)
        self.n_features = f
        self.halfspaces: tuple[np.ndarray, np.ndarray] | None = None
        if halfspaces is not None:
            A = _finite("halfspace_A", np.asarray(halfspaces[0], dtype=np.float64))
            if A.ndim != 2 or A.shape[1] != f or A.shape[0] == 0:
                raise ValueError(f"halfspace_A: shape {A.shape}, expected (K, {f}) with K >= 1")
            c = _shape("halfspace_c", halfspaces[1], (A.shape[0],))
            if np.any(A @ self.mean > c):
                raise ValueError("domain: the training mean is outside its own half-spaces")
            self.halfspaces = (A, c)
        # the half-spaces as a product of a row vector: x @ _hs_t - _hs_c <= 0 (None: none)
        self._hs_t = None if self.halfspaces is None else np.ascontiguousarray(self.halfspaces[0].T)
        self._hs_c = None if self.halfspaces is None else self.halfspaces[1]
        # dᵀ P d = |d W|² with W a symmetric square root of P (P is symmetric positive semi-definite)
        ev, vec = np.linalg.eigh((self.precision + self.precision.T) / 2)
        if ev.min() < -1e-9 * max(abs(ev).max(), 1e-300):
            raise ValueError("domain precision is not positive semi-definite")
        self._whiten = np.ascontiguousarray(vec @ np.diag(np.sqrt(np.clip(ev, 0.0, None))) @ vec.T)
        self._lo_list, self._hi_list = self.lo.tolist(), self.hi.tolist()
        self._t2 = self.threshold * self.threshold

    def distance(self, X: np.ndarray) -> np.ndarray:
        W = (np.atleast_2d(np.asarray(X, dtype=np.float64)) - self.mean) @ self._whiten
        return np.sqrt((W * W).sum(axis=1))

    def inside_hull(self, X: np.ndarray) -> np.ndarray:
        """(N,) A x <= c for every half-space (all True without half-spaces)."""
        X = np.atleast_2d(np.asarray(X, dtype=np.float64))
        if self._hs_t is None:
            return np.ones(len(X), dtype=bool)
        return np.all(X @ self._hs_t - self._hs_c <= 0.0, axis=1)

    def contains(self, x: np.ndarray) -> bool:
        if not self.inside_box(x):
            return False
        w = (x - self.mean) @ self._whiten
        if float(w @ w) > self._t2:
            return False
        return self._hs_t is None or float((x @ self._hs_t - self._hs_c).max()) <= 0.0

    def inside_box(self, x: np.ndarray) -> bool:
        """lo <= x <= hi per feature, on plain floats (cheaper than numpy for under ten features)."""
        return all(lo <= v <= hi for v, lo, hi in zip(x.tolist(), self._lo_list, self._hi_list))  # noqa: B905

    def contains_many(self, X: np.ndarray) -> np.ndarray:
        X = np.atleast_2d(np.asarray(X, dtype=np.float64))
        box = np.all((self.lo <= X) & (self.hi >= X), axis=1)
        return box & (self.distance(X) <= self.threshold) & self.inside_hull(X)
