"""docs/protocol.md agrees with the code: one table per message with exactly the class's fields and
the types their wire rules give, the rejection reasons the services count, a client config Zenoh
accepts."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest

from po4ao.common.transport import messages as M

ROOT = Path(__file__).resolve().parents[2]
DOC = (ROOT / "docs" / "protocol.md").read_text()


def _sections(text: str) -> dict[str, str]:
    """Heading text (without the #s) -> the body up to the next heading."""
    parts = re.split(r"^(#{2,3} .+)$", text, flags=re.M)
    return {parts[i].lstrip("#").strip(): parts[i + 1] for i in range(1, len(parts), 2)}


def _table(body: str, header: tuple[str, ...]) -> list[tuple[str, ...]]:
    """The rows of the first table in `body` whose header row is `header` (backticks stripped)."""
    lines = body.splitlines()
    for i, line in enumerate(lines):
        if _cells(line) == header:
            rows = []
            for row in lines[i + 2:]:
                if not row.startswith("|"):
                    break
                rows.append(_cells(row))
            return rows
    raise AssertionError(f"no table with header {header}")


def _cells(line: str) -> tuple[str, ...]:
    if not line.startswith("|"):
        return ()
    return tuple(c.strip().replace("`", "") for c in line.strip().strip("|").split("|"))


SECTIONS = _sections(DOC)
FIELDS = ("field", "type", "meaning")
MESSAGE_HEADINGS = {h.split()[0]: h for h in SECTIONS if h.split()[0] in {c.__name__ for c in M.MESSAGES} | {"Envelope"}}
ENVELOPE = [f.name for f in dataclasses.fields(M.Message)]


def test_every_message_has_a_section_in_the_code_order():
    doc_order = [h.split()[0] for h in SECTIONS if h.split()[0] in MESSAGE_HEADINGS and h.split()[0] != "Envelope"]
    assert doc_order == [c.__name__ for c in M.MESSAGES]


def test_the_envelope_table_is_the_envelope():
    rows = [(r[0], r[1]) for r in _table(SECTIONS[MESSAGE_HEADINGS["Envelope"]], FIELDS)]
    want = [("schema", "str"), ("version", "int")] + [(k, M.wire_fields(M.Message)[k].text) for k in ENVELOPE]
    assert rows == want


@pytest.mark.parametrize("cls", M.MESSAGES, ids=lambda c: c.__name__)
def test_each_message_table_lists_its_fields_with_their_wire_types(cls):
    rows = [(r[0], r[1]) for r in _table(SECTIONS[MESSAGE_HEADINGS[cls.__name__]], FIELDS)]
    want = [(k, rule.text) for k, rule in M.wire_fields(cls).items() if k not in ENVELOPE]
    assert rows == want, f"docs/protocol.md's {cls.__name__} table differs from the class (field, wire type)"
    assert all(r[2] for r in _table(SECTIONS[MESSAGE_HEADINGS[cls.__name__]], FIELDS)), "a field without a meaning"


def test_the_rejection_reasons_are_the_codes():
    rows = _table(SECTIONS["Rejection reasons"], ("reason", "found by", "meaning"))
    assert [r[0] for r in rows if r[1] == "decode"] == list(M.REASONS)
    assert [r[0] for r in rows if r[1] != "decode"] == list(M.SERVICE_REASONS)
    assert "publisher" in M.SERVICE_REASONS and set(M.ALL_REASONS) == {r[0] for r in rows}


def test_the_services_count_only_documented_reasons():
    """Every literal reason a service passes to its Rejections is in the doc's list (decode reasons come from MessageError)."""
    used = set()
    for path in [*ROOT.glob("plant/**/*.py"), *ROOT.glob("actor/**/*.py"), *ROOT.glob("learner/**/*.py"),
                 *ROOT.glob("common/**/*.py")]:
        used |= set(re.findall(r"rejected\w*\.add\(\s*\"(\w+)\"", path.read_text()))
    assert "publisher" in used
    assert used <= set(M.ALL_REASONS), used - set(M.ALL_REASONS)


def test_the_client_config_is_one_zenoh_accepts():
    zenoh = pytest.importorskip("zenoh")
    blocks = re.findall(r"```json5\n(.*?)```", SECTIONS["A Zenoh config for an outside client"], flags=re.S)
    assert len(blocks) == 1
    cfg = zenoh.Config.from_json5(blocks[0])
    assert cfg.get_json("mode") == '"client"' and cfg.get_json("transport/unicast/lowlatency") == "false"
    assert cfg.get_json("scouting/multicast/enabled") == "false"


def test_the_doc_names_no_unstable_sample_metadata():
    assert "SourceInfo" not in DOC and "`source`" not in DOC
