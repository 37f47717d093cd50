# fsd.ControlRequest: A request to a service's .../control queryable.
# generated from the fsd.ControlRequest dataclass by `fsd schemas`: do not edit

string command  # what to do, e.g. start, stop, push
string args  # JSON text: command arguments
uint8[] data  # binary payload, e.g. a calibration artifact (may be empty)
