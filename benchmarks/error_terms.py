"""Where a fitted calibration's tip-force error comes from, term by term (issue 28 item 6).

For a simulated rig (a directory `benchmarks/accuracy.py --keep DIR` left: its session.yaml, the
fitted hf.fsdcal and the drilling trials), each drilling trial's tip force is recomputed with the
fitted artifact, then with one of its terms taken from the oracle (the simulator's true
parameters, services.compensator.oracle.SimOracle) and the rest left fitted, then with every term
from the oracle:

- tool weight: the orientation-dependent load and the sensors' biases;
- hand force: the leaked hand wrench recovered from the wrist;
- inertia: the tool's d'Alembert load under the robot's acceleration;
- lever arm: the distance the tip force's torque is divided by (burr tip or centre);
- pose latency: how late the robot's states are taken to be.

Each row is computed twice: `offline` (every robot state known, what `fsd analyze` recomputes)
and `causal` (only what had arrived: the live compensator with `pose_wait_s: 0`), so the cost of
pairing a drill sample with late states shows as the difference of the two. Scored against the
simulator's true tip force: contact RMSE and the largest |tip| where there is no contact, mN. A
term whose oracle swap lowers the error by much is where the fit (or the model) falls short.

    python benchmarks/accuracy.py --rigs 1 --keep /tmp/zoo && python benchmarks/error_terms.py /tmp/zoo/rig00
"""

from __future__ import annotations

import argparse
import contextlib
import io
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.causal_replay import replay, score  # noqa: E402
from fsd_common.calibration.artifact import load_artifact  # noqa: E402
from fsd_common.compensation.pipeline import lever_arm  # noqa: E402
from fsd_common.config import load_config  # noqa: E402
from fsd_common.trialfile import read_trial  # noqa: E402
from services.compensator.oracle import SimOracle  # noqa: E402
from services.simulator import build_model  # noqa: E402

TERMS = ("tool weight", "hand force", "inertia", "lever arm", "pose latency")
DRILLING = ("egg-point", "egg-path", "phantom")


class Hybrid:
    """An artifact whose `oracle_terms` come from the oracle and the rest from the fitted artifact
    (the pipeline's ArtifactLike, plus inertial_load and pose_latency_s as both provide them)."""

    has_hand_force = True

    def __init__(self, fitted: Any, oracle: Any, oracle_terms: set[str]) -> None:
        unknown = oracle_terms - set(TERMS)
        if unknown:
            raise ValueError(f"unknown terms {sorted(unknown)}; known: {', '.join(TERMS)}")
        self.fitted, self.oracle, self.terms = fitted, oracle, oracle_terms
        self.id = "hybrid:" + ",".join(sorted(oracle_terms))
        geometry = oracle if "lever arm" in oracle_terms else fitted
        self.tip_offset_m = geometry.tip_offset_m
        self.lever_arm_m = lever_arm(geometry)
        self.pose_latency_s = (oracle if "pose latency" in oracle_terms else fitted).pose_latency_s

    def _of(self, term: str) -> Any:
        return self.oracle if term in self.terms else self.fitted

    def has_tool_weight(self, sensor: str) -> bool:
        return bool(self._of("tool weight").has_tool_weight(sensor))

    def tool_weight(self, sensor: str, roll: float, tilt: float) -> tuple[Any, bool]:
        return self._of("tool weight").tool_weight(sensor, roll, tilt)

    def hand_force(self, wrist_raw6: Any, drill_minus_tool6: Any, roll: float, tilt: float) -> tuple[Any, bool]:
        return self._of("hand force").hand_force(wrist_raw6, drill_minus_tool6, roll, tilt)

    def inertial_load(self, sensor: str, roll: float, tilt: float, acc: Any) -> Any:
        return self._of("inertia").inertial_load(sensor, roll, tilt, acc)


def rows(fitted: Any, oracle: Any) -> list[tuple[str, Any]]:
    """(name, artifact): fitted, each term from the oracle alone, then the oracle."""
    return ([("fitted", fitted)] + [(f"+oracle {t}", Hybrid(fitted, oracle, {t})) for t in TERMS]
            + [("oracle", oracle)])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("rig", type=Path, help="a rig directory of benchmarks/accuracy.py --keep (session.yaml, hf.fsdcal)")
    ap.add_argument("--labels", nargs="+", default=list(DRILLING))
    args = ap.parse_args()
    cfg = load_config(args.rig / "session.yaml")
    fitted, oracle = load_artifact(args.rig / "hf.fsdcal"), SimOracle(build_model(cfg))
    print("tip force vs the simulator's truth, mN: contact RMSE / largest |tip| without contact")
    for label in args.labels:
        for path in sorted(args.rig.glob(f"{label}-*.mcap")):
            trial = read_trial(path)
            print(f"\n{path.name}")
            print(f"  {'':22s} {'offline':>17s} {'causal':>17s}")
            for name, art in rows(fitted, oracle):
                cells = []
                for variant in ("offline", "causal"):
                    with contextlib.redirect_stderr(io.StringIO()):
                        free_max, _, contact, _ = score(trial, replay(trial, art, variant), label)
                    cells.append(f"{contact * 1e3:7.1f} / {free_max * 1e3:6.1f}")
                print(f"  {name:22s} {cells[0]:>17s} {cells[1]:>17s}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
