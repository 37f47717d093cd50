"""Tool-weight and hand-force calibration of the force-sensing drill (docs/calibration.md).

- `artifact`  the `.fsdcal` file: `load_artifact`, `Artifact`, `build_artifact`, `save_artifact`
- `runtime`   numpy-only evaluators the compensator runs per sample
- `bernstein`, `physics`, `handforce`  the scikit-learn estimators that are fitted
"""
