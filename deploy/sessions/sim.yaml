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
  scenario: idle
  robot_rate_hz: 200
  boxes:
    drill: {torque_unit: Nmm, noise_counts: 2000}
    wrist: {torque_unit: Nmm, noise_counts: 5000}
    phantom: {torque_unit: Nm, counts_per_torque: 1000000, noise_counts: 3000}
