"""The published JSON Schemas (schemas/) are the code's, and describe what the code puts on the wire."""

from __future__ import annotations

import json
import re
from pathlib import Path

import jsonschema
import pytest

from guidance.contracts import wire

ROOT = Path(__file__).resolve().parents[3]

SAMPLES = [
    wire.UavState(t=1.5, id=3, x=1.0, y=-2.0, z=-10.0, vx=0.5, vy=0.0, mode="OFFBOARD", armed=True, rx_t=1.49),
    wire.UavState(t=1.5, id=3, x=1.0, y=-2.0, vx=0.5, vy=0.0),
    wire.Setpoint(t=2.0, id=1, vx=0.1, vy=0.2, branch="repelling", input_age_s=0.01),
    wire.StateBatch(t=1.0, ids=[1, 2], x=[0.0, 1.0], y=[0.0, 1.0], z=[0.0, 0.0], vx=[0.0, 0.0], vy=[0.0, 0.0],
                    vz=[0.0, 0.0]),
    wire.SetpointBatch(t=1.0, ids=[1, 2], vx=[0.0, 1.0], vy=[0.0, 1.0], branch=[0, 2], input_age_s=[0.0, 0.0]),
    wire.SetpointBatch(t=1.0, ids=[1, 2], vx=[0.0, 1.0], vy=[0.0, 1.0], branch=[0, 1], input_age_s=[0.0, 0.0],
                       slot=[4, -1]),
    wire.Target(t=3.0, x=1.0, y=2.0, vx=0.0, vy=1.0, st=0.5),
    wire.Target(t=3.0, x=1.0, y=2.0, vx=0.0, vy=1.0),
    wire.ObstacleState(t=3.0, name="rock-1", x=1.0, y=2.0, vx=0.0, vy=0.0, radius=0.2),
    wire.VehicleStatus(t=1.0, id=1, phase="flying", mode="GUIDED", armed=True),
    wire.WorldStatus(t=1.0, st=0.0, running=False, duration_s=8.0),
    wire.Metrics(t=1.0, part="guidance", values={"tick_p50_s": 0.001, "ticks": 10, "shard": "a", "drops": {"x": 1}}),
]


def test_the_schema_files_are_generated_from_the_code() -> None:
    files = wire.schema_files()
    on_disk = {p.name: p.read_text() for p in (ROOT / "schemas").glob("*.json")}
    assert on_disk == files, "schemas/ is stale: python -m guidance.contracts.wire schemas"
    assert len(files) == len(wire.PAYLOAD_TYPES)


@pytest.mark.parametrize("payload", SAMPLES, ids=lambda p: type(p).__name__)
def test_what_the_code_encodes_validates_against_its_published_schema(payload: object) -> None:
    kind = type(payload)
    schema = json.loads((ROOT / "schemas" / f"{kind.KIND}.v{kind.VERSION}.json").read_text())
    jsonschema.validate(json.loads(wire.encode(payload)), schema)


def test_the_schemas_reject_what_decode_rejects() -> None:
    schema = json.loads((ROOT / "schemas" / "setpoint.v1.json").read_text())
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({"t": 1.0, "id": 1, "vx": 0.0, "vy": 0.0, "branch": "sideways"}, schema)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({"t": 1.0, "id": -1, "vx": 0.0, "vy": 0.0, "branch": "hold"}, schema)
    with pytest.raises(wire.WireError):
        wire.decode(b'{"t": 1.0, "id": 1, "vx": 0.0, "vy": 0.0, "branch": "sideways"}', wire.Setpoint)


def test_the_wire_format_page_lists_every_payload_and_field() -> None:
    doc = (ROOT / "docs" / "wire-format.md").read_text()
    for kind in wire.PAYLOAD_TYPES:
        row = next((ln for ln in doc.splitlines() if ln.startswith(f"| `{kind.KIND}` v{kind.VERSION} |")), None)
        assert row is not None, kind.KIND
        assert f"../schemas/{kind.KIND}.v{kind.VERSION}.json" in row
        assert set(re.findall(r"`(\w+)`\??", row.split("|")[4])) >= set(wire.json_schema(kind)["properties"])


def test_no_doc_links_outside_the_repository() -> None:
    for page in [ROOT / "README.md", *(ROOT / "docs").glob("*.md")]:
        assert "../shared" not in page.read_text(), page.name
