#!/usr/bin/env python3
"""An independent rmw_zenoh peer for reach-ros's tests (`node.middleware =
"zenoh"`), on Eclipse Zenoh's Python binding (PyPI `eclipse-zenoh`) with
`rosbags` for the CDR and the REP 2016 type hashes and `xxhash` for the
GIDs, written from rmw_zenoh's design (ros2/rmw_zenoh `docs/design.md`),
not from reach-ros:

- data keys `<domain>/<name>/<pkg>::msg::dds_::<Name>_/RIHS01_<hash>`;
- liveliness tokens `@ros2_lv/<domain>/<zid>/<node>/<entity>/<kind>/...`,
  read from the graph and checked field by field;
- a 33-byte attachment on every sample, query and reply (zenoh-ext's
  serialisation of int64 sequence, int64 source time, 16-byte GID), the
  GID being XXH3-128 of the writer's token;
- /tf_static published through zenoh-ext's AdvancedPublisher with a cache,
  as rmw_zenoh publishes TRANSIENT_LOCAL, so a subscriber that joins later
  must fetch the history itself;
- services as complete queryables, requests as queries.

It also runs the Zenoh router (rmw_zenohd's part) in its own session on
tcp/127.0.0.1:7447, and stands in for MoveIt Servo (twist input and its two
services), the robot (TF) and an operator (the Trigger services, the
status), speaking the same JSON lines as ros_peer.py:

Usage: ros_zenoh_peer.py [--servo-silent] [--static P C X Y Z QX QY QZ QW]
       -- REACH_ROS [ARGS...]
  --static publishes one static transform before reach-ros starts.

  {"op": "wait_matched"}          -> {"event": "matched", "tokens": [...]}
  {"op": "tf", "static": bool, "parent": P, "child": C,
   "t": [x, y, z], "q": [x, y, z, w], "age_s": A}  -> {"event": "tf_sent", ...}
  {"op": "call", "service": "arm"}  -> {"event": "reply", ...}
  twist received                    -> {"event": "twist", ...}
  status received                   -> {"event": "status", ...}
  {"op": "robot", ...}, {"op": "robot_stop"}, {"op": "servo", "answer": b}
                                    as ros_peer.py
  {"op": "tf_raw", "hex": H}        H's bytes on /tf -> {"event": "tf_raw_sent"}
  {"op": "call_raw", "service": S, "attachment": b, "payload": b}
      a query on S's key, with or without either
                                    -> {"event": "raw_reply", "ok": N, "errors": [...]}
  a request to Servo's services     -> {"event": "servo_call", ...}
  a sample or reply whose attachment or key is not rmw_zenoh's
                                    -> {"event": "error", "what": ...}
"""

import json
import os
import queue
import select
import sys
import time

import xxhash
import zenoh
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from zenoh.ext import CacheConfig, Int64, declare_advanced_publisher, z_deserialize, z_serialize

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from ros_peer import Robot, Servo, emit, start_reach_ros  # noqa: E402

DOMAIN = 0
ROUTER = "tcp/127.0.0.1:7447"
TS = get_typestore(Stores.ROS2_JAZZY)


def _rename(x, a, b):
    if isinstance(x, str):
        return x.replace(a, b)
    if isinstance(x, (tuple, list)):
        return type(x)(_rename(i, a, b) for i in x)
    return x


def register_service(pkg, name, request, response):
    """A service type as rosidl describes it (REP 2016): request, response
    and event messages. rosbags' parser files `srv` types under `msg`, so
    they are parsed there and renamed; rosidl reads ServiceEventInfo's
    `char[16]` as uint8 (ROS 2's `char` is an alias of uint8), rosbags as
    char, which would change the event's hash."""
    m, s = f"{pkg}/msg/{name}", f"{pkg}/srv/{name}"
    defs = {}
    defs.update(get_types_from_msg(request or "uint8 structure_needs_at_least_one_member\n", m + "_Request"))
    defs.update(get_types_from_msg(response, m + "_Response"))
    defs.update(get_types_from_msg(
        f"service_msgs/msg/ServiceEventInfo info\n{m}_Request[<=1] request\n{m}_Response[<=1] response\n",
        m + "_Event"))
    defs.update(get_types_from_msg(
        f"{m}_Request request_message\n{m}_Response response_message\n{m}_Event event_message\n", m))
    TS.register({_rename(k, m, s): _rename(v, m, s) for k, v in defs.items()})


TS.fielddefs["service_msgs/msg/ServiceEventInfo"] = _rename(
    TS.fielddefs["service_msgs/msg/ServiceEventInfo"], "char", "uint8")
register_service("std_srvs", "Trigger", "", "bool success\nstring message\n")
register_service("std_srvs", "SetBool", "bool data\n", "bool success\nstring message\n")
register_service("moveit_msgs", "ServoCommandType",
                 "int8 JOINT_JOG = 0\nint8 TWIST = 1\nint8 POSE = 2\nint8 command_type\n", "bool success\n")


def dds_name(ros_type):
    pkg, kind, name = ros_type.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def key(name, ros_type):
    return f"{DOMAIN}/{name.strip('/')}/{dds_name(ros_type)}/{TS.hash_rihs01(ros_type)}"


def mangle(s):
    return s.replace("/", "%") if s else "%"


def gid(token):
    return xxhash.xxh3_128_intdigest(token.encode()).to_bytes(16, "little")


def attachment(seq, g):
    return z_serialize((Int64(seq), Int64(time.time_ns()), g))


def read_attachment(a):
    """(seq, source time, gid) of an rmw_zenoh attachment, or an error string."""
    if a is None:
        return "no attachment"
    raw = a.to_bytes()
    if len(raw) != 33:
        return f"an attachment of {len(raw)} bytes"
    seq, stamp, g = z_deserialize(tuple[Int64, Int64, bytes], a)
    return int(seq), int(stamp), bytes(g)


def msg(ros_type, **fields):
    return TS.types[ros_type](**fields)


def time_msg(ns):
    return msg("builtin_interfaces/msg/Time", sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def session(mode, listen, connect):
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("listen/endpoints", json.dumps(listen))
    c.insert_json5("connect/endpoints", json.dumps(connect))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("timestamping/enabled", "true")
    return zenoh.open(c)


class Node:
    """This peer's own ROS node on the graph, announced as rmw_zenoh does."""

    def __init__(self, z, name):
        self.z, self.name, self.next_id, self.tokens = z, name, 0, []
        self.prefix = f"@ros2_lv/{DOMAIN}/{z.zid()}/0"
        self.tokens.append(z.liveliness().declare_token(f"{self.prefix}/0/NN/%/%/{name}"))

    def endpoint(self, kind, name, ros_type, qos):
        self.next_id += 1
        token = (f"{self.prefix}/{self.next_id}/{kind}/%/%/{self.name}/{mangle(name)}/"
                 f"{dds_name(ros_type)}/{TS.hash_rihs01(ros_type)}/{qos}")
        self.tokens.append(self.z.liveliness().declare_token(token))
        return gid(token)


def expected_tokens(config_node="reach"):
    """reach-ros's endpoints as this peer expects to find them on the graph:
    (kind, topic, type, qos string) after `.../<node>/`."""
    return [
        ("MP", "/servo_node/delta_twist_cmds", "geometry_msgs/msg/TwistStamped", "::,10:,:,:,,"),
        ("MP", "/reach/status", "diagnostic_msgs/msg/DiagnosticStatus", "::,1:,:,:,,"),
        ("MS", "/tf", "tf2_msgs/msg/TFMessage", "::,100:,:,:,,"),
        ("MS", "/tf_static", "tf2_msgs/msg/TFMessage", ":1:,100:,:,:,,"),
        ("SS", "/reach/arm", "std_srvs/srv/Trigger", "::,10:,:,:,,"),
        ("SS", "/reach/disarm", "std_srvs/srv/Trigger", "::,10:,:,:,,"),
        ("SS", "/reach/teach", "std_srvs/srv/Trigger", "::,10:,:,:,,"),
    ]


def main():
    split = sys.argv.index("--")
    own = sys.argv[1:split]
    argv = sys.argv[split + 1:]
    router = session("router", [ROUTER], [])
    z = session("peer", ["tcp/127.0.0.1:0"], [ROUTER])
    node = Node(z, "servo_node")
    inbox = queue.Queue()

    # The graph: every token of the domain, those live now and those to come.
    graph = {}

    def on_token(s):
        k = str(s.key_expr)
        if s.kind == zenoh.SampleKind.PUT:
            graph[k] = True
        else:
            graph.pop(k, None)

    graph_sub = z.liveliness().declare_subscriber(f"@ros2_lv/{DOMAIN}/**", on_token, history=True)

    twist_type, status_type = "geometry_msgs/msg/TwistStamped", "diagnostic_msgs/msg/DiagnosticStatus"
    tf_type = "tf2_msgs/msg/TFMessage"
    node.endpoint("MS", "/servo_node/delta_twist_cmds", twist_type, "::,10:,:,:,,")
    node.endpoint("MS", "/reach/status", status_type, "::,10:,:,:,,")
    subs = [
        z.declare_subscriber(key("/servo_node/delta_twist_cmds", twist_type),
                             lambda s: inbox.put(("twist", s))),
        z.declare_subscriber(key("/reach/status", status_type), lambda s: inbox.put(("status", s))),
    ]
    tf_gid = node.endpoint("MP", "/tf", tf_type, "::,100:,:,:,,")
    tf_pub = z.declare_publisher(key("/tf", tf_type), congestion_control=zenoh.CongestionControl.DROP)
    static_gid = node.endpoint("MP", "/tf_static", tf_type, ":1:,1:,:,:,,")
    static_pub = declare_advanced_publisher(
        z, key("/tf_static", tf_type), cache=CacheConfig(max_samples=1), publisher_detection=True)
    seqs = {"tf": 0, "tf_static": 0, "call": 0}
    servo = Servo()
    servo.answer = "--servo-silent" not in own
    servo_types = {"switch_command_type": "moveit_msgs/srv/ServoCommandType",
                   "pause_servo": "std_srvs/srv/SetBool"}
    queryables = []
    for leaf, ros_type in servo_types.items():
        node.endpoint("SS", f"/servo_node/{leaf}", ros_type, "::,10:,:,:,,")
        queryables.append(z.declare_queryable(
            key(f"/servo_node/{leaf}", ros_type), lambda q, leaf=leaf: inbox.put(("servo", (leaf, q))),
            complete=True))
    call_gids = {name: node.endpoint("SC", f"/reach/{name}", "std_srvs/srv/Trigger", "::,10:,:,:,,")
                 for name in ("arm", "disarm", "teach")}
    robot = None

    def tf_message(cmd):
        stamp_ns = time.time_ns() - int(cmd.get("age_s", 0.0) * 1e9)
        t, q = cmd["t"], cmd["q"]
        m = msg(tf_type, transforms=[msg(
            "geometry_msgs/msg/TransformStamped",
            header=msg("std_msgs/msg/Header", stamp=time_msg(stamp_ns), frame_id=cmd["parent"]),
            child_frame_id=cmd["child"],
            transform=msg("geometry_msgs/msg/Transform",
                          translation=msg("geometry_msgs/msg/Vector3", x=t[0], y=t[1], z=t[2]),
                          rotation=msg("geometry_msgs/msg/Quaternion", x=q[0], y=q[1], z=q[2], w=q[3])),
        )])
        return bytes(TS.serialize_cdr(m, tf_type)), stamp_ns

    def publish_tf(cmd, is_static):
        payload, stamp_ns = tf_message(cmd)
        name = "tf_static" if is_static else "tf"
        seqs[name] += 1
        pub, g = (static_pub, static_gid) if is_static else (tf_pub, tf_gid)
        pub.put(payload, attachment=attachment(seqs[name], g))
        return stamp_ns

    if "--static" in own:
        i = own.index("--static")
        p, c, *nums = own[i + 1:i + 10]
        nums = [float(x) for x in nums]
        publish_tf({"parent": p, "child": c, "t": nums[:3], "q": nums[3:]}, True)

    child = start_reach_ros(argv)
    emit({"event": "spawned", "pid": child.pid})

    def writer_gid(kind, name):
        """The GID of reach-ros's endpoint on `name`, from its token."""
        for t in list(graph):
            parts = t.split("/")
            if len(parts) > 10 and parts[5] == kind and parts[8] == "reach" and parts[9] == mangle(name):
                return gid(t)
        return None

    def check_attachment(a, kind, name):
        r = read_attachment(a)
        if isinstance(r, str):
            emit({"event": "error", "what": f"{name}: {r}"})
            return None
        seq, stamp, g = r
        if g != writer_gid(kind, name):
            emit({"event": "error", "what": f"{name}: GID {g.hex()} is not XXH3-128 of reach-ros's token"})
        return seq, stamp

    last_seq = {}

    def drain():
        while True:
            try:
                what, item = inbox.get_nowait()
            except queue.Empty:
                return
            if what == "twist":
                a = check_attachment(item.attachment, "MP", "/servo_node/delta_twist_cmds")
                m = TS.deserialize_cdr(item.payload.to_bytes(), twist_type)
                if a is not None:
                    if a[0] != last_seq.get("twist", 0) + 1:
                        emit({"event": "error", "what": f"twist sequence {a[0]} after {last_seq.get('twist')}"})
                    last_seq["twist"] = a[0]
                if robot is not None:
                    robot.take(m)
                    continue
                h, t = m.header, m.twist
                emit({"event": "twist", "seq": a[0] if a else None,
                      "stamp": [h.stamp.sec, h.stamp.nanosec], "frame_id": h.frame_id,
                      "linear": [t.linear.x, t.linear.y, t.linear.z],
                      "angular": [t.angular.x, t.angular.y, t.angular.z]})
            elif what == "status":
                check_attachment(item.attachment, "MP", "/reach/status")
                s = TS.deserialize_cdr(item.payload.to_bytes(), status_type)
                emit({"event": "status", "level": int.from_bytes(bytes(s.level), "little")
                      if isinstance(s.level, (bytes, bytearray)) else int(s.level),
                      "name": s.name, "message": s.message, "hardware_id": s.hardware_id,
                      "values": {kv.key: kv.value for kv in s.values}})
            elif what == "servo":
                leaf, q = item
                ros_type = servo_types[leaf]
                r = read_attachment(q.attachment)
                if isinstance(r, str):
                    emit({"event": "error", "what": f"{leaf} request: {r}"})
                    continue
                seq, _, g = r
                req = TS.deserialize_cdr(q.payload.to_bytes(), ros_type + "_Request")
                field = "command_type" if leaf == "switch_command_type" else "data"
                value = getattr(req, field)
                emit({"event": "servo_call", "service": leaf, field: value if field == "data" else int(value),
                      "answered": servo.answer,
                      "client_gid_ok": g == writer_gid("SC", f"/servo_node/{leaf}")})
                if not servo.answer:
                    continue
                if leaf == "switch_command_type":
                    servo.command_type = int(value)
                    resp = msg(ros_type + "_Response", success=True)
                else:
                    servo.paused = bool(value)
                    resp = msg(ros_type + "_Response", success=True,
                               message="Servo paused" if value else "Servo unpaused")
                q.reply(q.key_expr, bytes(TS.serialize_cdr(resp, ros_type + "_Response")),
                        attachment=attachment(seq, g))

    def wait(cond, what):
        give_up = time.monotonic() + 60  # a hang guard only
        while not cond():
            drain()
            if child.poll() is not None:
                emit({"event": "error", "what": f"reach-ros exited ({child.returncode}) while waiting for {what}"})
                sys.exit(1)
            if time.monotonic() > give_up:
                emit({"event": "error", "what": f"hang guard: {what}; graph: {sorted(graph)}"})
                sys.exit(1)
            time.sleep(0.002)

    def reach_tokens():
        """reach-ros's tokens, each as the tuple after its node name."""
        out = {}
        for t in list(graph):
            parts = t.split("/")
            if len(parts) >= 9 and parts[8] == "reach":
                out[t] = parts
        return out

    def matched():
        found = reach_tokens()
        kinds = {(p[5], p[9].replace("%", "/"), p[10], p[11], p[12]) for p in found.values() if len(p) == 13}
        want = {(k, n, dds_name(ty), TS.hash_rihs01(ty), q) for k, n, ty, q in expected_tokens()}
        return want <= kinds and any(p[5] == "NN" and len(p) == 9 for p in found.values())

    buffered = b""
    while True:
        timeout = 0.002
        if robot is not None:
            timeout = max(0.0, min(timeout, robot.next - time.monotonic()))
        ready, _, _ = select.select([sys.stdin.buffer], [], [], timeout)
        drain()
        if robot is not None and robot.tick(time.monotonic()):
            publish_tf({"parent": robot.base, "child": robot.ee, "t": robot.t, "q": robot.q}, False)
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
                wait(matched, "reach-ros's liveliness tokens")
                emit({"event": "matched", "tokens": sorted(reach_tokens())})
            elif op == "tf":
                stamp_ns = publish_tf(cmd, bool(cmd.get("static")))
                emit({"event": "tf_sent", "stamp_ns": stamp_ns, "child": cmd["child"]})
            elif op == "call":
                name = cmd["service"]
                seqs["call"] += 1
                seq = seqs["call"]
                g = call_gids[name]
                request = bytes(TS.serialize_cdr(
                    msg("std_srvs/srv/Trigger_Request", structure_needs_at_least_one_member=0),
                    "std_srvs/srv/Trigger_Request"))
                replies = z.get(key(f"/reach/{name}", "std_srvs/srv/Trigger"), payload=request,
                                attachment=attachment(seq, g), target=zenoh.QueryTarget.ALL_COMPLETE,
                                consolidation=zenoh.ConsolidationMode.NONE, timeout=30.0)
                answer = None
                for reply in replies:
                    if reply.ok is None:
                        emit({"event": "error", "what": f"{name}: an error reply"})
                        continue
                    r = read_attachment(reply.ok.attachment)
                    if isinstance(r, str) or r[0] != seq or r[2] != g:
                        emit({"event": "error", "what": f"{name}: the reply's attachment {r} is not the request's"})
                        continue
                    answer = TS.deserialize_cdr(reply.ok.payload.to_bytes(), "std_srvs/srv/Trigger_Response")
                if answer is None:
                    emit({"event": "error", "what": f"{name}: no answer"})
                    continue
                emit({"event": "reply", "service": name, "attempts": 1,
                      "success": bool(answer.success), "message": answer.message})
            elif op == "tf_raw":
                # Bytes that are not a TFMessage, on /tf's key, with an
                # attachment as rmw_zenoh sends it.
                seqs["tf"] += 1
                tf_pub.put(bytes.fromhex(cmd["hex"]), attachment=attachment(seqs["tf"], tf_gid))
                emit({"event": "tf_raw_sent"})
            elif op == "call_raw":
                # A query on the service's key that is no ROS call: without
                # the attachment, or without the request.
                kw = {"target": zenoh.QueryTarget.ALL_COMPLETE, "timeout": 30.0}
                if cmd.get("attachment", False):
                    seqs["call"] += 1
                    kw["attachment"] = attachment(seqs["call"], call_gids[cmd["service"]])
                if cmd.get("payload", False):
                    kw["payload"] = bytes(TS.serialize_cdr(
                        msg("std_srvs/srv/Trigger_Request", structure_needs_at_least_one_member=0),
                        "std_srvs/srv/Trigger_Request"))
                oks, errors = 0, []
                for reply in z.get(key(f"/reach/{cmd['service']}", "std_srvs/srv/Trigger"), **kw):
                    if reply.ok is not None:
                        oks += 1
                    else:
                        errors.append(reply.err.payload.to_string())
                emit({"event": "raw_reply", "ok": oks, "errors": errors})
            elif op == "robot":
                mount = {"parent": cmd["ee"], "child": cmd["camera"], "t": cmd["mount_t"], "q": cmd["mount_q"]}
                publish_tf(mount, True)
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
    del graph_sub, subs, queryables, router


if __name__ == "__main__":
    main()
