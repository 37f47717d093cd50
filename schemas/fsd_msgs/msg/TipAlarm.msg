# fsd.TipAlarm: Periodic force-limit state on tip/alarm (>= 50 Hz; silence means failure).
# generated from the fsd.TipAlarm dataclass by `fsd schemas`: do not edit

std_msgs/Header header  # stamp: acquisition time (in bags written by fsd export)
int64 stamp  # ns since the Unix epoch
string state  # ok | warn | limit | stale
float64 magnitude  # latest tip force magnitude, N
float64 warn_level  # warning level, N
float64 limit_level  # limit level, N
string[] flags  # flags of the latest tip sample
