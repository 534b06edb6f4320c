"""The per-frame codec (`frame_codec`): the writers' payloads are the generic codec's messages, and
the reader accepts and rejects exactly what `messages.decode` does, with the same reason."""

from __future__ import annotations

import numpy as np
import pytest

from po4ao.common.transport.frame_codec import (
    MAX_LAYOUTS,
    CmdWriter,
    FrameReader,
    ObsWriter,
)
from po4ao.common.transport.messages import Cmd, MessageError, Obs, decode, encode

N_ACT, LOOP, SESSION = 241, "run-abc", "0123456789abcdef0123456789abcdef"


def _obs_values(rng, source="actor"):
    return dict(seq=7, t_ns=1_700_000_000_000_000_000, frame=12, obs=rng.standard_normal(N_ACT),
                residual_nm=52.5, safe_mode=False, applied_command=rng.standard_normal(N_ACT).astype(np.float32),
                applied_source=source, applied_frame=11 if source in ("actor", "held") else -1)


def _same(a, b) -> None:
    for k in ("loop", "session", "seq", "t_ns", *(f for f in a.__dataclass_fields__ if f not in Obs.__base__.__dataclass_fields__)):
        va, vb = getattr(a, k), getattr(b, k)
        assert np.array_equal(va, vb) and type(va) is type(vb), k


def _outcome(fn):
    try:
        return "ok", fn()
    except MessageError as exc:
        return exc.reason, None


@pytest.mark.parametrize("source", ["actor", "held", "safe", "none"])
def test_obs_writer_payload_is_the_generic_codecs_message(source):
    rng = np.random.default_rng(0)
    v = _obs_values(rng, source)
    payload = bytes(ObsWriter(loop=LOOP, session=SESSION, n_act=N_ACT).encode(**v))
    generic = Obs(loop=LOOP, session=SESSION, **{**v, "obs": v["obs"].astype(np.float32)})
    _same(decode(payload, Obs, loop=LOOP, n_act=N_ACT), decode(encode(generic), Obs, loop=LOOP, n_act=N_ACT))


def test_cmd_writer_payload_is_the_generic_codecs_message_and_reuses_its_buffer():
    w = CmdWriter(loop=LOOP, session=SESSION, n_act=N_ACT)
    cmd = np.linspace(-1, 1, N_ACT, dtype=np.float32)
    first = w.encode(3, 40, cmd, 2, "po4ao", t_ns=99)
    got = decode(bytes(first), Cmd, loop=LOOP, n_act=N_ACT)
    want = decode(encode(Cmd(loop=LOOP, session=SESSION, seq=3, t_ns=99, frame=40, command=cmd, policy_version=2,
                             controller="po4ao")), Cmd, loop=LOOP, n_act=N_ACT)
    _same(got, want)
    assert w.encode(4, 41, cmd, 2, "po4ao") is first  # written in place: no new payload per frame


@pytest.mark.parametrize("bad, reason", [(np.nan, "nonfinite"), (np.inf, "nonfinite")])
def test_writers_refuse_what_encode_refuses(bad, reason):
    w = CmdWriter(loop=LOOP, session=SESSION, n_act=N_ACT)
    cmd = np.zeros(N_ACT, np.float32)
    cmd[5] = bad
    with pytest.raises(MessageError) as e:
        w.encode(0, 0, cmd, 0, "po4ao")
    assert e.value.reason == reason
    with pytest.raises(MessageError) as e:
        w.encode(-1, 0, np.zeros(N_ACT, np.float32), 0, "po4ao")
    assert e.value.reason == "field"
    with pytest.raises(MessageError) as e:
        w.encode(0, 0, np.zeros(N_ACT - 1, np.float32), 0, "po4ao")
    assert e.value.reason == "shape"
    ow = ObsWriter(loop=LOOP, session=SESSION, n_act=N_ACT)
    v = _obs_values(np.random.default_rng(1))
    with pytest.raises(MessageError) as e:
        ow.encode(**{**v, "applied_frame": v["frame"]})
    assert e.value.reason == "field"
    with pytest.raises(MessageError) as e:
        ow.encode(**{**v, "applied_source": "elsewhere"})
    assert e.value.reason == "field"
    with pytest.raises(MessageError) as e:
        ObsWriter(loop="bad/loop", session=SESSION, n_act=N_ACT)
    assert e.value.reason == "loop"


def test_reader_takes_the_fast_path_once_it_knows_the_senders_layout():
    rng = np.random.default_rng(2)
    w = ObsWriter(loop=LOOP, session=SESSION, n_act=N_ACT)
    r = FrameReader(Obs, loop=LOOP, n_act=N_ACT)
    for i in range(5):
        v = {**_obs_values(rng), "frame": 12 + i, "applied_frame": 11 + i}
        got = r.decode(bytes(w.encode(**v)))
        want = decode(bytes(w.encode(**v)), Obs, loop=LOOP, n_act=N_ACT)
        _same(got, want)
        assert not got.obs.flags.writeable
    assert (r.slow, r.fast) == (1, 4)
    generic = encode(Obs(loop=LOOP, session=SESSION, **{**v, "obs": v["obs"].astype(np.float32)}))
    _same(r.decode(generic), want)  # another writer's int widths: the generic decoder, same message
    assert r.slow == 2


def _mutants(payload: bytes, rng, n: int):
    """Byte flips, truncations and extensions of a valid payload; NaNs in its arrays."""
    b = bytearray(payload)
    for i in range(n):
        m = bytearray(b)
        kind = i % 4
        if kind == 0:
            for _ in range(rng.integers(1, 4)):
                m[rng.integers(len(m))] = rng.integers(256)
        elif kind == 1:
            m[rng.integers(len(m))] ^= 1 << int(rng.integers(8))
        elif kind == 2:
            m = m[: rng.integers(len(m))] if rng.random() < 0.5 else m + bytes(rng.integers(1, 5))
        else:
            j = len(m) - 4 * int(rng.integers(1, 400))
            m[j:j + 4] = np.float32(np.nan).tobytes()
        yield bytes(m)


@pytest.mark.parametrize("cls", [Obs, Cmd])
def test_reader_accepts_and_rejects_exactly_what_decode_does(cls):
    rng = np.random.default_rng(3)
    if cls is Obs:
        payload = bytes(ObsWriter(loop=LOOP, session=SESSION, n_act=N_ACT).encode(**_obs_values(rng)))
    else:
        payload = bytes(CmdWriter(loop=LOOP, session=SESSION, n_act=N_ACT).encode(1, 2, rng.standard_normal(N_ACT), 0, "integrator"))
    r = FrameReader(cls, loop=LOOP, n_act=N_ACT)
    r.decode(payload)  # learns the layout
    accepted = 0
    for m in _mutants(payload, rng, 3000):
        want, ref = _outcome(lambda m=m: decode(m, cls, loop=LOOP, n_act=N_ACT))
        got, msg = _outcome(lambda m=m: r.decode(m))
        assert got == want, (got, want)
        if want == "ok":
            accepted += 1
            _same(msg, ref)
    assert r.fast > 100 and accepted > 100  # both paths were exercised
    assert r.n_layouts <= MAX_LAYOUTS


def test_a_sender_of_generic_payloads_is_read_generically_without_relearning_and_layouts_are_recycled():
    r = FrameReader(Cmd, loop=LOOP, n_act=N_ACT)
    generic = encode(Cmd(loop=LOOP, session=SESSION, seq=1, t_ns=5, frame=2, command=np.zeros(N_ACT, np.float32),
                         policy_version=0, controller="po4ao"))
    for _ in range(3):
        r.decode(generic)
    assert (r.fast, r.slow, r.n_layouts, len(r._unlearnable)) == (0, 3, 0, 1)  # tried once, remembered
    # sessions of other lengths: other layouts; one more of them than the reader keeps
    writers = [CmdWriter(loop=LOOP, session="a" * (i + 1), n_act=N_ACT) for i in range(MAX_LAYOUTS + 1)]
    for w in writers:  # the least recently used is evicted
        r.decode(bytes(w.encode(1, 2, np.zeros(N_ACT), 0, "po4ao")))
    assert r.n_layouts == MAX_LAYOUTS
    r.decode(bytes(writers[-1].encode(2, 3, np.zeros(N_ACT), 0, "po4ao")))
    r.decode(bytes(writers[0].encode(2, 3, np.zeros(N_ACT), 0, "po4ao")))  # evicted: generic, then learned again
    assert r.fast == 1 and r.slow == 3 + MAX_LAYOUTS + 2 and r.n_layouts == MAX_LAYOUTS


def test_reader_refuses_another_loop_and_another_actuator_count():
    payload = bytes(CmdWriter(loop=LOOP, session=SESSION, n_act=N_ACT).encode(1, 2, np.zeros(N_ACT), 0, "po4ao"))
    with pytest.raises(MessageError) as e:
        FrameReader(Cmd, loop="run-other", n_act=N_ACT).decode(payload)
    assert e.value.reason == "loop"
    with pytest.raises(MessageError) as e:
        FrameReader(Cmd, loop=LOOP, n_act=N_ACT + 1).decode(payload)
    assert e.value.reason == "shape"
