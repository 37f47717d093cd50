"""Calibration fitting: `fsd calibrate tool-weight | hand-force | show` (docs/calibration.md).

The artifact format and the runtime evaluators live in fsd_common/calibration; this package holds
the fitting pipelines (toolweight.py, handfit.py), trial reading (tooldata.py), reports and figures
(report.py), the CLI (cli.py) and simulated/synthetic inputs for tests (simdata.py, synthetic.py).
"""
