# fsd.RecorderStatus: The recorder's state on recorder/status, periodically and on every change.
# generated from the fsd.RecorderStatus dataclass by `fsd schemas`: do not edit

std_msgs/Header header  # stamp: acquisition time (in bags written by fsd export)
int64 stamp  # ns since the Unix epoch
string state  # idle | recording | stopping
string trial  # running trial id, or the last one when idle
string label  # label of that trial
string path  # its final file path
float64 elapsed_s  # seconds since the start command (0 when idle)
int64 messages  # messages written into the running trial
int64 queue  # samples waiting between the Zenoh receive path and the writer
int64 overflow  # samples dropped because that queue was full (since the recorder started)
int64 malformed  # payloads that did not decode (since the recorder started)
float64 free_mb  # free space where trials are written, MB
string last_status  # status of the last finished trial: complete | stopped-disk | incomplete
string last_error  # the most recent problem, or empty
