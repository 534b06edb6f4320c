"""Key expressions: layout, loop isolation, validation."""

from __future__ import annotations

import pytest

from po4ao.common.transport.keys import SERVICES, Keys, check_loop


def all_keys(k: Keys) -> list[str]:
    """Every concrete key of a loop (no wildcards)."""
    keys = [k.obs, k.cmd, k.replay, k.policy, k.policy_latest, k.calibration, k.science]
    return keys + [k.status(s) for s in SERVICES] + [k.alive(s) for s in SERVICES]


def test_layout():
    k = Keys("papyrus")
    assert k.root == "po4ao/papyrus"
    assert k.obs == "po4ao/papyrus/plant/obs"
    assert k.cmd == "po4ao/papyrus/actor/cmd"
    assert k.replay == "po4ao/papyrus/actor/replay"
    assert k.policy == "po4ao/papyrus/learner/policy"
    assert k.policy_latest == "po4ao/papyrus/learner/policy/latest"
    assert k.calibration == "po4ao/papyrus/plant/calibration"
    assert k.science == "po4ao/papyrus/plant/science"
    assert k.status("actor") == "po4ao/papyrus/actor/status"
    assert k.alive("learner") == "po4ao/papyrus/alive/learner"
    assert k.alive_all == "po4ao/papyrus/alive/*"
    assert k.everything == "po4ao/papyrus/**"
    assert len(set(all_keys(k))) == len(all_keys(k))


@pytest.mark.parametrize("a, b", [("a", "ab"), ("papyrus", "papyrus-test"), ("x.1", "x.10")])
def test_loop_isolation(a, b):
    ka, kb = Keys(a), Keys(b)
    for key_a in all_keys(ka) + [ka.alive_all, ka.everything]:
        for key_b in all_keys(kb) + [kb.alive_all, kb.everything]:
            ca, cb = key_a.split("/"), key_b.split("/")
            assert ca[0] == cb[0] == "po4ao"
            assert ca[1] != cb[1]  # chunk-wise, nothing shared beyond po4ao/


@pytest.mark.parametrize("a, b", [("a", "ab"), ("papyrus", "papyrus-test")])
def test_loop_isolation_zenoh(a, b):
    zenoh = pytest.importorskip("zenoh")
    ka, kb = Keys(a), Keys(b)
    everything_a = zenoh.KeyExpr(ka.everything)
    for key in all_keys(ka):
        assert everything_a.includes(zenoh.KeyExpr(key))  # also: every key is a canonical key expression
    for key in all_keys(kb):
        assert not everything_a.intersects(zenoh.KeyExpr(key))
    alive_a = zenoh.KeyExpr(ka.alive_all)
    assert all(alive_a.includes(zenoh.KeyExpr(ka.alive(s))) for s in SERVICES)
    assert not any(alive_a.intersects(zenoh.KeyExpr(kb.alive(s))) for s in SERVICES)


@pytest.mark.parametrize("name", ["papyrus", "test-1.2_X", "a", "A" * 64, "..."])
def test_valid_loop_names(name):
    assert Keys(name).loop_name == check_loop(name) == name


@pytest.mark.parametrize("name, words", [
    ("", "empty"),
    ("a/b", "'/'"),
    ("a*", "'*'"),
    ("$x", "'$'"),
    ("a b", "' '"),
    ("a#?", "'#?'"),
    ("piñon", "'ñ'"),
    (".", "not allowed"),
    ("..", "not allowed"),
    ("x" * 65, "65 characters"),
    (None, "must be a str"),
    (7, "must be a str"),
])
def test_invalid_loop_names(name, words):
    with pytest.raises(ValueError, match="loop name") as info:
        Keys(name)  # type: ignore[arg-type]
    assert words in str(info.value)


def test_services_validated():
    k = Keys("papyrus")
    for bad in ("bogus", "", "plant/x", "*"):
        with pytest.raises(ValueError, match="unknown service"):
            k.status(bad)
        with pytest.raises(ValueError, match="unknown service"):
            k.alive(bad)
