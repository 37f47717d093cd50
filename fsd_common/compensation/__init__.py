"""The per-sample tip-force compensation, shared by the live compensator (services/compensator)
and analysis (re-scoring recorded trials): `pipeline.compensate` is the pure function, `tracks`
holds the robot-pose and wrist histories it is fed from."""
