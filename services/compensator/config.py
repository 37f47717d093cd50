"""The `compensator:` section of a session config, and the typed settings the service runs with.

Every threshold of the tip-force pipeline lives here, so a session file says exactly how its tip
force was produced (the recorder stores the session file with each trial).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fsd_common.config import (
    Field,
    Section,
    SessionConfig,
    host_port,
    in_range,
    non_negative,
    one_of,
    positive,
)

SECTION = Section(
    {
        "artifact": Field(str, default="", doc="calibration artifact to load and watch (atomic replace); "
                          "'' = <data_dir>/<session>/calibration/current.fsdcal"),
        "watch_period_s": Field(float, default=0.2, check=positive, doc="how often the artifact file is checked"),
        "drill_sensor": Field(str, default="drill", doc="sensor name of the drill sensor"),
        "wrist_sensor": Field(str, default="wrist", doc="sensor name of the robot's wrist sensor"),
        "roll_joint": Field(str, default="roll", doc="joint name of roll in robot/measured_js"),
        "tilt_joint": Field(str, default="tilt", doc="joint name of tilt in robot/measured_js"),
        "stale_after_s": Field(float, default=0.05, check=positive,
                               doc="robot state older than this at a drill stamp -> flag stale"),
        "wrist_skew_s": Field(float, default=0.02, check=positive,
                              doc="wrist samples farther than this from a drill stamp are not used"),
        "wrist_hold_s": Field(float, default=0.1, check=positive,
                              doc="no wrist sample within wrist_skew_s: use the newest one up to this old (flag "
                                  "stale) rather than remove no hand force at all"),
        "moving_rad_s": Field(float, default=0.05, check=non_negative,
                              doc="|roll/tilt velocity| above this -> flag moving"),
        "moving_m_s": Field(float, default=0.005, check=non_negative,
                            doc="|x/y/z velocity| above this -> flag moving"),
        "inertia": Field(bool, default=True,
                         doc="remove the tool's inertial load (identified mass x the robot's x/y/z acceleration); "
                             "off only for a rig model without inertia (the simulator's ideal profile)"),
        "pose_latency_s": Field(float, default=None, check=in_range(-0.2, 0.2),
                                doc="how late robot states arrive, s; unset = the artifact's pose_latency_s "
                                    "(estimated on the tool-weight sweeps)"),
        "predict_motion": Field(bool, default=False,
                                doc="experimental: predict the robot's acceleration from the wrist (an admittance "
                                    "identified online, used only while it beats the late robot states) for the "
                                    "inertial load; with inertia only (docs/compensator.md: off by default until "
                                    "it is safe at a hand's sudden release)"),
        "pose_wait_s": Field(float, default=0.0, check=in_range(0.0, 0.5),
                             doc="hold each drill sample up to this long for the robot states around it "
                                 "(pose interpolated, acceleration centred, not extrapolated); the tip comes "
                                 "that much later at most. 0 = causal: compensate at once"),
        "max_stamp_skew_s": Field(float, default=5.0, check=in_range(0.01, 3600),
                                  doc="inputs stamped further than this from this host's clock are dropped "
                                      "(counted implausible_stamp)"),
        "warn_n": Field(float, default=1.0, check=positive, doc="tip force magnitude that raises warn, N"),
        "limit_n": Field(float, default=2.0, check=positive, doc="tip force magnitude that raises limit, N"),
        "hysteresis_n": Field(float, default=0.1, check=non_negative,
                              doc="a state is left only when the magnitude falls this far below its level"),
        "overload_force_n": Field(float, default=18.0, check=positive, doc="drill sensor force range per axis, N"),
        "overload_torque_nm": Field(float, default=0.25, check=positive,
                                    doc="drill sensor torque range per axis, N·m (Nano43: 250 N·mm)"),
        "overload_fraction": Field(float, default=0.95, check=in_range(0.1, 1.0),
                                   doc="a raw axis above this fraction of its range -> flag overload"),
        "alarm_rate_hz": Field(float, default=100.0, check=in_range(50, 1000),
                               doc="tip/alarm publish rate (>= 50 Hz: silence means failure)"),
        "alarm_stale_s": Field(float, default=0.1, check=positive,
                               doc="no tip sample for this long -> alarm state stale"),
        "rezero_samples": Field(int, default=100, check=in_range(1, 100_000),
                                doc="drill samples averaged by a re-zero"),
        "rezero_timeout_s": Field(float, default=5.0, check=positive, doc="a re-zero gives up after this"),
        "rezero_max_n": Field(float, default=1.0, check=positive,
                              doc="refuse a re-zero whose tip force exceeds this (looks like contact), N"),
        "fallback_tip_offset_m": Field(float, default=0.15, check=positive,
                                       doc="tip offset used while no artifact is loaded (flag no-calibration)"),
        "queue_max": Field(int, default=20_000, check=in_range(100, 1_000_000),
                           doc="drill samples the input ring holds; beyond it the oldest are dropped, counted as overflow"),
        "realtime_priority": Field(int, default=0, check=in_range(0, 99),
                                   doc="SCHED_FIFO priority for every thread of the compensator (0 = normal "
                                       "scheduling); needs CAP_SYS_NICE or LimitRTPRIO= (deploy/systemd)"),
        "send_tip_topic": Field(str, default="tip/measured_cf",
                                doc="robot.send_tip: ROS topic (relative to robot.namespace) for the tip wrench"),
        "send_tip_rate_hz": Field(float, default=100.0, check=in_range(1, 1000),
                                  doc="robot.send_tip over rosbridge: rate at which the newest tip wrench is sent"),
        "send_tip_transport": Field(str, default="auto", check=one_of("auto", "udp", "rosbridge"),
                                    doc="robot.send_tip: udp = a feedback datagram per tip to the controller "
                                        "(docs/robot.md §2), rosbridge = WrenchStamped + alarm topics; auto = the "
                                        "robot adapter's"),
        "send_tip_address": Field(str, default="", check=lambda v: None if v == "" else host_port(v),
                                  doc="robot.send_tip over udp: host:port of the controller's feedback socket; "
                                      "'' = robot.address"),
        "send_tip_alarm_topic": Field(str, default="tip/alarm",
                                      doc="robot.send_tip over rosbridge: ROS topic (relative to robot.namespace) "
                                          "for the alarm state (std_msgs/String ok/warn/limit/stale); '' = none"),
    },
    rules=(lambda sec: ("limit_n", f"must be >= warn_n ({sec['warn_n']:g} N), got {sec['limit_n']:g}")
           if sec["limit_n"] < sec["warn_n"] else None,
           # a state is left only below its level less the hysteresis: at >= warn_n the alarm would
           # never fall back to ok, even at 0 N, until a restart (issue 30)
           lambda sec: ("hysteresis_n", f"must be below warn_n ({sec['warn_n']:g} N), got {sec['hysteresis_n']:g}: "
                                        "an alarm it raised could never clear")
           if sec["hysteresis_n"] >= sec["warn_n"] else None),
)


@dataclass(frozen=True)
class Settings:
    """The checked `compensator:` section (defaults filled), in the units the service uses."""

    artifact: Path
    watch_period_s: float
    drill_sensor: str
    wrist_sensor: str
    roll_joint: str
    tilt_joint: str
    stale_after_ns: int
    wrist_skew_ns: int
    wrist_hold_ns: int
    moving_rad_s: float
    moving_m_s: float
    inertia: bool
    predict_motion: bool
    pose_latency_s: float | None
    pose_wait_ns: int
    warn_n: float
    limit_n: float
    max_stamp_skew_s: float
    hysteresis_n: float
    overload_force_n: float
    overload_torque_nm: float
    overload_fraction: float
    alarm_rate_hz: float
    alarm_stale_ns: int
    rezero_samples: int
    rezero_timeout_s: float
    rezero_max_n: float
    fallback_tip_offset_m: float
    queue_max: int
    realtime_priority: int
    send_tip: bool
    send_tip_topic: str
    send_tip_rate_hz: float
    robot: dict[str, Any]
    send_tip_transport: str = "rosbridge"  # resolved: udp or rosbridge
    send_tip_address: str = ""             # udp: the controller's host:port
    send_tip_alarm_topic: str = "tip/alarm"

    @classmethod
    def from_config(cls, cfg: SessionConfig) -> Settings:
        from fsd_common.config import validate

        sec = cfg.section("compensator")
        if sec is None:  # no section: every default
            sec = validate(SECTION, {}, cfg.path, "compensator")
        artifact = Path(sec["artifact"]).expanduser() if sec["artifact"] else (
            cfg.session_dir() / "calibration" / "current.fsdcal")
        robot = cfg.robot or {}
        transport = sec["send_tip_transport"]
        if transport == "auto":
            transport = "udp" if robot.get("adapter", "udp") == "udp" else "rosbridge"
        address = sec["send_tip_address"] or str(robot.get("address", ""))
        if robot.get("send_tip", False) and transport == "udp" and not address:
            from fsd_common.errors import ConfigError

            raise ConfigError(cfg.path, "compensator.send_tip_address",
                              "robot.send_tip over udp needs the controller's host:port (or robot.address)")
        return cls(
            artifact=artifact,
            watch_period_s=sec["watch_period_s"],
            drill_sensor=sec["drill_sensor"],
            wrist_sensor=sec["wrist_sensor"],
            roll_joint=sec["roll_joint"],
            tilt_joint=sec["tilt_joint"],
            stale_after_ns=int(sec["stale_after_s"] * 1e9),
            wrist_skew_ns=int(sec["wrist_skew_s"] * 1e9),
            wrist_hold_ns=int(sec["wrist_hold_s"] * 1e9),
            moving_rad_s=sec["moving_rad_s"],
            moving_m_s=sec["moving_m_s"],
            inertia=bool(sec["inertia"]),
            predict_motion=bool(sec["predict_motion"]),
            pose_latency_s=sec.get("pose_latency_s"),
            pose_wait_ns=int(sec["pose_wait_s"] * 1e9),
            warn_n=sec["warn_n"],
            max_stamp_skew_s=sec["max_stamp_skew_s"],
            limit_n=sec["limit_n"],
            hysteresis_n=sec["hysteresis_n"],
            overload_force_n=sec["overload_force_n"],
            overload_torque_nm=sec["overload_torque_nm"],
            overload_fraction=sec["overload_fraction"],
            alarm_rate_hz=sec["alarm_rate_hz"],
            alarm_stale_ns=int(sec["alarm_stale_s"] * 1e9),
            rezero_samples=sec["rezero_samples"],
            rezero_timeout_s=sec["rezero_timeout_s"],
            rezero_max_n=sec["rezero_max_n"],
            fallback_tip_offset_m=sec["fallback_tip_offset_m"],
            queue_max=sec["queue_max"],
            realtime_priority=sec["realtime_priority"],
            send_tip=bool(robot.get("send_tip", False)),
            send_tip_topic=sec["send_tip_topic"],
            send_tip_rate_hz=sec["send_tip_rate_hz"],
            robot=dict(robot),
            send_tip_transport=transport,
            send_tip_address=address,
            send_tip_alarm_topic=sec["send_tip_alarm_topic"],
        )
