# fsd.CompensatorStatus: Compensator state on compensator/status: at 1 Hz and on every change (load, refusal, re-zero).
# generated from the fsd.CompensatorStatus dataclass by `fsd schemas`: do not edit

std_msgs/Header header  # stamp: acquisition time (in bags written by fsd export)
int64 stamp  # ns since the Unix epoch
string name  # compensator instance name
string state  # ok | no-calibration | degraded
string calibration  # id of the loaded artifact, empty when none
string source  # where it came from: file:<path> or push, empty when none
int64 loaded_at  # when it was swapped in, ns since the Unix epoch (0 = never)
string artifact_path  # a file with exactly the bytes of the loaded artifact (<dir>/history/<id>.fsdcal), empty when none
string watch_path  # the artifact file watched for atomic replacement
string[] info_keys  # keys of info: the artifact's own summary (Artifact.info(), values as text)
string[] info_values  # values of info, in the order of info_keys
float64[6] offset  # re-zero offset [N, N·m], zero when none
int64 rezero_stamp  # when the offset was set, 0 = never (cleared when a new artifact loads)
float64[2] rezero_pose  # roll, tilt at which the offset was set, rad
string last_refusal  # why the most recent refused artifact was refused, empty when none
int64 refused_at  # when that refusal happened, 0 = never
bool send_tip  # the tip wrench is also sent to the robot (robot.send_tip)
string scheduling  # how the compensator's threads are scheduled: other, fifo:<priority> (compensator.realtime_priority; 'other (fifo:N refused: why)' when the OS refused), or rr:<priority> when started so from outside
string[] counters_keys  # keys of counters: drill, wrist, robot, published, malformed, overflow, wrist_overflow, robot_overflow, reloads, refused, rezeros, wrist_held, hand_outside_domain, ...
int64[] counters_values  # values of counters, in the order of counters_keys
string[] latency_keys  # keys of latency: the compensator's own latency over the last 1000 tip samples, ms: stamp_p50, stamp_p99, stamp_max (drill receive stamp -> tip published, each tip's latency_ns), compute_p50, compute_p99, compute_max (drill sample taken from the input ring -> its tip published); empty before the first tip
float64[] latency_values  # values of latency, in the order of latency_keys
string[] motion_model_keys  # keys of motion_model: the wrist's motion predictor (predict_motion): its latest fit's cross-validated r2_acceleration, r2_lagged (the states' own late estimate), used (1/0), fits and predicted (drill samples); empty when off
float64[] motion_model_values  # values of motion_model, in the order of motion_model_keys
float64 in_domain  # share of the last 1000 tip samples whose hand wrench lay inside the hand-force model's training domain (1.0 before any, or without a hand-force model)
