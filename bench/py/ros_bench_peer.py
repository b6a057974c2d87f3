#!/usr/bin/env python3
"""The Cyclone DDS side of `reach-bench ros` (PyPI `cyclonedds`), written
from the ROS 2 DDS conventions (topics `rt/<name>`, types
`pkg::msg::dds_::Name_`), not from reach-ros; the message types and the QoS
are the test peer's (`tests/py/ros_peer.py`).

Roles (one per process; run inside the bench's private network namespace):

  sub --seconds S --out FILE        reads TwistStamped on
      rt/servo_node/delta_twist_cmds; prints "matched" once a writer is
      matched; for each sample records CLOCK_REALTIME at arrival minus its
      header stamp (ns); stops S s after the first sample (or 2 s after the
      last) and writes {"latencies_ns": [...], "frame_ids": {...}} to FILE.
  floor-pub --rate R --seconds S    writes TwistStamped stamped now at R Hz
      for S s once a reader is matched: Cyclone to Cyclone, the floor.
  tf --rate R --seconds S [--static-only]
      publishes tool0 -> camera_optical_frame on rt/tf_static (TRANSIENT_LOCAL)
      and, unless --static-only, base_link -> tool0 on rt/tf at R Hz stamped
      now, moving slowly; prints "matched" once its writers are matched.
"""

import argparse
import json
import math
import os
import sys
import time

from cyclonedds.domain import DomainParticipant
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration

# The ROS 2 message types (and the QoS helper) as the test peer defines them.
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "tests", "py"))
from ros_peer import (  # noqa: E402
    Header, Quaternion, TFMessage, Time, Transform, TransformStamped, Twist, TwistStamped,
    Vector3, reliable,
)


TWIST_TOPIC = "rt/servo_node/delta_twist_cmds"


def stamp_now():
    ns = time.time_ns()
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def say(line):
    sys.stdout.write(line + "\n")
    sys.stdout.flush()


def sub(args):
    dp = DomainParticipant(0)
    reader = DataReader(dp, Topic(dp, TWIST_TOPIC, TwistStamped), qos=reliable(1000))
    while reader.get_subscription_matched_status().current_count == 0:
        time.sleep(0.001)
    say("matched")
    latencies, frames = [], {}
    first = last = None
    give_up = time.monotonic() + args.seconds + 60.0  # a hang guard only
    while time.monotonic() < give_up:
        got = False
        for s in reader.take_iter(timeout=duration(milliseconds=100)):
            now = time.time_ns()
            got = True
            st = s.header.stamp
            latencies.append(now - (st.sec * 1_000_000_000 + st.nanosec))
            frames[s.header.frame_id] = frames.get(s.header.frame_id, 0) + 1
            last = time.monotonic()
            if first is None:
                first = last
            break
        if first is not None and (last - first > args.seconds or (not got and time.monotonic() - last > 2.0)):
            break
    with open(args.out, "w") as f:
        json.dump({"latencies_ns": latencies, "frame_ids": frames}, f)


def floor_pub(args):
    dp = DomainParticipant(0)
    writer = DataWriter(dp, Topic(dp, TWIST_TOPIC, TwistStamped), qos=reliable(1000))
    while writer.get_publication_matched_status().current_count == 0:
        time.sleep(0.001)
    time.sleep(0.5)
    period = 1.0 / args.rate
    start = next_at = time.monotonic()
    zero = Vector3(x=0.0, y=0.0, z=0.0)
    while time.monotonic() - start < args.seconds:
        writer.write(TwistStamped(header=Header(stamp=stamp_now(), frame_id="tool0"),
                                  twist=Twist(linear=zero, angular=zero)))
        next_at += period
        pause = next_at - time.monotonic()
        if pause > 0:
            time.sleep(pause)
    time.sleep(0.5)


def tf(args):
    dp = DomainParticipant(0)
    tf_writer = DataWriter(dp, Topic(dp, "rt/tf", TFMessage), qos=reliable(100))
    static_writer = DataWriter(dp, Topic(dp, "rt/tf_static", TFMessage), qos=reliable(1, transient_local=True))

    def transform(parent, child, t, q):
        return TFMessage(transforms=[TransformStamped(
            header=Header(stamp=stamp_now(), frame_id=parent),
            child_frame_id=child,
            transform=Transform(translation=Vector3(x=t[0], y=t[1], z=t[2]),
                                rotation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3])))])

    static_writer.write(transform("tool0", "camera_optical_frame", [0.04, 0.0, 0.15], [0.0, 0.0, 0.0, 1.0]))
    writers = [static_writer] + ([] if args.static_only else [tf_writer])
    while any(w.get_publication_matched_status().current_count == 0 for w in writers):
        time.sleep(0.001)
    say("matched")
    period = 1.0 / args.rate
    start = next_at = time.monotonic()
    while time.monotonic() - start < args.seconds:
        if not args.static_only:
            t = time.monotonic() - start
            a = 0.1 * math.sin(t)
            tf_writer.write(transform("base_link", "tool0", [0.4 + 0.01 * math.sin(t), 0.1, 0.5],
                                      [0.0, 0.0, math.sin(a / 2), math.cos(a / 2)]))
        next_at += period
        pause = next_at - time.monotonic()
        if pause > 0:
            time.sleep(pause)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("role", choices=["sub", "floor-pub", "tf"])
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--rate", type=float, default=1000.0)
    p.add_argument("--out")
    p.add_argument("--static-only", action="store_true")
    args = p.parse_args()
    {"sub": sub, "floor-pub": floor_pub, "tf": tf}[args.role](args)


if __name__ == "__main__":
    main()
