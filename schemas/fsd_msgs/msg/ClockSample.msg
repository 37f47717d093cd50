# fsd.ClockSample: One NTP-style exchange with a service's clock queryable, on /recorder/clock in trial files.
# offset = ((t1 - t0) + (t2 - t3)) / 2 is the remote clock minus the recorder's; rtt = (t3 - t0) - (t2 - t1). `best` marks the minimum-RTT exchange of each round (the one to use).
# generated from the fsd.ClockSample dataclass by `fsd schemas`: do not edit

std_msgs/Header header  # stamp: acquisition time (in bags written by fsd export)
int64 stamp  # recorder time of the exchange (t0), ns
string host  # host that answered
string service  # service kind
string name  # service instance
int64 t0  # recorder realtime when the query left, ns
int64 t1  # remote realtime when the query arrived, ns
int64 t2  # remote realtime when the reply left, ns
int64 t3  # recorder realtime when the reply arrived, ns
int64 offset_ns  # remote minus recorder clock, ns
int64 rtt_ns  # round-trip time without the remote's processing, ns
bool best  # the minimum-RTT exchange of its round
