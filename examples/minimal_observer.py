"""A minimal viewer of a po4ao loop, written from docs/protocol.md alone: zenoh, msgpack, numpy.

Prints the plant's status (its residual) and science frames (Strehl) as they come. It only
listens: it declares no token and publishes nothing, so it never touches the loop.

    python examples/minimal_observer.py --connect tcp/127.0.0.1:7448 --loop papyrus
"""

from __future__ import annotations

import argparse
import json
import queue
import signal
import sys

import msgpack
import numpy as np
import zenoh


def array(m: dict) -> np.ndarray:
    """A wire array map {dtype, shape, data} as a read-only numpy array."""
    return np.frombuffer(m["data"], dtype=np.dtype(m["dtype"])).reshape(m["shape"])


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    signal.signal(signal.SIGTERM, _interrupt)
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--loop", default="papyrus", help="loop name: keys live under po4ao/<loop>/")
    p.add_argument("--connect", action="append", default=[], help="Zenoh endpoint, e.g. tcp/127.0.0.1:7448 (repeatable)")
    p.add_argument("--mode", choices=("peer", "client"), help="Zenoh mode (default: zenoh's, peer)")
    p.add_argument("--zenoh-config", help="a Zenoh JSON5 config file (docs/protocol.md has an example)")
    p.add_argument("--count", type=int, default=0,
                   help="exit once this many plant statuses and this many science frames were printed (0: run until stopped)")
    args = p.parse_args(argv)

    conf = zenoh.Config.from_file(args.zenoh_config) if args.zenoh_config else zenoh.Config()
    if args.connect:
        conf.insert_json5("connect/endpoints", json.dumps(args.connect))
    if args.mode:
        conf.insert_json5("mode", json.dumps(args.mode))
    if not args.zenoh_config:
        conf.insert_json5("scouting/multicast/enabled", "false")

    prefix = f"po4ao/{args.loop}"
    inbox: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
    seen = {"po4ao.Status": 0, "po4ao.Science": 0}
    with zenoh.open(conf) as session:
        subs = [session.declare_subscriber(f"{prefix}/{key}", lambda s: inbox.put((str(s.key_expr), s.payload.to_bytes())))
                for key in ("plant/status", "plant/science")]
        print(f"listening on {prefix}/plant/status and {prefix}/plant/science", flush=True)
        try:
            while not args.count or min(seen.values()) < args.count:
                try:
                    key, payload = inbox.get(timeout=0.5)
                except queue.Empty:
                    continue
                try:
                    m = msgpack.unpackb(payload, raw=False)
                except Exception:  # noqa: BLE001 - not msgpack: not ours
                    continue
                if not isinstance(m, dict) or m.get("version") != 1 or m.get("loop") != args.loop:
                    continue
                if m.get("schema") == "po4ao.Status":
                    c = m["counters"]
                    print(f"status {m['service']} {m['state']}: frame {c.get('frames', 0)}, "
                          f"residual {c.get('residual_nm', float('nan')):.1f} nm, safe-mode frames "
                          f"{c.get('safe_mode_frames', 0)}, rejected commands {c.get('rejected_cmds', 0)}", flush=True)
                elif m.get("schema") == "po4ao.Science":
                    psf = array(m["psf"])
                    print(f"science frame {m['frame']}: Strehl {m['strehl']:.3f} (long exposure {m['strehl_long']:.3f}), "
                          f"PSF {psf.shape[0]}x{psf.shape[1]}", flush=True)
                else:
                    continue
                seen[m["schema"]] += 1
        except KeyboardInterrupt:
            pass
        for sub in subs:
            sub.undeclare()
    return 0


if __name__ == "__main__":
    sys.exit(main())
