"""Assemble an artifact from fitted models: the builder the CLI and analysis use.

    b = ArtifactBuilder(tip_offset_m=0.12, sensors={"drill": {...}}, source_trials=[...], burr_radius_m=0.00125)
    b.add_tool_weight("drill", physics=phys, bernstein=(coef, degree, axis_degrees), lo=..., hi=...)
    b.set_hand_force(variant=..., orientation=..., drill_to_wrist=Ad, model=est, fallback=lin, domain=dom)
    b.set_registration(R)            # 3x3 phantom->drill rotation (fsd calibrate registration)
    b.reports["tool_weight"] = {...}
    art = b.build()                  # encoded and fully validated; save with save_artifact

`ArtifactBuilder.from_artifact(art)` starts from an existing artifact (e.g. to add a registration);
the new artifact records the old id in `derived_from`.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from fsd_common.calibration.artifact import HAND_VARIANTS, INERTIA_SCALE_MAX, Artifact, build_artifact
from fsd_common.calibration.handforce import domain_spec, feature_names
from fsd_common.calibration.runtime import Domain, PhysicsEval
from fsd_common.errors import CalibrationError


class ArtifactBuilder:
    def __init__(self, *, tip_offset_m: float, sensors: dict[str, Any] | None = None,
                 source_trials: list[str] | None = None, burr_radius_m: float = 0.0) -> None:
        self.tip_offset_m = float(tip_offset_m)
        self.burr_radius_m = float(burr_radius_m)  # 0: not written (the manifest as before the key existed)
        self.sensors = dict(sensors or {})
        self.source_trials = list(source_trials or [])
        self.reports: dict[str, Any] = {}
        self._tool: dict[str, dict[str, Any]] = {}
        self._hand: dict[str, Any] | None = None
        self._arrays: dict[str, np.ndarray] = {}
        self._registration: np.ndarray | None = None
        self._derived_from: str | None = None
        self.pose_latency_s = 0.0  # how late the robot's pose arrives (estimated on the tool-weight sweeps)

    @classmethod
    def from_artifact(cls, art: Artifact) -> ArtifactBuilder:
        meta = art.meta
        b = cls(tip_offset_m=art.tip_offset_m, sensors=meta["sensors"], source_trials=meta["source_trials"],
                burr_radius_m=art.burr_radius_m)
        b.reports = meta["reports"]
        b._tool = meta["tool_weight"]
        b._hand = meta["hand_force"]
        b._arrays = {k: v for k, v in art.arrays.items() if k != "registration"}
        b._registration = art.registration
        b._derived_from = art.id
        b.pose_latency_s = art.pose_latency_s
        return b

    def add_tool_weight(self, sensor: str, *, physics: PhysicsEval, lo: Any, hi: Any,
                        bernstein: tuple[np.ndarray, int, list[int]] | None = None) -> None:
        """physics: the rigid-body model (always stored: it continues the Bernstein model outside
        the range); bernstein: (coef ((n+1)², 6), n, per-axis degrees) or None to use physics."""
        p = f"tw.{sensor}."
        self._arrays |= {p + "A": physics.A, p + "c": physics.c, p + "bias": physics.bias}
        spec: dict[str, Any] = {"lo": [float(x) for x in lo], "hi": [float(x) for x in hi],
                                "physics": {"A": p + "A", "c": p + "c", "bias": p + "bias",
                                            "convention": physics.convention}}
        if bernstein is None:
            spec["kind"] = "physics"
        else:
            coef, degree, axis_degrees = bernstein
            self._arrays[p + "coef"] = np.asarray(coef, dtype=np.float64)
            spec |= {"kind": "bernstein", "degree": int(degree), "coef": p + "coef",
                     "axis_degrees": [int(d) for d in axis_degrees]}
        self._tool[sensor] = spec

    def set_inertia_scale(self, sensor: str, scale: float, com: Any = None) -> None:
        """The tool's inertial mass over its static one (identified on the sweeps' moving samples):
        the compensator's d'Alembert load is the rigid-body model's times this; `com` (3,) m: the
        rigid tool's own centre of mass (None: the static fit's)."""
        if sensor not in self._tool:
            raise CalibrationError(f"no tool-weight model for sensor {sensor!r} to scale the inertia of")
        if not (math.isfinite(scale) and 0.0 < scale <= INERTIA_SCALE_MAX):
            raise CalibrationError(f"inertia scale {scale!r} of sensor {sensor!r} is not in (0, {INERTIA_SCALE_MAX}]")
        spec = dict(self._tool[sensor]) | {"inertia_scale": float(scale)}
        spec.pop("inertia_com", None)
        if com is not None:
            c = [float(x) for x in np.asarray(com, dtype=np.float64).reshape(3)]
            if not all(math.isfinite(x) for x in c):
                raise CalibrationError(f"inertial centre of mass {com!r} of sensor {sensor!r} is not finite")
            spec["inertia_com"] = c
        self._tool[sensor] = spec

    def set_hand_force(self, *, variant: str, orientation: bool, drill_to_wrist: np.ndarray, model: Any,
                       fallback: Any, domain: Domain) -> None:
        """model / fallback: fitted leakage estimators with `to_spec(prefix)` (fallback linear)."""
        if variant not in HAND_VARIANTS:
            raise CalibrationError(f"hand-force variant {variant!r} not one of {HAND_VARIANTS}")
        self._arrays = {k: v for k, v in self._arrays.items() if not k.startswith("hf.")}
        mspec, marr = model.to_spec("hf.model.")
        fspec, farr = fallback.to_spec("hf.fallback.")
        dspec, darr = domain_spec(domain, "hf.domain.")
        self._arrays |= marr | farr | darr | {"hf.drill_to_wrist": np.asarray(drill_to_wrist, dtype=np.float64)}
        self._hand = {"variant": variant, "orientation_features": bool(orientation),
                      "features": feature_names(orientation), "drill_to_wrist": "hf.drill_to_wrist",
                      "model": mspec, "fallback": fspec, "domain": dspec}

    def set_registration(self, R: np.ndarray | None) -> None:
        self._registration = None if R is None else np.asarray(R, dtype=np.float64)

    def build(self) -> Artifact:
        arrays = dict(self._arrays)
        meta: dict[str, Any] = {
            "sensors": self.sensors, "source_trials": self.source_trials, "tip_offset_m": self.tip_offset_m,
            "tool_weight": self._tool, "hand_force": self._hand, "reports": self.reports,
            "registration": None, "derived_from": self._derived_from, "pose_latency_s": float(self.pose_latency_s),
        }
        if self.burr_radius_m:
            meta["burr_radius_m"] = self.burr_radius_m
        if self._registration is not None:
            arrays["registration"] = self._registration
            meta["registration"] = "registration"
        return build_artifact(meta, arrays)
