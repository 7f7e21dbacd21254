"""The reference pages' settings tables list exactly the fields of the code they document."""

import dataclasses
import re
from pathlib import Path

from magijax.imagine import ImagineConfig
from magijax.occupancy.mapping import MapState
from magijax.planner import PlannerConfig
from magijax.scene import SPLITS

DOCS = Path(__file__).resolve().parents[1] / "docs"


def table_names(page: str) -> set[str]:
    """The backticked names in the first column of every table row of a page."""
    names = set()
    for line in (DOCS / page).read_text().splitlines():
        if line.startswith("| `"):
            names |= set(re.findall(r"`([A-Za-z_][A-Za-z0-9_]*)`", line.split("|")[1]))
    return names


def fields(cls) -> set[str]:
    return {f.name for f in dataclasses.fields(cls)}


def test_imagine_and_map_tables_list_every_field():
    assert fields(ImagineConfig) <= table_names("imagine.md")
    assert fields(MapState) <= table_names("occupancy.md")


def test_planner_config_signature_in_the_docs_is_the_dataclass():
    text = (DOCS / "planner.md").read_text()
    m = re.search(r"PlannerConfig\(([^)]*)\)", text.replace("\n", " "))
    assert m, "docs/planner.md should show PlannerConfig(...)"
    assert {s.strip().split("=")[0] for s in m.group(1).split(",")} == fields(PlannerConfig)


def test_splits_in_the_docs_are_the_code():
    rows = {line.split("|")[1].strip(" `"): line for line in (DOCS / "foundation.md").read_text().splitlines()
            if line.startswith("| `") and line.split("|")[1].strip(" `") in SPLITS}
    assert set(rows) == set(SPLITS)
    for split, scenes in SPLITS.items():
        assert all(s in rows[split] for s in scenes), split
