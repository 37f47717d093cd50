# fsd.ControlReply: The reply of a .../control queryable.
# generated from the fsd.ControlReply dataclass by `fsd schemas`: do not edit

bool ok  # true when the command was carried out
string error  # why it was refused, or empty
string result  # JSON text: command results
