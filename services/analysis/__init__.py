"""Analysis of recorded trials: the paper's metrics, one timeline, contact events, registration,
and the report with its figures (`fsd analyze`, `fsd calibrate registration`, `fsd demo`)."""
