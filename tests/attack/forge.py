"""An attacker that is not the project's own code: the `eclipse-zenoh` Python client and a
postcard encoder written here from the message definitions in protocol/src/messages.rs (not
generated from them, not calling the Rust encoder).

    python tests/attack/forge.py --connect tcp/127.0.0.1:7447 --prefix kgrl --agent a0 STEP...

Steps, in the order given:
  box-weights    PolicyWeights v1 of a 2-[8]-2 actor with the action box [-20, 20] (valid CRC)
  jump-weights   PolicyWeights of version 2^40 with the unit box
  estop          Command EStop for the agent
  stop           Command Stop for all agents
  sleep          wait 1 s

The agent must refuse the weights by name (its action box is its own) and obey the commands.
"""

import argparse
import json
import struct
import sys
import time
import zlib

import zenoh

PROTOCOL_VERSION = 11
# Body's variants, in the order of the enum (postcard writes the index).
BODY = {"TransitionAck": 1, "TrainingProgress": 2, "PolicyWeights": 4, "Command": 8}


def varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def string(s: str) -> bytes:
    b = s.encode()
    return varint(len(b)) + b


def seq(items, encode) -> bytes:
    return varint(len(items)) + b"".join(encode(x) for x in items)


def f32s_as_bytes(values) -> bytes:
    raw = b"".join(struct.pack("<f", v) for v in values)
    return varint(len(raw)) + raw


def header(sender: str, n: int) -> bytes:
    return varint(PROTOCOL_VERSION) + string(sender) + varint(n) + varint(time.time_ns())


def envelope(kind: str, body: bytes, n: int) -> bytes:
    return header("mallory", n) + varint(BODY[kind]) + body


def policy_weights(version: int, low: float, high: float) -> bytes:
    obs, act, hidden = 2, 2, [8]
    shapes, fan_in = [], obs
    for i, h in enumerate(hidden):
        shapes += [(f"trunk.{i}.weight", [h, fan_in]), (f"trunk.{i}.bias", [h])]
        fan_in = h
    for head in ("mean", "log_std"):
        shapes += [(f"{head}.weight", [act, fan_in]), (f"{head}.bias", [act])]
    tensors, crc = [], 0
    for name, shape in shapes:
        n = 1
        for d in shape:
            n *= d
        data = [0.01 * ((k % 7) - 3) for k in range(n)]
        crc = zlib.crc32(name.encode(), crc)
        for d in shape:
            crc = zlib.crc32(struct.pack("<I", d), crc)
        crc = zlib.crc32(b"".join(struct.pack("<f", v) for v in data), crc)
        tensors.append(string(name) + seq(shape, varint) + f32s_as_bytes(data))
    architecture = (
        varint(obs)
        + varint(act)
        + seq(hidden, varint)
        + varint(0)  # Activation::Relu
        + seq([low] * act, lambda v: struct.pack("<f", v))
        + seq([high] * act, lambda v: struct.pack("<f", v))
    )
    # postcard writes every unsigned integer, the u32 checksum too, as a varint.
    return varint(version) + varint(0) + architecture + varint(len(tensors)) + b"".join(tensors) + varint(crc & 0xFFFFFFFF)


def command(agent, kind: int) -> bytes:
    target = varint(0) if agent is None else varint(1) + string(agent)
    return target + varint(kind)


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--connect", required=True)
    p.add_argument("--prefix", default="kgrl")
    p.add_argument("--agent", default="a0")
    p.add_argument("steps", nargs="+")
    a = p.parse_args()
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("connect/endpoints", json.dumps([a.connect]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("transport/shared_memory/enabled", "false")
    session = zenoh.open(conf)
    # Until the agent's liveliness token is visible, its subscriptions may not have reached this
    # session either (a put now could go nowhere).
    token, deadline = f"{a.prefix}/agent/{a.agent}/alive", time.time() + 30.0
    while not any(getattr(r, "ok", None) is not None for r in session.liveliness().get(token, timeout=1.0)):
        if time.time() > deadline:
            print(f"forge.py: no liveliness token on {token}", file=sys.stderr)
            return 1
        time.sleep(0.05)
    policy, cmd_key, all_key = f"{a.prefix}/learner/policy", f"{a.prefix}/agent/{a.agent}/command", f"{a.prefix}/command"
    for n, step in enumerate(a.steps, 1):
        if step == "box-weights":
            session.put(policy, envelope("PolicyWeights", policy_weights(1, -20.0, 20.0), n))
        elif step == "jump-weights":
            session.put(policy, envelope("PolicyWeights", policy_weights(1 << 40, -1.0, 1.0), n))
        elif step == "estop":
            session.put(cmd_key, envelope("Command", command(a.agent, 5), n))
        elif step == "stop":
            session.put(all_key, envelope("Command", command(None, 1), n))
        elif step == "sleep":
            time.sleep(1.0)
        else:
            print(f"forge.py: unknown step {step!r}", file=sys.stderr)
            return 2
        print(f"sent {step}", flush=True)
    time.sleep(0.5)
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
