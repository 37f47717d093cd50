# fsd.TrialEvent: A trial event (start, stop, mark, rezero, ...) on trial/event and in the trial file.
# generated from the fsd.TrialEvent dataclass by `fsd schemas`: do not edit

std_msgs/Header header  # stamp: acquisition time (in bags written by fsd export)
int64 stamp  # ns since the Unix epoch
string session  # session name
string trial  # trial id
string label  # trial label, e.g. egg-point
string event  # start | stop | mark | rezero | calibration | scenario
string text  # free text (mark text, outcome, reason)
