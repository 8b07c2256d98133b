"""The optional `variant` block of manifest.json is checked like every other field (runtime.manifest)."""
from __future__ import annotations

import json

from runtime.manifest import check_manifest


def _manifest(bundle_dir) -> dict:
    return json.loads((bundle_dir / "manifest.json").read_text())


def test_variant_block_is_optional_and_its_names_graphs_and_tolerances_are_checked(tiny_bundle):
    data = _manifest(tiny_bundle)
    assert "variant" not in data and check_manifest(data) == []
    graph = next(iter(data["graphs"]))
    data["variant"] = {"name": "int8-dynamic", "graphs": {graph: {"choice": "int8-dynamic"}},
                       "tolerances": {"q_p99_points": 1.0}}
    assert check_manifest(data) == []
    data["variant"] = {"name": "int4", "graphs": {"nope": {"choice": "fp32"}, graph: {"choice": "bf16"}},
                       "tolerances": {"q_p99_points": -1.0}}
    problems = "; ".join(check_manifest(data))
    assert "variant.name: 'int4'" in problems
    assert "variant.graphs.nope" in problems and f"variant.graphs.{graph}.choice" in problems
    assert "variant.tolerances.q_p99_points" in problems
