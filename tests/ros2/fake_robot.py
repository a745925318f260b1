#!/usr/bin/env python3
"""A fake ROS 2 robot node on rmw_zenoh, written from rmw_zenoh's wire format and the ROS 2
message definitions, without any of this project's code: the messages are serialised and
deserialised by the `rosbags` package (its ROS 2 Jazzy type store, which also gives the RIHS01
type hashes), the transport is the `eclipse-zenoh` Python package.

As a ROS 2 node with a Cartesian impedance controller would, it
  * publishes the tool's pose, geometry_msgs/msg/PoseStamped in `base_link`, on
    `<ns>/current_pose` at --rate-hz (a point mass under an impedance law, K = 400 1/s²,
    critically damped, following the newest target; the orientation takes the target's at once);
  * with --camera-info, publishes sensor_msgs/msg/CameraInfo on `<ns>/camera/camera_info`;
  * with --wrench, publishes geometry_msgs/msg/WrenchStamped in `tool0` on `<ns>/ft_sensor_wrench`
    (the spring force of the impedance law);
  * subscribes geometry_msgs/msg/PoseStamped on `<ns>/target_frame`;
  * declares the liveliness tokens of its node, publishers and subscription;
and it checks what the agent sends: every target is deserialised by rosbags and serialised back,
which must give the very bytes received; every attachment must be rmw_zenoh's 33 bytes with a
sequence number that grows. With --junk it also publishes, at 20 Hz, poses in the wrong frame
far away and truncated CDR, which the agent must refuse.

It runs until --stop-file exists (or --seconds pass) and then writes --report (JSON).
"""

import argparse
import json
import math
import os
import struct
import sys
import threading
import time

import zenoh
from rosbags.typesys import Stores, get_typestore

TS = get_typestore(Stores.ROS2_JAZZY)
T = TS.types
POSE = "geometry_msgs/msg/PoseStamped"
WRENCH = "geometry_msgs/msg/WrenchStamped"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"


def camera_info(stamp_ns: int):
    # OpenCV's sample calibration of its left*.jpg views (left_intrinsics.yml), rounded.
    import numpy as np
    return T[CAMERA_INFO](
        header=header(stamp_ns, "cam0_optical"), height=480, width=640, distortion_model="plumb_bob",
        d=np.array([-0.2866, 0.0847, 0.0013, -0.0003, 0.0]),
        k=np.array([535.92, 0.0, 342.28, 0.0, 535.92, 235.57, 0.0, 0.0, 1.0]),
        r=np.array([1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]),
        p=np.array([535.92, 0.0, 342.28, 0.0, 0.0, 535.92, 235.57, 0.0, 0.0, 0.0, 1.0, 0.0]),
        binning_x=0, binning_y=0,
        roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))


def dds_name(ros_name: str) -> str:
    pkg, kind, name = ros_name.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def data_key(domain: int, topic: str, ros_name: str) -> str:
    return f"{domain}/{topic.strip('/')}/{dds_name(ros_name)}/{TS.hash_rihs01(ros_name)}"


def mangle(name: str) -> str:
    return name.replace("/", "%")


def attachment(seq: int, stamp_ns: int, gid: bytes) -> bytes:
    return struct.pack("<qq", seq, stamp_ns) + bytes([16]) + gid


def header(stamp_ns: int, frame: str):
    return T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000),
        frame_id=frame,
    )


def pose_msg(stamp_ns: int, frame: str, p, q):
    return T[POSE](
        header=header(stamp_ns, frame),
        pose=T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
            orientation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
        ),
    )


def main() -> int:
    a = argparse.ArgumentParser()
    a.add_argument("--connect", required=True)
    a.add_argument("--mode", default="peer", help="zenoh mode: peer (rmw_zenoh's nodes) or client")
    a.add_argument("--domain", type=int, default=0)
    a.add_argument("--namespace", default="/")
    a.add_argument("--rate-hz", type=float, default=250.0)
    a.add_argument("--start", default="0.0,0.0,0.3", help="initial tool position x,y,z (m)")
    a.add_argument("--wrench", action="store_true")
    a.add_argument("--junk", action="store_true")
    a.add_argument("--camera-info", action="store_true",
                   help="also publish sensor_msgs/msg/CameraInfo on <ns>/camera/camera_info at 10 Hz")
    a.add_argument("--stop-file", required=True)
    a.add_argument("--seconds", type=float, default=600.0)
    a.add_argument("--report", required=True)
    args = a.parse_args()

    ns = args.namespace.rstrip("/")
    pose_topic, wrench_topic, target_topic = f"{ns}/current_pose", f"{ns}/ft_sensor_wrench", f"{ns}/target_frame"
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(args.mode))
    conf.insert_json5("connect/endpoints", json.dumps([args.connect]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("transport/shared_memory/enabled", "false")
    session = zenoh.open(conf)
    zid = str(session.info.zid())

    # Liveliness tokens as rmw_zenoh declares them (rmw_zenoh's default QoS string for
    # reliable, volatile, keep-last 10).
    qos = "::,10:,:,:,,"
    node = f"@ros2_lv/{args.domain}/{zid}/0/0/NN/%/{mangle(args.namespace)}/fake_robot"

    def entity(eid, kind, topic, ros_name):
        base = f"@ros2_lv/{args.domain}/{zid}/0/{eid}/{kind}/%/{mangle(args.namespace)}/fake_robot"
        return f"{base}/{mangle(topic)}/{mangle(dds_name(ros_name))}/{TS.hash_rihs01(ros_name)}/{qos}"
    tokens = [session.liveliness().declare_token(node)]
    tokens.append(session.liveliness().declare_token(entity(1, "MP", pose_topic, POSE)))
    tokens.append(session.liveliness().declare_token(entity(3, "MS", target_topic, POSE)))
    if args.wrench:
        tokens.append(session.liveliness().declare_token(entity(2, "MP", wrench_topic, WRENCH)))
    info_topic = f"{ns}/camera/camera_info"
    if args.camera_info:
        tokens.append(session.liveliness().declare_token(entity(4, "MP", info_topic, CAMERA_INFO)))

    lock = threading.Lock()
    report = {
        "targets": 0,
        "target_bytes_mismatch": 0,
        "target_decode_errors": 0,
        "bad_attachments": 0,
        "sequence_not_increasing": 0,
        "target_frames": [],
        "target_z": [],
        "target_orientations": [],
        "poses_published": 0,
        "junk_published": 0,
        "agent_tokens": [],
        "keys": {"pose": data_key(args.domain, pose_topic, POSE), "target": data_key(args.domain, target_topic, POSE),
                 "wrench": data_key(args.domain, wrench_topic, WRENCH)},
    }
    start = [float(v) for v in args.start.split(",")]
    # The tool points down (π about x) until a target turns it.
    state = {"p": list(start), "v": [0.0, 0.0, 0.0], "target": list(start), "last_seq": 0, "q": (1.0, 0.0, 0.0, 0.0)}
    q_tool = state["q"]

    def on_target(sample):
        raw = bytes(sample.payload.to_bytes())
        att = sample.attachment
        with lock:
            report["targets"] += 1
            a_bytes = bytes(att.to_bytes()) if att is not None else b""
            if len(a_bytes) != 33 or a_bytes[16] != 16:
                report["bad_attachments"] += 1
            else:
                seq = struct.unpack("<q", a_bytes[:8])[0]
                if seq <= state["last_seq"]:
                    report["sequence_not_increasing"] += 1
                state["last_seq"] = seq
            try:
                msg = TS.deserialize_cdr(raw, POSE)
            except Exception as e:  # noqa: BLE001 - any failure counts
                report["target_decode_errors"] += 1
                print(f"fake_robot: target does not decode: {e}", file=sys.stderr)
                return
            if bytes(TS.serialize_cdr(msg, POSE)) != raw:
                report["target_bytes_mismatch"] += 1
            f = msg.header.frame_id
            if f not in report["target_frames"]:
                report["target_frames"].append(f)
            p, o = msg.pose.position, msg.pose.orientation
            if len(report["target_z"]) < 2000:
                report["target_z"].append(p.z)
                report["target_orientations"].append([o.x, o.y, o.z, o.w])
            state["target"] = [p.x, p.y, p.z]
            # The orientation follows the target at once (a fake: no rotational dynamics).
            state["q"] = (o.x, o.y, o.z, o.w)

    sub = session.declare_subscriber(data_key(args.domain, target_topic, POSE), on_target)
    pub_pose = session.declare_publisher(data_key(args.domain, pose_topic, POSE))
    pub_wrench = session.declare_publisher(data_key(args.domain, wrench_topic, WRENCH)) if args.wrench else None
    pub_info = session.declare_publisher(data_key(args.domain, info_topic, CAMERA_INFO)) if args.camera_info else None
    next_info = time.time()
    gid_pose, gid_wrench = os.urandom(16), os.urandom(16)

    k, d = 400.0, 40.0
    period = 1.0 / args.rate_hz
    seq, junk_seq, t_end = 0, 0, time.time() + args.seconds
    next_t, next_junk = time.time(), time.time()
    while not os.path.exists(args.stop_file) and time.time() < t_end:
        with lock:
            p, v, tgt = state["p"], state["v"], state["target"]
            sub_dt = period / 4
            for _ in range(4):
                acc = [k * (tgt[i] - p[i]) - d * v[i] for i in range(3)]
                for i in range(3):
                    v[i] += acc[i] * sub_dt
                    p[i] += v[i] * sub_dt
            pos, q_now = list(p), state["q"]
            spring = [k * (tgt[i] - p[i]) for i in range(3)]
        now = time.time_ns()
        seq += 1
        pub_pose.put(bytes(TS.serialize_cdr(pose_msg(now, "base_link", pos, q_now), POSE)),
                     attachment=attachment(seq, now, gid_pose))
        if pub_wrench is not None:
            V = T["geometry_msgs/msg/Vector3"]
            w = T[WRENCH](header=header(now, "tool0"),
                          wrench=T["geometry_msgs/msg/Wrench"](force=V(x=spring[0], y=spring[1], z=spring[2]),
                                                               torque=V(x=0.0, y=0.0, z=0.0)))
            pub_wrench.put(bytes(TS.serialize_cdr(w, WRENCH)), attachment=attachment(seq, now, gid_wrench))
        report["poses_published"] += 1
        if pub_info is not None and time.time() >= next_info:
            next_info += 0.1
            pub_info.put(bytes(TS.serialize_cdr(camera_info(now), CAMERA_INFO)), attachment=attachment(seq, now, gid_pose))
        if args.junk and time.time() >= next_junk:
            next_junk += 0.05
            junk_seq += 1
            if junk_seq % 2:
                junk = TS.serialize_cdr(pose_msg(now, "world", [5.0, 5.0, 5.0], q_tool), POSE)
            else:
                junk = TS.serialize_cdr(pose_msg(now, "base_link", [5.0, 5.0, 5.0], q_tool), POSE)[:30]
            pub_pose.put(bytes(junk), attachment=attachment(seq, now, gid_pose))
            report["junk_published"] += 1
        next_t += period
        delay = next_t - time.time()
        if delay > 0:
            time.sleep(delay)
        else:
            next_t = time.time()

    # The agent's node and entities as the ROS graph would list them.
    for reply in session.liveliness().get(f"@ros2_lv/{args.domain}/**", timeout=2.0):
        ok = getattr(reply, "ok", None)
        if ok is not None:
            key = str(ok.key_expr)
            if zid not in key:
                report["agent_tokens"].append(key)
    with lock:
        with open(args.report, "w") as f:
            json.dump(report, f, indent=1)
    sub.undeclare()
    for t in tokens:
        t.undeclare()
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
