"""A minimal actor for a po4ao plant, written from docs/protocol.md alone: zenoh, msgpack, numpy.

It closes the loop with the plant's own law, the leaky integrator
v_t = leak * v_(t-1) - gain * o_t (clamped to +-1), gain and leak read from the plant's calibration
(its config), so on a lockstep plant it reproduces `po4ao-plant --standalone` to float32 rounding.

    python examples/minimal_actor.py --connect tcp/127.0.0.1:7448 --loop papyrus

The steps any client takes, in this order:
1. fetch the calibration (query `po4ao/<loop>/plant/calibration`), for n_act, gain and leak;
2. subscribe to `plant/obs` and declare the `actor/cmd` publisher;
3. declare the liveliness token `po4ao/<loop>/alive/actor/<zid>`: from now on the plant (lockstep)
   steps frame 0 and waits for our command each frame;
4. answer every Obs from a plant session (one holding `alive/plant/<zid>`) with a Cmd of its frame,
   stamped with our session id.
"""

from __future__ import annotations

import argparse
import json
import queue
import signal
import sys
import time
import tomllib

import msgpack
import numpy as np
import zenoh

VERSION = 1  # the message format version this client speaks


def open_session(args: argparse.Namespace) -> zenoh.Session:
    conf = zenoh.Config.from_file(args.zenoh_config) if args.zenoh_config else zenoh.Config()
    if args.connect:
        conf.insert_json5("connect/endpoints", json.dumps(args.connect))
    if args.mode:
        conf.insert_json5("mode", json.dumps(args.mode))
    if not args.zenoh_config:
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("transport/link/tx/lease", "1000")  # [ms]: a hung client's token goes within ~1 s
    return zenoh.open(conf)


def array(m: dict) -> np.ndarray:
    """A wire array map {dtype, shape, data} as a read-only numpy array."""
    return np.frombuffer(m["data"], dtype=np.dtype(m["dtype"])).reshape(m["shape"])


def f32(a: np.ndarray) -> dict:
    """A wire array map of float32 `a`."""
    a = np.ascontiguousarray(a, dtype="<f4")
    return {"dtype": "<f4", "shape": list(a.shape), "data": a.tobytes()}


def unpack(payload: bytes, schema: str, loop: str) -> dict | None:
    """The message map, or None when it is not a version-1 `schema` message of our loop."""
    try:
        m = msgpack.unpackb(payload, raw=False)
    except Exception:  # noqa: BLE001 - not msgpack at all
        return None
    ok = isinstance(m, dict) and m.get("schema") == schema and m.get("version") == VERSION and m.get("loop") == loop
    return m if ok else None


def fetch_calibration(session: zenoh.Session, prefix: str, loop: str, timeout_s: float) -> dict:
    """The plant's Calibration; retried: a query reaches only the queryables the session knows yet."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for reply in session.get(f"{prefix}/plant/calibration", timeout=2.0):
            if reply.ok is not None and (cal := unpack(reply.ok.payload.to_bytes(), "po4ao.Calibration", loop)):
                return cal
        time.sleep(0.2)
    sys.exit(f"no calibration from {prefix}/plant/calibration within {timeout_s:.0f} s")


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt  # SIGTERM too: leave the loop, print the count, close the session


def main(argv: list[str] | None = None) -> int:
    signal.signal(signal.SIGTERM, _interrupt)
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--loop", default="papyrus", help="loop name: keys live under po4ao/<loop>/")
    p.add_argument("--connect", action="append", default=[], help="Zenoh endpoint, e.g. tcp/127.0.0.1:7448 (repeatable)")
    p.add_argument("--mode", choices=("peer", "client"), help="Zenoh mode (default: zenoh's, peer)")
    p.add_argument("--zenoh-config", help="a Zenoh JSON5 config file (docs/protocol.md has an example)")
    p.add_argument("--frames", type=int, default=0, help="stop after answering this many frames (0: run until stopped)")
    p.add_argument("--wait-plant", type=float, default=60.0, help="how long to wait for the plant's calibration [s]")
    args = p.parse_args(argv)

    loop, prefix = args.loop, f"po4ao/{args.loop}"
    with open_session(args) as session:
        zid = str(session.zid())  # lowercase hex, as the plant sees it in our token's key

        cal = fetch_calibration(session, prefix, loop, args.wait_plant)
        n_act = int(np.count_nonzero(array(cal["mask"])))
        control = tomllib.loads(cal["config_toml"])["control"]
        gain, leak = float(control["gain"]), float(control["leak"])
        print(f"calibration: {n_act} actuators, {cal['loop_hz']:.0f} Hz, gain {gain}, leak {leak}", flush=True)

        # the plant sessions: an Obs is answered only when its `session` holds a plant token
        plants: set[str] = set()

        def on_token(sample: zenoh.Sample) -> None:
            plant_zid = str(sample.key_expr).rsplit("/", 1)[1]
            (plants.add if sample.kind == zenoh.SampleKind.PUT else plants.discard)(plant_zid)

        tokens = session.liveliness().declare_subscriber(f"{prefix}/alive/plant/*", on_token, history=True)
        inbox: queue.SimpleQueue[bytes] = queue.SimpleQueue()
        obs_sub = session.declare_subscriber(f"{prefix}/plant/obs", lambda s: inbox.put(s.payload.to_bytes()))
        pub = session.declare_publisher(f"{prefix}/actor/cmd", express=True, priority=zenoh.Priority.REAL_TIME,
                                        congestion_control=zenoh.CongestionControl.DROP)
        deadline = time.monotonic() + 10.0
        while not plants and time.monotonic() < deadline:  # the plant's token names the session to answer
            time.sleep(0.05)
        # last: subscribed and ready, so the plant's frame 0 finds us listening
        token = session.liveliness().declare_token(f"{prefix}/alive/actor/{zid}")

        v = np.zeros(n_act)  # the integrator's state, in float64 like the plant's own
        plant, last_frame, answered, refused = None, -1, 0, 0
        try:
            while not args.frames or answered < args.frames:
                try:
                    payload = inbox.get(timeout=0.5)
                except queue.Empty:
                    continue
                obs = unpack(payload, "po4ao.Obs", loop)
                if obs is None or obs["session"] not in plants:
                    refused += 1
                    continue
                if obs["session"] != plant:  # the first plant, or a restarted one: start afresh
                    plant, last_frame, v = obs["session"], -1, np.zeros(n_act)
                frame = obs["frame"]
                if frame <= last_frame:  # a duplicate or out of order: never answered twice
                    continue
                last_frame = frame
                o = array(obs["obs"])
                v = np.clip(leak * v - gain * o, -1.0, 1.0)
                cmd = {"schema": "po4ao.Cmd", "version": VERSION, "loop": loop, "session": zid, "seq": answered,
                       "t_ns": time.time_ns(), "frame": frame, "command": f32(v), "policy_version": 0,
                       "controller": "integrator"}
                pub.put(msgpack.packb(cmd, use_bin_type=True))
                answered += 1
            # leave only once the plant has taken the last command (it checks our token when it takes
            # one): when its next Obs comes, or its token goes (a plant run for so many frames ends)
            deadline = time.monotonic() + 5.0
            while plant in plants and time.monotonic() < deadline:
                try:
                    obs = unpack(inbox.get(timeout=0.05), "po4ao.Obs", loop)
                except queue.Empty:
                    continue
                if obs is not None and obs["session"] == plant and obs["frame"] > last_frame:
                    break
        except KeyboardInterrupt:
            pass
        print(f"answered {answered} frames, refused {refused} messages", flush=True)
        for entity in (token, pub, obs_sub, tokens):
            entity.undeclare()
    return 0


if __name__ == "__main__":
    sys.exit(main())
