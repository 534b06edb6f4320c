"""The per-frame messaging alone: Obs and Cmd decode + encode + publish, generic codec vs frame codec.

    .venv/bin/python benchmarks/messaging.py [--frames 20000] [--n-act 241] [--cpu 1] [--json PATH]

Two Zenoh sessions in this process on loopback (a plant-side peer listening on a free port, an
actor-side peer connected to it, each subscribing to the other's key, so every put leaves on a
real link). Per frame, for each side, the two paths interleaved frame by frame:
- actor: decode the Obs, encode the Cmd, `Publisher.put` it;
- plant: encode the Obs, `Publisher.put` it, decode the Cmd;
'generic' = `messages.decode` / `encode` (the reference, what the services ran before), 'frame' =
`frame_codec.FrameReader` / `CmdWriter` / `ObsWriter` (preallocated buffers). Each part is timed
alone too. Prints a markdown table (p50 / p99 [us]); `--json PATH` writes the records.
"""

from __future__ import annotations

import argparse  # noqa: E402
import datetime  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from machine import cpu_name  # noqa: F401 - first: one BLAS thread

from po4ao.common.config import BusConfig  # noqa: E402
from po4ao.common.transport.bus import Bus, endpoint, free_port  # noqa: E402
from po4ao.common.transport.frame_codec import CmdWriter, FrameReader, ObsWriter  # noqa: E402
from po4ao.common.transport.keys import Keys  # noqa: E402
from po4ao.common.transport.messages import Cmd, Obs, decode, encode  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=20000, help="frames per path (after 500 of warm-up)")
    p.add_argument("--n-act", type=int, default=241, help="actuators (PAPYRUS's 17x17 DM: 241)")
    p.add_argument("--cpu", type=int, default=None, help="pin this process to this core")
    p.add_argument("--json", type=Path, default=None, help="write the records as JSON here")
    args = p.parse_args()
    if args.cpu is not None:
        os.sched_setaffinity(0, {args.cpu})
    n, loop = args.n_act, f"msg-{os.getpid()}"
    keys = Keys(loop)
    ep = endpoint(free_port())
    rng = np.random.default_rng(0)
    obs64, applied, command = rng.standard_normal(n), rng.standard_normal(n).astype(np.float32), rng.standard_normal(n).astype(np.float32)
    with Bus(BusConfig(loop=loop, listen=[ep]), role="plant") as plant, Bus(BusConfig(loop=loop, connect=[ep]), role="actor") as actor:
        obs_pub, cmd_pub = plant.publisher(keys.obs, kind="latest"), actor.publisher(keys.cmd, kind="latest")
        obs_sub, cmd_sub = actor.subscribe(keys.obs, kind="latest", size=4), plant.subscribe(keys.cmd, kind="latest", size=4)
        if not (obs_pub.wait_matched(10) and cmd_pub.wait_matched(10)):
            raise SystemExit("the two sessions did not match on loopback")
        ow, cw = ObsWriter(loop=loop, session=plant.zid, n_act=n), CmdWriter(loop=loop, session=actor.zid, n_act=n)
        obs_reader, cmd_reader = FrameReader(Obs, loop=loop, n_act=n), FrameReader(Cmd, loop=loop, n_act=n)
        t_ns = time.time_ns()

        def obs_generic(f):
            return encode(Obs(loop=loop, session=plant.zid, seq=f, t_ns=t_ns, frame=f + 1, obs=obs64.astype(np.float32),
                              residual_nm=50.0, safe_mode=False, applied_command=applied, applied_source="actor", applied_frame=f))

        def obs_frame(f):
            return ow.encode(f, t_ns, f + 1, obs64, 50.0, False, applied, "actor", f)

        def cmd_generic(f):
            return encode(Cmd(loop=loop, session=actor.zid, seq=f, frame=f + 1, command=command, policy_version=1, controller="po4ao"))

        def cmd_frame(f):
            return cw.encode(f, f + 1, command, 1, "po4ao")

        paths = {
            "generic": (obs_generic, cmd_generic, lambda b: decode(b, Obs, loop=loop, n_act=n), lambda b: decode(b, Cmd, loop=loop, n_act=n)),
            "frame": (obs_frame, cmd_frame, obs_reader.decode, cmd_reader.decode),
        }
        obs_bytes = {k: bytes(v[0](0)) for k, v in paths.items()}
        cmd_bytes = {k: bytes(v[1](0)) for k, v in paths.items()}
        parts = ("actor_decode_obs", "actor_encode_cmd", "actor_put_cmd", "actor_total",
                 "plant_encode_obs", "plant_put_obs", "plant_decode_cmd", "plant_total")
        times = {k: {q: np.zeros(args.frames, np.int64) for q in parts} for k in paths}
        clock = time.perf_counter_ns
        for i in range(-500, args.frames):
            for name, (enc_obs, enc_cmd, dec_obs, dec_cmd) in (paths.items() if i % 2 else reversed(paths.items())):
                t0 = clock()
                dec_obs(obs_bytes[name])
                t1 = clock()
                payload = enc_cmd(i + 600)
                t2 = clock()
                cmd_pub.put(payload)
                t3 = clock()
                payload = enc_obs(i + 600)
                t4 = clock()
                obs_pub.put(payload)
                t5 = clock()
                dec_cmd(cmd_bytes[name])
                t6 = clock()
                if i >= 0:
                    tt = times[name]
                    for q, dt in zip(parts, (t1 - t0, t2 - t1, t3 - t2, t3 - t0, t4 - t3, t5 - t4, t6 - t5, t6 - t3)):
                        tt[q][i] = dt
            if i % 64 == 0:
                obs_sub.drain(), cmd_sub.drain()
        assert obs_reader.fast and cmd_reader.fast, "the frame codec never took its fast path"
    records = []
    for name, tt in times.items():
        rec = {"path": name, "n_act": n, "frames": args.frames}
        for q, arr in tt.items():
            p50, p99 = np.percentile(arr, (50, 99)) / 1e3
            rec[f"{q}_us"] = {"p50": float(p50), "p99": float(p99), "max": float(arr.max() / 1e3)}
        records.append(rec)
    out = {"date": str(datetime.date.today()), "cpu": cpu_name(), "python": platform.python_version(),
           "pinned": args.cpu, "command": " ".join(sys.argv), "records": records}
    print(f"{out['date']}, {out['cpu']}, Python {out['python']}, {n} actuators, {args.frames} frames per path, "
          f"paths interleaved frame by frame{'' if args.cpu is None else f', pinned to core {args.cpu}'}\n")
    print("| path | " + " | ".join(q.replace("_", " ") for q in parts) + " |")
    print("|---|" + "---|" * len(parts))
    for rec in records:
        print(f"| {rec['path']} | " + " | ".join(f"{rec[q + '_us']['p50']:.1f} / {rec[q + '_us']['p99']:.1f}" for q in parts) + " |")
    print("\np50 / p99 [us]")
    if args.json:
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
