# The lab rig: three Net F/T boxes at their static IPs, the REMS robot through rosbridge, and the
# session's router on the lab PC. Copy and edit per experiment session (the session name goes into
# every key expression and every trial path).
session: lab
data_dir: /var/lib/fsd

zenoh:
  # the router (`fsd run router`, started by `fsd up`) binds this; every service connects to it
  router: tcp/127.0.0.1:7447
  # the way in for other machines (monitor laptop, PI's office): the router also listens here
  listen: [tcp/192.168.1.10:7447]
  lease_ms: 3000
  # auth + access control for remote users (deploy/router/, docs/remote.md)
  # user/password auth + role ACL (service/operator/monitor) for remote users: docs/remote.md
  router_config: ../router/router-acl.json5
  credentials: /etc/fsd/service.credentials.yaml

sensors:
  drill:                          # ATI Nano43 (drill sensor)
    address: 192.168.1.21:49152
    http_port: 80                 # netftapi2.xml gives counts per unit and units
    rate_hz: 100
    # rdt_buffer_size: 10         # kHz rates: RDT buffered mode, 10 records a datagram (set the same
    #                             # "RDT buffer size" on the box's page; docs/netft.md)
  wrist:                          # the REMS wrist sensor (surgeon's hand force)
    address: 192.168.1.22:49152
    rate_hz: 200
  phantom:                        # ATI Gamma under the specimen (ground truth)
    address: 192.168.1.23:49152
    rate_hz: 100

compensator:                      # tip force from drill + wrist + robot (docs/compensator.md)
  # every thread SCHED_FIFO at this priority, so the tip stream does not wait behind other work on
  # a busy PC (0 = normal scheduling); the unit's drop-in allows it: deploy/systemd/fsd@compensator.service.d
  realtime_priority: 10
  # pose_wait_s: 0.05             # each tip waits (~20 ms) for the robot states around its drill sample:
  #                               # no extrapolated poses on fast moves (docs/compensator.md)

robot:
  adapter: rosbridge              # REMS publishes CRTK topics on ROS 1 (docs/robot.md)
  host: 192.168.1.30
  port: 9090
  namespace: /REMS/Research
  measured_cp: measured_cp
  measured_js: measured_js        # roll/tilt are derived from measured_cp when this is absent
  position_scale: 0.001           # REMS poses are in mm
  rate_hz: 100

# The rig's geometry as the lab knows it: from the CAD of the drill holder and the sleeve, checked
# with a ruler. Written into every trial; `fsd calibrate` uses it (its flags override it). Fill in
# before fitting a calibration; a wrong roll/tilt convention shows as a physics tool-weight fit far
# worse than the Bernstein fit, and the report then says so (docs/calibration.md).
# rig:
#   tip_offset_m: 0.125                        # drill sensor origin to the burr tip along the tool axis, m
#   burr_radius_m: 0.00125                     # half the burr head's diameter (catalogue or calipers), m:
#                                              # the tip force's lever arm is to the burr's centre, 0.12375
#   drill_in_wrist_xyz_m: [0.0, 0.035, -0.06]  # drill sensor origin in the wrist sensor frame, m
#   drill_in_wrist_rpy_deg: [145, 0, 20]       # drill sensor axes in the wrist frame, deg, Rz·Ry·Rx
#   roll_tilt_convention: roll-tilt            # R = Rx(roll)·Ry(tilt); tilt-roll = Ry(tilt)·Rx(roll)
#   serials: {drill: FT00000, wrist: FT00001, phantom: FT00002}
#   source: "CAD rev A, measured YYYY-MM-DD"

# Optional services: uncomment a section and `fsd up` starts its service.
# audio_feedback:                  # the tip force as sound for the surgeon (docs/audio.md)
#   device: default                # a sounddevice output (pip install 'fsd[audio]'); wav: FILE writes it too
#   volume: 0.5
# lsl:                             # drill, wrist, phantom and tip as LSL streams for LabRecorder (docs/lsl.md)
#   sources: [drill, wrist, phantom, tip]
