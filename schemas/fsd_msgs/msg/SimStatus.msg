# fsd.SimStatus: The simulator's scenario state on sim/status, at 1 Hz and whenever the run or step changes.
# generated from the fsd.SimStatus dataclass by `fsd schemas`: do not edit

std_msgs/Header header  # stamp: acquisition time (in bags written by fsd export)
int64 stamp  # simulated time, ns since the Unix epoch
string scenario  # running scenario (idle when nothing was asked)
int64 run  # run number, +1 per scenario start (the idle loop too)
int64 step  # scenario step (pose, push, point or stroke index)
int64 started_ns  # when this run started
int64 ends_ns  # when this run ends (planned)
bool requested  # started by the config or a control request (not the idle loop)
bool contact  # the burr touches the specimen
bool enabled  # robot actuators enabled
int64 seed  # random seed of the rig
