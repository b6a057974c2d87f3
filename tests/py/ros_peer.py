#!/usr/bin/env python3
"""An independent ROS 2 peer for reach-ros's tests, on Eclipse Cyclone DDS
(PyPI `cyclonedds`), written from the ROS 2 DDS conventions, not from
reach-ros: topics `rt/<name>`, types `pkg::msg::dds_::Name_`, services on
`rq/<name>Request` and `rr/<name>Reply` with rmw_cyclonedds's 16-byte request
header (client GUID's last 8 bytes, sequence number) ahead of the fields.

It stands in for MoveIt Servo (subscribes to the twist input), for the
robot (publishes /tf and /tf_static) and for an operator (`ros2 service
call /reach/arm std_srvs/srv/Trigger`, `ros2 topic echo /reach/status`).

Usage: ros_peer.py [--servo-silent] [--tf-best-effort] -- REACH_ROS [ARGS...]: starts reach-ros as its child
(sent SIGTERM when this process dies), then reads one JSON command per line on stdin
and writes one JSON event per line on stdout:

  {"op": "wait_matched"}                      -> {"event": "matched"}
  {"op": "tf", "static": bool, "parent": P, "child": C,
   "t": [x, y, z], "q": [x, y, z, w], "age_s": A}   (stamp: now - A)
  {"op": "call", "service": "arm"}            -> {"event": "reply", ...}
  twist received                              -> {"event": "twist", ...}
  status received                             -> {"event": "status", ...}
  {"op": "robot", "rate_hz": R, "base": B, "ee": E, "camera": C,
   "t": [x, y, z], "q": [x, y, z, w],                (E in B at the start)
   "mount_t": [...], "mount_q": [...],               (C in E, on /tf_static)
   "timeout_s": T}                            -> {"event": "robot_started"}
  {"op": "robot_stop"}                        -> {"event": "robot_stopped", ...}
      (twists taken, transforms published, twists in an unknown frame, and
      each twist's CLOCK_REALTIME at arrival minus its header stamp, ns)
  {"op": "servo", "answer": bool}             -> {"event": "servo_set"}
  request to /servo_node/switch_command_type or /servo_node/pause_servo
      -> {"event": "servo_call", "service": S, "command_type"|"data": V,
          "answered": bool}

The peer also serves MoveIt Servo's `~/switch_command_type`
(`moveit_msgs/srv/ServoCommandType`) and `~/pause_servo`
(`std_srvs/srv/SetBool`) as `servo_node`: it answers success while
`answer` is true (the default) and ignores requests while it is false, and
keeps Servo's state (the command type, paused or not); `--servo-silent`
starts it ignoring requests; `--tf-best-effort` makes its /tf writer
BEST_EFFORT (RELIABLE otherwise). A `robot` started
with `"servo_strict": true` applies twists only as a stock Servo does: when
TWIST is the command type and Servo is not paused; others are counted in
`robot_stopped` as `refused`.

`robot` makes this peer the arm as MoveIt Servo drives it: every 1/R s of
the wall clock it applies the newest twist (the velocity of E's origin and
E's angular velocity, both expressed in the twist's header frame, E or B,
as Servo reads `~/delta_twist_cmds`) for that period, holds still when the
newest twist is older than T (Servo's `incoming_command_timeout`), and
publishes E in B on /tf stamped now; twists are no longer echoed as events.
"""

import ctypes
import json
import math
import os
import select
import signal
import subprocess
import sys
import time
from dataclasses import dataclass

from cyclonedds.core import Policy, Qos
from cyclonedds.domain import DomainParticipant
from cyclonedds.idl import IdlStruct
from cyclonedds.idl import types
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration


@dataclass
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: types.int32
    nanosec: types.uint32


@dataclass
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time
    frame_id: str


@dataclass
class Vector3(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3_"):
    x: types.float64
    y: types.float64
    z: types.float64


@dataclass
class Quaternion(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    x: types.float64
    y: types.float64
    z: types.float64
    w: types.float64


@dataclass
class Twist(IdlStruct, typename="geometry_msgs::msg::dds_::Twist_"):
    linear: Vector3
    angular: Vector3


@dataclass
class TwistStamped(IdlStruct, typename="geometry_msgs::msg::dds_::TwistStamped_"):
    header: Header
    twist: Twist


@dataclass
class Transform(IdlStruct, typename="geometry_msgs::msg::dds_::Transform_"):
    translation: Vector3
    rotation: Quaternion


@dataclass
class TransformStamped(IdlStruct, typename="geometry_msgs::msg::dds_::TransformStamped_"):
    header: Header
    child_frame_id: str
    transform: Transform


@dataclass
class TFMessage(IdlStruct, typename="tf2_msgs::msg::dds_::TFMessage_"):
    transforms: types.sequence[TransformStamped]


@dataclass
class KeyValue(IdlStruct, typename="diagnostic_msgs::msg::dds_::KeyValue_"):
    key: str
    value: str


@dataclass
class DiagnosticStatus(IdlStruct, typename="diagnostic_msgs::msg::dds_::DiagnosticStatus_"):
    level: types.uint8
    name: str
    message: str
    hardware_id: str
    values: types.sequence[KeyValue]


# rmw_cyclonedds puts its request header (the client's GUID, last 8 bytes,
# and a sequence number) in front of the service's fields.
@dataclass
class TriggerRequest(IdlStruct, typename="std_srvs::srv::dds_::Trigger_Request_"):
    client_guid: types.array[types.uint8, 8]
    seq: types.int64
    structure_needs_at_least_one_member: types.uint8


@dataclass
class TriggerResponse(IdlStruct, typename="std_srvs::srv::dds_::Trigger_Response_"):
    client_guid: types.array[types.uint8, 8]
    seq: types.int64
    success: bool
    message: str


@dataclass
class ServoCommandTypeRequest(IdlStruct, typename="moveit_msgs::srv::dds_::ServoCommandType_Request_"):
    client_guid: types.array[types.uint8, 8]
    seq: types.int64
    command_type: types.int8


@dataclass
class ServoCommandTypeResponse(IdlStruct, typename="moveit_msgs::srv::dds_::ServoCommandType_Response_"):
    client_guid: types.array[types.uint8, 8]
    seq: types.int64
    success: bool


@dataclass
class SetBoolRequest(IdlStruct, typename="std_srvs::srv::dds_::SetBool_Request_"):
    client_guid: types.array[types.uint8, 8]
    seq: types.int64
    data: bool


@dataclass
class SetBoolResponse(IdlStruct, typename="std_srvs::srv::dds_::SetBool_Response_"):
    client_guid: types.array[types.uint8, 8]
    seq: types.int64
    success: bool
    message: str


# MoveIt Servo's ServoCommandType constants.
JOINT_JOG, TWIST, POSE = 0, 1, 2


class Servo:
    """What MoveIt Servo's two services set, as this peer serves them."""

    def __init__(self):
        self.answer = True
        self.command_type = JOINT_JOG
        self.paused = False

    def accepts_twists(self):
        return self.command_type == TWIST and not self.paused


def q_mul(a, b):
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return [aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz]


def q_rotate(q, v):
    x, y, z, w = q
    r = q_mul(q_mul(q, [v[0], v[1], v[2], 0.0]), [-x, -y, -z, w])
    return r[:3]


def q_exp(w, dt):
    """The rotation by the angular velocity `w` for `dt`."""
    a = [c * dt for c in w]
    angle = math.sqrt(sum(c * c for c in a))
    if angle < 1e-12:
        return [0.5 * a[0], 0.5 * a[1], 0.5 * a[2], 1.0]
    s = math.sin(0.5 * angle) / angle
    return [a[0] * s, a[1] * s, a[2] * s, math.cos(0.5 * angle)]


def q_normalise(q):
    n = math.sqrt(sum(c * c for c in q))
    return [c / n for c in q]


class Robot:
    """The arm under MoveIt Servo, integrated on the wall clock."""

    def __init__(self, cmd, servo):
        self.servo = servo if cmd.get("servo_strict") else None
        self.refused = 0
        self.period = 1.0 / cmd["rate_hz"]
        self.base, self.ee = cmd["base"], cmd["ee"]
        self.t, self.q = list(cmd["t"]), q_normalise(list(cmd["q"]))
        self.timeout = cmd.get("timeout_s", 0.1)
        self.twist = None          # (frame, linear, angular, received)
        self.next = time.monotonic()
        self.last = None
        self.twists = 0
        self.published = 0
        self.unknown_frames = 0
        self.latencies = []        # CLOCK_REALTIME at arrival - header stamp, ns

    def take(self, s):
        if self.servo is not None and not self.servo.accepts_twists():
            self.refused += 1
            return
        self.twists += 1
        st = s.header.stamp
        self.latencies.append(time.time_ns() - (st.sec * 1_000_000_000 + st.nanosec))
        t = s.twist
        self.twist = (s.header.frame_id, [t.linear.x, t.linear.y, t.linear.z],
                      [t.angular.x, t.angular.y, t.angular.z], time.monotonic())

    def tick(self, now):
        """Moves over the time since the last tick; True when it is time to publish."""
        if now < self.next:
            return False
        dt = 0.0 if self.last is None else now - self.last
        self.last = now
        self.next += self.period
        if self.next < now:
            self.next = now + self.period
        if self.twist is not None and now - self.twist[3] <= self.timeout and dt > 0.0:
            frame, v, w, _ = self.twist
            if frame == self.ee:
                self.t = [p + d * dt for p, d in zip(self.t, q_rotate(self.q, v))]
                self.q = q_normalise(q_mul(self.q, q_exp(w, dt)))
            elif frame == self.base:
                self.t = [p + d * dt for p, d in zip(self.t, v)]
                self.q = q_normalise(q_mul(q_exp(w, dt), self.q))
            else:
                self.unknown_frames += 1
        return True


def emit(doc):
    sys.stdout.write(json.dumps(doc) + "\n")
    sys.stdout.flush()


def reliable(depth, transient_local=False):
    return Qos(
        Policy.Reliability.Reliable(duration(seconds=1)),
        Policy.Durability.TransientLocal if transient_local else Policy.Durability.Volatile,
        Policy.History.KeepLast(depth),
    )


def start_reach_ros(argv):
    libc = ctypes.CDLL("libc.so.6", use_errno=True)
    PR_SET_PDEATHSIG = 1

    def die_with_parent():
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)

    return subprocess.Popen(argv, preexec_fn=die_with_parent, stdin=subprocess.DEVNULL)


def main():
    split = sys.argv.index("--")
    argv = sys.argv[split + 1:]
    dp = DomainParticipant(0)
    twist_reader = DataReader(dp, Topic(dp, "rt/servo_node/delta_twist_cmds", TwistStamped), qos=reliable(100))
    status_reader = DataReader(dp, Topic(dp, "rt/reach/status", DiagnosticStatus), qos=reliable(10))
    if "--tf-best-effort" in sys.argv[1:sys.argv.index("--")]:
        # A robot whose /tf publisher is BEST_EFFORT (as some drivers'
        # are): only a BEST_EFFORT subscription matches it.
        tf_qos = Qos(Policy.Reliability.BestEffort, Policy.Durability.Volatile, Policy.History.KeepLast(100))
    else:
        tf_qos = reliable(100)
    tf_writer = DataWriter(dp, Topic(dp, "rt/tf", TFMessage), qos=tf_qos)
    tf_static_writer = DataWriter(dp, Topic(dp, "rt/tf_static", TFMessage), qos=reliable(1, transient_local=True))
    services = {}
    for name in ("arm", "disarm", "teach"):
        rq = DataWriter(dp, Topic(dp, f"rq/reach/{name}Request", TriggerRequest), qos=reliable(10))
        rr = DataReader(dp, Topic(dp, f"rr/reach/{name}Reply", TriggerResponse), qos=reliable(10))
        services[name] = (rq, rr)
    servo = Servo()
    servo.answer = "--servo-silent" not in sys.argv[1:split]
    servo_rq = {
        "switch_command_type": (
            DataReader(dp, Topic(dp, "rq/servo_node/switch_command_typeRequest", ServoCommandTypeRequest),
                       qos=reliable(10)),
            DataWriter(dp, Topic(dp, "rr/servo_node/switch_command_typeReply", ServoCommandTypeResponse),
                       qos=reliable(10)),
        ),
        "pause_servo": (
            DataReader(dp, Topic(dp, "rq/servo_node/pause_servoRequest", SetBoolRequest), qos=reliable(10)),
            DataWriter(dp, Topic(dp, "rr/servo_node/pause_servoReply", SetBoolResponse), qos=reliable(10)),
        ),
    }
    guid = list(os.urandom(8))
    seq = 0
    robot = None
    child = start_reach_ros(argv)
    emit({"event": "spawned", "pid": child.pid})

    def drain():
        for s in twist_reader.take(N=100):
            if robot is not None:
                robot.take(s)
                continue
            h, t = s.header, s.twist
            emit({
                "event": "twist",
                "stamp": [h.stamp.sec, h.stamp.nanosec],
                "frame_id": h.frame_id,
                "linear": [t.linear.x, t.linear.y, t.linear.z],
                "angular": [t.angular.x, t.angular.y, t.angular.z],
            })
        reader, writer = servo_rq["switch_command_type"]
        for r in reader.take(N=10):
            emit({"event": "servo_call", "service": "switch_command_type",
                  "command_type": r.command_type, "answered": servo.answer})
            if servo.answer:
                servo.command_type = r.command_type
                writer.write(ServoCommandTypeResponse(client_guid=r.client_guid, seq=r.seq, success=True))
        reader, writer = servo_rq["pause_servo"]
        for r in reader.take(N=10):
            emit({"event": "servo_call", "service": "pause_servo", "data": r.data,
                  "answered": servo.answer})
            if servo.answer:
                servo.paused = r.data
                writer.write(SetBoolResponse(client_guid=r.client_guid, seq=r.seq, success=True,
                                             message="Servo paused" if r.data else "Servo unpaused"))
        for s in status_reader.take(N=100):
            emit({
                "event": "status",
                "level": s.level,
                "name": s.name,
                "message": s.message,
                "hardware_id": s.hardware_id,
                "values": {kv.key: kv.value for kv in s.values},
            })

    def wait(cond, what):
        give_up = time.monotonic() + 60  # a hang guard only
        while not cond():
            drain()
            if child.poll() is not None:
                emit({"event": "error", "what": f"reach-ros exited ({child.returncode}) while waiting for {what}"})
                sys.exit(1)
            if time.monotonic() > give_up:
                emit({"event": "error", "what": f"hang guard: {what}"})
                sys.exit(1)
            time.sleep(0.002)

    def tf_message(cmd):
        stamp_ns = time.time_ns() - int(cmd.get("age_s", 0.0) * 1e9)
        stamp = Time(sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)
        t, q = cmd["t"], cmd["q"]
        return TFMessage(transforms=[TransformStamped(
            header=Header(stamp=stamp, frame_id=cmd["parent"]),
            child_frame_id=cmd["child"],
            transform=Transform(
                translation=Vector3(x=t[0], y=t[1], z=t[2]),
                rotation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]),
            ),
        )]), stamp_ns

    buffered = b""
    while True:
        timeout = 0.002
        if robot is not None:
            timeout = max(0.0, min(timeout, robot.next - time.monotonic()))
        ready, _, _ = select.select([sys.stdin.buffer], [], [], timeout)
        drain()
        if robot is not None and robot.tick(time.monotonic()):
            m, _ = tf_message({"parent": robot.base, "child": robot.ee, "t": robot.t, "q": robot.q})
            tf_writer.write(m)
            robot.published += 1
        if child.poll() is not None:
            emit({"event": "exited", "code": child.returncode})
            return
        if not ready:
            continue
        chunk = os.read(sys.stdin.fileno(), 65536)
        if not chunk:
            child.terminate()
            child.wait()
            return
        buffered += chunk
        while b"\n" in buffered:
            line, buffered = buffered.split(b"\n", 1)
            cmd = json.loads(line)
            op = cmd["op"]
            if op == "wait_matched":
                wait(lambda: twist_reader.get_subscription_matched_status().current_count > 0
                     and status_reader.get_subscription_matched_status().current_count > 0
                     and tf_writer.get_publication_matched_status().current_count > 0
                     and tf_static_writer.get_publication_matched_status().current_count > 0
                     and all(rq.get_publication_matched_status().current_count > 0
                             and rr.get_subscription_matched_status().current_count > 0
                             for rq, rr in services.values()),
                     "reach-ros's endpoints")
                emit({"event": "matched"})
            elif op == "tf":
                m, stamp_ns = tf_message(cmd)
                (tf_static_writer if cmd.get("static") else tf_writer).write(m)
                emit({"event": "tf_sent", "stamp_ns": stamp_ns, "child": cmd["child"]})
            elif op == "call":
                # Discovery is not symmetric: this peer can see reach-ros's
                # endpoints before reach-ros sees this peer's, and a request
                # or reply sent in between is lost (VOLATILE), as for any
                # ROS 2 client. So the peer does what a ROS client with a
                # timeout does: it sends the request again, under a new
                # sequence number, until one is answered.
                rq, rr = services[cmd["service"]]
                sent = set()
                answer = []
                next_send = 0.0

                def answered():
                    nonlocal seq, next_send
                    now = time.monotonic()
                    if now >= next_send:
                        seq += 1
                        sent.add(seq)
                        rq.write(TriggerRequest(client_guid=guid, seq=seq,
                                                structure_needs_at_least_one_member=0))
                        next_send = now + 1.0
                    for r in rr.take(N=10):
                        if list(r.client_guid) == guid and r.seq in sent:
                            answer.append(r)
                    return bool(answer)

                wait(answered, f"the answer to {cmd['service']}")
                emit({"event": "reply", "service": cmd["service"], "attempts": len(sent),
                      "success": answer[0].success, "message": answer[0].message})
            elif op == "robot":
                mount = {"parent": cmd["ee"], "child": cmd["camera"],
                         "t": cmd["mount_t"], "q": cmd["mount_q"]}
                tf_static_writer.write(tf_message(mount)[0])
                robot = Robot(cmd, servo)
                emit({"event": "robot_started"})
            elif op == "robot_stop":
                r, robot = robot, None
                emit({"event": "robot_stopped", "twists": r.twists if r else 0,
                      "published": r.published if r else 0,
                      "unknown_frames": r.unknown_frames if r else 0,
                      "refused": r.refused if r else 0,
                      "latencies_ns": r.latencies if r else []})
            elif op == "servo":
                servo.answer = bool(cmd["answer"])
                emit({"event": "servo_set"})
            else:
                emit({"event": "error", "what": f"unknown op {op}"})


if __name__ == "__main__":
    main()
