# fsd.SimTruth: Ground truth of the rig simulator at the drill rate, joined to drill/measured_cf by rdt_seq.
# generated from the fsd.SimTruth dataclass by `fsd schemas`: do not edit

std_msgs/Header header  # stamp: acquisition time (in bags written by fsd export)
int64 stamp  # simulated acquisition time, ns since the Unix epoch
int64 rdt_seq  # RDT sequence of the drill record this truth belongs to
int64 ft_seq  # ft_sequence of the drill record this truth belongs to
float64[3] tip_force  # true force at the burr tip, drill sensor frame, N
float64[6] tool_weight  # true tool-weight wrench on the drill sensor [N, N·m]
float64[6] leakage  # true hand-force leakage wrench on the drill sensor [N, N·m]
float64[6] hand_force  # true hand wrench on the sleeve, wrist sensor frame [N, N·m]
bool contact  # the burr touches the specimen
string scenario  # running scenario
int64 step  # scenario step counter
