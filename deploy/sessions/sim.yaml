# The default session: the simulated rig on loopback. `fsd up` starts the router, the simulator,
# one Net F/T bridge per sensor and the robot bridge; nothing leaves this machine.
session: sim
data_dir: ./fsd-data

zenoh:
  router: tcp/127.0.0.1:7447     # the Python router that `fsd up` starts; every service connects here
  lease_ms: 3000

sensors:
  drill:                         # ATI Nano43 on the drill (100 Hz, as in the paper)
    address: 127.0.0.1:49152
    http_port: 18080
    rate_hz: 100
  wrist:                         # the robot's wrist sensor: the surgeon's hand force (200 Hz)
    address: 127.0.0.1:49153
    http_port: 18081
    rate_hz: 200
  phantom:                       # ATI Gamma under the egg / bone phantom: ground truth (100 Hz)
    address: 127.0.0.1:49154
    http_port: 18082
    rate_hz: 100

robot:
  adapter: udp
  address: 127.0.0.1:49200
  rate_hz: 200

simulator:
  seed: 1
  profile: ideal                 # ideal | realistic: inertia, drift, burr radius, motor vibration, pose latency, hysteresis, position-dependent cable (docs/simulator.md)
  scenario: idle                 # at start: tool-weight-sweep | hand-force | egg-point | egg-path | phantom | freehand | idle
  robot_rate_hz: 200
  boxes:                         # noise, resolution and range of each transducer come from the rig model
    drill: {torque_unit: Nmm}
    wrist: {torque_unit: Nmm}
    phantom: {torque_unit: Nm, counts_per_torque: 1000000}
  physics: {}                    # RigParams overrides (docs/simulator.md), e.g. {cable: false, thermal_drift: true}
  scenarios: {}                  # per-scenario options, e.g. {hand-force: {trials: 2}, egg-point: {speed: 2}}

compensator:                     # tip force from drill + wrist + robot (docs/compensator.md)
  artifact: ""                   # '' = <data_dir>/<session>/calibration/current.fsdcal, watched for atomic replace
  stale_after_s: 0.05            # robot state older than this at a drill stamp -> flag stale
  wrist_skew_s: 0.02             # nearest wrist samples within this of the drill stamp
  moving_rad_s: 0.05             # roll/tilt speed above this -> flag moving
  inertia: false                 # the ideal profile simulates no inertia (a real rig, and profile realistic: true)
  warn_n: 1.0                    # force-limit state: warn / limit levels and hysteresis, N
  limit_n: 2.0
  hysteresis_n: 0.1
  alarm_rate_hz: 100             # tip/alarm is periodic: silence means failure
  rezero_samples: 100            # fsd rezero averages this many drill samples

recorder:                        # synchronized MCAP trials (docs/recorder.md)
  pretrigger_s: 2.0              # every stream from this long before `fsd trial start`
  postroll_s: 0.5                # ... to this long after `fsd trial stop`
  flush_s: 1.0                   # a chunk ends this often: the most a kill -9 loses
  reserve_mb: 500                # refuse a start below this much free space; stop a trial when reached
  required:                      # pre-flight: streams that must be alive and at rate, per label
    freehand: [phantom]          # the hand-held drill has no robot and no drill sensor in the loop
    default: [drill, wrist, phantom, robot]

# The rig's geometry as a lab knows it (CAD drawings, a ruler), written into every trial and read by
# `fsd calibrate` (its flags override it; docs/calibration.md). For the simulated rig these are
# nominal values 1.5 mm and 1.5 deg off the simulator's truth, as real CAD would be
# (services.simulator.cad.nominal_rig; tests/test_sim_cad.py keeps them in step).
rig:
  tip_offset_m: 0.1265                              # drill sensor origin to burr tip, along the tool axis
  drill_in_wrist_xyz_m: [0.000903, 0.034248, -0.059067]   # drill sensor origin in the wrist sensor frame
  drill_in_wrist_rpy_deg: [145.8265, 0.9791, 19.2272]     # drill sensor axes in the wrist frame, Rz·Ry·Rx
  roll_tilt_convention: roll-tilt                   # the robot: R = Rx(roll)·Ry(tilt) (tilt-roll: Ry·Rx)
  serials: {drill: SIM-drill, wrist: SIM-wrist, phantom: SIM-phantom}
  source: "nominal CAD of the simulated rig (its truth off by 1.5 mm and 1.5 deg)"
