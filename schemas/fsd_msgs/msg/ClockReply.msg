# fsd.ClockReply: A host's realtime clock, for NTP-style offset measurement (clock/<service>/<name>).
# generated from the fsd.ClockReply dataclass by `fsd schemas`: do not edit

int64 recv_ns  # host realtime when the query arrived
int64 send_ns  # host realtime when the reply left
string host  # host name
string service  # service kind
string name  # instance name
