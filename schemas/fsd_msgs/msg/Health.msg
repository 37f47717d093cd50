# fsd.Health: Service health on health/<service>/<name>, at 1 Hz and on every state change.
# generated from the fsd.Health dataclass by `fsd schemas`: do not edit

std_msgs/Header header  # stamp: acquisition time (in bags written by fsd export)
int64 stamp  # ns since the Unix epoch
string service  # service kind, e.g. netft-bridge
string name  # instance name, e.g. drill
string state  # ok | degraded | error
float64 rate_hz  # measured output rate over the last second
string[] counters_keys  # keys of counters: monotonic counters, e.g. samples, lost, malformed; and the load figures of the last health period, unit in the name: cpu_permille, lag_n, lag_p50_us, lag_p99_us, lag_max_us, lag_late, stall_max_ms, and stalls since the start (fsd_common/load.py)
int64[] counters_values  # values of counters, in the order of counters_keys
string last_error  # the most recent problem, or empty
