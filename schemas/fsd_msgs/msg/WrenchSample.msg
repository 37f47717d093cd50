# fsd.WrenchSample: One Net F/T record, raw (no tare applied), in SI units, on <sensor>/measured_cf.
# generated from the fsd.WrenchSample dataclass by `fsd schemas`: do not edit

std_msgs/Header header  # stamp: acquisition time (in bags written by fsd export)
int64 stamp  # host receive time (the kernel's, where it stamps datagrams), ns since the Unix epoch (CLOCK_REALTIME)
int64 seq  # the bridge's own counter, +1 per published record
int64 rdt_seq  # the box's RDT sequence (restarts at 1 per start request)
int64 ft_seq  # the box's 7000 Hz internal sample counter since power-up
int64 status  # the box's status word (0 = healthy)
float64[3] force  # [fx, fy, fz] in N, sensor frame
float64[3] torque  # [tx, ty, tz] in N·m, sensor frame
string frame  # name of the sensor frame
