#!/usr/bin/env python3
"""The rmw_zenoh side of `reach-bench ros` (PyPI `eclipse-zenoh`, with
rosbags and xxhash), written from rmw_zenoh's design, not from reach-ros;
keys, type hashes, tokens and attachments are the test peer's
(`tests/py/ros_zenoh_peer.py`).

Roles (one per process; run inside the bench's private network namespace):

  router                            the Zenoh router (rmw_zenohd's part) on
      tcp/127.0.0.1:7447; prints "matched" once it listens; runs until killed.
  sub --seconds S --out FILE [--writer NODE]
      reads TwistStamped on /servo_node/delta_twist_cmds; prints "matched"
      once the writer's liveliness token (node NODE, default reach) is on
      the graph; for each sample records CLOCK_REALTIME at arrival minus its
      header stamp (ns); stops S s after the first sample (or 2 s after the
      last) and writes {"latencies_ns": [...], "frame_ids": {...}} to FILE.
  floor-pub --rate R --seconds S    publishes TwistStamped stamped now at R Hz
      for S s once the sub's token is on the graph: Zenoh to Zenoh, the floor.
  tf --rate R --seconds S           publishes tool0 -> camera_optical_frame on
      /tf_static (TRANSIENT_LOCAL: zenoh-ext's cached publisher) and
      base_link -> tool0 on /tf at R Hz stamped now, moving slowly; prints
      "matched" once reach-ros's /tf subscription is on the graph.
"""

import argparse
import json
import math
import os
import sys
import time

import zenoh
from zenoh.ext import CacheConfig, declare_advanced_publisher

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "tests", "py"))
from ros_zenoh_peer import (  # noqa: E402
    DOMAIN, ROUTER, TS, Node, attachment, key, mangle, msg, session, time_msg,
)

TWIST = "geometry_msgs/msg/TwistStamped"
TF = "tf2_msgs/msg/TFMessage"
TWIST_TOPIC = "/servo_node/delta_twist_cmds"


def say(line):
    sys.stdout.write(line + "\n")
    sys.stdout.flush()


def peer():
    return session("peer", ["tcp/127.0.0.1:0"], [ROUTER])


def wait_token(z, kind, node_name, topic):
    """Until an endpoint of `kind` on `topic`, of node `node_name`, is on the graph."""
    found = []
    part = f"/{kind}/%/%/{node_name}/{mangle(topic)}/"

    def on_token(s):
        if s.kind == zenoh.SampleKind.PUT and part in str(s.key_expr):
            found.append(str(s.key_expr))

    sub = z.liveliness().declare_subscriber(f"@ros2_lv/{DOMAIN}/**", on_token, history=True)
    while not found:
        time.sleep(0.001)
    del sub
    return found[0]


def router(_args):
    z = session("router", [ROUTER], [])
    say("matched")
    while True:
        time.sleep(1.0)
    del z


def sub(args):
    z = peer()
    node = Node(z, "bench_servo")
    node.endpoint("MS", TWIST_TOPIC, TWIST, "::,10:,:,:,,")
    arrivals = []

    def on_sample(s):
        arrivals.append((time.time_ns(), s.payload.to_bytes()))

    sub_ = z.declare_subscriber(key(TWIST_TOPIC, TWIST), on_sample)
    wait_token(z, "MP", args.writer, TWIST_TOPIC)
    say("matched")
    first, seen, changed = None, 0, time.monotonic()
    while True:
        time.sleep(0.05)
        now = time.monotonic()
        if len(arrivals) != seen:
            seen, changed = len(arrivals), now
            if first is None:
                first = now
        if first is not None and (now - first > args.seconds or now - changed > 2.0):
            break
    del sub_
    latencies, frames = [], {}
    for at, payload in list(arrivals):
        m = TS.deserialize_cdr(payload, TWIST)
        st = m.header.stamp
        latencies.append(at - (st.sec * 1_000_000_000 + st.nanosec))
        frames[m.header.frame_id] = frames.get(m.header.frame_id, 0) + 1
    with open(args.out, "w") as f:
        json.dump({"latencies_ns": latencies, "frame_ids": frames}, f)


def twist_payload(stamp_ns):
    v = msg("geometry_msgs/msg/Vector3", x=0.0, y=0.0, z=0.0)
    return bytes(TS.serialize_cdr(msg(
        TWIST, header=msg("std_msgs/msg/Header", stamp=time_msg(stamp_ns), frame_id="tool0"),
        twist=msg("geometry_msgs/msg/Twist", linear=v, angular=v)), TWIST))


def floor_pub(args):
    z = peer()
    node = Node(z, "bench_floor")
    g = node.endpoint("MP", TWIST_TOPIC, TWIST, "::,10:,:,:,,")
    pub = z.declare_publisher(key(TWIST_TOPIC, TWIST), congestion_control=zenoh.CongestionControl.DROP)
    wait_token(z, "MS", "bench_servo", TWIST_TOPIC)
    period = 1.0 / args.rate
    t0 = time.monotonic()
    nxt, seq = t0, 0
    while time.monotonic() - t0 < args.seconds:
        seq += 1
        pub.put(twist_payload(time.time_ns()), attachment=attachment(seq, g))
        nxt += period
        d = nxt - time.monotonic()
        if d > 0:
            time.sleep(d)


def tf_payload(parent, child, t, q):
    m = msg(TF, transforms=[msg(
        "geometry_msgs/msg/TransformStamped",
        header=msg("std_msgs/msg/Header", stamp=time_msg(time.time_ns()), frame_id=parent),
        child_frame_id=child,
        transform=msg("geometry_msgs/msg/Transform",
                      translation=msg("geometry_msgs/msg/Vector3", x=t[0], y=t[1], z=t[2]),
                      rotation=msg("geometry_msgs/msg/Quaternion", x=q[0], y=q[1], z=q[2], w=q[3])),
    )])
    return bytes(TS.serialize_cdr(m, TF))


def tf(args):
    z = peer()
    node = Node(z, "bench_robot")
    tf_gid = node.endpoint("MP", "/tf", TF, "::,100:,:,:,,")
    static_gid = node.endpoint("MP", "/tf_static", TF, ":1:,1:,:,:,,")
    tf_pub = z.declare_publisher(key("/tf", TF), congestion_control=zenoh.CongestionControl.DROP)
    static_pub = declare_advanced_publisher(
        z, key("/tf_static", TF), cache=CacheConfig(max_samples=1), publisher_detection=True)
    static_pub.put(tf_payload("tool0", "camera_optical_frame", [0.0, 0.05, 0.1], [1.0, 0.0, 0.0, 0.0]),
                   attachment=attachment(1, static_gid))
    wait_token(z, "MS", "reach", "/tf")
    say("matched")
    period = 1.0 / args.rate
    t0 = time.monotonic()
    nxt, seq = t0, 0
    while time.monotonic() - t0 < args.seconds:
        seq += 1
        s = 0.1 * math.sin(seq * period)
        tf_pub.put(tf_payload("base_link", "tool0", [0.4 + s, 0.1, 0.5], [0.0, 0.0, 0.0, 1.0]),
                   attachment=attachment(seq, tf_gid))
        nxt += period
        d = nxt - time.monotonic()
        if d > 0:
            time.sleep(d)


def main():
    p = argparse.ArgumentParser()
    sp = p.add_subparsers(dest="role", required=True)
    sp.add_parser("router")
    s = sp.add_parser("sub")
    s.add_argument("--seconds", type=float, required=True)
    s.add_argument("--out", required=True)
    s.add_argument("--writer", default="reach")
    f = sp.add_parser("floor-pub")
    f.add_argument("--rate", type=float, required=True)
    f.add_argument("--seconds", type=float, required=True)
    t = sp.add_parser("tf")
    t.add_argument("--rate", type=float, required=True)
    t.add_argument("--seconds", type=float, required=True)
    args = p.parse_args()
    {"router": router, "sub": sub, "floor-pub": floor_pub, "tf": tf}[args.role](args)


if __name__ == "__main__":
    main()
