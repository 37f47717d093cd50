# fsd.TipForce: Compensated tip force on tip/measured_cf, one per drill sample.
# generated from the fsd.TipForce dataclass by `fsd schemas`: do not edit

std_msgs/Header header  # stamp: acquisition time (in bags written by fsd export)
int64 stamp  # stamp of the drill sample, ns since the Unix epoch
int64 seq  # seq of the drill sample
float64[3] force  # force at the tip, drill sensor frame, N
float64 magnitude  # norm of force, N
float64[6] wrench  # compensated drill wrench [N, N·m]
float64[6] tool_weight  # removed tool weight [N, N·m]
float64[6] hand_force  # removed hand-force leakage [N, N·m]
string calibration  # artifact id that produced this sample, empty when none
string[] flags  # stale, moving, extrapolated, no-calibration, overload, hand-outside-domain
int64 latency_ns  # publish time minus drill stamp
