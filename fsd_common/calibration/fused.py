"""The compensator's usual batch in a few dozen numpy calls: `FusedBatch`.

At 7 kHz the compensator gets its drill samples in batches of about ten (one Net F/T datagram).
For arrays that small numpy's cost is per call, not per number: `compensate_many` through the
artifact's general batch evaluators makes ~130 calls per batch (each evaluator converts, checks its
range with reductions and handles the extrapolated case), so it costs about what ten per-sample
calls do. `FusedBatch` is the same arithmetic for the batch that has nothing unusual in it, with
the calls shared:

- every pose inside the tool-weight ranges, told on the Python floats before any array exists (the
  rare batch that is not goes the general way, with its physics continuation);
- the drill's tool weight and the wrist's baseline from one polynomial pass when their Bernstein
  models share degree and range (they do when fitted from one sweep);
- an MLP's first layer, the domain's whitening and its hull half-spaces in one matrix product (as
  the per-sample path's `MLPEval.gated`); samples outside the domain take the linear fallback, as in `HandForceEval`.

It returns None for what it does not cover (a pose outside a range, a physics-only or forest model)
and `compensate_many` then takes the general path. `batch_consistent` checks, per loaded artifact,
that this path gives what `compensate` gives per sample (tests/test_fused.py checks it over random
artifacts and inputs).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from fsd_common.calibration.runtime import _TOL, BernsteinEval, LinearEval, MLPEval, signed_squares


class _Poly:
    """Bernstein tool-weight models of one degree and one (roll, tilt) range, evaluated together:
    (N, 6·k) for k models."""

    def __init__(self, models: Sequence[BernsteinEval]) -> None:
        b = models[0]
        n1 = b.degree + 1
        self.n1, self.k = n1, len(models)
        self.lo_r, self.lo_t, self.sr, self.st = b._lo_r, b._lo_t, b._sr, b._st
        self.lo2 = np.array([[b._lo_r], [b._lo_t]])
        self.span2 = np.array([[b._sr], [b._st]])
        self.j = b._j
        # each model's (u power, v power * 6) matrix side by side on the wrench axis
        m = np.concatenate([x._m2.reshape(n1, n1, 6) for x in models], axis=2)
        self.m2 = np.ascontiguousarray(m.reshape(n1, n1 * 6 * self.k))

    @staticmethod
    def same(a: BernsteinEval, b: BernsteinEval) -> bool:
        return a.degree == b.degree and bool(np.array_equal(a.lo, b.lo) and np.array_equal(a.hi, b.hi))

    def inside(self, rmin: float, rmax: float, tmin: float, tmax: float) -> bool:
        """Every pose inside the range, as BernsteinEval decides it (u = (roll - lo) / span is
        monotonic, so the extreme poses decide)."""
        u0, u1 = (rmin - self.lo_r) / self.sr, (rmax - self.lo_r) / self.sr
        v0, v1 = (tmin - self.lo_t) / self.st, (tmax - self.lo_t) / self.st
        return -_TOL <= u0 <= u1 <= 1.0 + _TOL and -_TOL <= v0 <= v1 <= 1.0 + _TOL

    def __call__(self, rt: np.ndarray) -> np.ndarray:
        pw = ((rt - self.lo2) / self.span2 - 0.5)[:, :, None] ** self.j  # (2, N, n1): u and v powers
        return np.matmul(pw[1][:, None, :], (pw[0] @ self.m2).reshape(-1, self.n1, 6 * self.k))[:, 0, :]


class FusedBatch:
    """`compensate_many`'s models for a batch with every pose inside the ranges and every wrist
    sample present, without acceleration (see the module docstring). Build with `FusedBatch.of`."""

    def __init__(self, drill: BernsteinEval, hand: Any | None) -> None:
        self.hand = hand
        if hand is None:
            self.polys = [_Poly([drill])]
            self.wrist_at: tuple[int, int] = (0, 0)
        else:
            wrist: BernsteinEval = hand.wrist.model
            if _Poly.same(drill, wrist):
                self.polys = [_Poly([drill, wrist])]
                self.wrist_at = (0, 6)
            else:
                self.polys = [_Poly([drill]), _Poly([wrist])]
                self.wrist_at = (1, 0)
            self.minus = hand._minus
            self.adjoint_t = np.ascontiguousarray(hand.adjoint.T) if hand._minus else None
            self.orientation = hand.orientation
            dom = hand.domain
            self.lo, self.hi, self.t2 = dom.lo, dom.hi, dom._t2
            self.hs_t, self.hs_c = dom._hs_t, dom._hs_c  # the hull's half-spaces (None: none)
            self.model = hand.model
            self.fallback = hand.fallback
            if isinstance(hand.model, MLPEval) and hand.model._hidden:
                m = hand.model
                (w0, b0), self.rest = m._hidden[0], m._hidden[1:]
                self.n_hidden = w0.shape[1]
                self.dist_end = self.n_hidden + dom._whiten.shape[1]
                parts, offs = [w0, dom._whiten], [b0, -(dom.mean @ dom._whiten)]
                if self.hs_t is not None and self.hs_c is not None:  # as MLPEval.gated: one product
                    parts.append(self.hs_t)
                    offs.append(-self.hs_c)
                self.w_first = np.ascontiguousarray(np.hstack(parts))
                self.b_first = np.concatenate(offs)
                self.act, self.wout, self.bout, self.lin = m._act, m._wout, m._bout, m._lin
            else:
                self.n_hidden = 0
                # a domain with no Mahalanobis part (handfit.BOX_ONLY) needs no whitening product
                self.whiten = None if not dom._whiten.any() else dom._whiten
                self.mean = dom.mean

    @classmethod
    def of(cls, artifact: Any, drill_sensor: str) -> FusedBatch | None:
        """The fused path for this artifact, or None when its models are not ones it covers."""
        tool = getattr(artifact, "_tool", {}).get(drill_sensor)
        if tool is None or not isinstance(tool.model, BernsteinEval):
            return None
        hand = artifact.hand if artifact.has_hand_force else None
        if hand is not None:
            if not isinstance(hand.wrist.model, BernsteinEval):
                return None
            if not isinstance(hand.model, (LinearEval, MLPEval)):
                return None
        return cls(tool.model, hand)

    def __call__(self, drill: Sequence[Sequence[float]], wrist: Sequence[Sequence[float]] | None,
                 roll: Sequence[float], tilt: Sequence[float], offset: Sequence[float]
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None] | None:
        """(drill, drill − tool weight − offset − hand force, tool weight, hand force, per sample
        outside the hand-force domain or None when none is), (N, 6) arrays and (N,); None when a pose
        is outside a range (the general path extrapolates)."""
        rmin, rmax, tmin, tmax = min(roll), max(roll), min(tilt), max(tilt)
        if not all(p.inside(rmin, rmax, tmin, tmax) for p in self.polys):
            return None
        rt = np.array((roll, tilt), dtype=np.float64)
        ys = [p(rt) for p in self.polys]
        tw = ys[0][:, :6]
        if self.hand is None:
            d = np.array(drill, dtype=np.float64)
        else:
            dw = np.array((drill, wrist), dtype=np.float64)  # (2, N, 6): one conversion for both
            d = dw[0]
        # as compensate: drill − (tool weight + offset)
        wc = d - (tw + np.asarray(offset, dtype=np.float64)) if any(offset) else d - tw
        if self.hand is None:
            return d, wc, tw, None, None
        i, at = self.wrist_at
        x = dw[1] - ys[i][:, at:at + 6]
        if self.minus:
            x = x - wc @ self.adjoint_t
        if self.orientation:
            x = np.concatenate((x, rt.T), axis=1)
        hf, inside = self._hand(x)
        outside = None
        if not inside.all():
            hf = np.where(inside[:, None], hf, self.fallback.predict(x))
            outside = ~inside
        return d, wc - hf, tw, hf, outside

    def _hand(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The model's leakage for every row and whether each row is inside the domain."""
        box = ((x >= self.lo) & (x <= self.hi)).all(axis=1)
        if self.n_hidden:
            z = x @ self.w_first + self.b_first
            m = z[:, self.n_hidden:self.dist_end]
            inside = box & (np.einsum("ij,ij->i", m, m) <= self.t2)
            if self.hs_t is not None:
                inside &= z[:, self.dist_end:].max(axis=1) <= 0.0
            h = self.act(z[:, :self.n_hidden])
            for w, b in self.rest:
                h = self.act(h @ w + b)
            y = h @ self.wout + self.bout
            return (y if self.lin is None else y + x @ self.lin), inside
        if self.whiten is not None:
            m = (x - self.mean) @ self.whiten
            box = box & (np.einsum("ij,ij->i", m, m) <= self.t2)
        if self.hs_t is not None and self.hs_c is not None:
            box = box & np.all(x @ self.hs_t - self.hs_c <= 0.0, axis=1)
        model: LinearEval = self.model
        if model.squares is None:
            return x @ model.W.T + model.b, box
        frame, s = model.squares
        return x @ model.W.T + model.b + signed_squares(x[:, :6], frame) @ s.T, box
