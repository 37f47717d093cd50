# fsd.JointState: Robot joint state on robot/measured_js (CRTK measured_js); names include roll and tilt.
# generated from the fsd.JointState dataclass by `fsd schemas`: do not edit

std_msgs/Header header  # stamp: acquisition time (in bags written by fsd export)
int64 stamp  # acquisition time, ns since the Unix epoch
int64 seq  # the bridge's own counter
string[] name  # joint names, e.g. x, y, z, roll, tilt
float64[] position  # joint positions, m or rad
float64[] velocity  # joint velocities, m/s or rad/s (may be empty)
bool enabled  # actuators enabled
